import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from avss_jax.nn.nniol import NNIOLModel, NNIOLStructure, Scaling, make_regressors  # noqa: E402
from avss_jax.nn.nniol_fit import fit_nniol, nniol_filter_spec, nniol_residuals  # noqa: E402

STRUCTURES = [
    NNIOLStructure(),  # Table 3
    NNIOLStructure(n_af=3, n_bf=3, n_ag=2, n_bg=2, delay=2, hidden_f=4, hidden_g=2),
    NNIOLStructure(n_af=1, n_bf=1, n_ag=1, n_bg=3, delay=1, hidden_f=2, hidden_g=2),
]


def _records(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return 1e-2 * rng.standard_normal(n), 1e-3 * rng.standard_normal(n)


def _reference_regressors(y, u, s):
    """Hand-built loop over eq (43) in the NNSYSID convention."""
    lag = max(s.n_af, s.n_ag, s.delay + s.n_bf - 1, s.delay + s.n_bg - 1)
    phi_f, phi_g, u_lag, target = [], [], [], []
    for k in range(lag, len(y)):
        row_f = [y[k - i] for i in range(1, s.n_af + 1)]
        row_f += [u[k - s.delay - j] for j in range(1, s.n_bf)]
        row_g = [y[k - i] for i in range(1, s.n_ag + 1)]
        row_g += [u[k - s.delay - j] for j in range(1, s.n_bg)]
        phi_f.append(row_f)
        phi_g.append(row_g)
        u_lag.append(u[k - s.delay])
        target.append(y[k])
    return (
        np.array(phi_f).reshape(-1, s.n_phi_f),
        np.array(phi_g).reshape(-1, s.n_phi_g),
        np.array(u_lag),
        np.array(target),
    )


def _model(s, y, u, seed=1):
    return NNIOLModel.init(s, Scaling.from_data(y, u), key=jr.PRNGKey(seed))


@pytest.mark.parametrize("s", STRUCTURES)
def test_regressors_match_loop(s):
    y, u = _records()
    got = make_regressors(y, u, s)
    want = _reference_regressors(y, u, s)
    for g, w in zip(got, want):
        assert g.shape == w.shape
        np.testing.assert_array_equal(np.asarray(g), w)


def test_table3_regressor_layout():
    # eq (43) with Table 3: phi_f = [y(k-1), y(k-2), u(k-2)], phi_g = [y(k-1)], u(k-1).
    s = NNIOLStructure()
    assert (s.n_phi_f, s.n_phi_g, s.max_lag) == (3, 1, 2)
    y = jnp.arange(10.0)
    u = 100 + jnp.arange(10.0)
    phi_f, phi_g, u_lag, target = make_regressors(y, u, s)
    np.testing.assert_array_equal(phi_f[0], [1.0, 0.0, 100.0])
    np.testing.assert_array_equal(phi_g[0], [1.0])
    assert u_lag[0] == 101.0 and target[0] == 2.0


def test_structure_validation():
    with pytest.raises(ValueError):
        NNIOLStructure(delay=0)
    with pytest.raises(ValueError):
        NNIOLStructure(n_bf=0)
    with pytest.raises(ValueError):
        make_regressors(jnp.zeros(2), jnp.zeros(2), NNIOLStructure())


@pytest.mark.parametrize("s", STRUCTURES)
def test_affine_decomposition_physical_units(s):
    y, u = _records()
    m = _model(s, y, u)
    phi_f, phi_g, u_lag, target = make_regressors(y, u, s)
    f = m.f_value(phi_f)
    g = m.g_value(phi_g)
    pred = m.predict_one_step(y, u)
    np.testing.assert_allclose(f + g * u_lag, pred, rtol=1e-12, atol=1e-15)
    # The physical-units mapping of the module docstring, written out by hand.
    sc = m.scaling
    mean_f = np.r_[np.full(s.n_af, sc.y_mean), np.full(s.n_bf - 1, sc.u_mean)]
    std_f = np.r_[np.full(s.n_af, sc.y_std), np.full(s.n_bf - 1, sc.u_std)]
    mean_g = np.r_[np.full(s.n_ag, sc.y_mean), np.full(s.n_bg - 1, sc.u_mean)]
    std_g = np.r_[np.full(s.n_ag, sc.y_std), np.full(s.n_bg - 1, sc.u_std)]
    big_f = jax.vmap(m.f)((phi_f - mean_f) / std_f)
    big_g = jax.vmap(m.g)((phi_g - mean_g) / std_g)
    np.testing.assert_allclose(f, sc.y_mean + sc.y_std * big_f, rtol=1e-12)
    np.testing.assert_allclose(g, sc.y_std / sc.u_std * big_g, rtol=1e-12)
    # A controller's u = (nu - f)/g reproduces nu exactly (eqs (44)-(47)).
    nu = 0.01 + 0 * f
    np.testing.assert_allclose(f + g * (nu - f) / g, nu, rtol=1e-10)
    # Training residual is the scaled prediction error.
    r = nniol_residuals(m, (phi_f, phi_g, u_lag, target))
    np.testing.assert_allclose(r * sc.y_std, target - pred, rtol=1e-9, atol=1e-15)


def test_batched_values_match_loop():
    s = NNIOLStructure()
    y, u = _records()
    m = _model(s, y, u)
    phi_f, phi_g, _, _ = make_regressors(y, u, s)
    batch = phi_f[:12].reshape(3, 4, -1)
    got = m.f_value(batch)
    want = np.array([[m.f_value(batch[i, j]) for j in range(4)] for i in range(3)])
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert m.g_value(phi_g[0]).shape == ()


@pytest.mark.parametrize("s", STRUCTURES)
def test_simulate_consistent_with_one_step(s):
    y, u = _records()
    m = _model(s, y, u)
    y_sim = m.simulate(y[: s.max_lag], u)
    assert y_sim.shape == y.shape
    np.testing.assert_array_equal(y_sim[: s.max_lag], y[: s.max_lag])
    np.testing.assert_allclose(m.predict_one_step(y_sim, u), y_sim[s.max_lag :], rtol=1e-12)
    jitted = eqx.filter_jit(NNIOLModel.simulate)(m, y[: s.max_lag], u)
    np.testing.assert_allclose(jitted, y_sim, rtol=1e-12)


def test_filter_spec_freezes_scaling():
    s = NNIOLStructure()
    y, u = _records()
    m = _model(s, y, u)
    trainable, frozen = eqx.partition(m, nniol_filter_spec(m))
    n_trainable = sum(x.size for x in jax.tree_util.tree_leaves(trainable))
    # Table 3 sizes: f 3->5->1 (26 weights), g 1->3->1 (10 weights).
    assert n_trainable == 36
    assert eqx.is_array(frozen.scaling.y_std)


def test_fit_nniol_takes_the_solver():
    """`fit_nniol(..., solver=Marq(...))` runs that solver from the seeded initialisations:
    the iterates of `levenberg_marquardt` on the best restart's start (to rounding: the restarts
    are vmapped), with the scaling frozen."""
    from avss_jax.nn.lm import Marq
    from avss_jax.nn.lm_run import levenberg_marquardt

    s = NNIOLStructure()
    y, u = _records(300)
    solver = Marq(max_iter=6, jacobian="rows", weight_decay=1e-6)
    model, result = fit_nniol(y, u, s, key=jr.PRNGKey(2), n_restarts=2, solver=solver)
    assert result.best.history.shape == (7,) and int(result.best.n_iter) <= 6
    start = NNIOLModel.init(
        s, Scaling.from_data(y, u), key=jr.split(jr.PRNGKey(2), 2)[int(result.best_index)]
    )
    data = make_regressors(y, u, s)
    alone = levenberg_marquardt(
        nniol_residuals, start, data, solver=solver, filter_spec=nniol_filter_spec(start)
    )
    np.testing.assert_allclose(alone.history, result.best.history, rtol=1e-10)
    np.testing.assert_allclose(alone.params.f.layers[0].weight, model.f.layers[0].weight, rtol=1e-8)
    np.testing.assert_array_equal(model.scaling.y_std, start.scaling.y_std)
