"""Perturbation ensembles (`avss run --ensemble N`) and the tuner's selection pieces."""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SHORT_BUMP

from avss_jax import cli
from avss_jax.config import build, resolve
from avss_jax.model.params import PlantParams
from avss_jax.model.roads import Bump
from avss_jax.sim.ensemble import evaluate_members, perturb, spread
from avss_jax.sim.experiment import evaluate_jit
from avss_jax.studies.tune import make_optimizer
from avss_jax.studies.tune_scenarios import jitter, make_scenarios
from avss_jax.studies.tune_validation import _score

SHORT = (
    SHORT_BUMP
    + """
[[controllers]]
name = "fbl"
kind = "fbl"
poles = [-60.0, -60.0, -69.0, -69.0]
[[controllers]]
name = "none"
kind = "none"
"""
)


def test_perturb_moves_every_field_and_state_by_at_most_rel():
    p = PlantParams()
    plants, x0 = perturb(p, 16, rel=1e-9, seed=3)
    assert x0.shape == (16, 6)
    for f in dataclasses.fields(p):
        if f.metadata.get("static", False):  # `tyre`: the program, not a value
            assert getattr(plants, f.name) == getattr(p, f.name)
            continue
        nominal = float(getattr(p, f.name))
        vals = np.asarray(getattr(plants, f.name))
        assert vals.shape == (16,)
        if nominal != 0:
            rel = np.abs(vals / nominal - 1)
            assert np.all(rel <= 1e-9 * (1 + 1e-6)) and np.any(rel > 1e-11), f.name
    scale = np.array([0.1, 0.1, 1.0, 1.0, float(p.Ps), float(p.x6_max)])
    assert np.all(np.abs(np.asarray(x0)) <= 1e-9 * scale) and np.all(np.abs(np.asarray(x0)) > 0)
    # seeded: the same seed gives the same members, another seed others
    np.testing.assert_array_equal(np.asarray(perturb(p, 16, 1e-9, 3)[1]), np.asarray(x0))
    assert not np.array_equal(np.asarray(perturb(p, 16, 1e-9, 4)[1]), np.asarray(x0))


def test_members_at_rel_zero_equal_the_nominal_run():
    sc = build(resolve(tomllib.loads(SHORT)))
    plants, x0 = perturb(sc.plant, 3, rel=0.0)
    for name in ("none", "fbl"):
        ctrl = sc.controllers[name]
        m = evaluate_members(plants, x0, sc.road, ctrl, sc.reference, sc.sim, sc.metrics)
        _, m0 = evaluate_jit(sc.plant, sc.road, ctrl, sc.reference, sc.sim, sc.metrics)
        # vmapped against single: the loops out of saturation agree to rounding
        np.testing.assert_allclose(np.asarray(m["J"]), float(m0["J"]), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(m["travel_max"]), float(m0["travel_max"]), rtol=1e-9)


def _members(meets, rise):
    n = len(meets)
    return {
        "J": np.linspace(0.1, 0.2, n),
        "rise_time_s": np.asarray(rise, dtype=float),
        "overshoot_pct": np.full(n, 2.0),
        "steady_state_error_pct": np.zeros(n),
        "control_peak_pct": np.full(n, 100.0),
        "travel_max": np.full(n, 0.03),
        "settle_dev": np.full(n, 5e-4),
        "meets_requirements": np.asarray(meets),
        "status": np.zeros(n, dtype=int),
    }


def test_spread_and_verdict():
    s = spread(_members([True, True, True], [0.09, 0.095, 0.092]), nominal_meets=True)
    assert s["verdict"] == "met" and s["n_meet"] == 3 and s["n"] == 3
    assert s["rise_time_s"] == {"min": 0.09, "median": 0.092, "max": 0.095}
    assert s["J"]["min"] == pytest.approx(0.1) and s["J"]["max"] == pytest.approx(0.2)
    assert spread(_members([True, False, True], [0.09] * 3), True)["verdict"] == "fragile"
    assert spread(_members([True, True, True], [0.09] * 3), False)["verdict"] == "fragile"
    assert spread(_members([False] * 3, [0.09] * 3), False)["verdict"] == "not met"
    # a step that never rose (NaN) is the worst member, and JSON gets null, not Infinity
    s = spread(_members([False, True], [np.nan, 0.09]), True)
    assert s["rise_time_s"]["max"] is None and s["rise_time_s"]["min"] == 0.09
    json.dumps(s, allow_nan=False)


def test_run_ensemble_writes_spread_to_metrics_and_table4(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(SHORT)
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), "--ensemble", "3"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for name in ("fbl", "none"):
        e = m[name]["ensemble"]
        assert e["n"] == 3 and e["rel"] == 1e-9 and e["verdict"] in ("met", "fragile", "not met")
        assert e["J"]["min"] <= e["J"]["median"] <= e["J"]["max"]
    # the open loop is not chaotic: 1e-9 noise moves J by about that much
    assert m["none"]["ensemble"]["J"]["max"] == pytest.approx(m["none"]["J"], rel=1e-6)
    assert m["none"]["ensemble"]["verdict"] == "not met"  # the open loop does not track
    table = (out / "table4.md").read_text()
    assert "Ensemble: members meeting" in table and "ensemble of 3 runs" in table
    assert "ensemble of 3 (rel 1e-09)" in capsys.readouterr().out
    assert "ensemble" in (out / "config.toml").read_text()
    # the config key does the same as the flag
    cfg.write_text(SHORT + "\n[ensemble]\nn = 2\n")
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "o2")]) == 0
    assert json.loads((tmp_path / "o2" / "metrics.json").read_text())["fbl"]["ensemble"]["n"] == 2


@pytest.mark.parametrize(
    "args, key",
    [
        (["--set", "ensemble.n=-1"], "ensemble.n"),
        (["--ensemble", "5000"], "ensemble.n"),
        (["--set", "ensemble.rel=0.5"], "ensemble.rel"),
        (["--set", "ensemble.rel='x'"], "ensemble.rel"),
        (["--set", "ensemble.seed=-2"], "ensemble.seed"),
        (["--set", "ensemble.size=3"], "ensemble.size"),
    ],
)
def test_bad_ensemble_keys_exit_2(tmp_path, capsys, args, key):
    cfg = tmp_path / "c.toml"
    cfg.write_text(SHORT)
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"avss: error: {key}") and "\n" not in err, err
    assert not os.path.exists(out)


def test_jitter_keeps_member_zero_and_bounds_the_others():
    plants, roads, _ = make_scenarios(PlantParams(), Bump(), V=[20.0, 30.0])
    jp, jr = jitter(plants, roads, 4, t_start=0.005, V=0.01, seed=0)
    V, t0 = np.asarray(jr.V), np.asarray(jr.t_start)
    assert V.shape == (8,) and np.asarray(jp.ms).shape == (8,)
    np.testing.assert_array_equal(V[[0, 4]], [20.0, 30.0])
    np.testing.assert_array_equal(t0[[0, 4]], [1.25, 1.25])
    base = np.repeat([20.0, 30.0], 4)
    assert np.all(np.abs(V / base - 1) <= 0.01) and np.all(np.abs(t0 - 1.25) <= 0.005)
    assert len(set(V.tolist())) == 8
    one = jitter(plants, roads, 1, 0.005, 0.01)[1]
    np.testing.assert_array_equal(np.asarray(one.V), [20.0, 30.0])


def test_selection_order_and_optimizer_cache():
    feasible = {"feasible": True, "J_mean": 0.3, "rise_max": 0.09, "overshoot_max": 3.0}
    better = dict(feasible, J_mean=0.2)
    close = {"feasible": False, "J_mean": 0.1, "rise_max": 0.096, "overshoot_max": 3.0}
    far = dict(close, overshoot_max=40.0)
    order = sorted([far, feasible, close, better], key=lambda v: _score(v, 0.095, 4.0))
    assert order == [better, feasible, close, far]
    # equal settings give the same optax object, so tune's jitted step does not recompile
    assert make_optimizer("adam", 0.03, 1.0, "cosine", 60) is make_optimizer("adam", 0.03, 1.0, "cosine", 60)
    sched = make_optimizer("sgd", 1.0, 0.0, "cosine", 10)
    state = sched.init(jnp.zeros(1))
    steps = []
    for _ in range(11):
        upd, state = sched.update(jnp.ones(1), state)
        steps.append(-float(upd[0]))
    assert steps[0] == pytest.approx(1.0) and steps[-1] == pytest.approx(0.1) and steps[5] < steps[0]
