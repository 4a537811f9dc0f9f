"""The PID benchmark of eq (18), Table 2, discretised by Tustin, with saturation and anti-windup."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model.params import _check, _f, check_nonnegative, check_positive
from ._base import AbstractController


class PID(AbstractController):
    """`U(s) = Kp (1 + Ti s)/(Ti s) (1 + Td s)/(1 + alpha Td s) E(s)`, eq (18), Table 2 defaults.

    Discretisation: Tustin (bilinear) for both factors, i.e. the lead-lag
    `e_f[k] = ((1+c) e[k] + (1-c) e[k-1] - (1 - alpha c) e_f[k-1]) / (1 + alpha c)`, `c = 2 Td/Ts`,
    and the trapezoidal integrator `I[k] = I[k-1] + Ts/(2 Ti) (e_f[k] + e_f[k-1])`, so that
    `u = direction Kp (e_f + I)`. This matches `scipy.signal.cont2discrete(..., "bilinear")` of
    eq (18) exactly (tested).

    - `direction`: the plant's input sign. Under the consistent actuator sign
      (`docs/model.md#actuator-sign`) a positive `u` makes the travel negative, so the loop needs
      `direction = -1` (reverse acting) for `e = y_ref - y` to give negative feedback.
    - Saturation at `±u_max` with clamping anti-windup: the integrator holds while the output is
      saturated and the error drives it further into saturation. Saturated samples are counted.
    """

    Kp: Float[Array, ""] = eqx.field(converter=_f, default=3.0)
    Ti: Float[Array, ""] = eqx.field(converter=_f, default=0.0133)
    Td: Float[Array, ""] = eqx.field(converter=_f, default=3.8404e-3)
    alpha: Float[Array, ""] = eqx.field(converter=_f, default=0.047)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    direction: Float[Array, ""] = eqx.field(converter=_f, default=-1.0)
    saturate: bool = eqx.field(static=True, default=True)

    # `u_max` defaults to `plant.u_max` in a config (`avss_jax.config`)
    CONTEXT_KEYS: ClassVar[tuple[str, ...]] = ("u_max",)
    # the sample time rides in the state (`step` gets no `Ts`) and passes through unchanged
    CONSTANT_STATE: ClassVar[tuple[str, ...]] = ("Ts",)

    def __check_init__(self):
        check_positive(self, ("Ti", "alpha", "u_max"))
        check_nonnegative(self, ("Kp", "Td"))
        _check(self, ("direction",), lambda v: (v == 1) | (v == -1), "must be -1 or 1")

    def init(self, plant, Ts):
        z = jnp.zeros(())
        return {"e": z, "ef": z, "I": z, "Ts": jnp.asarray(Ts, dtype=float), "n_sat": z}

    def step(self, state, t, measurement, reference):
        Ts = state["Ts"]
        e = reference - measurement.y
        c = 2 * self.Td / Ts
        ef = ((1 + c) * e + (1 - c) * state["e"] - (1 - self.alpha * c) * state["ef"]) / (1 + self.alpha * c)
        I_new = state["I"] + Ts / (2 * self.Ti) * (ef + state["ef"])
        u_raw = self.direction * self.Kp * (ef + I_new)
        if self.saturate:
            u = jnp.clip(u_raw, -self.u_max, self.u_max)
            sat = jnp.abs(u_raw) > self.u_max
            winding = sat & (jnp.sign(u_raw) == jnp.sign(self.direction * ef))
            I_new = jnp.where(winding, state["I"], I_new)
        else:
            u, sat = u_raw, jnp.array(False)
        new = {"e": e, "ef": ef, "I": I_new, "Ts": Ts, "n_sat": state["n_sat"] + sat}
        return u, new

    def counters(self, state):
        return {"n_saturated": state["n_sat"]}
