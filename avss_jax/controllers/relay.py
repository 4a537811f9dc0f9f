"""A relay (bang-bang) controller for the Ziegler-Nichols relay experiment (Astrom-Hagglund)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model.params import _f
from ._base import AbstractController


class Relay(AbstractController):
    """`u = direction * d * sign(r - y)`: drives the loop into its limit cycle at the phase
    crossover, whose amplitude `a` and period `Pu` give the ultimate gain `Ku = 4 d / (pi a)`."""

    d: Float[Array, ""] = eqx.field(converter=_f, default=1e-4)
    direction: Float[Array, ""] = eqx.field(converter=_f, default=-1.0)

    def init(self, plant, Ts):
        return jnp.zeros(())

    def step(self, state, t, measurement, reference):
        e = reference - measurement.y
        return self.direction * self.d * jnp.where(e >= 0, 1.0, -1.0), state

    def counters(self, state):
        return {}
