"""The ISO 2631-1 Wk weighting against the standard's table, the passive baseline
against an independent SciPy oracle, and the comfort / road-holding metrics recomputed by hand."""

import numpy as np
import pytest
import scipy.signal as ss
from helpers import TABLE1
from scipy.integrate import solve_ivp

from avss_jax import cli
from avss_jax.config import ConfigError, build, resolve
from avss_jax.model.comfort import weighted_rms, wk_analog, wk_filter, wk_response, wk_sos
from avss_jax.sim.experiment import evaluate_jit
from avss_jax.sim.metrics import ratios_to_passive

# ISO 2631-1:1997, Table 3 ("Principal frequency weightings in one-third octaves"), column Wk,
# weighting factor x 1000, one-third-octave bands 0.5-80 Hz (band numbers -3 .. 19; the exact
# band centre is 10^(x/10) Hz, the standard's tabulated values are computed there).
WK_TABLE = {
    0.5: 418,
    0.63: 459,
    0.8: 477,
    1.0: 482,
    1.25: 484,
    1.6: 494,
    2.0: 531,
    2.5: 631,
    3.15: 804,
    4.0: 967,
    5.0: 1039,
    6.3: 1054,
    8.0: 1036,
    10.0: 988,
    12.5: 902,
    16.0: 768,
    20.0: 636,
    25.0: 513,
    31.5: 405,
    40.0: 314,
    50.0: 246,
    63.0: 186,
    80.0: 132,
}
F_EXACT = 10 ** (np.arange(-3, 20) / 10)
TABLE = np.array(list(WK_TABLE.values())) / 1000


def _db(a, b):
    return 20 * np.log10(np.abs(a) / np.abs(b))


def test_wk_matches_the_standards_table():
    assert len(WK_TABLE) == F_EXACT.size
    assert np.max(np.abs(_db(wk_analog(F_EXACT), TABLE))) < 0.2  # the analogue filter of Annex A
    for Ts in (1e-3, 5e-4):  # the digital filter the metrics run
        assert np.max(np.abs(_db(wk_response(F_EXACT, Ts), TABLE))) < 0.5
    # and the time-domain scan: steady-state sine amplitude through `wk_filter`
    Ts = 1e-3
    t = np.arange(int(12 / Ts)) * Ts
    for f, g in [(0.5, 0.418), (1.0, 0.482), (5.0, 1.039), (12.5, 0.902), (50.0, 0.246), (80.0, 0.132)]:
        fe = F_EXACT[np.argmin(np.abs(F_EXACT - f))]
        y = np.asarray(wk_filter(np.sin(2 * np.pi * fe * t), Ts))[t > 8]
        tt = t[t > 8]
        amp = np.hypot(*(2 * np.mean(y * fn(2 * np.pi * fe * tt)) for fn in (np.sin, np.cos)))
        assert abs(_db(amp, g)) < 0.5, (f, amp, g)


def test_wk_scan_equals_scipy_sosfilt_and_rms():
    x = np.random.default_rng(0).normal(size=3000)
    y = np.asarray(wk_filter(x, 1e-3))
    assert np.max(np.abs(y - ss.sosfilt(wk_sos(1e-3), x))) < 1e-10
    valid = np.arange(3000) < 2000
    assert np.isclose(float(weighted_rms(x, 1e-3, valid)), np.sqrt(np.mean(y[:2000] ** 2)), rtol=1e-12)


def _passive_oracle(t_eval, a=0.11, V=30.0, lam=7.5, t_start=1.25):
    """The bypassed quarter car written out independently: two masses, the Table 1 spring and
    damper of eqs (1)-(2), the tyre, the eq (5) bump; no hydraulics."""
    p = TABLE1

    def road(t):
        s = t - t_start
        return 0.5 * a * (1 - np.cos(2 * np.pi * V * s / lam)) if 0 <= s <= lam / V else 0.0

    def f(t, z):
        x1, x2, x3, x4 = z
        d, v = x2 - x1, x4 - x3
        F = p["ks_lin"] * d + p["ks_nl"] * d**3 + p["bs_lin"] * v - p["bs_sym"] * abs(v)
        F += p["bs_nl"] * np.sign(v) * np.sqrt(abs(v))
        return [x3, x4, F / p["ms"], (-F - p["kt"] * (x2 - road(t))) / p["mu"]]

    sol = solve_ivp(
        f, (0, t_eval[-1]), np.zeros(4), method="DOP853", t_eval=t_eval, rtol=1e-10, atol=1e-12, max_step=1e-3
    )
    return sol.y[1] - sol.y[0]


def _run(road, controllers, t_final=5.0):
    cfg = resolve({"road": road, "sim": {"t_final": t_final}, "controllers": controllers})
    scen = build(cfg)
    return scen, {
        n: evaluate_jit(scen.plant, scen.road, c, scen.reference, scen.sim, scen.metrics)
        for n, c in scen.controllers.items()
    }


def test_passive_is_the_spring_and_damper_alone():
    scen, res = _run({"kind": "bump"}, [{"name": "p", "kind": "passive"}, {"name": "n", "kind": "none"}], 3.0)
    sol, m = res["p"]
    assert np.all(np.asarray(sol.x[:, 4]) == 0)  # no pressure builds with the bypass open
    y = _passive_oracle(np.asarray(sol.t))
    assert np.max(np.abs(np.asarray(sol.y) - y)) < 1e-5  # exact sqrt|v| damper: RK4 at ~order 1.5
    assert 0.07 < float(m["travel_max"]) < 0.09
    # the locked strut (kind "none") is not a passive suspension: 10x the peak tyre load
    assert float(res["n"][1]["tyre_load_ratio_peak"]) > 5 * float(m["tyre_load_ratio_peak"])


def test_comfort_metrics_recomputed_by_hand():
    ctrls = [{"name": "passive", "kind": "passive"}, {"name": "pid", "kind": "pid"}]
    scen, res = _run({"kind": "iso8608", "road_class": "C", "V": 20.0}, ctrls, 2.0)
    p = scen.plant
    static = (float(p.ms) + float(p.mu)) * 9.81
    for name, (sol, m) in res.items():
        x, w = np.asarray(sol.x), np.asarray(sol.w)
        defl = x[:, 1] - w
        load = float(p.kt) * defl / static  # > 1: past the static load in tension, lifted off
        assert np.isclose(float(m["tyre_load_rms_ratio"]), np.sqrt(np.mean(load**2)), rtol=1e-10)
        assert np.isclose(float(m["tyre_load_ratio_peak"]), np.max(np.abs(load)), rtol=1e-10)
        assert np.isclose(float(m["time_off_ground_s"]), 1e-3 * np.sum(load > 1), atol=1e-12)
        assert np.isclose(float(m["travel_rms"]), np.sqrt(np.mean(np.asarray(sol.y) ** 2)), rtol=1e-10)
        assert np.isclose(float(m["travel_limit_use"]), float(m["travel_max"]) / 0.1, rtol=1e-12)
        d, v = x[:, 1] - x[:, 0], x[:, 3] - x[:, 2]  # the body acceleration from eq (1)
        F = (
            TABLE1["ks_lin"] * d
            + TABLE1["ks_nl"] * d**3
            + TABLE1["bs_lin"] * v
            - TABLE1["bs_sym"] * np.abs(v)
        )
        F += TABLE1["bs_nl"] * np.sign(v) * np.sqrt(np.abs(v)) + TABLE1["A"] * x[:, 4]
        aw = np.sqrt(np.mean(ss.sosfilt(wk_sos(1e-3), F / TABLE1["ms"]) ** 2))
        assert np.isclose(float(m["body_acc_wk_rms"]), aw, rtol=1e-9)
    assert float(res["pid"][1]["time_off_ground_s"]) > 0  # the stiff strut lifts the wheel
    r = ratios_to_passive(res["pid"][1], res["passive"][1])
    for k, v in r.items():
        assert np.isclose(float(v), float(res["pid"][1][k]) / float(res["passive"][1][k]), rtol=1e-12)
    assert float(r["body_acc_wk_rms"]) > 2  # the stiff strut is far worse than passive


def test_bypass_is_validated(capsys, tmp_path):
    with pytest.raises(ConfigError, match=r"plant.bypass: .*\[0, 1\]"):
        resolve({"plant": {"bypass": 2.0}})
    code = cli.main(
        ["run", "configs/open_loop.toml", "--set", "plant.bypass=-1", "--out", str(tmp_path / "x")]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("avss: error: plant.bypass")
