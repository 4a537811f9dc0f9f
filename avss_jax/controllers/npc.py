"""NN predictive control (NPC) on an identified NNIOL model, eq (43) (NNCTRL's `npccon`).

At every model instant `j` (model sample time `T_m = hold * Ts`) the controller minimises, over
the next `N` inputs `U = [u(j), ..., u(j+N-1)]` with `|u| <= u_max`,

    J(U) = sum_{i=d}^{d+N-1} (r(j) - yhat(j+i) - dhat)^2 + rho sum_{i=0}^{N-1} (u(j+i) - u(j+i-1))^2,

where `yhat(j+i)` are the NNIOL model's `d..d+N-1`-step predictions (eq (43) iterated on its own
outputs from the measured past outputs and the applied past inputs), `r(j)` is the current
reference held over the horizon (no preview) or, with `ref_pole = p > 0` rad/s, the GPC
reference trajectory `w(j+i) = r(j) + (y(j) - r(j)) exp(-p i T_m)` that approaches it, `rho` is
`npccon`'s input-move weight (raw units,
m^2 of travel per m^2 of spool) and `dhat = y(j) - yhat(j | j-1)` is the model's current
one-step error, a constant output-disturbance estimate (`offset_correction`, as in GPC/DMC; 0
reproduces `npccon`). With `integral = Ki > 0` (1/s) the reference is shifted by
`Ki int (r - y) dt` (integration paused while `u` is at the valve limit): the model's own
equilibrium need not be the plant's near-integrating one (u ~ 0 at any travel), and without it
the loop settles a few per cent off the reference. Only `u(j)` is applied (receding horizon), held for `T_m`.

Unlike NNFBL (`avss_jax.controllers.nnfbl`) the law never inverts the model, so it does not
cancel the ZOH sampling zeros of the relative-degree-4 plant that lie outside the unit circle
(docs/reproducing.md#identification).

**Solver.** `n_iter` projected Levenberg-Marquardt (Gauss-Newton) passes on the stacked
residual `[r - yhat - dhat; sqrt(rho) du]`, warm-started from the previous instant's solution
shifted by one sample, in the scaled variable `v = U / u_max`. A pass solves
`(J_F'J_F + lambda diag(J_F'J_F)) h_F = -J_F'res` on the free set `F` (the inputs not held at a bound by a
gradient pointing out of the box), clips the candidate to the box and keeps it only if `J`
fell; `lambda` follows NNSYSID `marq`'s rule (`avss_jax.nn.lm.marq_lambda_update`). The whole
solve is traced (a fixed number of passes), so the controller runs inside the simulator's
`lax.scan`, under `vmap` and `grad`, like every other controller. Counted: `n_saturated` (model
instants with `|u(j)| = u_max`) and `n_rejected` (passes whose candidate did not lower `J`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model.params import ParameterError, _f, check_nonnegative
from ..model.schema import ConfigPath
from ..nn.lm import marq_lambda_update
from ..nn.nniol import NNIOLModel, regressors
from ._base import AbstractController, AbstractControllerConfig, BuildContext
from .nnfbl import model_hold, required_file

MAX_HORIZON = 200  # the predictions are unrolled in the trace
MAX_ITER = 100


def _lengths(model: NNIOLModel) -> tuple[int, int]:
    s = model.structure
    return max(s.n_af, s.n_ag, 1), max(s.delay + max(s.n_bf, s.n_bg) - 1, 1)


def predict(
    model: NNIOLModel,
    y_hist: Float[Array, " n_y"],
    u_hist: Float[Array, " n_u"],
    U: Float[Array, " N"],
) -> Float[Array, " N"]:
    """The NNIOL model's predictions `yhat(j+d), ..., yhat(j+d+N-1)` under the inputs `U`, eq (43).

    **Arguments:**

    - `model`: the `NNIOLModel` (`y(k) = f~(phi_f(k)) + g~(phi_g(k)) u(k-d)`).
    - `y_hist`: measured `y(j), y(j-1), ...` (newest first, model rate).
    - `u_hist`: applied `u(j-1), u(j-2), ...` (newest first).
    - `U`: the future inputs `u(j), ..., u(j+N-1)`.

    **Returns:** the `N` predictions; intermediate outputs are the model's own (free run).
    """
    s = model.structure
    d = s.delay
    n = U.shape[0]
    ys = {-i: y_hist[i] for i in range(y_hist.shape[0])}

    def u_at(o):
        return u_hist[-o - 1] if o < 0 else U[o]

    out = []
    for k in range(1, d + n):
        yp = [ys[k - 1 - m] for m in range(s.n_y_past)]
        pf, pg = regressors(s, yp, [u_at(k - d - 1 - m) for m in range(s.n_u_past)])
        ys[k] = model.f_value(pf) + model.g_value(pg) * u_at(k - d)
        if k >= d:
            out.append(ys[k])
    return jnp.stack(out)


def one_step(
    model: NNIOLModel, y_hist: Float[Array, " n_y"], u_hist: Float[Array, " n_u"]
) -> Float[Array, ""]:
    """The model's prediction of the next output `y(j+1)` from `y(j), ...` and `u(j), u(j-1), ...`
    (here `u_hist[0] = u(j)`), eq (43)."""
    s = model.structure
    d = s.delay
    pf, pg = regressors(s, y_hist, u_hist[d:])
    return model.f_value(pf) + model.g_value(pg) * u_hist[d - 1]


class NPC(AbstractController):
    """NN predictive control on an NNIOL model (module docstring).

    **Arguments:**

    - `model`: the identified `NNIOLModel` (weights traced).
    - `rho`: input-move weight; `lambda0`: initial LM damping per instant.
    - `ref_pole` (rad/s): the reference trajectory's pole (0: a held step); `T_model`: `hold * Ts`.
    - `u_max`: the input bound `|u| <= u_max`.
    - `horizon`: `N` (static); `n_iter`: LM passes per instant (static).
    - `hold`: model sample time in loop samples (static).
    - `offset_correction`: add the model's current one-step error to the predictions (static).
    """

    model: NNIOLModel
    rho: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    ref_pole: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    integral: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    T_model: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    lambda0: Float[Array, ""] = eqx.field(converter=_f, default=1e-2)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    horizon: int = eqx.field(static=True, default=10)
    n_iter: int = eqx.field(static=True, default=5)
    hold: int = eqx.field(static=True, default=1)
    offset_correction: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        check_nonnegative(self, ("rho", "lambda0", "ref_pole", "integral", "T_model"))
        for name, lo in (("horizon", 1), ("n_iter", 0), ("hold", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"NPC.{name} must be an int >= {lo}, got {v!r}")

    def init(self, plant, Ts):
        n_y, n_u = _lengths(self.model)
        z = jnp.zeros(())
        return {
            "k": jnp.zeros((), int),
            "u": z,
            "y_hist": jnp.zeros(n_y),
            "u_hist": jnp.zeros(n_u),
            "U": jnp.zeros(self.horizon),  # the last solution (warm start)
            "cost": z,
            "r_int": z,  # the integral action's reference shift
            "n_sat": z,
            "n_rej": z,
        }

    def residuals(
        self,
        v: Float[Array, " N"],
        y_hist: Float[Array, " n_y"],
        u_hist: Float[Array, " n_u"],
        r: Float[Array, ""],
        dhat: Float[Array, ""],
    ) -> Float[Array, " 2N"]:
        """`[r - yhat - dhat; sqrt(rho) du]` at `U = u_max v`; `J = |residuals|^2`."""
        U = self.u_max * v
        i = jnp.arange(self.model.structure.delay, self.model.structure.delay + v.shape[0])
        decay = jnp.where(self.ref_pole > 0, jnp.exp(-self.ref_pole * self.T_model * i), 0.0)
        w = r + (y_hist[0] - r) * decay
        e = w - predict(self.model, y_hist, u_hist, U) - dhat
        du = U - jnp.concatenate([u_hist[:1], U[:-1]])
        return jnp.concatenate([e, jnp.sqrt(self.rho) * du])

    def cost(self, U, y_hist, u_hist, r, dhat=0.0) -> Float[Array, ""]:
        """The NPC criterion `J(U)` (module docstring) in physical units."""
        res = self.residuals(jnp.asarray(U) / self.u_max, y_hist, u_hist, r, jnp.asarray(dhat, float))
        return jnp.sum(res**2)

    def solve(self, U0, y_hist, u_hist, r, dhat=0.0, n_iter: int | None = None):
        """`n_iter` projected LM passes from `U0` (module docstring).

        **Returns:** `(U, J, n_rejected)`.
        """
        n_iter = self.n_iter if n_iter is None else n_iter
        dhat = jnp.asarray(dhat, float)

        def res(v):
            return self.residuals(v, y_hist, u_hist, r, dhat)

        v0 = jnp.clip(jnp.asarray(U0) / self.u_max, -1.0, 1.0)
        c0 = jnp.sum(res(v0) ** 2)

        def body(_, carry):
            v, c, lam, n_rej = carry
            rv = res(v)
            Jv = jax.jacfwd(res)(v)
            grad = Jv.T @ rv
            H = Jv.T @ Jv
            # Inputs held at a bound by a gradient pointing outward are fixed for this pass.
            fixed = ((v >= 1.0) & (grad < 0)) | ((v <= -1.0) & (grad > 0))
            free = ~fixed
            # Marquardt's scaling (lambda times diag(H)) makes the damping independent of the units
            # of the residuals; the tiny floor keeps a column with no influence solvable.
            dH = jnp.diag(H) + 1e-12 * jnp.max(jnp.diag(H)) + 1e-300
            Hf = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(jnp.where(free, lam * dH, 1.0))
            h = jnp.linalg.solve(Hf, -jnp.where(free, grad, 0.0))
            v_new = jnp.clip(v + h, -1.0, 1.0)
            step = v_new - v
            c_new = jnp.sum(res(v_new) ** 2)
            # Gauss-Newton prediction of the decrease of |res|^2 for the step actually taken.
            predicted = -(2 * grad @ step + step @ H @ step)
            ok = jnp.isfinite(c_new)
            safe = jnp.where(predicted > 0, predicted, 1.0)
            ratio = jnp.where(ok & (predicted > 0), (c - c_new) / safe, -jnp.inf)
            accept = ok & (c_new < c)
            lam = marq_lambda_update(lam, ratio)
            return (
                jnp.where(accept, v_new, v),
                jnp.where(accept, c_new, c),
                lam,
                n_rej + (~accept),
            )

        v, c, _, n_rej = jax.lax.fori_loop(0, n_iter, body, (v0, c0, self.lambda0, jnp.zeros(())))
        return self.u_max * v, c, n_rej

    def step(self, state, t, measurement, reference):
        # The sample index from `t` (the simulator's scan input, never batched by a sweep) rather
        # than from the carried counter (batched under vmap with the rest of the state): the
        # `cond` then stays a branch under vmap and the solve runs at model instants only, not a
        # `select` that solves at every sample, `hold` times as often.
        n = jnp.round(jnp.asarray(t) * self.hold / self.T_model).astype(int)
        due = n % self.hold == 0

        def fresh(_):
            y = measurement.y
            if self.offset_correction:
                dhat = y - one_step(self.model, state["y_hist"], state["u_hist"])
                dhat = jnp.where(n == 0, 0.0, dhat)
            else:
                dhat = jnp.zeros(())
            y_hist = jnp.concatenate([y[None], state["y_hist"][:-1]])
            U_prev = state["U"]
            U0 = jnp.concatenate([U_prev[1:], U_prev[-1:]])
            r_eff = reference + state["r_int"]
            U, c, n_rej = self.solve(U0, y_hist, state["u_hist"], r_eff, dhat)
            u = jnp.clip(U[0], -self.u_max, self.u_max)
            free = jnp.abs(u) < self.u_max * (1 - 1e-9)  # no integration at the limit (anti-windup)
            r_int = state["r_int"] + jnp.where(free, self.integral * self.T_model * (reference - y), 0.0)
            return {
                "k": state["k"] + 1,
                "u": u,
                "y_hist": y_hist,
                "u_hist": jnp.concatenate([u[None], state["u_hist"][:-1]]),
                "U": U,
                "cost": c,
                "r_int": r_int,
                "n_sat": state["n_sat"] + (jnp.abs(u) >= self.u_max * (1 - 1e-9)),
                "n_rej": state["n_rej"] + n_rej,
            }

        def held(_):
            return dict(state, k=state["k"] + 1)

        new = jax.lax.cond(due, fresh, held, None)
        return new["u"], new

    def counters(self, state):
        return {"n_saturated": state["n_sat"], "n_rejected": state["n_rej"]}


class NPCConfig(AbstractControllerConfig):
    """Config kind `npc`: an NNIOL model file (`avss identify`) and the settings of `NPC`
    (horizon `N` in model samples, input-move weight `rho`, LM passes `n_iter` per model
    instant, ...), with `NPC`'s defaults."""

    model_file: ConfigPath | None = None  # relative: to the config file's folder
    horizon: int = NPC.horizon
    rho: float = NPC.rho
    n_iter: int = NPC.n_iter
    lambda0: float = NPC.lambda0
    offset_correction: bool = NPC.offset_correction
    ref_pole: float = NPC.ref_pole  # rad/s; 0: the reference held over the horizon (npccon)
    integral: float = NPC.integral  # 1/s; 0: no integral action (npccon)
    u_max: float | None = None

    def __check_init__(self):
        required_file(self.model_file, "an NNIOL model written by `avss identify`")
        if not 1 <= self.horizon <= MAX_HORIZON:
            raise ParameterError("horizon", f"must be in 1..{MAX_HORIZON}, got {self.horizon}")
        if not 0 <= self.n_iter <= MAX_ITER:
            raise ParameterError("n_iter", f"must be in 0..{MAX_ITER}, got {self.n_iter}")
        for k in ("rho", "lambda0", "ref_pole", "integral"):
            if getattr(self, k) < 0:
                raise ParameterError(k, f"must be >= 0, got {getattr(self, k)}")

    def build(self, ctx: BuildContext) -> NPC:
        """The controller (`ctx.model`, the physical design model, is unused)."""
        nn, Ts_model = ctx.load("nniol", "model_file", self.model_file)
        hold = model_hold(Ts_model, ctx.Ts, self.model_file)
        return NPC(
            model=nn,
            rho=self.rho,
            ref_pole=self.ref_pole,
            integral=self.integral,
            T_model=hold * ctx.Ts,
            lambda0=self.lambda0,
            u_max=ctx.u_max if self.u_max is None else self.u_max,
            horizon=self.horizon,
            n_iter=self.n_iter,
            hold=hold,
            offset_correction=self.offset_correction,
        )
