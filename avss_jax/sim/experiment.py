"""One scenario, end to end: simulate a controller and measure it (`evaluate`), and a batch of
scenarios measured online (`evaluate_batch`). Pure and vmappable."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float

from .._x64 import require_x64
from ..controllers import AbstractController
from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from .loop import no_axes, run
from .metrics import MetricSettings
from .simulate import Solution, to_solution
from .simulator import Simulator


def evaluate(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
    x0: Float[Array, " 6"] | None = None,
) -> tuple[Solution, dict]:
    """Simulate and measure one run: the unit of work of `avss run`.

    **Arguments:** `plant`, `road`, `controller`, `reference`, `sim`, `x0` as `simulate`;
    `settings`, the `MetricSettings` of `compute_metrics` (J's normalisers of eq (17), the
    requirements).

    **Returns:** `(solution, metrics)`: the `Solution` and the dict of `compute_metrics` over the
    horizon `sim.n_steps * sim.Ts`, measured online in the same loop. `evaluate_jit` is the
    same, jitted (`eqx.filter_jit`).
    """
    require_x64("evaluate")
    out = run(plant, road, controller, reference, sim, settings, x0, record=True)
    return to_solution(road, reference, sim, controller, out), out.metrics


evaluate_jit = eqx.filter_jit(evaluate)


def evaluate_batch(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
    x0: Float[Array, "B 6"] | None = None,
    *,
    batch: int,
    axes: tuple | None = None,
) -> dict[str, Array]:
    """The metrics of `B` scenarios, run as one component-major batch with nothing stored per
    sample (`avss_jax.sim.loop`): the path of `avss sweep`, the ensembles and the tuner's
    validation.

    **Arguments:** as `evaluate`, plus
    - `batch` (static): the batch size `B`;
    - `axes`: `vmap` `in_axes` prefixes of `(plant, road, controller, reference)` saying which
      leaves carry the batch on axis 0 (`batch_axes`; default none: `B` copies). A batched
      `PlantParams` leaf must have shape `(B,)`; `sim.travel_limit` and the `settings` leaves may
      be scalars or `(B,)`.
    - `x0`: `(B, 6)` initial states (default at rest).

    **Returns:** the dict of `compute_metrics`, each value of shape `(B,)`.
    """
    require_x64("evaluate_batch")
    return run(plant, road, controller, reference, sim, settings, x0, batch=batch, axes=axes).metrics


def batch_axes(tree, where=None):
    """A `vmap` `in_axes` prefix for `tree`: `0` at the leaves `where(tree)` selects (a node or
    a sequence of nodes, as in `eqx.tree_at`), `None` elsewhere; `where=None`: no leaf batched.
    E.g. `batch_axes(plant, lambda p: p.ms)`; `batch_axes(plant, lambda p: p)`: every leaf."""
    axes = no_axes(tree)
    if where is None:
        return axes
    return eqx.tree_at(where, axes, replace_fn=lambda _: 0, is_leaf=lambda x: x is None)


__all__ = ["evaluate", "evaluate_jit", "evaluate_batch", "batch_axes"]
