import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.optimize  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from avss_jax.model.params import ParameterError  # noqa: E402
from avss_jax.nn.lm import LMResults, Marq, marq_lambda_update, result_code  # noqa: E402
from avss_jax.nn.lm_run import levenberg_marquardt, train_restarts  # noqa: E402
from avss_jax.nn.nniol import NNIOLModel, NNIOLStructure, Scaling, make_regressors  # noqa: E402
from avss_jax.nn.nniol_fit import nniol_filter_spec, nniol_residuals  # noqa: E402

NOISE = 1e-5


def _true_system(n=2000, seed=0):
    """Seeded data from a hidden input-affine ARX system of the Table 3 orders (eq (43))."""
    rng = np.random.default_rng(seed)
    u = 1e-3 * rng.standard_normal(n)
    y = np.zeros(n)
    for k in range(2, n):
        f = 1.6 * y[k - 1] - 0.7 * y[k - 2] + 0.5 * u[k - 2] + 1e-3 * np.tanh(100 * y[k - 1])
        g = 3.0 + 100.0 * y[k - 1]
        y[k] = f + g * u[k - 1] + NOISE * rng.standard_normal()
    return y, u


@pytest.fixture(scope="module")
def problem():
    s = NNIOLStructure()
    y, u = _true_system()
    scaling = Scaling.from_data(y, u)
    data = make_regressors(y, u, s)
    model0 = NNIOLModel.init(s, scaling, key=jr.PRNGKey(0))
    spec = nniol_filter_spec(model0)
    noise_floor = 0.5 * (NOISE / float(scaling.y_std)) ** 2
    return dict(s=s, scaling=scaling, data=data, model0=model0, spec=spec, floor=noise_floor)


@pytest.fixture(scope="module")
def lm_result(problem):
    return levenberg_marquardt(
        nniol_residuals,
        problem["model0"],
        problem["data"],
        solver=Marq(max_iter=300),
        filter_spec=problem["spec"],
    )


def _theta_fns(problem):
    dynamic, static = eqx.partition(problem["model0"], problem["spec"])
    theta0, unravel = ravel_pytree(dynamic)

    def residual(theta):
        return nniol_residuals(eqx.combine(unravel(theta), static), problem["data"])

    return theta0, residual


def test_matches_scipy_least_squares(problem, lm_result):
    theta0, residual = _theta_fns(problem)
    res = jax.jit(residual)
    jac = jax.jit(jax.jacfwd(residual))
    sol = scipy.optimize.least_squares(
        lambda th: np.asarray(res(jnp.asarray(th))),
        np.asarray(theta0),
        jac=lambda th: np.asarray(jac(jnp.asarray(th))),
        method="lm",
        max_nfev=800,
    )
    n = problem["data"][3].shape[0]
    scipy_cost = sol.cost / n  # scipy's cost is 0.5*sum(r^2); ours divides by N as marq does.
    lm_cost = float(lm_result.cost)
    assert abs(lm_cost - scipy_cost) <= 0.05 * scipy_cost, (lm_cost, scipy_cost)
    # Both reach the noise floor of the hidden system (the model can represent it).
    assert lm_cost < 1.2 * problem["floor"]
    # The returned params reproduce the reported cost.
    r = nniol_residuals(lm_result.params, problem["data"])
    np.testing.assert_allclose(0.5 * jnp.mean(r**2), lm_cost, rtol=1e-10)


def test_history_is_monotone_and_padded(lm_result):
    hist = np.asarray(lm_result.history)
    n = int(lm_result.n_iter)
    assert hist.shape == (301,)
    assert np.all(np.isfinite(hist[: n + 1]))
    assert np.all(np.isnan(hist[n + 1 :]))
    assert np.all(np.diff(hist[: n + 1]) <= 0)
    assert hist[n] == float(lm_result.cost)


def test_beats_gradient_descent(problem, lm_result):
    theta0, residual = _theta_fns(problem)

    def cost(theta):
        return 0.5 * jnp.mean(residual(theta) ** 2)

    grad = jax.grad(cost)

    @jax.jit
    def gd(theta):
        def step(th, _):
            return th - 0.2 * grad(th), None

        return jax.lax.scan(step, theta, None, length=300)[0]

    gd_cost = float(cost(gd(theta0)))
    assert np.isfinite(gd_cost)
    assert float(lm_result.cost) < 0.1 * gd_cost


def test_restarts_pick_minimum(problem):
    s, scaling = problem["s"], problem["scaling"]

    def init_fn(key):
        return NNIOLModel.init(s, scaling, key=key)

    out = train_restarts(
        jr.PRNGKey(3),
        3,
        init_fn,
        nniol_residuals,
        problem["data"],
        solver=Marq(max_iter=10),
        filter_spec=problem["spec"],
    )
    costs = np.asarray(out.costs)
    assert costs.shape == (3,)
    assert len(np.unique(costs)) == 3  # different seeds, different runs
    assert int(out.best_index) == int(np.argmin(costs))
    assert float(out.best.cost) == costs.min()
    r = nniol_residuals(out.best.params, problem["data"])
    np.testing.assert_allclose(0.5 * jnp.mean(r**2), costs.min(), rtol=1e-10)


def _multimodal(x, args):
    # Several local minima in x; the global one is near x = -0.5.
    return jnp.array([jnp.sin(3.0 * x[0]) + 1.0, 0.3 * x[0]])


def test_restarts_vmap_matches_loop():
    def init_fn(key):
        return jr.uniform(key, (1,), minval=-4.0, maxval=4.0)

    calls = []
    out = train_restarts(
        jr.PRNGKey(0),
        6,
        init_fn,
        _multimodal,
        solver=Marq(
            max_iter=50, callback=lambda n, c, lam: calls.append((int(n), float(c))), callback_every=10
        ),
    )
    # One report per restart and period (plus each restart's last pass), never every pass.
    finals = set(np.asarray(out.all_results.n_iter).tolist())
    assert calls and all(n % 10 == 0 or n in finals for n, _ in calls)
    assert len(calls) <= 6 * (50 // 10 + 1)
    keys = jr.split(jr.PRNGKey(0), 6)
    loop = [float(levenberg_marquardt(_multimodal, init_fn(k), solver=Marq(max_iter=50)).cost) for k in keys]
    np.testing.assert_allclose(out.costs, loop, rtol=1e-10)
    assert float(out.best.cost) == min(loop)
    assert len(np.unique(np.round(loop, 6))) > 1  # the starts really found different minima


def test_marq_lambda_rule():
    assert float(marq_lambda_update(1.0, 0.9)) == 0.5
    assert float(marq_lambda_update(1.0, 0.1)) == 2.0
    assert float(marq_lambda_update(1.0, 0.5)) == 1.0
    assert float(marq_lambda_update(1.0, -3.0)) == 2.0
    assert float(marq_lambda_update(1.0, jnp.nan)) == 2.0


def _rosenbrock(x, args):
    return jnp.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_rosenbrock_converges_monotonically():
    calls = []
    out = levenberg_marquardt(
        _rosenbrock,
        jnp.array([-1.2, 1.0]),
        solver=Marq(
            max_iter=200,
            cost_min=1e-20,
            cost_tol=1e-20,
            grad_tol=1e-14,
            step_tol=1e-12,
            callback=lambda *a: calls.append([float(np.asarray(v)) for v in a]),
            callback_every=5,
        ),
    )
    np.testing.assert_allclose(out.params, [1.0, 1.0], atol=1e-8)
    assert bool(out.converged)
    assert bool((out.result == LMResults.cost_min) | (out.result == LMResults.tolerances))
    hist = np.asarray(out.history)[: int(out.n_iter) + 1]
    assert np.all(np.diff(hist) <= 0)
    assert calls and all(c[0] % 5 == 0 or c[0] == int(out.n_iter) for c in calls)
    assert calls[-1][0] == int(out.n_iter)


def test_weight_decay_matches_ridge():
    # Linear residual b - A theta: marq with decay D minimises |r|^2 + D|theta|^2.
    rng = np.random.default_rng(1)
    a = rng.standard_normal((50, 4))
    b = rng.standard_normal(50)
    d = 3.0
    out = levenberg_marquardt(
        lambda th, args: args[1] - args[0] @ th,
        jnp.zeros(4),
        (jnp.asarray(a), jnp.asarray(b)),
        solver=Marq(weight_decay=d, max_iter=100, cost_tol=1e-16, grad_tol=1e-12, step_tol=1e-12),
    )
    ridge = np.linalg.solve(a.T @ a + d * np.eye(4), a.T @ b)
    np.testing.assert_allclose(out.params, ridge, rtol=1e-8)
    want = (np.sum((b - a @ ridge) ** 2) + d * ridge @ ridge) / (2 * 50)
    np.testing.assert_allclose(out.cost, want, rtol=1e-10)


def test_stagnation_and_nonfinite_are_values():
    out = levenberg_marquardt(lambda x, _: jnp.array([jnp.nan * x[0]]), jnp.array([1.0]))
    assert bool(out.result == LMResults.nonfinite) and int(out.n_iter) == 0
    assert LMResults[out.result] == "non-finite initial cost"
    assert not bool(out.converged)
    # A minimum with nonzero residual: steps stop lowering the cost and lambda runs away.
    out = levenberg_marquardt(
        lambda x, _: jnp.array([x[0] - 1.0, x[0] + 1.0]),
        jnp.array([5.0]),
        solver=Marq(cost_tol=0.0, grad_tol=0.0, step_tol=0.0, max_iter=500),
    )
    assert bool(out.result == LMResults.lambda_max)
    np.testing.assert_allclose(out.params, [0.0], atol=1e-10)


def _exp_fit(params, args):
    t, y = args
    return y - params["a"] * jnp.exp(-params["c"] * t) - params["b"]


def test_one_step_jit_matches_eager():
    t = jnp.linspace(0.0, 3.0, 40)
    y = 2.0 * jnp.exp(-1.3 * t) + 0.5 + 0.01 * jnp.sin(7 * t)
    params = {"a": jnp.array(1.0), "b": jnp.array(0.0), "c": jnp.array(0.5)}
    solver = Marq(weight_decay=1e-3)
    state = solver.init(_exp_fit, params, (t, y))
    jitted = eqx.filter_jit(solver.step)(_exp_fit, state, (t, y))
    with jax.disable_jit():
        eager = solver.step(_exp_fit, state, (t, y))
    for a, b in zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
    assert int(jitted.n_iter) == 1 and float(jitted.cost) <= float(state.cost)
    assert set(jitted.params()) == {"a", "b", "c"}


def test_init_step_terminate_is_the_driver():
    """A Python loop over `Marq.init`, `step` and `terminate` gives the driver's iterates exactly."""
    t = jnp.linspace(0.0, 3.0, 40)
    y = 2.0 * jnp.exp(-1.3 * t) + 0.5 + 0.01 * jnp.sin(7 * t)
    params = {"a": jnp.array(1.0), "b": jnp.array(0.0), "c": jnp.array(0.5)}
    solver = Marq(max_iter=60, weight_decay=1e-4, grad_tol=1e-9, step_tol=1e-9, cost_tol=1e-12)
    step = eqx.filter_jit(solver.step)
    state = solver.init(_exp_fit, params, (t, y))
    done, result = solver.terminate(state)
    while not bool(done):
        state = step(_exp_fit, state, (t, y))
        done, result = solver.terminate(state)
    out = levenberg_marquardt(_exp_fit, params, (t, y), solver=solver)
    assert 0 < int(out.n_iter) == int(state.n_iter) < 60
    assert bool(out.result == result) and bool(out.result == LMResults.tolerances)
    np.testing.assert_array_equal(out.history, state.history)
    for k in params:
        np.testing.assert_array_equal(out.params[k], state.params()[k])
    # The pass count stops it with `max_iter` when nothing else fires.
    short = Marq(max_iter=3, cost_tol=0.0, grad_tol=0.0, step_tol=0.0)
    state = short.init(_exp_fit, params, (t, y))
    for _ in range(3):
        assert not bool(short.terminate(state)[0])
        state = short.step(_exp_fit, state, (t, y))
    done, result = short.terminate(state)
    assert bool(done) and bool(result == LMResults.max_iter)


def test_results_are_an_enumeration_with_messages():
    assert LMResults[LMResults.max_iter] == "max_iter passes done"
    assert LMResults[LMResults.tolerances] == "cost, gradient and step tolerances met"
    assert "lambda_max" in LMResults[LMResults.lambda_max]
    # `result_code` is the integer `identification.json` records (the old reason codes).
    names = ["max_iter", "cost_min", "tolerances", "lambda_max", "nonfinite"]
    assert [int(result_code(getattr(LMResults, k))) for k in names] == list(range(5))
    # Under vmap the outcome is batched like any other leaf.
    out = jax.vmap(lambda x0: levenberg_marquardt(_rosenbrock, x0, solver=Marq(max_iter=3)).result)(
        jnp.array([[-1.2, 1.0], [jnp.nan, 1.0]])
    )
    assert result_code(out).tolist() == [0, 4]


@pytest.mark.parametrize(
    "field, value",
    [
        ("max_iter", -1),
        ("max_iter", 2.5),
        ("callback_every", 0),
        ("lambda0", 0.0),
        ("lambda0", jnp.inf),
        ("weight_decay", -1e-3),
        ("weight_decay", np.array([1.0, np.nan])),
        ("cost_min", -1.0),
        ("cost_tol", np.nan),
        ("grad_tol", -1e-4),
        ("step_tol", -1e-3),
        ("lambda_max", 0.0),
        ("jacobian", "rev"),
        ("callback", 3),
    ],
)
def test_settings_are_validated_naming_the_field(field, value):
    with pytest.raises(ParameterError, match=rf"^Marq\.{field} ") as e:
        Marq(**{field: value})
    assert e.value.field == field
    assert isinstance(e.value, ValueError)


def test_settings_are_traced_not_recompiled():
    """A new tolerance or weight decay is a new array value, not a new compilation."""
    t = jnp.linspace(0.0, 3.0, 40)
    y = 2.0 * jnp.exp(-1.3 * t) + 0.5
    params = {"a": jnp.array(1.0), "b": jnp.array(0.0), "c": jnp.array(0.5)}
    lm = eqx.debug.assert_max_traces(levenberg_marquardt.__wrapped__, max_traces=1)
    run = eqx.filter_jit(lm)
    a = run(_exp_fit, params, (t, y), solver=Marq(max_iter=20, weight_decay=0.0, cost_tol=1e-7))
    b = run(_exp_fit, params, (t, y), solver=Marq(max_iter=20, weight_decay=1e-2, cost_tol=1e-9))
    assert float(a.cost) != float(b.cost)


def test_row_jacobian_equals_jacfwd(problem, lm_result):
    """`jacobian="rows"` (per-row reverse mode, what NNIOL training uses) gives jacfwd's Jacobian
    to rounding, so the same iterates."""
    kw = dict(filter_spec=problem["spec"])
    s_fwd = Marq().init(nniol_residuals, problem["model0"], problem["data"], **kw)
    s_rows = Marq(jacobian="rows").init(nniol_residuals, problem["model0"], problem["data"], **kw)
    np.testing.assert_allclose(s_rows.residual, s_fwd.residual, rtol=0, atol=1e-13)
    np.testing.assert_allclose(s_rows.jac, s_fwd.jac, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(s_fwd.jac))))
    rows = levenberg_marquardt(
        nniol_residuals, problem["model0"], problem["data"], solver=Marq(max_iter=300, jacobian="rows"), **kw
    )
    assert int(rows.n_iter) == int(lm_result.n_iter)
    np.testing.assert_allclose(float(rows.cost), float(lm_result.cost), rtol=1e-6)
