"""One scenario, end to end: simulate a controller and measure it. Pure and vmappable."""

from __future__ import annotations

import equinox as eqx

from .._x64 import require_x64
from ..controllers import AbstractController
from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from .metrics import MetricSettings, compute_metrics
from .simulate import Simulator, Solution, simulate


def evaluate(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
) -> tuple[Solution, dict]:
    """`simulate` then `compute_metrics`: the unit of work of `avss run` and of a sweep row.

    **Arguments:** `plant`, `road`, `controller`, `reference`, `sim` as `simulate`; `settings`,
    the `MetricSettings` of `compute_metrics` (J's normalisers of eq (17), the requirements).

    **Returns:** `(solution, metrics)`: the `Solution` and the dict of `compute_metrics` over the
    horizon `sim.n_steps * sim.Ts`. `evaluate_jit` is the same, jitted (`eqx.filter_jit`).
    """
    require_x64("evaluate")
    sol = simulate(plant, road, controller, reference, sim)
    return sol, compute_metrics(sol, plant, reference, settings, sim.n_steps * sim.Ts)


evaluate_jit = eqx.filter_jit(evaluate)
