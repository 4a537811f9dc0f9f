"""The road-preview comfort law (`controllers.preview`, `studies.comfort_tune`): the loop hands it the
road ahead, in one trajectory and in a batch; the imitation fit recovers a law from its own run;
the comfort objective's gradient equals finite differences; the shipped law beats the passive car
on class B and contracts."""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avss_jax.cli.common import read_config
from avss_jax.config import build
from avss_jax.controllers.preview import ROAD_SCALE, Preview
from avss_jax.model.roads import Sine
from avss_jax.sim.experiment import batch_axes, evaluate_jit
from avss_jax.sim.loop import no_axes, run
from avss_jax.studies import comfort_tune
from avss_jax.studies.tune_settings import TuneSettings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMFORT = os.path.join(ROOT, "configs", "comfort_iso.toml")
NO_STEPS = "reference.levels=[0.0,0.0,0.0]"


def _class_b(t_final):
    sets = ['road.road_class="B"', "road.V=20.0", NO_STEPS, f"sim.t_final={t_final}"]
    return read_config(COMFORT, sets, scenario=True)[1]


def test_the_loop_hands_the_controller_the_road_ahead():
    """With one tap and no feedback, `u = u_max tanh(F (w(t + s) - w(t)) / W)` at every sample:
    the recorded input is that function of the road itself, for a single run and for every
    member of a batch over road frequencies (component-major layout)."""
    sc = _class_b(0.3)
    ctrl = Preview(gains=jnp.zeros(6), taps=jnp.asarray([0.7]), spacing=0.013, u_max=1e-3)
    assert ctrl.preview() == (0.013,)
    road = Sine(amplitude=0.01, freq=3.0)
    t = np.arange(sc.sim.n_steps) * sc.sim.Ts

    def expect(rd):
        ahead = np.asarray(jax.vmap(rd)(t + 0.013)) - np.asarray(jax.vmap(rd)(t))
        return 1e-3 * np.tanh(0.7 * ahead / ROAD_SCALE)

    out = run(sc.plant, road, ctrl, sc.reference, sc.sim, record=True)
    np.testing.assert_allclose(np.asarray(out.outs[2]), expect(road), rtol=1e-12, atol=1e-18)
    freqs = jnp.asarray([1.0, 3.0, 7.0])
    roads = Sine(amplitude=jnp.full(3, 0.01), freq=freqs, t_start=jnp.zeros(3))
    axes = (no_axes(sc.plant), batch_axes(roads, lambda a: a), no_axes(ctrl), no_axes(sc.reference))
    out = run(sc.plant, roads, ctrl, sc.reference, sc.sim, batch=3, axes=axes, record=True)
    for i, f in enumerate([1.0, 3.0, 7.0]):
        np.testing.assert_allclose(
            np.asarray(out.outs[2])[:, i], expect(Sine(amplitude=0.01, freq=f)), rtol=1e-12, atol=1e-18
        )


def test_imitation_recovers_a_law_from_its_own_run():
    """The ridge fit (`imitate`, ridge ~0) of a preview law's own exact-plant run gives back its
    gains and taps: the regressors are the ones the law reads."""
    sc = _class_b(1.0)
    rng = np.random.default_rng(0)
    true = Preview(
        gains=jnp.asarray(0.3 * rng.standard_normal(6)),
        taps=jnp.asarray(0.3 * rng.standard_normal(8)),
        spacing=0.01,
    )
    sol, m = evaluate_jit(sc.plant, sc.road, true, sc.reference, sc.sim, sc.metrics)
    assert int(m["status"]) == 0
    start = Preview(gains=jnp.zeros(6), taps=jnp.zeros(8), spacing=0.01)
    fit = comfort_tune.imitate(start, [(sol.t, sol.x, sol.u, sc.road)], 1e-3, t_skip=0.0, ridge=1e-14)
    np.testing.assert_allclose(np.asarray(fit.gains), np.asarray(true.gains), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fit.taps), np.asarray(true.taps), rtol=1e-5, atol=1e-6)


def test_comfort_gradient_matches_finite_differences():
    """Reverse mode through the checkpointed loop against central differences along random
    directions in gain space, on 0.6 s of class B (two roads)."""
    sc = _class_b(0.6)
    ctrl = sc.controllers["preview"]
    roads, _ = _two_roads(sc)
    problem = comfort_tune.ComfortProblem.make(ctrl, sc.plant, roads, roads, sc.reference, sc.sim, sc.metrics)
    settings = TuneSettings(w_comfort=1.0, w_tyre=0.3, gradient="reverse")
    f = eqx.filter_jit(lambda th: comfort_tune.objective(th, problem, settings)[0])
    g = np.asarray(
        eqx.filter_jit(jax.grad(lambda th: comfort_tune.objective(th, problem, settings)[0]))(
            problem.theta0()
        )
    )
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    rng = np.random.default_rng(2)
    th, h = problem.theta0(), 1e-4
    for _ in range(3):
        d = rng.standard_normal(th.shape[0])
        d /= np.linalg.norm(d)
        fd = (float(f(th + h * d)) - float(f(th - h * d))) / (2 * h)
        assert abs(g @ d - fd) <= 1e-4 * abs(fd) + 1e-8, (g @ d, fd)


def _two_roads(sc):
    from avss_jax.cli.tune_comfort import _roads

    cfg, _ = read_config(COMFORT, ['road.road_class="B"', "road.V=20.0"], scenario=True)
    return _roads(cfg["road"], [0, 1], [20.0])


def _passive_and_preview(road_class, ms_rel=0.0):
    sets = [f'road.road_class="{road_class}"', "road.V=20.0", NO_STEPS]
    cfg, _ = read_config(COMFORT, sets, scenario=True)
    cfg["plant"]["ms"] = float(cfg["plant"]["ms"]) * (1 + ms_rel)
    sc = build(cfg)
    return {
        n: evaluate_jit(sc.plant, sc.road, sc.controllers[n], sc.reference, sc.sim, sc.metrics)
        for n in ("passive", "preview")
    }


def test_shipped_preview_beats_passive_on_class_b():
    """configs/comfort_iso.toml's preview law (from `avss tune configs/tune_preview.toml`) on 5 s
    of ISO 8608 class B at 20 m/s with no travel steps: Wk-weighted body acceleration below the
    passive car's, RMS dynamic tyre load at most 1.1x passive's, status ok (measured: 0.75x and
    0.74x)."""
    runs = _passive_and_preview("B")
    (_, m), (_, p) = runs["preview"], runs["passive"]
    assert int(m["status"]) == 0
    assert float(m["body_acc_wk_rms"]) < float(p["body_acc_wk_rms"])
    assert float(m["tyre_load_rms_ratio"]) <= 1.1 * float(p["tyre_load_rms_ratio"])


@pytest.mark.parametrize("road_class", ["B", "C"])
def test_preview_loop_contracts(road_class):
    """A 1e-14 relative change of the sprung mass moves the preview law's travel by at most
    1e-9 m over 5 s of class B and of class C (where the valve saturates) at 20 m/s."""
    y0 = np.asarray(_passive_and_preview(road_class)["preview"][0].y)
    y1 = np.asarray(_passive_and_preview(road_class, 1e-14)["preview"][0].y)
    assert float(np.max(np.abs(y1 - y0))) <= 1e-9


TUNE = os.path.join(ROOT, "configs", "tune_preview.toml")
TINY = ["sim.t_final=0.6", "tune.iterations=2", "tune.members=1", "tune.validate_members=2"]


def _sets(extra=()):
    return [a for s in (*TINY, *extra) for a in ("--set", s)]


def test_tune_preview_command_descends_and_writes_a_runnable_config(tmp_path, capsys):
    """`avss tune configs/tune_preview.toml` on 0.6 s, from the bound's fit (2 L-BFGS iterations):
    the history, the validation before and after, and a `tuned.toml` whose preview gains are the
    selected iterate's and which `avss run` reads; the selected iterate scores no worse on the
    validation roads than the start."""
    import json
    import tomllib

    from avss_jax import cli

    out = os.path.join(tmp_path, "out")
    assert cli.main(["tune", TUNE, "--out", out, "--quiet", *_sets(["tune.bound_iterations=2"])]) == 0
    with open(os.path.join(out, "metrics.json")) as f:
        m = json.load(f)
    assert m["start"]["kind"] == "bound" and m["start"]["bound_a_w"] > 0
    assert m["after"]["n"] == 2 and len(m["roads"]["validation"]) == 2
    b, a = m["before"], m["after"]
    assert a["feasible"] or not b["feasible"]
    if a["feasible"] == b["feasible"]:
        assert a["score"] <= b["score"]
    with open(os.path.join(out, "history.csv")) as f:
        assert len(f.read().strip().splitlines()) == 1 + 3
    assert os.path.exists(os.path.join(out, "figures", "loss.png"))
    with open(os.path.join(out, "tuned.toml"), "rb") as f:
        tuned = tomllib.load(f)
    c = next(c for c in tuned["controllers"] if c["name"] == "preview")
    assert len(c["gains"]) == 6 and len(c["taps"]) == 20 and m["selection"]["iteration"] >= 0
    _, sc = read_config(os.path.join(out, "tuned.toml"), scenario=True)
    np.testing.assert_array_equal(np.asarray(sc.controllers["preview"].gains), np.asarray(c["gains"]))
    assert "selected iteration" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, key",
    [
        (["tune.factors=['real','real','real','real']"], "tune.factors"),
        (["tune.start='zero'"], "tune.start"),
        (["tune.validate_members=0"], "tune.validate_members"),
        (["tune.tyre_target=-1.0"], "tune.tyre_target"),
    ],
)
def test_bad_preview_tune_keys_exit_2(tmp_path, capsys, extra, key):
    from avss_jax import cli

    out = os.path.join(tmp_path, "out")
    assert cli.main(["tune", TUNE, "--out", out, *_sets(extra)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"avss: error: {key}"), err
    assert not os.path.exists(out)


def test_the_one_sample_linear_loop_refuses_a_preview_law():
    """The Bode study's one-sample linear loop has no road ahead: it refuses the preview law in
    one line instead of failing inside its step."""
    from avss_jax.model.params import PlantParams
    from avss_jax.sim.transmissibility import linear_loop

    with pytest.raises(ValueError, match="reads the road ahead"):
        linear_loop(PlantParams(), Preview(), 1e-3)
