"""The passive baseline: the same car with the actuator out of the load path."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from ..model.params import PlantParams
from ._base import AbstractController


class Passive(AbstractController):
    """The suspension the car would have without the active hydraulics (config kind `passive`).

    The plant runs with `PlantParams.bypass = 1`: the actuator's chambers are connected, no
    pressure difference builds and the strut carries only the Table 1 spring and damper of
    eqs (1)-(2) (`ks_lin`, `ks_nl`, `bs_lin`, `bs_sym`, `bs_nl`). `u = 0`. Compare kind `none`
    (`OpenLoop`), which keeps the actuator in the load path with the valve closed: a
    hydraulically locked strut (a 5 MN/m spring, `alpha A^2`), not a passive suspension.
    """

    def init(self, plant, Ts):
        return jnp.zeros(())

    def step(self, state, t, measurement, reference):
        return jnp.zeros_like(measurement.y), state

    def acting_on(self, plant: PlantParams) -> PlantParams:
        return dataclasses.replace(plant, bypass=jnp.ones_like(plant.bypass))

    def counters(self, state):
        return {}
