"""One scenario, end to end: simulate a controller and measure it. Pure and vmappable."""

from __future__ import annotations

import equinox as eqx

from .controllers import AbstractController
from .metrics import MetricSettings, compute_metrics
from .params import PlantParams
from .reference import StepSequence
from .roads import AbstractRoad
from .simulate import Simulator, Solution, simulate


def evaluate(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
) -> tuple[Solution, dict]:
    """`simulate` then `compute_metrics`: the unit of work of `avss run` and of a sweep row."""
    sol = simulate(plant, road, controller, reference, sim)
    return sol, compute_metrics(sol, plant, reference, settings, sim.n_steps * sim.Ts)


evaluate_jit = eqx.filter_jit(evaluate)
