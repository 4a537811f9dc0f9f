"""Levenberg-Marquardt training with the NNSYSID `marq` damping rule (Table 3).

The paper trains the NNIOL networks "by Levenberg-Marquardt, 500 iterations" (Table 3) with the
NNSYSID toolbox, whose `marq` routine is reproduced here for a generic least-squares problem.

**Problem.** `fn(params, args) -> r`, a residual vector of length `N` defined as *target minus
prediction* (`r = y - yhat`, as in `marq`'s `E`). The trainable parameters are the inexact-array
leaves of `params` selected by `filter_spec` (`eqx.partition`), flattened by
`jax.flatten_util.ravel_pytree` into `theta` (length `P`). With `J = d yhat / d theta = -dr/dtheta`
(by `jax.jacfwd`, since `N >> P`, or row by row with `jacobian="rows"`) and an optional weight
decay `D` (scalar or `(P,)`), the criterion is `marq`'s

    cost(theta) = (r'r + theta' diag(D) theta) / (2 N).

**Iteration** (one per pass, accepted or not; `max_iter` counts passes like `marq`):

1. `G = J'r - D theta`, `H = J'J + diag(D + lambda)`; solve `H h = G` (Cholesky of the normal
   equations, as `marq`'s `H\\G`), candidate `theta + h`.
2. Predicted reduction of `2 N cost` by the Gauss-Newton model: `L = h'G + lambda h'h`.
3. Gain ratio `rho = (2N cost - 2N cost_new) / L`: `lambda /= 2` if `rho > 0.75`,
   `lambda *= 2` if `rho < 0.25` (a non-finite candidate counts as `rho = -inf`).
4. Accept the step only if the cost decreased; the Jacobian is re-evaluated only then.

**Stopping** (`reason` codes in `LMResult.reason`):

- `MAX_ITER = 0`: `max_iter` passes done (Table 3's intended stop);
- `COST_MIN = 1`: `cost < cost_min` (`marq`'s `critmin`);
- `TOLERANCES = 2`: after an accepted step, *all* of cost decrease `< cost_tol`, gradient
  `max|dcost/dtheta| < grad_tol` and step `max|h| < step_tol` (NNSYSID's `critterm`,
  `gradterm`, `paramterm` are combined the same way);
- `LAMBDA_MAX = 3`: `lambda > lambda_max` (`marq`'s stagnation stop: no step can lower the
  cost any more, usually rounding at a minimum);
- `NONFINITE = 4`: the initial cost is not finite.

The whole loop is one `lax.while_loop` inside `eqx.filter_jit`; `train_restarts` `vmap`s it.

**Why marq's rule and not `optimistix.LevenbergMarquardt`.** optimistix 0.1.0's LM is a
trust-region style method (damped Newton step solved by QR of the augmented system, its own
acceptance and radius rules) which is sound, but (a) Table 3 specifies NNSYSID's algorithm and
iteration count, and the iteration count of a different damping schedule is not comparable;
(b) optimistix has no weight-decay term, no per-iteration cost history and no
restarts; (c) it stops on `rtol/atol` of `y` and `f` only. Measured on a Table 3 sized
problem (synthetic input-affine ARX data, N = 4998 regressors, P = 36 weights, float64, a shared
and loaded 2-core CPU, same initialisation, seed 0, times after compilation):

    marq rule (this module), 500 passes:            cost 2.0637e-07   2.0 s
    scipy least_squares(method="lm"), 3600 nfev:    cost 2.0638e-07   39 s (host callbacks)
    optimistix.LevenbergMarquardt(1e-8, 1e-8):      cost 2.0648e-07   5.1 s, hit max_steps=500

so optimistix reaches nearly the same cost but is slower and does not terminate within 500
steps, and it cannot express the reference algorithm; we therefore keep marq's rule.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import jax.scipy.linalg as jsl
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray, PyTree

__all__ = [
    "MAX_ITER",
    "COST_MIN",
    "TOLERANCES",
    "LAMBDA_MAX",
    "NONFINITE",
    "LMState",
    "LMResult",
    "RestartsResult",
    "marq_lambda_update",
    "lm_init",
    "lm_step",
    "levenberg_marquardt",
    "train_restarts",
]

MAX_ITER = 0
COST_MIN = 1
TOLERANCES = 2
LAMBDA_MAX = 3
NONFINITE = 4

REASONS = {
    MAX_ITER: "max_iter reached",
    COST_MIN: "cost below cost_min",
    TOLERANCES: "cost, gradient and step tolerances met",
    LAMBDA_MAX: "lambda above lambda_max (no further decrease possible)",
    NONFINITE: "non-finite initial cost",
}


class _Config(eqx.Module):
    # Numeric settings are arrays so that changing them does not recompile.
    max_iter: int = eqx.field(static=True)
    callback: Callable | None = eqx.field(static=True)
    callback_every: int = eqx.field(static=True)
    weight_decay: Float[Array, " P"]
    cost_min: Float[Array, ""]
    cost_tol: Float[Array, ""]
    grad_tol: Float[Array, ""]
    step_tol: Float[Array, ""]
    lambda_max: Float[Array, ""]


class LMState(eqx.Module):
    """State of the `marq` iteration (see the module docstring).

    **Arguments:**

    - `theta`: flattened trainable parameters, `(P,)`.
    - `residual`: `r = target - prediction` at `theta`, `(N,)`.
    - `jac`: `J = d prediction / d theta = -dr/dtheta` at `theta`, `(N, P)`.
    - `cost`: `(r'r + theta'D theta) / (2N)`.
    - `lam`: the damping `lambda`.
    - `n_iter`: passes done.
    - `reason`: stop code (`MAX_ITER` while running).
    - `done`: whether a stopping test has fired.
    - `history`: cost after each pass, `history[0]` the initial cost, NaN-padded,
      `(max_iter + 1,)`.
    - `grad_max`: `max |dcost/dtheta|` at `theta`.
    """

    theta: Float[Array, " P"]
    residual: Float[Array, " N"]
    jac: Float[Array, "N P"]
    cost: Float[Array, ""]
    lam: Float[Array, ""]
    n_iter: Int[Array, ""]
    reason: Int[Array, ""]
    done: Bool[Array, ""]
    history: Float[Array, " H"]
    grad_max: Float[Array, ""]


class LMResult(eqx.Module):
    """Outcome of `levenberg_marquardt`.

    **Arguments:**

    - `params`: the trained parameters (same PyTree structure as the input `params`).
    - `cost`: final cost `(r'r + theta'D theta) / (2N)`.
    - `n_iter`: passes done (accepted and rejected steps both count, as in `marq`).
    - `history`: cost after each pass, `history[0]` initial, NaN-padded to `max_iter + 1`.
    - `reason`: stop code (`MAX_ITER`, `COST_MIN`, `TOLERANCES`, `LAMBDA_MAX`, `NONFINITE`).
    - `converged`: `reason in (COST_MIN, TOLERANCES)`.
    - `lam`: final damping.
    - `grad_max`: final `max |dcost/dtheta|`.
    """

    params: PyTree
    cost: Float[Array, ""]
    n_iter: Int[Array, ""]
    history: Float[Array, " H"]
    reason: Int[Array, ""]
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


def marq_lambda_update(lam: Float[ArrayLike, ""], ratio: Float[ArrayLike, ""]) -> Float[Array, ""]:
    """`marq`'s damping rule: halve `lambda` if `ratio > 0.75`, double it if `ratio < 0.25`.

    **Arguments:**

    - `lam`: current `lambda`.
    - `ratio`: actual over predicted reduction of the cost (NaN is treated as a failure).

    **Returns:**

    The new `lambda`.
    """
    lam = jnp.asarray(lam)
    ratio = jnp.where(jnp.isnan(ratio), -jnp.inf, ratio)
    return jnp.where(ratio > 0.75, lam / 2, jnp.where(ratio < 0.25, lam * 2, lam))


class _Problem:
    # A plain closure holder, never passed through a JAX transformation boundary: the frozen
    # part of `params` (e.g. an NNIOL model's scaling) stays traced rather than baked in.
    def __init__(self, fn, static, unravel, args, jacobian="fwd"):
        if jacobian not in ("fwd", "rows"):
            raise ValueError(f"jacobian must be 'fwd' or 'rows', got {jacobian!r}")
        self.fn = fn
        self.static = static
        self.unravel = unravel
        self.args = args
        self.jacobian = jacobian

    def residual(self, theta):
        params = eqx.combine(self.unravel(theta), self.static)
        return jnp.asarray(self.fn(params, self.args))

    def residual_and_jac(self, theta):
        # The sign flip gives J = d prediction / d theta, marq's PSI'.
        if self.jacobian == "rows":
            # Row i of r depends on row i of every `args` leaf only: one reverse-mode gradient
            # per row, vmapped (about 3 forward costs in all, against P for forward mode).
            def row(theta, a):
                return self.fn(self.params(theta), jax.tree.map(lambda x: x[None], a))[0]

            r, g = jax.vmap(jax.value_and_grad(row), in_axes=(None, 0))(theta, self.args)
            return r, -g
        # N >> P for system identification, so forward mode (P JVPs) beats reverse mode (N VJPs).
        r = self.residual(theta)
        jac = -jax.jacfwd(self.residual)(theta)
        return r, jac

    def params(self, theta):
        return eqx.combine(self.unravel(theta), self.static)


def _split(params, filter_spec):
    dynamic, static = eqx.partition(params, filter_spec)
    theta, unravel = ravel_pytree(dynamic)
    return theta, unravel, static


def _wd_cost(theta, r, weight_decay):
    return (jnp.sum(r**2) + jnp.sum(weight_decay * theta**2)) / (2 * r.shape[0])


def _grad_max(theta, r, jac, weight_decay):
    g = jac.T @ r - weight_decay * theta
    return jnp.max(jnp.abs(g)) / r.shape[0], g


def _make_config(
    theta,
    *,
    max_iter,
    weight_decay,
    cost_min,
    cost_tol,
    grad_tol,
    step_tol,
    lambda_max,
    callback,
    callback_every,
):
    dtype = theta.dtype
    wd = jnp.broadcast_to(jnp.asarray(weight_decay, dtype=dtype), theta.shape)
    return _Config(
        max_iter=int(max_iter),
        callback=callback,
        callback_every=int(callback_every),
        weight_decay=wd,
        cost_min=jnp.asarray(cost_min, dtype=dtype),
        cost_tol=jnp.asarray(cost_tol, dtype=dtype),
        grad_tol=jnp.asarray(grad_tol, dtype=dtype),
        step_tol=jnp.asarray(step_tol, dtype=dtype),
        lambda_max=jnp.asarray(lambda_max, dtype=dtype),
    )


def _init_state(problem: _Problem, theta, lambda0, config: _Config) -> LMState:
    r, jac = problem.residual_and_jac(theta)
    cost = _wd_cost(theta, r, config.weight_decay)
    grad_max, _ = _grad_max(theta, r, jac, config.weight_decay)
    history = jnp.full(config.max_iter + 1, jnp.nan, dtype=cost.dtype).at[0].set(cost)
    finite = jnp.isfinite(cost)
    return LMState(
        theta=theta,
        residual=r,
        jac=jac,
        cost=cost,
        lam=jnp.asarray(lambda0, dtype=theta.dtype),
        n_iter=jnp.array(0),
        reason=jnp.where(finite, MAX_ITER, NONFINITE),
        done=~finite,
        history=history,
        grad_max=grad_max,
    )


def _step(problem: _Problem, state: LMState, config: _Config) -> LMState:
    theta, r, jac, lam = state.theta, state.residual, state.jac, state.lam
    n = r.shape[0]
    wd = config.weight_decay
    _, g = _grad_max(theta, r, jac, wd)
    hess = jac.T @ jac + jnp.diag(wd + lam)
    chol = jnp.linalg.cholesky(hess)
    h = jsl.cho_solve((chol, True), g)
    theta_new = theta + h
    r_new = problem.residual(theta_new)
    sse = 2 * n * state.cost
    sse_new = jnp.sum(r_new**2) + jnp.sum(wd * theta_new**2)
    predicted = h @ g + lam * (h @ h)
    actual = sse - sse_new
    ok = jnp.isfinite(sse_new) & jnp.all(jnp.isfinite(h))
    # Double where: the ratio is only used where predicted > 0 and the candidate is finite.
    safe_pred = jnp.where(predicted > 0, predicted, 1.0)
    ratio = jnp.where(ok & (predicted > 0), actual / safe_pred, -jnp.inf)
    lam_new = marq_lambda_update(lam, ratio)
    accept = ok & (sse_new < sse)

    def accepted(_):
        r_a, jac_a = problem.residual_and_jac(theta_new)
        return theta_new, r_a, jac_a

    def rejected(_):
        return theta, r, jac

    theta_o, r_o, jac_o = jax.lax.cond(accept, accepted, rejected, None)
    cost_o = jnp.where(accept, sse_new / (2 * n), state.cost)
    grad_max_o, _ = _grad_max(theta_o, r_o, jac_o, wd)
    n_iter = state.n_iter + 1

    cost_drop = state.cost - cost_o
    tol_met = (
        accept
        & (cost_drop < config.cost_tol)
        & (grad_max_o < config.grad_tol)
        & (jnp.max(jnp.abs(h)) < config.step_tol)
    )
    below = cost_o < config.cost_min
    stuck = lam_new > config.lambda_max
    reason = jnp.where(
        below, COST_MIN, jnp.where(tol_met, TOLERANCES, jnp.where(stuck, LAMBDA_MAX, MAX_ITER))
    )
    done = below | tol_met | stuck

    if config.callback is not None:
        cb = config.callback

        def report(n, cost, lam, due):
            # Filter on the host: under vmap a traced `lax.cond` would become a select and
            # fire on every pass, so the period test is applied here instead.
            if bool(due):
                cb(n, cost, lam)

        # `state.done` on entry: under vmap finished restarts are still stepped (and discarded).
        due = ~state.done & ((n_iter % config.callback_every == 0) | done | (n_iter == config.max_iter))
        jax.debug.callback(report, n_iter, cost_o, lam_new, due)

    return LMState(
        theta=theta_o,
        residual=r_o,
        jac=jac_o,
        cost=cost_o,
        lam=lam_new,
        n_iter=n_iter,
        reason=reason,
        done=done,
        history=state.history.at[n_iter].set(cost_o),
        grad_max=grad_max_o,
    )


def _config_kwargs(max_iter, weight_decay, cost_min, cost_tol, grad_tol, step_tol, lambda_max, cb, every):
    return dict(
        max_iter=max_iter,
        weight_decay=weight_decay,
        cost_min=cost_min,
        cost_tol=cost_tol,
        grad_tol=grad_tol,
        step_tol=step_tol,
        lambda_max=lambda_max,
        callback=cb,
        callback_every=every,
    )


def lm_init(
    fn: Callable[[PyTree, Any], Float[Array, " N"]],
    params: PyTree,
    args: PyTree = None,
    *,
    lambda0: float = 1.0,
    max_iter: int = 500,
    weight_decay: Float[ArrayLike, "*P"] = 0.0,
    cost_min: float = 0.0,
    cost_tol: float = 1e-7,
    grad_tol: float = 1e-4,
    step_tol: float = 1e-3,
    lambda_max: float = 1e7,
    filter_spec: PyTree = eqx.is_inexact_array,
    jacobian: str = "fwd",
) -> tuple[LMState, Callable[[LMState], LMState], Callable[[LMState], PyTree]]:
    """Set up the `marq` iteration without running it (for tests and custom loops).

    **Arguments:** as `levenberg_marquardt` (no callback).

    **Returns:**

    `(state, step, to_params)`: the initial `LMState`, a pure function performing one `marq`
    pass (eager unless you `jax.jit` it), and a function mapping a state's `theta` back to the
    parameter PyTree.
    """
    theta, unravel, static = _split(params, filter_spec)
    problem = _Problem(fn=fn, static=static, unravel=unravel, args=args, jacobian=jacobian)
    config = _make_config(
        theta,
        **_config_kwargs(max_iter, weight_decay, cost_min, cost_tol, grad_tol, step_tol, lambda_max, None, 1),
    )
    state = _init_state(problem, theta, lambda0, config)

    def step(s: LMState) -> LMState:
        return _step(problem, s, config)

    def to_params(s: LMState) -> PyTree:
        return problem.params(s.theta)

    return state, step, to_params


def lm_step(
    fn: Callable[[PyTree, Any], Float[Array, " N"]],
    state: LMState,
    params: PyTree,
    args: PyTree = None,
    *,
    weight_decay: Float[ArrayLike, "*P"] = 0.0,
    filter_spec: PyTree = eqx.is_inexact_array,
    jacobian: str = "fwd",
) -> LMState:
    """One `marq` pass from `state` (pure; works eagerly or under `jax.jit`).

    **Arguments:**

    - `fn`: the residual function `fn(params, args) -> r` (target minus prediction).
    - `state`: an `LMState` from `lm_init` or a previous `lm_step`.
    - `params`: a parameter PyTree with the structure of the trained one (only its
      non-trainable part and tree structure are used; `theta` comes from `state`).
    - `args`: passed to `fn`.
    - `weight_decay`: `D`, scalar or `(P,)`.
    - `filter_spec`: trainable leaves (as in `eqx.partition`).
    - `jacobian`: as in `levenberg_marquardt`.

    **Returns:**

    The next `LMState`. Stopping tests are evaluated but not enforced.
    """
    _, unravel, static = _split(params, filter_spec)
    problem = _Problem(fn=fn, static=static, unravel=unravel, args=args, jacobian=jacobian)
    config = _make_config(
        state.theta,
        **_config_kwargs(state.history.shape[0] - 1, weight_decay, 0.0, 0.0, 0.0, 0.0, jnp.inf, None, 1),
    )
    return _step(problem, state, config)


@eqx.filter_jit
def levenberg_marquardt(
    fn: Callable[[PyTree, Any], Float[Array, " N"]],
    params: PyTree,
    args: PyTree = None,
    *,
    max_iter: int = 500,
    lambda0: Float[ArrayLike, ""] = 1.0,
    weight_decay: Float[ArrayLike, "*P"] = 0.0,
    cost_min: Float[ArrayLike, ""] = 0.0,
    cost_tol: Float[ArrayLike, ""] = 1e-7,
    grad_tol: Float[ArrayLike, ""] = 1e-4,
    step_tol: Float[ArrayLike, ""] = 1e-3,
    lambda_max: Float[ArrayLike, ""] = 1e7,
    filter_spec: PyTree = eqx.is_inexact_array,
    jacobian: str = "fwd",
    callback: Callable[[Array, Array, Array], None] | None = None,
    callback_every: int = 10,
) -> LMResult:
    """Minimise `(r'r + theta'D theta)/(2N)` by NNSYSID `marq` Levenberg-Marquardt (Table 3).

    **Arguments:**

    - `fn`: residual function `fn(params, args) -> r`, `r = target - prediction`, shape `(N,)`.
      Pass the same function object on every call to avoid recompiling.
    - `params`: initial parameters (any PyTree, e.g. an `NNIOLModel`).
    - `args`: data passed to `fn` (traced).
    - `max_iter`: number of passes (Table 3: 500); static, it sizes `history`.
    - `lambda0`: initial damping (`marq` default 1).
    - `weight_decay`: `D`, scalar or `(P,)` in `ravel_pytree` order (default 0).
    - `cost_min`, `cost_tol`, `grad_tol`, `step_tol`, `lambda_max`: stopping tests (module
      docstring). Set the three tolerances to 0 and `lambda_max=inf` to always run `max_iter`.
    - `filter_spec`: which leaves are trained (`eqx.partition` spec; default all inexact
      arrays). `avss_jax.nniol.nniol_filter_spec` freezes an NNIOL model's scaling.
    - `jacobian`: `"fwd"` (default, any `fn`): `jax.jacfwd`, P forward-mode passes. `"rows"`:
      for residuals whose row `i` depends only on row `i` of every `args` leaf (a one-step-ahead
      prediction error, as NNIOL's): one `value_and_grad` per row, vmapped. Same Jacobian (to
      rounding); 13x faster on the Table 3 networks (36 weights, 5000 rows).
    - `callback`: optional host function `callback(n_iter, cost, lam)`, called through
      `jax.debug.callback` every `callback_every` passes and at the end. Off by default.
    - `callback_every`: callback period in passes.

    **Returns:**

    An `LMResult`.
    """
    theta0, unravel, static = _split(params, filter_spec)
    problem = _Problem(fn=fn, static=static, unravel=unravel, args=args, jacobian=jacobian)
    config = _make_config(
        theta0,
        **_config_kwargs(
            max_iter,
            weight_decay,
            cost_min,
            cost_tol,
            grad_tol,
            step_tol,
            lambda_max,
            callback,
            callback_every,
        ),
    )
    state = _init_state(problem, theta0, lambda0, config)

    def cond(s):
        return (~s.done) & (s.n_iter < config.max_iter)

    state = jax.lax.while_loop(cond, lambda s: _step(problem, s, config), state)
    return LMResult(
        params=problem.params(state.theta),
        cost=state.cost,
        n_iter=state.n_iter,
        history=state.history,
        reason=state.reason,
        converged=(state.reason == COST_MIN) | (state.reason == TOLERANCES),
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
    **lm_kwargs,
) -> RestartsResult:
    """Run `levenberg_marquardt` from `n_restarts` seeded initialisations (vmapped); keep the best.

    **Arguments:**

    - `key`: PRNG key, split into `n_restarts` initialisation keys.
    - `n_restarts`: number of initialisations (static).
    - `init_fn`: `init_fn(key) -> params`, e.g. `lambda k: NNIOLModel.init(s, sc, key=k)`.
    - `fn`, `args`: residual function and data, as in `levenberg_marquardt`.
    - `lm_kwargs`: any keyword of `levenberg_marquardt`. A `callback` is called once per
      restart and report, with that restart's scalar `(n_iter, cost, lam)`.

    **Returns:**

    A `RestartsResult`; `best` has the minimum final cost (NaN costs rank last).
    """
    keys = jr.split(key, n_restarts)
    params = eqx.filter_vmap(init_fn)(keys)
    results = eqx.filter_vmap(lambda p: levenberg_marquardt(fn, p, args, **lm_kwargs))(params)
    costs = results.cost
    best_index = jnp.argmin(jnp.where(jnp.isnan(costs), jnp.inf, costs))
    best = jax.tree_util.tree_map(lambda x: x[best_index] if eqx.is_array(x) else x, results)
    return RestartsResult(best=best, best_index=best_index, costs=costs, all_results=results)
