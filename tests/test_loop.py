"""`avss_jax.sim.loop`: the one closed loop. Its online metrics equal `compute_metrics` on the
stored trajectory; the component-major batch equals the runs one by one; the `vmap` fallback
equals the batch; the stored trajectory is the same whether or not it is measured."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import avss_jax as av
from avss_jax.model.poles import to_arrays
from avss_jax.sim.loop import run

SIM = av.Simulator(t_final=2.0)  # the bump (1.25-1.5 s) and the first step (0.5 s) inside
REF = av.StepSequence()
ST = av.MetricSettings()
PLANT = av.PlantParams()
# Where the loop is not chaotic (the open loop; the PID; the FBL without the bump) the sums
# agree to rounding: sequential online, pairwise in compute_metrics.
RTOL = 1e-9


def _ctrl(kind, plant=PLANT):
    if kind == "none":
        return av.OpenLoop()
    if kind == "passive":
        return av.Passive()
    if kind == "pid":
        return av.PID()
    return av.FBL(plant.smoothed(), *to_arrays([-30.0, -30.0, -35.0, -35.0]))


def _offline(plant, road, c, sim=SIM, ref=REF, st=ST):
    sol = av.simulate(plant, road, c, ref, sim)
    return av.compute_metrics(sol, plant, ref, st, sim.n_steps * sim.Ts)


def _check(got, want):
    assert list(got) == list(want)  # the same keys, in the same order (the sweep's columns)
    for k in want:
        a, b = np.asarray(got[k]), np.asarray(want[k])
        assert a.dtype == b.dtype, (k, a.dtype, b.dtype)
        assert np.allclose(a.astype(float), b.astype(float), rtol=RTOL, atol=1e-300, equal_nan=True), (
            k,
            a,
            b,
        )


CASES = {
    "open_loop": ("none", av.Bump()),
    "passive": ("passive", av.Bump()),
    "pid": ("pid", av.Bump()),
    "fbl_no_bump": ("fbl", av.Bump(a=0.0)),
    "pid_travel_limit": ("pid", av.Bump(a=3.0)),
    "pid_iso_road": ("pid", av.ISO8608.make("C", 20.0, key=jax.random.key(0))),
}


@pytest.mark.parametrize("case", list(CASES))
def test_online_metrics_equal_compute_metrics(case):
    kind, road = CASES[case]
    c = _ctrl(kind)
    want = jax.jit(_offline)(PLANT, road, c)
    sol, got = av.evaluate_jit(PLANT, road, c, REF, SIM, ST)
    _check(got, want)
    if case == "pid_travel_limit":  # the failure case really fails, measured before it
        assert int(got["status"]) == av.Status.TRAVEL_LIMIT and bool(got["J_partial"])
        assert 0 < int(got["k_fail"]) < SIM.n_steps
    if case == "pid_iso_road":  # a road that moves until the end has no settling window
        assert np.isnan(float(got["settle_dev"])) and float(got["body_acc_wk_rms"]) > 0
    # Measuring does not change the run: the stored trajectory is simulate's (to rounding: they
    # are two compiled programs).
    plain = av.simulate_jit(PLANT, road, c, REF, SIM)
    assert np.allclose(np.asarray(sol.x), np.asarray(plain.x), rtol=1e-9, atol=1e-12)
    assert int(sol.status) == int(plain.status) and int(sol.k_fail) == int(plain.k_fail)


def test_a_failure_inside_a_step_window_has_no_steady_state_error():
    """A failure cuts the 0.5 s step's window short: rise and overshoot are measured on its
    samples before the failure, the steady-state error (the window's last 10 %) is NaN, online
    and offline alike."""
    road = av.Bump(a=3.0, t_start=0.6)
    c = av.PID()
    want = jax.jit(_offline)(PLANT, road, c)
    _, got = av.evaluate_jit(PLANT, road, c, REF, SIM, ST)
    _check(got, want)
    assert int(got["status"]) == av.Status.TRAVEL_LIMIT and 0.5 < int(got["k_fail"]) * SIM.Ts < 1.2
    assert np.isfinite(float(got["overshoot_pct"])) and np.isnan(float(got["steady_state_error_pct"]))


class _Huge(av.OpenLoop):
    """An input that grows until its square overflows (the valve saturates, the state stays
    finite)."""

    def step(self, state, t, measurement, reference):
        return jnp.exp(t * 800.0) + 0.0 * measurement.y, state


def test_overflowing_sums_mark_the_run_nonfinite_at_the_same_sample():
    """An input whose square overflows (the state stays finite): `nonfinite` from that sample,
    online as offline (`metrics.nonfinite_from`)."""
    c = _Huge()
    want = jax.jit(lambda p: _offline(p, av.Bump(), c))(PLANT)
    _, got = av.evaluate_jit(PLANT, av.Bump(), c, REF, SIM, ST)
    _check(got, want)
    assert int(got["status"]) == av.Status.NONFINITE and 0 < int(got["k_fail"]) < SIM.n_steps


@pytest.mark.parametrize("kind", ["pid", "fbl"])
def test_batch_equals_runs_one_by_one(kind):
    """The component-major batch equals `evaluate` per scenario; sprung mass batched in the plant
    (and in the FBL's design model), one scenario hits the travel limit."""
    ms = jnp.array([250.0, 290.0, 330.0, 450.0])
    a = jnp.array([0.0, 0.0, 0.0, 3.0]) if kind == "fbl" else jnp.array([0.11, 0.05, 0.11, 3.0])

    def batch(ms, a):
        p = dataclasses.replace(PLANT, ms=ms)
        road = av.Bump(a=a)
        c = _ctrl(kind, p)
        ca = av.batch_axes(c) if kind == "pid" else av.batch_axes(c, lambda q: q.model.ms)
        axes = (av.batch_axes(p, lambda q: q.ms), av.batch_axes(road, lambda q: q.a), ca, av.batch_axes(REF))
        return av.evaluate_batch(p, road, c, REF, SIM, ST, batch=4, axes=axes)

    def one(m, a):
        p = dataclasses.replace(PLANT, ms=m)
        return av.evaluate(p, av.Bump(a=a), _ctrl(kind, p), REF, SIM, ST)[1]

    got = jax.jit(batch)(ms, a)
    want = jax.jit(jax.vmap(one))(ms, a)
    _check(got, want)
    assert list(np.asarray(got["status"])) == [0, 0, 0, av.Status.TRAVEL_LIMIT]


def test_other_solvers_batch_through_vmap():
    """A batch with a diffrax solver runs the one-trajectory loop under `vmap`, with the batch
    layout's outputs; it agrees with the inlined RK4 batch to the solvers' difference."""
    ms = jnp.array([250.0, 330.0])
    p = dataclasses.replace(PLANT, ms=ms)
    axes = (
        av.batch_axes(p, lambda q: q.ms),
        av.batch_axes(av.Bump()),
        av.batch_axes(av.PID()),
        av.batch_axes(REF),
    )
    sims = (SIM, dataclasses.replace(SIM, solver="rk4_diffrax"))
    a, b = (
        jax.jit(lambda p, s=s: run(p, av.Bump(), av.PID(), REF, s, ST, batch=2, axes=axes))(p) for s in sims
    )
    assert a.x_final.shape == b.x_final.shape == (6, 2)
    assert np.allclose(np.asarray(a.metrics["J"]), np.asarray(b.metrics["J"]), rtol=1e-12)


def test_segments_are_the_same_loop():
    """The checkpointed segments (the tuner's rollout) run the same samples: the same trajectory."""
    whole = run(PLANT, av.Bump(), av.PID(), REF, SIM, record=True)
    parts = run(PLANT, av.Bump(), av.PID(), REF, SIM, record=True, segment=50)
    assert np.array_equal(np.asarray(whole.outs[0]), np.asarray(parts.outs[0]))
    with pytest.raises(ValueError, match="must divide"):
        run(PLANT, av.Bump(), av.PID(), REF, SIM, segment=300)
