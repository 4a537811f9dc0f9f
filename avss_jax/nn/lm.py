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

**Solver.** `Marq` is a solver Module in the shape of optimistix's: its settings are fields
(Table 3's 500 passes by default), `Marq.init` evaluates the starting point, `Marq.step` does one
pass and `Marq.terminate` says whether to stop and why. `levenberg_marquardt` runs them in one
`lax.while_loop` inside `eqx.filter_jit`; `train_restarts` `vmap`s it over initialisations.

**Iteration** (one per pass, accepted or not; `max_iter` counts passes like `marq`):

1. `G = J'r - D theta`, `H = J'J + diag(D + lambda)`; solve `H h = G` (Cholesky of the normal
   equations, as `marq`'s `H\\G`), candidate `theta + h`.
2. Predicted reduction of `2 N cost` by the Gauss-Newton model: `L = h'G + lambda h'h`.
3. Gain ratio `rho = (2N cost - 2N cost_new) / L`: `lambda /= 2` if `rho > 0.75`,
   `lambda *= 2` if `rho < 0.25` (a non-finite candidate counts as `rho = -inf`).
4. Accept the step only if the cost decreased; the Jacobian is re-evaluated only then.

**Stopping** (`LMResults`, in `LMResult.result`):

- `LMResults.max_iter`: `max_iter` passes done (Table 3's intended stop);
- `LMResults.cost_min`: `cost < cost_min` (`marq`'s `critmin`);
- `LMResults.tolerances`: after an accepted step, *all* of cost decrease `< cost_tol`, gradient
  `max|dcost/dtheta| < grad_tol` and step `max|h| < step_tol` (NNSYSID's `critterm`,
  `gradterm`, `paramterm` are combined the same way);
- `LMResults.lambda_max`: `lambda > lambda_max` (`marq`'s stagnation stop: no step can lower the
  cost any more, usually rounding at a minimum);
- `LMResults.nonfinite`: the initial cost is not finite.

`result_code` gives an outcome's index in that order (0 to 4), the integer that
`identification.json` records as `lm.reason`.

**Why marq's rule and not `optimistix.LevenbergMarquardt`.** optimistix 0.1.0's LM is a
trust-region style method (damped Newton step solved by QR of the augmented system, its own
acceptance and radius rules) which is sound, but (a) Table 3 specifies NNSYSID's algorithm and
iteration count, and the iteration count of a different damping schedule is not comparable;
(b) optimistix has no weight-decay term, no per-iteration cost history and no
restarts; (c) it stops on `rtol/atol` of `y` and `f` only. On a Table 3 sized problem
(synthetic input-affine ARX data, 4998 regressors, 36 weights, float64, the same initialisation)
optimistix reaches nearly the same cost as marq's rule but takes longer and does not terminate
within 500 steps, and `scipy.optimize.least_squares(method="lm")`, through host callbacks, takes
far longer (`benchmarks/bench_lm.py` times marq against SciPy). Since optimistix also cannot
express the reference algorithm, we keep marq's rule, in optimistix's solver shape.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree

from ..model.params import ParameterError

__all__ = [
    "LMResults",
    "Marq",
    "LMState",
    "marq_lambda_update",
    "result_code",
]

JACOBIANS = ("fwd", "rows")


class LMResults(eqx.Enumeration):
    """Why `marq` stopped (module docstring); the order is that of `result_code`."""

    max_iter = "max_iter passes done"
    cost_min = "cost below cost_min"
    tolerances = "cost, gradient and step tolerances met"
    lambda_max = "lambda above lambda_max (no further decrease possible)"
    nonfinite = "non-finite initial cost"


def result_code(result: LMResults) -> Int[Array, "*batch"]:
    """The index of `result` in `LMResults` order (`max_iter` 0 ... `nonfinite` 4).

    This is the integer `avss identify` writes as `lm.reason` in `identification.json`.
    """
    return jnp.asarray(result._value)


def _setting(x):
    # Numeric settings become arrays so that a new value is traced, not recompiled. NumPy (not
    # jnp) keeps a default `Marq()` built before `jax_enable_x64` in float64; `init` casts each
    # to the dtype of `theta`, as the keyword version of this solver did.
    return x if isinstance(x, jax.Array) else np.asarray(x, dtype=float)


class LMState(eqx.Module):
    """State of the `marq` iteration (see the module docstring).

    **Arguments:**

    - `theta`: flattened trainable parameters, `(P,)`.
    - `residual`: `r = target - prediction` at `theta`, `(N,)`.
    - `jac`: `J = d prediction / d theta = -dr/dtheta` at `theta`, `(N, P)`.
    - `cost`: `(r'r + theta'D theta) / (2N)`.
    - `lam`: the damping `lambda`.
    - `n_iter`: passes done.
    - `result`: an `LMResults` (`max_iter` while running).
    - `done`: whether a stopping test (other than the pass count) has fired.
    - `history`: cost after each pass, `history[0]` the initial cost, NaN-padded,
      `(max_iter + 1,)`.
    - `grad_max`: `max |dcost/dtheta|` at `theta`.
    - `frozen`: the part of `params` that is not trained (e.g. an NNIOL model's `Scaling`).
    - `unravel`: maps `theta` back to the trained part of `params` (`ravel_pytree`'s).
    """

    theta: Float[Array, " P"]
    residual: Float[Array, " N"]
    jac: Float[Array, "N P"]
    cost: Float[Array, ""]
    lam: Float[Array, ""]
    n_iter: Int[Array, ""]
    result: LMResults
    done: Bool[Array, ""]
    history: Float[Array, " H"]
    grad_max: Float[Array, ""]
    frozen: PyTree
    unravel: Callable = eqx.field(static=True)

    def params(self, theta: Float[Array, " P"] | None = None) -> PyTree:
        """The parameter PyTree at `theta` (default: the state's own)."""
        return eqx.combine(self.unravel(self.theta if theta is None else theta), self.frozen)


class Marq(eqx.Module):
    """NNSYSID `marq` Levenberg-Marquardt (Table 3), as an optimistix-style solver.

    **Arguments:**

    - `max_iter`: number of passes (Table 3: 500); static, it sizes `history`.
    - `lambda0`: initial damping (`marq` default 1).
    - `weight_decay`: `D`, scalar or `(P,)` in `ravel_pytree` order (default 0).
    - `cost_min`, `cost_tol`, `grad_tol`, `step_tol`, `lambda_max`: stopping tests (module
      docstring). Set the three tolerances to 0 and `lambda_max=inf` to always run `max_iter`.
    - `jacobian`: `"fwd"` (default, any `fn`): `jax.jacfwd`, P forward-mode passes. `"rows"`:
      for residuals whose row `i` depends only on row `i` of every `args` leaf (a one-step-ahead
      prediction error, as NNIOL's): one `value_and_grad` per row, vmapped. Same Jacobian (to
      rounding); far faster where rows outnumber weights, as for the Table 3 networks
      (36 weights, 5000 rows; `benchmarks/bench_lm.py` times both).
    - `callback`: optional host function `callback(n_iter, cost, lam)`, called through
      `jax.debug.callback` every `callback_every` passes and at the end. Off by default.
    - `callback_every`: callback period in passes.

    Numeric settings are arrays (a new value does not recompile); `max_iter`, `jacobian` and
    the callback are static. An invalid setting raises `avss_jax.model.params.ParameterError` naming
    the field (`Marq.<field> ...`).
    """

    max_iter: int = eqx.field(static=True, default=500)
    lambda0: Float[ArrayLike, ""] = eqx.field(converter=_setting, default=1.0)
    weight_decay: Float[ArrayLike, "*P"] = eqx.field(converter=_setting, default=0.0)
    cost_min: Float[ArrayLike, ""] = eqx.field(converter=_setting, default=0.0)
    cost_tol: Float[ArrayLike, ""] = eqx.field(converter=_setting, default=1e-7)
    grad_tol: Float[ArrayLike, ""] = eqx.field(converter=_setting, default=1e-4)
    step_tol: Float[ArrayLike, ""] = eqx.field(converter=_setting, default=1e-3)
    lambda_max: Float[ArrayLike, ""] = eqx.field(converter=_setting, default=1e7)
    jacobian: str = eqx.field(static=True, default="fwd")
    callback: Callable[[Array, Array, Array], None] | None = eqx.field(static=True, default=None)
    callback_every: int = eqx.field(static=True, default=10)

    def __check_init__(self):
        def fail(name, what, value):
            raise ParameterError(name, f"Marq.{name} {what}, got {value!r}")

        for name, low in (("max_iter", 0), ("callback_every", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                fail(name, f"must be an integer >= {low}", value)
        if self.jacobian not in JACOBIANS:
            fail("jacobian", "must be 'fwd' or 'rows'", self.jacobian)
        if self.callback is not None and not callable(self.callback):
            fail("callback", "must be callable or None", self.callback)
        checks = (
            ("lambda0", lambda v: np.isfinite(v) & (v > 0), "must be finite and > 0"),
            ("weight_decay", lambda v: np.isfinite(v) & (v >= 0), "must be finite and >= 0"),
            ("cost_min", lambda v: v >= 0, "must be >= 0"),
            ("cost_tol", lambda v: v >= 0, "must be >= 0"),
            ("grad_tol", lambda v: v >= 0, "must be >= 0"),
            ("step_tol", lambda v: v >= 0, "must be >= 0"),
            ("lambda_max", lambda v: v > 0, "must be > 0"),
        )
        for name, ok, what in checks:
            try:
                value = np.asarray(getattr(self, name), dtype=float)
            except Exception:  # a tracer: checked where it is concrete
                continue
            if not np.all(ok(value)):  # NaN fails every test
                fail(name, what, value.tolist())
            if name != "weight_decay" and value.ndim != 0:
                fail(name, "must be a scalar", value.tolist())

    def _settings(self, theta):
        dtype = theta.dtype
        wd = jnp.broadcast_to(jnp.asarray(self.weight_decay, dtype=dtype), theta.shape)
        return wd, {
            name: jnp.asarray(getattr(self, name), dtype=dtype)
            for name in ("cost_min", "cost_tol", "grad_tol", "step_tol", "lambda_max")
        }

    def _residual(self, fn, params_at, theta, args):
        return jnp.asarray(fn(params_at(theta), args))

    def _residual_and_jac(self, fn, params_at, theta, args):
        # The sign flip gives J = d prediction / d theta, marq's PSI'.
        if self.jacobian == "rows":
            # Row i of r depends on row i of every `args` leaf only: one reverse-mode gradient
            # per row, vmapped (about 3 forward costs in all, against P for forward mode).
            def row(theta, a):
                return fn(params_at(theta), jax.tree.map(lambda x: x[None], a))[0]

            r, g = jax.vmap(jax.value_and_grad(row), in_axes=(None, 0))(theta, args)
            return r, -g

        # N >> P for system identification, so forward mode (P JVPs) beats reverse mode (N VJPs).
        def residual(theta):
            return self._residual(fn, params_at, theta, args)

        return residual(theta), -jax.jacfwd(residual)(theta)

    def init(
        self,
        fn: Callable[[PyTree, Any], Float[Array, " N"]],
        params: PyTree,
        args: PyTree = None,
        *,
        filter_spec: PyTree = eqx.is_inexact_array,
    ) -> LMState:
        """The state at the initial `params`: residual, Jacobian, cost, `lambda = lambda0`.

        **Arguments:**

        - `fn`: residual function `fn(params, args) -> r`, `r = target - prediction`, `(N,)`.
        - `params`: initial parameters (any PyTree, e.g. an `NNIOLModel`).
        - `args`: data passed to `fn`.
        - `filter_spec`: which leaves are trained (`eqx.partition` spec; default all inexact
          arrays). `avss_jax.nn.nniol_fit.nniol_filter_spec` freezes an NNIOL model's scaling.

        **Returns:**

        An `LMState` with `n_iter = 0` (`result = nonfinite` and `done` if the cost is not
        finite).
        """
        dynamic, frozen = eqx.partition(params, filter_spec)
        theta, unravel = ravel_pytree(dynamic)
        wd, _ = self._settings(theta)

        def params_at(theta):
            return eqx.combine(unravel(theta), frozen)

        r, jac = self._residual_and_jac(fn, params_at, theta, args)
        cost = _wd_cost(theta, r, wd)
        grad_max, _ = _grad_max(theta, r, jac, wd)
        history = jnp.full(self.max_iter + 1, jnp.nan, dtype=cost.dtype).at[0].set(cost)
        finite = jnp.isfinite(cost)
        return LMState(
            theta=theta,
            residual=r,
            jac=jac,
            cost=cost,
            lam=jnp.asarray(self.lambda0, dtype=theta.dtype),
            n_iter=jnp.array(0),
            result=LMResults.where(finite, LMResults.max_iter, LMResults.nonfinite),
            done=~finite,
            history=history,
            grad_max=grad_max,
            frozen=frozen,
            unravel=unravel,
        )

    def step(
        self, fn: Callable[[PyTree, Any], Float[Array, " N"]], state: LMState, args: PyTree = None
    ) -> LMState:
        """One `marq` pass from `state` (pure; eager, or under `eqx.filter_jit`).

        **Arguments:**

        - `fn`, `args`: as in `init`.
        - `state`: an `LMState` from `init` or a previous `step`.

        **Returns:**

        The next `LMState`. The stopping tests are evaluated (`result`, `done`) but not
        enforced: `terminate` reads them.
        """
        theta, r, jac, lam = state.theta, state.residual, state.jac, state.lam
        n = r.shape[0]
        wd, tol = self._settings(theta)
        _, g = _grad_max(theta, r, jac, wd)
        hess = jac.T @ jac + jnp.diag(wd + lam)
        chol = jnp.linalg.cholesky(hess)
        h = jsl.cho_solve((chol, True), g)
        theta_new = theta + h
        r_new = self._residual(fn, state.params, theta_new, args)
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
            r_a, jac_a = self._residual_and_jac(fn, state.params, theta_new, args)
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
            & (cost_drop < tol["cost_tol"])
            & (grad_max_o < tol["grad_tol"])
            & (jnp.max(jnp.abs(h)) < tol["step_tol"])
        )
        below = cost_o < tol["cost_min"]
        stuck = lam_new > tol["lambda_max"]
        where = LMResults.where
        result = where(
            below,
            LMResults.cost_min,
            where(tol_met, LMResults.tolerances, where(stuck, LMResults.lambda_max, LMResults.max_iter)),
        )
        done = below | tol_met | stuck

        if self.callback is not None:
            cb = self.callback

            def report(n, cost, lam, due):
                # Filter on the host: under vmap a traced `lax.cond` would become a select and
                # fire on every pass, so the period test is applied here instead.
                if bool(due):
                    cb(n, cost, lam)

            # `state.done` on entry: under vmap finished restarts are still stepped (and discarded).
            due = ~state.done & ((n_iter % self.callback_every == 0) | done | (n_iter == self.max_iter))
            jax.debug.callback(report, n_iter, cost_o, lam_new, due)

        return LMState(
            theta=theta_o,
            residual=r_o,
            jac=jac_o,
            cost=cost_o,
            lam=lam_new,
            n_iter=n_iter,
            result=result,
            done=done,
            history=state.history.at[n_iter].set(cost_o),
            grad_max=grad_max_o,
            frozen=state.frozen,
            unravel=state.unravel,
        )

    def terminate(self, state: LMState) -> tuple[Bool[Array, ""], LMResults]:
        """Whether to stop after `state`, and the outcome (`LMResults.max_iter` if only the pass
        count stops it)."""
        return state.done | (state.n_iter >= self.max_iter), state.result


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


def _wd_cost(theta, r, weight_decay):
    return (jnp.sum(r**2) + jnp.sum(weight_decay * theta**2)) / (2 * r.shape[0])


def _grad_max(theta, r, jac, weight_decay):
    g = jac.T @ r - weight_decay * theta
    return jnp.max(jnp.abs(g)) / r.shape[0], g
