"""The excitation controller of identification data generation (Table 3's records)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._base import AbstractController


class Excited(AbstractController):
    """`u(k) = clip(base(k) + excitation(k), ±u_max)`, held for `hold` samples (data generation).

    With `base = None` the input is the excitation alone (open loop: "play this sequence").
    The base controller is stepped every `hold` samples only, i.e. it runs at `hold * Ts`.
    `avss_jax.studies.identification_data.generate_data` drives the plant with it.

    **Arguments:**

    - `excitation`: the signal at the simulation rate, `(n,)`; its last value is held after `n`.
    - `base`: the stabilising controller (closed loop), or `None` (open loop).
    - `u_max`: the input limit (the valve range).
    - `hold`: zero-order-hold factor in samples (static).
    """

    excitation: Float[Array, " n"]
    base: AbstractController | None
    u_max: Float[Array, ""]
    hold: int = eqx.field(static=True, default=1)

    def init(self, plant, Ts):
        base = None if self.base is None else self.base.init(plant, Ts * self.hold)
        return {"k": jnp.zeros((), int), "u": jnp.zeros(()), "base": base}

    def step(self, state, t, measurement, reference):
        k = state["k"]
        due = k % self.hold == 0

        def fresh(_):
            e = self.excitation[jnp.minimum(k, self.excitation.shape[0] - 1)]
            if self.base is None:
                return jnp.clip(e, -self.u_max, self.u_max), state["base"]
            ub, bs = self.base.step(state["base"], t, measurement, reference)
            return jnp.clip(ub + e, -self.u_max, self.u_max), bs

        def held(_):
            return state["u"], state["base"]

        u, base = jax.lax.cond(due, fresh, held, None)
        return u, {"k": k + 1, "u": u, "base": base}

    def counters(self, state):
        return {}
