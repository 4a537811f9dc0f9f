"""Running the `Marq` solver of `avss_jax.nn.lm`: `levenberg_marquardt` (one `lax.while_loop` in
`eqx.filter_jit`) and `train_restarts` (vmapped over seeded initialisations, keeping the best).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, PyTree

from .lm import LMResults, Marq

__all__ = [
    "LMResult",
    "RestartsResult",
    "levenberg_marquardt",
    "train_restarts",
]


class LMResult(eqx.Module):
    """Outcome of `levenberg_marquardt`.

    **Arguments:**

    - `params`: the trained parameters (same PyTree structure as the input `params`).
    - `cost`: final cost `(r'r + theta'D theta) / (2N)`.
    - `n_iter`: passes done (accepted and rejected steps both count, as in `marq`).
    - `history`: cost after each pass, `history[0]` initial, NaN-padded to `max_iter + 1`.
    - `result`: why it stopped, an `LMResults` (`LMResults[result]` is the message).
    - `converged`: `result` is `cost_min` or `tolerances`.
    - `lam`: final damping.
    - `grad_max`: final `max |dcost/dtheta|`.
    """

    params: PyTree
    cost: Float[Array, ""]
    n_iter: Int[Array, ""]
    history: Float[Array, " H"]
    result: LMResults
    converged: Bool[Array, ""]
    lam: Float[Array, ""]
    grad_max: Float[Array, ""]


class RestartsResult(eqx.Module):
    """Outcome of `train_restarts`.

    **Arguments:**

    - `best`: the `LMResult` with the lowest final cost (NaN costs never win).
    - `best_index`: its index among the restarts.
    - `costs`: all final costs, `(n_restarts,)`.
    - `all_results`: every `LMResult`, batched along a leading axis.
    """

    best: LMResult
    best_index: Int[Array, ""]
    costs: Float[Array, " n_restarts"]
    all_results: LMResult


@eqx.filter_jit
def levenberg_marquardt(
    fn: Callable[[PyTree, Any], Float[Array, " N"]],
    params: PyTree,
    args: PyTree = None,
    *,
    solver: Marq = Marq(),
    filter_spec: PyTree = eqx.is_inexact_array,
) -> LMResult:
    """Minimise `(r'r + theta'D theta)/(2N)` by NNSYSID `marq` Levenberg-Marquardt (Table 3).

    `solver.init`, then `solver.step` until `solver.terminate`, in one `lax.while_loop`.

    **Arguments:**

    - `fn`: residual function `fn(params, args) -> r`, `r = target - prediction`, shape `(N,)`.
      Pass the same function object on every call to avoid recompiling.
    - `params`: initial parameters (any PyTree, e.g. an `NNIOLModel`).
    - `args`: data passed to `fn` (traced).
    - `solver`: a `Marq` with the settings (default: Table 3's 500 passes, `marq`'s defaults).
    - `filter_spec`: which leaves are trained (`eqx.partition` spec; default all inexact
      arrays). `avss_jax.nn.nniol_fit.nniol_filter_spec` freezes an NNIOL model's scaling.

    **Returns:**

    An `LMResult`.
    """
    state = solver.init(fn, params, args, filter_spec=filter_spec)
    # The loop carries the arrays only; the rest (e.g. an MLP's activation) is closed over.
    carry, static = eqx.partition(state, eqx.is_array)

    def cond(c):
        return ~solver.terminate(eqx.combine(c, static))[0]

    def body(c):
        return eqx.filter(solver.step(fn, eqx.combine(c, static), args), eqx.is_array)

    state = eqx.combine(jax.lax.while_loop(cond, body, carry), static)
    _, result = solver.terminate(state)
    return LMResult(
        params=state.params(),
        cost=state.cost,
        n_iter=state.n_iter,
        history=state.history,
        result=result,
        converged=(result == LMResults.cost_min) | (result == LMResults.tolerances),
        lam=state.lam,
        grad_max=state.grad_max,
    )


@eqx.filter_jit
def train_restarts(
    key: PRNGKeyArray,
    n_restarts: int,
    init_fn: Callable[[PRNGKeyArray], PyTree],
    fn: Callable[[PyTree, Any], Float[Array, " N"]],
    args: PyTree = None,
    *,
    solver: Marq = Marq(),
    filter_spec: PyTree = eqx.is_inexact_array,
) -> RestartsResult:
    """Run `levenberg_marquardt` from `n_restarts` seeded initialisations (vmapped); keep the best.

    **Arguments:**

    - `key`: PRNG key, split into `n_restarts` initialisation keys.
    - `n_restarts`: number of initialisations (static).
    - `init_fn`: `init_fn(key) -> params`, e.g. `lambda k: NNIOLModel.init(s, sc, key=k)`.
    - `fn`, `args`, `filter_spec`: as in `levenberg_marquardt`.
    - `solver`: the `Marq`, shared by every restart. Its `callback` is called once per
      restart and report, with that restart's scalar `(n_iter, cost, lam)`.

    **Returns:**

    A `RestartsResult`; `best` has the minimum final cost (NaN costs rank last).
    """
    keys = jr.split(key, n_restarts)
    params = eqx.filter_vmap(init_fn)(keys)
    results = eqx.filter_vmap(
        lambda p: levenberg_marquardt(fn, p, args, solver=solver, filter_spec=filter_spec)
    )(params)
    costs = results.cost
    best_index = jnp.argmin(jnp.where(jnp.isnan(costs), jnp.inf, costs))
    best = jax.tree_util.tree_map(lambda x: x[best_index] if eqx.is_array(x) else x, results)
    return RestartsResult(best=best, best_index=best_index, costs=costs, all_results=results)
