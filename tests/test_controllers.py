"""PID against scipy.signal, exact FBL (Lie derivatives, relative degree, designed error
dynamics, guards), and the metrics against hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal as sig

import avss_jax as av
from avss_jax.controllers import Measurement
from avss_jax.controllers.fbl import FBL, lie_derivatives, relative_degree
from avss_jax.controllers.pid import PID
from avss_jax.model.plant import travel, vector_field
from avss_jax.model.poles import to_arrays
from avss_jax.model.reference import Prefilter, char_poly
from avss_jax.sim.metrics import MetricSettings, compute_metrics, performance_index, step_metrics


def _pid_response(pid, e, Ts):
    """Drive the controller with an error sequence e (reference e, measurement 0)."""
    state = pid.init(av.PlantParams(), Ts)

    def body(s, ek):
        u, s = pid.step(s, 0.0, Measurement(y=jnp.zeros(()), x=jnp.zeros(6), w=jnp.zeros(())), ek)
        return s, u

    return np.asarray(jax.lax.scan(body, state, jnp.asarray(e))[1])


def _eq18(Kp, Ti, Td, alpha):
    num = Kp * np.polymul([Ti, 1.0], [Td, 1.0])
    den = np.polymul([Ti, 0.0], [alpha * Td, 1.0])
    return num, den


def test_pid_matches_bilinear_discretisation_of_eq18():
    Kp, Ti, Td, alpha, Ts = 3.0, 0.0133, 3.8404e-3, 0.047, 1e-3
    pid = PID(Kp=Kp, Ti=Ti, Td=Td, alpha=alpha, direction=1.0, saturate=False)
    e = np.random.default_rng(0).normal(size=400)
    ours = _pid_response(pid, e, Ts)
    numd, dend, _ = sig.cont2discrete(_eq18(Kp, Ti, Td, alpha), Ts, method="bilinear")
    ref = sig.lfilter(np.ravel(numd), np.ravel(dend), e)
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_pid_step_matches_continuous_eq18_at_small_Ts():
    Kp, Ti, Td, alpha, Ts = 3.0, 0.0133, 3.8404e-3, 0.047, 1e-5
    pid = PID(Kp=Kp, Ti=Ti, Td=Td, alpha=alpha, direction=1.0, saturate=False)
    n = 5000
    ours = _pid_response(pid, np.ones(n), Ts)
    t = np.arange(n) * Ts
    _, yc = sig.step(sig.lti(*_eq18(Kp, Ti, Td, alpha)), T=t)
    # compare away from t = 0, where the Tustin sample of the derivative kick differs
    sel = t > 20 * alpha * Td
    np.testing.assert_allclose(ours[sel], yc[sel], rtol=2e-3)


def test_pid_saturation_and_anti_windup():
    pid = PID(direction=1.0, u_max=1e-3)
    u = _pid_response(pid, np.full(300, 1.0), 1e-3)
    assert np.max(np.abs(u)) <= 1e-3 + 1e-15
    # after the error reverses, clamping lets the output leave the rail at once; an unclamped
    # integrator would hold it there for 300 samples' worth of wound-up integral
    e = np.r_[np.full(300, 1.0), np.full(50, -1.0)]
    u2 = _pid_response(pid, e, 1e-3)
    assert u2[302] == pytest.approx(-1e-3)
    raw = _pid_response(PID(direction=1.0, saturate=False), e, 1e-3)
    assert raw[302] > 1e-3


def test_lie_derivatives_match_finite_differences_and_relative_degree():
    model = av.PlantParams().smoothed()
    x = jnp.array([0.004, 0.012, 0.05, -0.08, 1.5e6, 2e-4])
    L, g = lie_derivatives(x, model)
    # Lf^k h = d^k y/dt^k along the drift (u = 0, no road): compare with FD of the simulated output
    args = (model, av.Flat(), 0.0)

    def flow(xx, h):  # RK4 steps of the vector field
        for _ in range(8):
            k1 = vector_field(0, xx, args)
            k2 = vector_field(0, xx + h / 16 * k1, args)
            k3 = vector_field(0, xx + h / 16 * k2, args)
            k4 = vector_field(0, xx + h / 8 * k3, args)
            xx = xx + h / 48 * (k1 + 2 * k2 + 2 * k3 + k4)
        return xx

    def ys(h):
        return np.array([float(travel(flow(x, k * h))) for k in (-1, 0, 1)])

    y1, y2 = ys(1e-7), ys(1e-5)
    assert float(L[0]) == pytest.approx(y1[1], rel=1e-12)
    assert float(L[1]) == pytest.approx((y1[2] - y1[0]) / 2e-7, rel=1e-6)
    assert float(L[2]) == pytest.approx((y2[2] - 2 * y2[1] + y2[0]) / 1e-10, rel=1e-4)
    # Lf^3 h against a jvp-free finite difference of Lf^2 h along f
    f = vector_field(0, x, args)
    eps = 1e-7
    lf2 = lambda z: lie_derivatives(z, model)[0][2]  # noqa: E731
    lf3 = lambda z: lie_derivatives(z, model)[0][3]  # noqa: E731
    assert float(L[3]) == pytest.approx(float((lf2(x + eps * f) - lf2(x - eps * f)) / (2 * eps)), rel=1e-5)
    assert float(L[4]) == pytest.approx(float((lf3(x + eps * f) - lf3(x - eps * f)) / (2 * eps)), rel=1e-4)
    # Lg Lf^k h = 0 for k < 3, != 0 for k = 3 (relative degree 4)
    gvec = jnp.zeros(6).at[5].set(model.Kv / model.tau)
    fns = [travel, lambda z: lie_derivatives(z, model)[0][1], lf2, lf3]
    lg = [float(jax.jvp(fn, (x,), (gvec,))[1]) for fn in fns]
    assert lg[0] == 0 and lg[1] == 0 and lg[2] == 0
    assert lg[3] == pytest.approx(float(g), rel=1e-12) and abs(lg[3]) > 1e8
    assert relative_degree(x, model) == 4


def _nested_jvp_lie(x, model, out, w=0.0):
    """The oracle: `[Lf^k out]` (k <= 4) and `Lg Lf^3 out` by nested `jax.jvp` of the drift
    (eqs (20)-(23) as written), for the closed forms of `lie_derivatives` and
    `sky_lie_derivatives`."""
    from avss_jax.model.plant import drift, input_vector

    bump = jnp.zeros(6).at[3].set(model.kt * w / model.mu)

    def lie(k):
        if k == 0:
            return out
        prev = lie(k - 1)
        return lambda z: jax.jvp(prev, (z,), (drift(z, model) + bump,))[1]

    L = jnp.stack([lie(k)(x) for k in range(5)])
    return L, jax.jvp(lie(3), (x,), (input_vector(model),))[1]


@pytest.mark.parametrize("kind", ["smoothed", "exact", "bypass"])
def test_closed_form_lie_derivatives_equal_nested_jvp(kind):
    """Random states (some at the damper's kink v = 0 and the valve's x6 = 0), with and without
    the road fed forward: the closed forms agree with nested autodiff to rounding, relative to
    each derivative's size over the sample; for the travel, `h`, `Lf h`, `Lf^2 h` bit for bit
    (the controllers use the closed forms; nested `jax.jvp` of the drift is the reference here)."""
    from avss_jax.controllers.fbl_sky import sky_lie_derivatives, sky_output

    model = {
        "smoothed": av.PlantParams().smoothed(),
        "exact": av.PlantParams(),
        "bypass": av.PlantParams(bypass=0.5).smoothed(),
    }[kind]
    rng = np.random.default_rng(3)
    X = rng.normal(size=(64, 6)) * np.array([0.01, 0.01, 0.2, 0.5, 3e6, 8e-4])
    X[:4, 3] = X[:4, 2]
    X[4:8, 5] = 0.0
    sky = 0.0285
    cases = [
        (travel, lambda x, w: lie_derivatives(x, model, w)),
        (lambda z: sky_output(z, model, sky), lambda x, w: sky_lie_derivatives(x, model, sky, w)),
    ]
    for i, (out, closed) in enumerate(cases):
        for w in (0.0, 0.03):
            La, ga = jax.vmap(lambda x: _nested_jvp_lie(x, model, out, w))(X)
            Lb, gb = jax.vmap(lambda x: closed(x, w))(X)
            La, Lb, ga, gb = map(np.asarray, (La, Lb, ga, gb))
            assert np.all(np.isfinite(Lb)) and np.all(np.isfinite(gb))
            scale = np.abs(La).max(axis=0)
            # the sky output's Lf^4 h by nested jvp sums ms Lf^4 x3 + mu Lf^4 x4, in which the third
            # time derivative of the suspension force cancels only to rounding: a looser bound there
            tol = 1e-13 if i == 0 else 1e-11
            assert np.all(np.abs(La - Lb) <= tol * scale), (i, w, np.abs(La - Lb).max(0) / scale)
            assert np.all(np.abs(ga - gb) <= 1e-13 * np.abs(ga).max())
            if i == 0:
                np.testing.assert_array_equal(La[:, :3], Lb[:, :3])


def test_fbl_has_exactly_the_designed_error_dynamics():
    """No road, no saturation, model == plant (smooth): e = y - r_f obeys eq (42).

    The prefiltered reference rests at 0, so we start the plant off it (body displaced 2 mm,
    springs out of balance) and check e(t) against the designed 4th-order linear ODE. The
    sampled (ZOH) loop converges to the continuous design at first order in Ts: the stated
    tolerance is 5 % of the peak error at Ts = 0.1 ms and 1.5 % at Ts = 0.03 ms (at Ts = 1 ms
    it is ~40 %: the 61 Hz hydraulic mode moves Lf^4 h within one sample; docs/model.md#sampled-fbl).
    """
    from scipy.linalg import expm

    p = av.PlantParams(u_max=1.0, x6_max=1.0).smoothed()  # no valve limit in play
    poles = [-20.0, -25.0, -30.0, -35.0]
    ctrl = FBL(p, *to_arrays(poles), saturate=False, g_floor=0.0)
    ref = av.StepSequence(times=(0.0,), levels=(0.0,))
    x0 = jnp.array([-0.002, 0.0, 0.0, 0.0, 0.0, 0.0])  # y(0) = 2 mm
    A = np.zeros((4, 4))
    A[0, 1] = A[1, 2] = A[2, 3] = 1
    A[3] = -np.asarray(char_poly(jnp.asarray(poles, dtype=complex)))[::-1]
    e0 = np.asarray(lie_derivatives(x0, p)[0][:4])  # e^(i)(0) = Lf^i h(x0), since r = 0
    errs = []
    for Ts in (1e-4, 3e-5):
        sol = av.simulate_jit(p, av.Flat(), ctrl, ref, av.Simulator(t_final=0.2, Ts=Ts), x0)
        assert int(sol.status) == 0
        e_pred = np.array([(expm(A * tk) @ e0)[0] for tk in np.asarray(sol.t)])
        errs.append(np.abs(np.asarray(sol.y) - e_pred).max() / np.abs(e_pred).max())
    assert errs[0] < 0.05 and errs[1] < 0.015, errs
    assert errs[1] / errs[0] == pytest.approx(0.3, abs=0.05)  # first order in Ts


def test_guards_act_are_counted_and_unguarded_singularity_is_flagged():
    p = av.PlantParams()
    model = p.smoothed()
    poles = to_arrays([-60.0, -60.0, -69.0, -69.0])
    ref = av.StepSequence()
    guarded = av.simulate_jit(p, av.Bump(), FBL(model, *poles), ref)
    assert int(guarded.status) == 0
    assert int(guarded.counters["n_saturated"]) > 0 and int(guarded.counters["n_g_floor"]) > 0
    # guards off and a wide-open valve: the bump drives Lg Lf^3 h through 0 (|x5| -> Ps)
    wide = av.PlantParams(x6_max=1.0, u_max=1.0)
    off = FBL(wide.smoothed(), *poles, saturate=False, g_floor=0.0)
    sol = av.simulate_jit(wide, av.Bump(), off, ref)
    assert int(sol.status) != 0
    assert np.all(np.isfinite(np.asarray(sol.x)))  # frozen at the last finite state, no NaN


def test_constant_state_is_returned_unchanged_and_not_frozen():
    """The keys a controller names in `CONSTANT_STATE` come back from `step` unchanged, and
    `freeze` carries them as they are (every other leaf: `new` while alive, else `old`)."""
    from avss_jax.controllers.fbl_sky import SkyFBL

    model = av.PlantParams().smoothed()
    poles = to_arrays([-60.0, -60.0, -69.0, -69.0])
    m = Measurement(y=jnp.asarray(0.01), x=jnp.asarray([0.0, 0.01, 0.1, -0.2, 1e5, 1e-4]), w=jnp.zeros(()))
    for ctrl in (PID(), FBL(model, *poles), SkyFBL(model, *poles, two_dof=True)):
        old = ctrl.init(model, 1e-3)
        _, new = ctrl.step(old, 0.0, m, jnp.asarray(0.02))
        assert ctrl.CONSTANT_STATE and set(ctrl.CONSTANT_STATE) <= set(old)
        for k in ctrl.CONSTANT_STATE:
            np.testing.assert_array_equal(np.asarray(new[k]), np.asarray(old[k]))
        dead, alive = ctrl.freeze(False, new, old), ctrl.freeze(True, new, old)
        for k in old:
            assert (dead[k] is old[k]) if k in ctrl.CONSTANT_STATE else np.array_equal(dead[k], old[k])
            np.testing.assert_array_equal(np.asarray(alive[k]), np.asarray(new[k]))


@pytest.mark.parametrize("pole,Ts", [(10.0, 1e-3), (60.0, 1e-4), (60.0, 1e-3), (300.0, 1e-3), (2000.0, 1e-3)])
def test_prefilter_closed_form_matches_scipy_expm(pole, Ts):
    """The closed-form ZOH discretisation equals SciPy's expm of the augmented matrix, with the
    k-th state scaled by pole^k (the states are r_f and its derivatives)."""
    from scipy.linalg import expm

    A, B, Ad, Bd = (np.asarray(m) for m in Prefilter(pole).matrices(Ts))
    M = np.zeros((5, 5))
    M[:4, :4], M[:4, 4] = A, B
    E = expm(M * Ts)
    d = pole ** np.arange(4.0)
    np.testing.assert_allclose(Ad * d / d[:, None], E[:4, :4] * d / d[:, None], rtol=0, atol=1e-13)
    np.testing.assert_allclose(Bd / d, E[:4, 4] / d, rtol=0, atol=1e-13)


def test_prefilter_derivatives_and_dc_gain():
    pf = Prefilter(50.0)
    A, B, Ad, Bd = pf.matrices(1e-3)
    z = jnp.zeros(4)
    zs = []
    for _ in range(2000):
        zs.append(z)
        z = Ad @ z + Bd * 1.0
    zs = np.asarray(zs)
    assert zs[-1, 0] == pytest.approx(1.0, abs=1e-9)
    # state 2 is the derivative of state 1
    np.testing.assert_allclose(np.gradient(zs[:, 0], 1e-3)[50:1000], zs[50:1000, 1], rtol=0, atol=2e-2)


def test_char_poly_matches_numpy():
    poles = [-0.7 + 2.43e-7j, -0.7 - 2.43e-7j, -0.75 + 2.67e-7j, -0.75 - 2.67e-7j]
    ours = np.asarray(char_poly(jnp.asarray(poles)))
    np.testing.assert_allclose(ours, np.real(np.poly(poles))[1:], rtol=1e-12)
    # eq (39) as printed: s^4 + 2.9 s^3 + 3.153 s^2 + 1.523 s + 0.276 (printed to 3-4 digits)
    np.testing.assert_allclose(ours, [2.9, 3.153, 1.523, 0.276], rtol=3e-3)


# ---------------------------------------------------------------- metrics, hand-computed cases
def test_performance_index_hand_computed():
    y = jnp.array([0.0, 0.1, 0.2, 0.1])
    r = jnp.array([0.0, 0.0, 0.1, 0.1])
    u = jnp.array([0.0, 1e-3, 0.0, -1e-3])
    # ((0)^2 + 1^2 + 1^2 + 0) + (0 + 1 + 0 + 1) = 4, mean over 4 samples = 1.0
    assert float(performance_index(None, y, r, u, 0.1, 1e-3)) == pytest.approx(1.0)


def test_step_metrics_hand_computed():
    t = jnp.arange(0, 2.0, 0.01)
    # a ramp from 0 to 1 over [0.5, 0.7], overshoot to 1.1 at 0.8, settling at 1.02
    y = jnp.interp(t, jnp.array([0.0, 0.5, 0.7, 0.8, 0.9, 2.0]), jnp.array([0, 0, 1.0, 1.1, 1.02, 1.02]))
    ref = av.StepSequence(times=(0.5,), levels=(1.0,))
    rise, over, sse = step_metrics(t, y, ref, 2.0)
    # 10 % at 0.52 s, 90 % at 0.68 s
    assert float(rise[0]) == pytest.approx(0.16, abs=0.011)
    assert float(over[0]) == pytest.approx(10.0, abs=1e-6)
    assert float(sse[0]) == pytest.approx(2.0, abs=1e-6)
    # a downward step is measured the same way
    rise2, over2, sse2 = step_metrics(t, -y, av.StepSequence(times=(0.5,), levels=(-1.0,)), 2.0)
    assert float(over2[0]) == pytest.approx(10.0, abs=1e-6) and float(rise2[0]) == float(rise[0])
    # a step that never arrives has an infinite rise time
    rise3, _, _ = step_metrics(t, 0 * y, ref, 2.0)
    assert np.isinf(float(rise3[0]))


def test_compute_metrics_keys_and_comfort_values():
    p = av.PlantParams()
    sol = av.simulate_jit(p, av.Bump(), av.OpenLoop(), av.StepSequence())
    m = compute_metrics(sol, p, av.StepSequence(), MetricSettings(), 5.0)
    assert float(m["control_peak_pct"]) == 0.0
    assert float(m["travel_max"]) == pytest.approx(float(jnp.max(jnp.abs(sol.y))))
    acc = np.gradient(np.asarray(sol.x[:, 2]), 1e-3)
    assert float(m["body_acc_peak"]) == pytest.approx(np.abs(acc).max(), rel=0.05)
    static = (290 + 40) * 9.81
    assert float(m["tyre_load_ratio_peak"]) == pytest.approx(
        float(jnp.max(jnp.abs(1.9e5 * (sol.x[:, 1] - sol.w)))) / static
    )
    assert not bool(m["meets_requirements"])  # the passive plant does not track


def test_ziegler_nichols_relay_experiment():
    from avss_jax.studies.ziegler_nichols import relay_experiment, zn_gains

    Ku1, Pu1 = relay_experiment(av.PlantParams(), d=5e-5)
    Ku2, Pu2 = relay_experiment(av.PlantParams(), d=2e-4)
    # the limit cycle of a near-linear loop does not depend on the relay amplitude
    assert Ku2 == pytest.approx(Ku1, rel=0.1) and Pu2 == pytest.approx(Pu1, rel=0.1)
    assert 0.02 < Pu1 < 0.2 and Ku1 > 0
    # the relay really measures the loop: a 4x valve gain gives a 4x smaller ultimate gain
    Ku4, _ = relay_experiment(av.PlantParams(Kv=4.0), d=5e-5)
    assert Ku4 == pytest.approx(Ku1 / 4, rel=0.15)
    g = zn_gains(Ku1, Pu1)
    assert g["Kp"] == pytest.approx(0.6 * Ku1) and g["Ti"] == 0.5 * Pu1 and g["Td"] == 0.125 * Pu1


def test_every_metric_on_a_hand_built_trajectory():
    """compute_metrics on a Solution built by hand, every value computed on paper."""
    from avss_jax.sim.simulate import Solution

    p = av.PlantParams()
    n, Ts = 10, 0.1
    t = jnp.arange(n) * Ts
    # body at rest at x1 = 0, wheel displaced: y = x2 = 0.01 m from sample 5; no velocities
    x2 = jnp.where(t >= 0.5, 0.01, 0.0)
    x = jnp.zeros((n, 6)).at[:, 1].set(x2).at[:, 4].set(1e5)  # 1e5 Pa pressure drop throughout
    y = x2
    r = jnp.where(t >= 0.5, 0.01, 0.0)
    u = jnp.zeros(n).at[3].set(5e-4)
    w = jnp.zeros(n)
    sol = Solution(
        t=t,
        x=x,
        y=y,
        u=u,
        w=w,
        y_ref=r,
        x_final=x[-1],
        status=jnp.array(0),
        k_fail=jnp.array(n),
        counters={"n_saturated": jnp.array(2.0)},
    )
    ref = av.StepSequence(times=(0.5,), levels=(0.01,))
    m = compute_metrics(sol, p, ref, MetricSettings(), n * Ts)
    assert float(m["J"]) == pytest.approx(0.5**2 / n)  # tracking error 0; one u sample at u_max/2
    assert float(m["control_peak_pct"]) == pytest.approx(50.0)
    assert float(m["control_rms"]) == pytest.approx(5e-4 / np.sqrt(n))
    # body force = spring ks d + ks_nl d^3 + A x5 (no velocity): acc = force / ms
    d = 0.01
    acc_step = (2.35e4 * d + 2.35e6 * d**3 + 3.35e-4 * 1e5) / 290.0
    acc_rest = 3.35e-4 * 1e5 / 290.0
    assert float(m["body_acc_peak"]) == pytest.approx(acc_step)
    assert float(m["body_acc_rms"]) == pytest.approx(np.sqrt((5 * acc_step**2 + 5 * acc_rest**2) / n))
    assert float(m["travel_max"]) == pytest.approx(0.01)
    assert float(m["tyre_deflection_rms"]) == pytest.approx(0.01 * np.sqrt(0.5))
    assert float(m["tyre_load_ratio_peak"]) == pytest.approx(1.9e5 * 0.01 / (330 * 9.81))
    assert float(m["rise_time_s"]) == pytest.approx(0.0)  # an ideal step
    assert float(m["overshoot_pct"]) == 0.0 and float(m["steady_state_error_pct"]) == 0.0
    assert bool(m["meets_requirements"]) and int(m["n_saturated"]) == 2 and int(m["n_g_floor"]) == 0
