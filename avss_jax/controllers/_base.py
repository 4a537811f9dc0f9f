"""The controller interface of the closed-loop simulator."""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PyTree

from ..params import PlantParams


class Measurement(eqx.Module):
    """What a controller may read at a sample instant.

    - `y`: the measured suspension travel `x2 - x1` (m), for output-feedback controllers (PID,
      NNFBL);
    - `x`: the full state, for state-feedback controllers (exact FBL);
    - `w`: the road height (m). Not measurable on a car: only controllers with an explicit
      disturbance feed-forward option read it.
    """

    y: Float[Array, ""]
    x: Float[Array, " 6"]
    w: Float[Array, ""]


class AbstractController(eqx.Module):
    """A sampled controller: `init` once, then `step` at every sample instant `t_k = k Ts`.

    `step(state, t, measurement, reference) -> (u, state)`; `u` is held over `[t_k, t_k + Ts)`.
    The state is any PyTree of arrays (counters of guard activity live there too); it must keep
    its structure and shapes so that the loop runs under `lax.scan`, `vmap` and `grad`.
    """

    @abc.abstractmethod
    def init(self, plant: PlantParams, Ts: float) -> PyTree[Array]:
        """The controller state at t = 0 (plant at rest, at the origin)."""

    @abc.abstractmethod
    def step(
        self,
        state: PyTree[Array],
        t: ArrayLike,
        measurement: Measurement,
        reference: Float[Array, ""],
    ) -> tuple[Float[Array, ""], PyTree[Array]]:
        """One sample: the input `u(t_k)` and the next state."""

    def counters(self, state: PyTree[Array]) -> dict[str, Array]:
        """Counts of guard and saturation activity in a final state (name -> count)."""
        return {}

    def acting_on(self, plant: PlantParams) -> PlantParams:
        """The plant this controller runs: `plant` itself, unless the controller changes the
        hardware (`Passive` opens the actuator's bypass, issue 17). The simulator applies it."""
        return plant


class OpenLoop(AbstractController):
    """The passive plant, `u = 0` (config kind `none`)."""

    def init(self, plant, Ts):
        return jnp.zeros(())

    def step(self, state, t, measurement, reference):
        return jnp.zeros_like(measurement.y), state
