"""jit vs eager, vmap vs loop, no recompilation, gradients vs finite differences, solver order."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FD_RTOL, tree_close_scaled

import avss_jax as av
from avss_jax.controllers.fbl import FBL
from avss_jax.controllers.pid import PID
from avss_jax.model.poles import to_arrays

SIM = av.Simulator()
REF = av.StepSequence()
# Small steps and bumps: the closed loop stays out of saturation. Saturated runs through the
# full bump are chaotic (a 1e-14 relative change of ms moves the travel by millimetres,
# docs/model.md#chaos), so vmap-vs-loop equality to round-off is only meaningful in the
# well-conditioned regime.
SMALL_REF = av.StepSequence(levels=(0.002, -0.002, 0.0))


def _run(V, a, ms):
    """The passive plant through the full bump: nonlinear, but no controller switching."""
    return av.simulate(av.PlantParams(ms=ms), av.Bump(a=a, V=V), av.OpenLoop(), REF, SIM)


def _run_fbl(pole, g_floor, ms):
    """FBL on the small-step reference, flat road: stays out of saturation."""
    p = av.PlantParams(ms=ms)
    poles = to_arrays([-30.0, -30.0, -35.0, -35.0])[0] * pole / 30.0
    ctrl = FBL(p.smoothed(), poles, jnp.zeros(4), g_floor=g_floor)
    return av.simulate(p, av.Flat(), ctrl, SMALL_REF, SIM)


run_jit = eqx.filter_jit(_run)
run_fbl_jit = eqx.filter_jit(_run_fbl)


def _check_vmap_vs_loop(fn, fn_jit, args):
    batched = eqx.filter_jit(jax.vmap(fn))(*args)
    assert np.all(np.asarray(batched.status) == 0)
    for i in range(args[0].shape[0]):
        one = fn_jit(*(a[i] for a in args))
        assert tree_close_scaled(jax.tree.map(lambda z: z[i], batched), one, rtol=1e-9), i
    assert len(set(np.asarray(batched.y[:, 1600]).round(12))) > len(args[0]) - 4  # values differ
    return batched


def test_vmap_matches_loop_and_jit_matches_eager():
    k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
    V = jax.random.uniform(k1, (64,), minval=15.0, maxval=40.0)
    a = jax.random.uniform(k2, (64,), minval=0.02, maxval=0.12)
    ms = jax.random.uniform(k3, (64,), minval=250.0, maxval=450.0)
    _check_vmap_vs_loop(_run, run_jit, (V, a, ms))
    # controller parameters too, in closed loop
    pole = jax.random.uniform(k1, (16,), minval=20.0, maxval=60.0)
    g_floor = jax.random.uniform(k2, (16,), minval=0.0, maxval=0.5)
    b = _check_vmap_vs_loop(_run_fbl, run_fbl_jit, (pole, g_floor, ms[:16]))
    assert np.all(np.asarray(b.counters["n_saturated"]) == 0)  # the well-conditioned regime
    # jit against eager (op by op), on a short horizon through a bump and a step
    short = av.Simulator(t_final=0.04)
    ref = av.StepSequence(times=(0.02,), levels=(0.02,))
    args = (av.PlantParams(), av.Bump(t_start=0.01, V=300.0), PID(), ref, short)
    with jax.disable_jit():
        eager = av.simulate(*args)
    assert tree_close_scaled(eager, av.simulate_jit(*args), rtol=1e-12)


def test_new_parameter_values_do_not_recompile():
    traces = []

    def f(p, road):
        traces.append(1)
        return av.simulate(p, road, PID(), REF, av.Simulator(t_final=1.0)).y

    fj = eqx.filter_jit(f)
    y1 = fj(av.PlantParams(), av.Bump())
    y2 = fj(av.PlantParams(ms=400.0, kt=2e5, Ps=9e6), av.Bump(V=20.0, a=0.05))
    assert len(traces) == 1
    assert not np.allclose(y1, y2)


def _objective(theta, names, t_final=2.0):
    """A scalar of the trajectory: mean squared travel of the smooth passive plant under the bump.

    (Gradients through the closed FBL loop are checked in tests/test_tune.py.)"""
    plant_kw = {n: theta[i] for i, n in enumerate(names) if n != "V"}
    V = theta[names.index("V")] if "V" in names else 30.0
    p = dataclasses.replace(av.PlantParams().smoothed(), **plant_kw)
    sol = av.simulate(p, av.Bump(V=V, t_start=0.5), av.OpenLoop(), REF, av.Simulator(t_final=t_final))
    return jnp.mean(sol.y**2)


@pytest.mark.parametrize(
    "names, theta0",
    [
        (["ms", "V"], [290.0, 30.0]),
        (["eps_v", "bs_nl", "ks_lin"], [1e-3, 400.0, 2.35e4]),
        (["kt", "bs_lin", "mu"], [1.9e5, 700.0, 40.0]),
    ],
)
def test_grad_matches_central_fd(names, theta0):
    theta0 = jnp.asarray(theta0)
    f = jax.jit(lambda th: _objective(th, names))
    g = jax.jit(jax.grad(lambda th: _objective(th, names)))(theta0)
    for i in range(len(names)):
        h = 1e-4 * abs(float(theta0[i]))
        e = jnp.zeros_like(theta0).at[i].set(h)
        fd = (f(theta0 + e) - f(theta0 - e)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=FD_RTOL), names[i]
        assert float(g[i]) != 0.0


def test_rk4_convergence_order():
    """Log-log regression of the travel error against the step: slope ~ 4 for the smooth plant."""
    p = av.PlantParams(bs_nl=0.0, bs_sym=0.0).smoothed()
    road = av.Sine(amplitude=0.01, freq=2.0)
    ctrl = av.OpenLoop()
    ref = av.StepSequence(times=(0.0,), levels=(0.0,))
    Ts = 4e-3
    exact = av.simulate_jit(p, road, ctrl, ref, av.Simulator(t_final=0.4, Ts=Ts, n_sub=64)).y
    hs, errs = [], []
    for n in (1, 2, 4, 8):
        y = av.simulate_jit(p, road, ctrl, ref, av.Simulator(t_final=0.4, Ts=Ts, n_sub=n)).y
        hs.append(Ts / n)
        errs.append(float(jnp.max(jnp.abs(y - exact))))
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert 3.5 < slope < 4.6, (slope, errs)


def test_adaptive_solver_agrees_and_reports_status():
    p = av.PlantParams()
    fixed = av.simulate_jit(p, av.Bump(), av.OpenLoop(), REF)
    adapt = av.simulate_jit(
        p, av.Bump(), av.OpenLoop(), REF, av.Simulator(adaptive=True, solver="dopri5", rtol=1e-9, atol=1e-12)
    )
    assert int(adapt.status) == 0
    assert float(jnp.max(jnp.abs(fixed.y - adapt.y))) < 1e-6
    starved = av.simulate_jit(
        p,
        av.Bump(),
        av.OpenLoop(),
        REF,
        av.Simulator(adaptive=True, solver="dopri5", max_steps=1, rtol=1e-12, atol=1e-14),
    )
    assert int(starved.status) == av.Status.SOLVER_FAILURE


def test_divergence_is_a_status_not_an_exception():
    """A travel-limit breach is flagged, the run is frozen, and arrays stay finite."""
    sol = av.simulate_jit(
        av.PlantParams(), av.Bump(a=0.11), av.OpenLoop(), REF, av.Simulator(travel_limit=1e-3)
    )
    assert int(sol.status) == av.Status.TRAVEL_LIMIT
    assert 1250 < int(sol.k_fail) < 1400
    assert np.all(np.isfinite(np.asarray(sol.x)))


def test_inlined_rk4_equals_diffrax_rk4():
    """The default path inlines the RK4 step for speed; it must equal diffrax's solver.step."""
    args = (av.PlantParams(), av.Bump(), av.OpenLoop(), REF)
    a = av.simulate_jit(*args, av.Simulator(t_final=2.0, solver="rk4"))
    b = av.simulate_jit(*args, av.Simulator(t_final=2.0, solver="rk4_diffrax"))
    assert tree_close_scaled(a, b, rtol=1e-12)
