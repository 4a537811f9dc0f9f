"""The optimal-control bound (`avss_jax.studies.bound`, `avss bound`): its gradient equals finite
differences, a controller's recorded input replays its own run exactly, and the descent from it
ends below that controller: the bound is never above a controller it starts from."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avss_jax.cli.common import read_config
from avss_jax.sim.experiment import evaluate_jit
from avss_jax.studies.bound import BoundSettings, Scenario, exact_metrics, loss, solve, theta_of

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, "configs", "comfort_iso.toml")


def _scenario(t_final, road_class="B"):
    sets = [f'road.road_class="{road_class}"', "reference.levels=[0.0,0.0,0.0]", f"sim.t_final={t_final}"]
    _, sc = read_config(CONFIG, sets, scenario=True)
    return sc, Scenario(sc.plant, sc.road, sc.reference, sc.sim, sc.metrics)


@pytest.mark.parametrize("objective", ["comfort", "J"])
def test_bound_gradient_matches_finite_differences(objective):
    """Reverse mode through the checkpointed loop against central differences along random
    directions, on a 0.2 s horizon (200 inputs), from a part-open valve."""
    _, scen = _scenario(0.2)
    settings = BoundSettings(objective=objective)
    f = eqx.filter_jit(lambda th: loss(th, scen, settings)[0])
    g = eqx.filter_jit(jax.grad(lambda th: loss(th, scen, settings)[0]))
    rng = np.random.default_rng(1)
    th = jnp.asarray(0.5 * rng.standard_normal(scen.sim.n_steps))
    grad = np.asarray(g(th))
    assert np.all(np.isfinite(grad)) and np.linalg.norm(grad) > 0
    h = 1e-4
    for _ in range(3):
        d = rng.standard_normal(th.shape[0])
        d /= np.linalg.norm(d)
        fd = (float(f(th + h * d)) - float(f(th - h * d))) / (2 * h)
        assert abs(grad @ d - fd) <= 1e-4 * abs(fd) + 1e-9 * np.linalg.norm(grad), (grad @ d, fd)


def test_bound_beats_the_controller_it_starts_from():
    """On 1 s of ISO 8608 class B at 20 m/s: the recorded input of the best active controller
    (lowest a_w among those of the config that run this actuator) replays its run to rounding,
    and 15 L-BFGS iterations from it lower a_w on the exact plant below 0.95x it (the best is the
    comfort law `preview`: 0.92x measured)."""
    sc, scen = _scenario(1.0)
    runs = {}
    for name, c in sc.controllers.items():
        if name in ("passive", "npc") or c.acting_on(sc.plant) is not sc.plant:
            continue
        sol, m = evaluate_jit(sc.plant, sc.road, c, sc.reference, sc.sim, sc.metrics)
        if int(m["status"]) == 0:
            runs[name] = (sol, float(m["body_acc_wk_rms"]))
    best = min(runs, key=lambda n: runs[n][1])
    sol, aw = runs[best]
    replayed = float(exact_metrics(sol.u, scen)["body_acc_wk_rms"])
    assert abs(replayed - aw) <= 1e-9 * aw, (best, replayed, aw)
    res = solve(scen, sol.u, BoundSettings(iterations=15))
    assert res.start_value == pytest.approx(aw, rel=1e-9)
    assert res.value < 0.95 * aw, (best, res.value, aw)
    assert int(res.metrics["status"]) == 0 and float(res.metrics["time_off_ground_s"]) == 0.0
    assert np.max(np.abs(res.u)) <= float(sc.plant.u_max)


def test_theta_of_inverts_the_input_map():
    u = jnp.linspace(-0.9e-3, 0.9e-3, 7)
    assert np.allclose(1e-3 * np.tanh(np.asarray(theta_of(u, 1e-3))), np.asarray(u), rtol=1e-12)


def test_bound_command_writes_its_outputs(tmp_path):
    """`avss bound` end to end on 0.3 s: bound.json with the bound below every controller that
    runs this actuator, the loss figure and the input."""
    out = tmp_path / "b"
    cmd = [
        sys.executable, "-m", "avss_jax.cli", "bound", CONFIG, "--out", str(out), "--iterations", "5",
        "--set", "sim.t_final=0.3", "--set", "reference.levels=[0.0,0.0,0.0]", "--quiet",
    ]  # fmt: skip
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    d = json.loads((out / "bound.json").read_text())
    assert d["objective"] == "comfort" and d["bound"]["status"] == "ok"
    assert d["below_every_controller"] and "passive" in d["controllers"]
    assert (out / "figures" / "loss.png").stat().st_size > 0 and (out / "input.npz").exists()
    bad = subprocess.run([*cmd[:-1], "--start", "nope"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--start" in bad.stderr
