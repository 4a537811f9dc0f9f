"""The command line: outputs, bad input (one line, exit 2, no traceback, no output folder),
and the paper config (smoke on a short horizon; the full run is marked slow)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from avss_jax import cli

OPEN = "configs/open_loop.toml"
PAPER = "configs/paper.toml"


def _fail(capsys, tmp_path, argv, needle):
    out = tmp_path / "never"
    code = cli.main([*argv, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert needle in err, err
    assert not out.exists()
    assert not any(p.name.startswith(".avss-tmp") for p in tmp_path.iterdir())


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    "sets, needle",
    [
        (["plant.mss=300"], "plant.mss"),  # unknown (mistyped) key
        (["plant.ms=-290"], "plant.ms"),  # non-physical
        (["plant.tau=0"], "plant.tau"),
        (["plant.ms=nan"], "plant.ms"),  # NaN
        (["plant.kt='stiff'"], "plant.kt"),  # wrong type
        (["road.kind='pothole'"], "road.kind"),
        (["road.V=0"], "road.V"),
        (["road.lam=-1"], "road.lam"),
        (["sim.Ts=0"], "sim.Ts"),
        (["sim.solver='rk5'"], "sim.solver"),
        (["sim.n_sub=0"], "sim.n_sub"),
        (["sim.adaptive=1"], "sim.adaptive"),
        (["reference.times=[1.0, 0.5, 2.0]"], "reference.times"),
        (["reference.levels=[0.01]"], "reference.levels"),
        (["metrics.y_max=0"], "metrics.y_max"),
        (["bogus.key=1"], "bogus"),
        (["plantms=1"], "--set"),
        (["controllers.nobody.Kp=1"], "nobody"),
    ],
)
def test_bad_config_values(capsys, tmp_path, sets, needle):
    argv = ["run", OPEN]
    for s in sets:
        argv += ["--set", s]
    _fail(capsys, tmp_path, argv, needle)


@pytest.mark.parametrize(
    "sets, needle",
    [
        (["controllers.fbl_fast.poles=[-1.0, -2.0, 3.0, -4.0]"], "controllers.fbl_fast.poles"),  # RHP
        (["controllers.fbl_fast.poles=[-1.0, -2.0, -3.0]"], "exactly 4 poles"),
        (["controllers.fbl_fast.poles=[[-1.0, 2.0], [-1.0, 2.0], -3.0, -4.0]"], "conjugate"),
        (["controllers.pid.Ti=-0.01"], "controllers.pid.Ti"),
        (["controllers.pid.Kp=-3"], "controllers.pid.Kp"),
        (["controllers.pid.direction=2"], "controllers.pid.direction"),
        (["controllers.fbl_fast.g_floor=-1"], "controllers.fbl_fast.g_floor"),
        (["controllers.fbl_fast.prefilter_pole=0"], "controllers.fbl_fast.prefilter_pole"),
        (["controllers.pid.gain=3"], "controllers.pid.gain"),
        (["controllers.pid.u_max=0"], "controllers.pid.u_max"),
    ],
)
def test_bad_controller_settings(capsys, tmp_path, sets, needle):
    argv = ["run", PAPER]
    for s in sets:
        argv += ["--set", s]
    _fail(capsys, tmp_path, argv, needle)


def test_bad_files(capsys, tmp_path):
    _fail(capsys, tmp_path, ["run", str(tmp_path / "missing.toml")], "missing.toml")
    _fail(capsys, tmp_path, ["run", _write(tmp_path, "[plant\nms = 1")], "invalid TOML")
    _fail(
        capsys,
        tmp_path,
        ["run", _write(tmp_path, "[[controllers]]\nname='a'\nkind='lqr'\n")],
        "controllers.a.kind",
    )
    _fail(
        capsys,
        tmp_path,
        [
            "run",
            _write(
                tmp_path, "[[controllers]]\nname='a'\nkind='none'\n[[controllers]]\nname='a'\nkind='none'\n"
            ),
        ],
        "duplicate",
    )


def test_bad_config_subprocess_has_no_traceback(tmp_path):
    out = tmp_path / "o"
    r = subprocess.run(
        [sys.executable, "-m", "avss_jax.cli", "run", OPEN, "--out", str(out), "--set", "plant.ms=-1"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1
    assert not out.exists()


def _recompute_J(d, name, y_max, u_max):
    e = (d[f"{name}.y"] - d["y_ref"]) / y_max
    return float(np.mean(e**2 + (d[f"{name}.u"] / u_max) ** 2))


def test_paper_config_smoke(tmp_path):
    """configs/paper.toml on a shortened horizon (CI smoke)."""
    out = tmp_path / "paper"
    code = cli.main(["run", PAPER, "--out", str(out), "--set", "sim.t_final=1.2", "--ensemble", "0"])
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert {"pid", "pid_zn", "fbl_paper", "fbl_fast"} <= set(m)
    d = np.load(out / "trajectories.npz")
    assert d["t"].shape == (1200,)
    for name, mm in m.items():
        for k in (
            "J",
            "rise_time_s",
            "overshoot_pct",
            "steady_state_error_pct",
            "control_peak_pct",
            "status",
            "n_saturated",
        ):
            assert k in mm
        assert mm["J"] == pytest.approx(_recompute_J(d, name, 0.1, 1e-3), rel=1e-12)
    assert (out / "table4.md").read_text().count("|") > 20
    for f in ("road", "travel", "control"):
        assert (out / "figures" / f"{f}.png").stat().st_size > 1000


@pytest.mark.slow
def test_paper_config_full(tmp_path):
    out = tmp_path / "paper"
    assert cli.main(["run", PAPER, "--out", str(out), "--ensemble", "0"]) == 0  # ensemble: test_reproduce
    m = json.loads((out / "metrics.json").read_text())
    d = np.load(out / "trajectories.npz")
    for name in m:
        n = m[name]["k_fail"]  # a failed run's J covers the samples before its failure (J_partial)
        part = {k: v[:n] for k, v in d.items() if k.startswith(f"{name}.") or k == "y_ref"}
        assert m[name]["J_partial"] == (m[name]["status"] != "ok")
        assert m[name]["J"] == pytest.approx(_recompute_J(part, name, 0.1, 1e-3), rel=1e-12)
    fast = m["fbl_fast"]
    assert fast["status"] == "ok"
    assert fast["J"] < m["pid"]["J"] and fast["J"] < m["pid_zn"]["J"]
    assert fast["rise_time_s"] <= 0.1 and fast["overshoot_pct"] <= 5.0 and fast["meets_requirements"]
    # the paper's poles (39) are far too slow: reported, not hidden
    assert m["fbl_paper"]["J"] > fast["J"]
