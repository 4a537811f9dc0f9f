"""Fitting an `NNIOLModel` (`avss_jax.nn.nniol`): the regressors of recorded input-output data, the
residuals and the Levenberg-Marquardt training with restarts (`fit_nniol`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .lm import Marq
from .lm_run import RestartsResult, train_restarts
from .nniol import NNIOLModel, NNIOLStructure, Scaling, make_regressors

__all__ = [
    "nniol_residuals",
    "nniol_filter_spec",
    "fit_nniol",
]


def nniol_residuals(
    model: NNIOLModel,
    data: tuple[Float[Array, "M n_phi_f"], Float[Array, "M n_phi_g"], Float[Array, " M"], Float[Array, " M"]],
) -> Float[Array, " M"]:
    """Training residuals `(y(k) - yhat(k)) / y_std` in scaled units (target minus prediction).

    This is the `fn(params, args)` handed to `avss_jax.nn.lm_run.levenberg_marquardt`; the LM cost is
    then `0.5 * mean(r**2)` in scaled units, NNSYSID's criterion.

    **Arguments:**

    - `model`: the `NNIOLModel`.
    - `data`: `(phi_f, phi_g, u_lag, target)` from `make_regressors`.

    **Returns:**

    The residual vector, length `M`.
    """
    phi_f, phi_g, u_lag, target = data
    sc = model.scaling
    # Work in scaled units directly (not via f_value) so the residual is O(1) and the
    # Jacobian is well conditioned.
    f_s = jax.vmap(lambda p: model.f(model._scale_phi(p, model.structure.n_af)))(phi_f)
    g_s = jax.vmap(lambda p: model.g(model._scale_phi(p, model.structure.n_ag)))(phi_g)
    y_s = (target - sc.y_mean) / sc.y_std
    return y_s - (f_s + g_s * u_lag / sc.u_std)


def nniol_filter_spec(model: NNIOLModel):
    """Filter spec marking the weights of `f` and `g` trainable and the `Scaling` frozen.

    **Arguments:**

    - `model`: an `NNIOLModel` (only its tree structure is used).

    **Returns:**

    A PyTree of bools with the structure of `model`, for `eqx.partition`.
    """
    spec = jax.tree_util.tree_map(lambda _: False, model)
    return eqx.tree_at(
        lambda m: (m.f, m.g),
        spec,
        replace=(
            jax.tree_util.tree_map(eqx.is_inexact_array, model.f),
            jax.tree_util.tree_map(eqx.is_inexact_array, model.g),
        ),
    )


def fit_nniol(
    y: Float[ArrayLike, " N"],
    u: Float[ArrayLike, " N"],
    structure: NNIOLStructure | None = None,
    *,
    key: PRNGKeyArray,
    n_restarts: int = 1,
    solver: Marq | None = None,
) -> tuple[NNIOLModel, RestartsResult]:
    """Identify an NNIOL model from records by Levenberg-Marquardt (Table 3: 500 iterations).

    Scales the data (`Scaling.from_data`), builds the regressors, and runs
    `avss_jax.nn.lm_run.train_restarts` over `n_restarts` seeded initialisations.

    **Arguments:**

    - `y`, `u`: training records (physical units), Table 3: 5000 samples at `T_s = 1 ms`.
    - `structure`: the `NNIOLStructure` (Table 3 by default).
    - `key`: PRNG key for the initial weights.
    - `n_restarts`: number of random initialisations; the lowest final cost wins.
    - `solver`: the `avss_jax.nn.lm.Marq` (default `Marq(jacobian="rows")`: Table 3's 500
      passes with the row-by-row Jacobian, which NNIOL's row-separable residuals allow). A
      solver passed here is used as given, so give it `jacobian="rows"` too for speed.

    **Returns:**

    `(model, result)`: the trained `NNIOLModel` and the `avss_jax.nn.lm_run.RestartsResult`.
    """
    structure = NNIOLStructure() if structure is None else structure
    solver = Marq(jacobian="rows") if solver is None else solver
    scaling = Scaling.from_data(y, u)
    data = make_regressors(y, u, structure)
    skeleton = NNIOLModel.init(structure, scaling, key=jr.PRNGKey(0))

    def init_fn(k):
        return NNIOLModel.init(structure, scaling, key=k)

    spec = nniol_filter_spec(skeleton)
    result = train_restarts(key, n_restarts, init_fn, nniol_residuals, data, solver=solver, filter_spec=spec)
    return result.best.params, result
