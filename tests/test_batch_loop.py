"""`avss_jax.sim.batch_loop`: the online-metrics loop equals simulate + compute_metrics."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import avss_jax as av
from avss_jax.model.poles import to_arrays
from avss_jax.sim.batch_loop import FULL_KEYS, batch_axes, batch_metrics, loop_metrics

SIM = av.Simulator(t_final=2.0)  # the bump (1.25-1.5 s) and the first step (0.5 s) inside
REF = av.StepSequence()
ST = av.MetricSettings()
PLANT = av.PlantParams()
KEYS = FULL_KEYS + ("n_g_floor", "n_saturated")
# Where the loop is not chaotic (the open loop; the PID; the FBL without the bump) the sums
# agree to rounding; sequential here, pairwise in compute_metrics.
RTOL = 1e-9


def _ctrl(kind, plant=PLANT):
    if kind == "none":
        return av.OpenLoop()
    if kind == "pid":
        return av.PID()
    return av.FBL(plant.smoothed(), *to_arrays([-30.0, -30.0, -35.0, -35.0]))


def _reference(plant, road, c):
    sol = av.simulate(plant, road, c, REF, SIM)
    return av.compute_metrics(sol, plant, REF, ST, SIM.n_steps * SIM.Ts)


def _check(got, want):
    for k in KEYS:
        a, b = np.asarray(got[k], float), np.asarray(want[k], float)
        assert np.allclose(a, b, rtol=RTOL, atol=1e-300, equal_nan=True), (k, a, b)


@pytest.mark.parametrize(
    "kind, road",
    [("none", av.Bump()), ("pid", av.Bump()), ("fbl", av.Bump(a=0.0)), ("pid", av.Bump(a=3.0))],
    ids=["open_loop", "pid", "fbl_no_bump", "pid_travel_limit"],
)
def test_loop_metrics_equal_simulate(kind, road):
    c = _ctrl(kind)
    want = jax.jit(_reference)(PLANT, road, c)
    got = jax.jit(lambda p, r, c: loop_metrics(p, r, c, REF, SIM, ST, full=True))(PLANT, road, c)
    _check(got, want)
    if road.a > 1:  # the failure case really fails, and is measured on the samples before it
        assert int(got["status"]) == av.Status.TRAVEL_LIMIT and bool(got["J_partial"])
        assert 0 < int(got["k_fail"]) < SIM.n_steps


@pytest.mark.parametrize("kind", ["pid", "fbl"])
def test_batch_metrics_equal_loop(kind):
    """The component-major batch equals simulate + compute_metrics per scenario; sprung mass
    batched in the plant (and in the FBL's design model), one scenario hits the travel limit."""
    ms = jnp.array([250.0, 290.0, 330.0, 450.0])
    a = jnp.array([0.0, 0.0, 0.0, 3.0]) if kind == "fbl" else jnp.array([0.11, 0.05, 0.11, 3.0])

    def batch(ms, a):
        p = dataclasses.replace(PLANT, ms=ms)
        road = av.Bump(a=a)
        c = _ctrl(kind, p)
        ca = None if kind == "pid" else batch_axes(c, lambda q: q.model.ms)
        axes = (batch_axes(p, lambda q: q.ms), batch_axes(road, lambda q: q.a), ca)
        return batch_metrics(p, road, c, REF, SIM, ST, axes=axes, batch=4, full=True)

    def one(m, a):
        p = dataclasses.replace(PLANT, ms=m)
        return _reference(p, av.Bump(a=a), _ctrl(kind, p))

    got = jax.jit(batch)(ms, a)
    want = jax.jit(jax.vmap(one))(ms, a)
    _check(got, want)
    assert list(np.asarray(got["status"])) == [0, 0, 0, av.Status.TRAVEL_LIMIT]
