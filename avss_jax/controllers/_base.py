"""The controller interface of the closed-loop simulator."""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PyTree

from ..model.params import PlantParams


class Measurement(eqx.Module):
    """What a controller may read at a sample instant.

    - `y`: the measured suspension travel `x2 - x1` (m), for output-feedback controllers (PID,
      NNFBL);
    - `x`: the full state, for state-feedback controllers (exact FBL);
    - `w`: the road height (m). Not measurable on a car: only controllers with an explicit
      disturbance feed-forward option read it;
    - `ahead`: the road heights at `t_k + s` for the offsets `s` of the controller's `preview()`
      (m; a look-ahead sensor), `None` for a controller without preview.
    """

    y: Float[Array, ""]
    x: Float[Array, " 6"]
    w: Float[Array, ""]
    ahead: Float[Array, " p"] | None = None


class AbstractController(eqx.Module):
    """A sampled controller: `init` once, then `step` at every sample instant `t_k = k Ts`.

    `step(state, t, measurement, reference) -> (u, state)`; `u` is held over `[t_k, t_k + Ts)`.
    The state is any PyTree of arrays (counters of guard activity live there too); it must keep
    its structure and shapes so that the loop runs under `lax.scan`, `vmap` and `grad`.

    A dict state may hold constants that `step` returns unchanged (the prefilter's matrices,
    `Ts`): `CONSTANT_STATE` names those keys, and `freeze` carries them as they are.
    """

    # keys of a dict state that `step` never changes (see `freeze`)
    CONSTANT_STATE: ClassVar[tuple[str, ...]] = ()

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

    @abc.abstractmethod
    def counters(self, state: PyTree[Array]) -> dict[str, Array]:
        """Counts of guard and saturation activity in a final state (name -> count; `{}` for a
        controller without guards)."""

    def freeze(self, alive: ArrayLike, new: PyTree[Array], old: PyTree[Array]) -> PyTree[Array]:
        """The state the simulator carries to the next sample: `new` where `alive`, else `old`
        (the loop freezes after the first failure). The `CONSTANT_STATE` keys are carried as
        `old` without a `where`: under `vmap` a `where` on them would make them batched (`alive`
        is), turning e.g. the FBL prefilter's `Ad @ z` into a batched matmul inside the loop."""
        keep = self.CONSTANT_STATE
        if not (keep and isinstance(new, dict)):
            return _where(alive, new, old)
        return {k: old[k] if k in keep else _where(alive, v, old[k]) for k, v in new.items()}

    def preview(self) -> tuple[float, ...]:
        """The offsets `s` (s, > 0; static) of the road heights `w(t_k + s)` that `step` reads in
        `Measurement.ahead`: a road-preview sensor. `()` (the default): no preview."""
        return ()

    def acting_on(self, plant: PlantParams) -> PlantParams:
        """The plant this controller runs: `plant` itself, unless the controller changes the
        hardware (`Passive` opens the actuator's bypass). The simulator applies it."""
        return plant


def _where(alive, new, old):
    return jax.tree.map(lambda a, b: jnp.where(alive, a, b), new, old)


class OpenLoop(AbstractController):
    """The passive plant, `u = 0` (config kind `none`)."""

    def init(self, plant, Ts):
        return jnp.zeros(())

    def step(self, state, t, measurement, reference):
        return jnp.zeros_like(measurement.y), state

    def counters(self, state):
        return {}


@dataclasses.dataclass(frozen=True)
class BuildContext:
    """What a controller's config needs from the rest of the scenario (`avss_jax.config`).

    - `model`: the design model (`[plant]` smoothed, overridden by `[model]`);
    - `u_max`: `plant.u_max`, the input limit of a controller that does not set its own;
    - `Ts`: the loop's sample time `sim.Ts` (s);
    - `load(kind, key, path)`: reads a model file (`kind` "nniol" or "lie") and returns
      `(model, Ts_model)`, raising `ConfigError` naming `key`. `avss_jax.config.build` passes
      `avss_jax.nn.model_files.load` unless given another; the controllers open no file.
    """

    model: PlantParams
    u_max: float
    Ts: float
    load: Callable[[str, str, str], tuple[Any, float | None]]


class AbstractControllerConfig(eqx.Module):
    """The `[[controllers]]` keys of a controller kind whose keys are not the controller's own
    fields: its fields are the keys (`avss_jax.model.schema`), `__check_init__` validates them and
    `build` makes the controller. (A controller whose fields *are* its keys, such as `PID`, is
    its own config class.) A key left `None` (`u_max`) takes the `BuildContext`'s value in `build`.
    """

    @abc.abstractmethod
    def build(self, ctx: BuildContext) -> AbstractController:
        """The controller, for the scenario described by `ctx`."""
