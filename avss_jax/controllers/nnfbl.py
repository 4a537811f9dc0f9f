"""NNFBL: feedback linearisation of an identified NNIOL model with pole placement, eqs (44)-(48).

The model (eq (43), `avss_jax.nn.nniol`) is `y(i) = f~(phi_f(i)) + g~(phi_g(i)) u(i-d)` at the model
sample time `T_m = hold * Ts`. As in NNCTRL's feedback-linearisation controller, at model instant
`j` the input `u(j)` is chosen so that the model's `y(j+d)` equals a virtual input `nu(j)`:

    u(j) = (nu(j) - f~(phi_f(j+d))) / g~(phi_g(j+d)),                          eqs (44)-(47)

and `nu` is a discrete pole placement for the linearised loop `y(j+d) = nu(j)`:

    nu(j) = Am(1) r(j) - a_1 y(j+d-1) - ... - a_n y(j+d-n),

so that the closed loop obeys `Am(q^-1) y(j+d) = Am(1) r(j)`, `Am(z) = prod (1 - z_i z^-1)`, which
has unity DC gain. Poles are given as discrete `z_i` (`|z_i| < 1`) or continuous `s_i` (rad/s,
mapped by `z_i = exp(s_i T_m)`). For `d > 1` the outputs `y(j+1..j+d-1)` that the regressors and
`nu` need are predicted by the model itself from the already applied inputs.

Guards (better than NNCTRL, which only clips `u`): `|g~|` is floored at `g_floor` times
`|g~|` at the rest regressor, and a `g~` of the wrong sign (the model's sign at rest) is floored
too; `u` is clipped to `±u_max`. Each is counted (`n_g_floor`, `n_saturated`, model instants).
The controller is an output-feedback law: it reads only `measurement.y` and keeps the regressor
history (past `y` and applied `u` at the model rate) in its state. Between model instants `u` is
held (zero-order hold at `T_m`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..model import poles as _poles
from ..model.params import MAX_SAMPLES, ParameterError, _f, check_nonnegative, check_positive
from ..model.poles import char_poly
from ..model.schema import ConfigPath, Poles
from ..nn.model_io import model_paths
from ..nn.nniol import NNIOLModel, regressors
from ._base import AbstractController, AbstractControllerConfig, BuildContext


class NNFBL(AbstractController):
    """Feedback linearisation of an NNIOL model with discrete pole placement (module docstring).

    **Arguments:**

    - `model`: the identified `NNIOLModel` (weights are traced).
    - `am`: `[a_1, ..., a_n]` of `Am(q^-1) = 1 + a_1 q^-1 + ... + a_n q^-n` (use
      `am_coefficients`).
    - `hold`: model sample time in units of the loop's `Ts` (static).
    - `g_floor`: floor on `|g~|` as a fraction of `|g~|` at rest (0: sign check only).
    - `u_max`: valve range; `saturate` clips `u` to it.
    """

    model: NNIOLModel
    am: Float[Array, " n"]
    g_floor: Float[Array, ""] = eqx.field(converter=_f, default=0.3)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    hold: int = eqx.field(static=True, default=1)
    saturate: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        check_nonnegative(self, ("g_floor",))
        check_positive(self, ("u_max",))
        if not isinstance(self.hold, int) or self.hold < 1:
            raise ValueError(f"NNFBL.hold must be an int >= 1, got {self.hold!r}")

    @property
    def _lengths(self) -> tuple[int, int]:
        s = self.model.structure
        n_y = max(s.n_af, s.n_ag, self.am.shape[0], 1)
        n_u = s.delay + max(s.n_bf, s.n_bg) - 1
        return n_y, max(n_u, 1)

    def _g0(self):
        s = self.model.structure
        return self.model.g_value(jnp.zeros(s.n_phi_g))

    def init(self, plant, Ts):
        n_y, n_u = self._lengths
        z = jnp.zeros(())
        return {
            "k": jnp.zeros((), int),
            "u": z,
            "y_hist": jnp.zeros(n_y),  # y(j), y(j-1), ... (newest first), at the model rate
            "u_hist": jnp.zeros(n_u),  # u(j-1), u(j-2), ...
            "g_min": z,  # smallest |g~| used
            "n_floor": z,
            "n_sat": z,
        }

    def _law(self, y_hist, u_hist, r):
        s = self.model.structure
        d = s.delay
        ys = {-i: y_hist[i] for i in range(y_hist.shape[0])}  # offset from j -> y

        def u_at(o):  # o <= -1
            return u_hist[-o - 1]

        def phi(i):  # phi_f(j+i), phi_g(j+i)
            yp = [ys[i - 1 - m] for m in range(s.n_y_past)]
            return regressors(s, yp, [u_at(i - d - 1 - m) for m in range(s.n_u_past)])

        for i in range(1, d):
            pf, pg = phi(i)
            ys[i] = self.model.f_value(pf) + self.model.g_value(pg) * u_at(i - d)
        pf, pg = phi(d)
        f = self.model.f_value(pf)
        g = self.model.g_value(pg)
        n = self.am.shape[0]
        nu = (1.0 + jnp.sum(self.am)) * r - sum(self.am[m] * ys[d - 1 - m] for m in range(n))
        return nu, f, g

    def step(self, state, t, measurement, reference):
        due = state["k"] % self.hold == 0

        def fresh(_):
            y_hist = jnp.concatenate([measurement.y[None], state["y_hist"][:-1]])
            nu, f, g = self._law(y_hist, state["u_hist"], reference)
            g0 = self._g0()
            sign0 = jnp.where(g0 >= 0, 1.0, -1.0)
            floor = self.g_floor * jnp.abs(g0)
            floored = (jnp.abs(g) < floor) | (sign0 * g <= 0)
            g_used = jnp.where(floored, sign0 * jnp.maximum(floor, 1e-300), g)
            u_raw = (nu - f) / g_used
            if self.saturate:
                sat = jnp.abs(u_raw) > self.u_max
                u = jnp.clip(u_raw, -self.u_max, self.u_max)
            else:
                sat, u = jnp.array(False), u_raw
            u_hist = jnp.concatenate([u[None], state["u_hist"][:-1]])
            return {
                "k": state["k"] + 1,
                "u": u,
                "y_hist": y_hist,
                "u_hist": u_hist,
                "g_min": jnp.where(
                    state["k"] == 0, jnp.abs(g_used), jnp.minimum(state["g_min"], jnp.abs(g_used))
                ),
                "n_floor": state["n_floor"] + floored,
                "n_sat": state["n_sat"] + sat,
            }

        def held(_):
            return dict(state, k=state["k"] + 1)

        new = jax.lax.cond(due, fresh, held, None)
        return new["u"], new

    def counters(self, state):
        return {"n_g_floor": state["n_floor"], "n_saturated": state["n_sat"]}


def am_coefficients(poles, domain: str, T_model: float) -> np.ndarray:
    """`[a_1..a_n]` of `Am(q^-1) = prod (1 - z_i q^-1)` from config poles.

    **Arguments:**

    - `poles`: numbers or `[re, im]` pairs (conjugate pairs for complex poles).
    - `domain`: `"continuous"` (`s_i` in rad/s, `z_i = exp(s_i T_model)`) or `"discrete"`.
    - `T_model`: the model sample time (s).

    **Returns:**

    The real coefficients, `(n,)` (`avss_jax.model.poles.char_poly` of the `z_i`).
    """
    re, im = _poles.to_arrays(poles)
    p = np.asarray(re) + 1j * np.asarray(im)
    z = np.exp(p * T_model) if domain == "continuous" else p
    return np.asarray(_char_poly_jit(jnp.asarray(z)))


# one compiled call at build, not ~20 eager operations (each a dispatch of its own)
_char_poly_jit = jax.jit(char_poly)


def model_hold(Ts_model: float | None, Ts: float, model_file: str) -> int:
    """The model sample time in loop samples (`Ts_model / Ts`, 1 if `None`); raises
    `ParameterError("model_file", ...)`, naming the sidecar of `model_file`, if it is not a
    whole number of samples."""
    where = model_paths(model_file)[1]
    if Ts_model is None:
        return 1
    ratio = Ts_model / Ts
    if not ratio <= MAX_SAMPLES:
        raise ParameterError(
            "model_file",
            f"{where}: config.Ts_model = {Ts_model:g} s is {ratio:.3g} loop samples "
            f"(sim.Ts = {Ts:g} s), more than the maximum {MAX_SAMPLES}",
        )
    hold = int(round(ratio))
    if hold < 1 or abs(hold * Ts - Ts_model) > 1e-9 * Ts_model:
        raise ParameterError(
            "model_file", f"{where}: config.Ts_model = {Ts_model:g} s is not a multiple of sim.Ts = {Ts:g} s"
        )
    return hold


def required_file(path, what: str) -> None:
    """Raise `ParameterError("model_file", ...)` if a controller's `model_file` is not given."""
    if path is None:
        raise ParameterError("model_file", f"required ({what})")


class NNFBLConfig(AbstractControllerConfig):
    """Config kind `nnfbl`: an `avss identify` model file, the poles of `Am` (continuous `s_i`
    in rad/s or discrete `z_i`, `poles_domain`), and the guards; defaults those of `NNFBL`."""

    model_file: ConfigPath | None = None  # relative: to the config file's folder (avss_jax.cli)
    poles: Poles = (-60.0, -69.0)
    poles_domain: str = "continuous"
    g_floor: float = NNFBL.g_floor
    saturate: bool = NNFBL.saturate
    u_max: float | None = None

    def __check_init__(self):
        required_file(self.model_file, "a model written by `avss identify`")
        _poles.check(self.poles, domain=self.poles_domain)

    def build(self, ctx: BuildContext) -> NNFBL:
        """The controller; the physical design model `ctx.model` is unused: NNFBL knows the
        plant only through its identified network."""
        nn, Ts_model = ctx.load("nniol", "model_file", self.model_file)
        hold = model_hold(Ts_model, ctx.Ts, self.model_file)
        am = am_coefficients(self.poles, self.poles_domain, hold * ctx.Ts)
        return NNFBL(
            model=nn,
            am=jnp.asarray(am),
            g_floor=self.g_floor,
            u_max=ctx.u_max if self.u_max is None else self.u_max,
            hold=hold,
            saturate=self.saturate,
        )
