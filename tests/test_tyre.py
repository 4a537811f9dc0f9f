"""The unilateral tyre (`plant.tyre = "unilateral"`, `model.plant.tyre_force`): against the SciPy
oracle through a bump that lifts the wheel, identical to the paper's linear tyre while the wheel is
on the road, and its tyre load never pulls."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from helpers import scipy_open_loop

import avss_jax as av
from avss_jax import cli
from avss_jax.model.plant import outputs

# the locked strut (valve closed) through a 15 cm eq (5) bump at 30 m/s: the wheel leaves the road
BUMP = av.Bump(a=0.15)


def _open_loop(tyre, road=BUMP, t_final=2.5, n_sub=1):
    p = av.PlantParams(tyre=tyre)
    sim = av.Simulator(t_final=t_final, n_sub=n_sub)
    return av.simulate_jit(p, road, av.OpenLoop(), av.StepSequence(), sim), p


def test_unilateral_tyre_matches_scipy_and_lifts_off():
    """The exact plant with the unilateral tyre against solve_ivp: the travel within 1e-6 m at the
    default step, and the wheel (which flies ~0.57 m) within 1e-6 m with 16 RK4 sub-steps (the
    kink at lift-off costs RK4 its order: 1.8e-5 m at 1, 1.1e-6 at 4, 6.8e-8 at 16 measured); the
    wheel leaves the road (the linear tyre's run differs by more than a millimetre), and the
    reported tyre load never goes below minus the static load where the linear one does."""
    s, p = _open_loop("unilateral")
    t = np.asarray(s.t)
    X = scipy_open_loop(t, a=0.15, unilateral=True)
    assert np.abs((X[:, 1] - X[:, 0]) - np.asarray(s.y)).max() <= 1e-6
    fine, _ = _open_loop("unilateral", n_sub=16)
    assert np.abs(X[:, 1] - np.asarray(fine.x)[:, 1]).max() <= 1e-6
    lin, _ = _open_loop("linear")
    assert np.abs(np.asarray(lin.x)[:, 1] - np.asarray(s.x)[:, 1]).max() > 1e-3
    static = float((p.ms + p.mu) * 9.81)
    w = np.asarray([float(BUMP(tk)) for tk in t])
    load = np.asarray(outputs(s.x, jnp.asarray(w), p)["tyre_load"])
    assert load.min() >= -static * (1 + 1e-12)
    assert (
        np.asarray(outputs(lin.x, jnp.asarray(w), dataclasses.replace(p, tyre="linear"))["tyre_load"]).min()
        < -static
    )
    m = av.evaluate_jit(
        p, BUMP, av.OpenLoop(), av.StepSequence(), av.Simulator(t_final=2.5), av.MetricSettings()
    )[1]
    assert float(m["time_off_ground_s"]) > 0


def test_unilateral_tyre_is_the_linear_one_on_the_road():
    """On a road that never lifts the wheel (a 1 cm bump), both tyres give the same bits."""
    a, _ = _open_loop("unilateral", av.Bump(a=0.01))
    b, _ = _open_loop("linear", av.Bump(a=0.01))
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))


def test_bad_tyre_is_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["run", "configs/open_loop.toml", "--set", 'plant.tyre="flat"', "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("avss: error: plant.tyre"), err
    assert not out.exists()
