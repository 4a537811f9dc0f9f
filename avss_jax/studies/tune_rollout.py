"""The tuner's checkpointed closed loop: `rollout` is `simulate`'s loop, sample for sample, as a
scan over `jax.checkpoint`-ed segments (memory O(n / segment + segment) on the backward pass;
see `avss_jax.studies.tune_objective`).
"""

from __future__ import annotations

import math

from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from ..sim.loop import run
from ..sim.simulate import Solution, to_solution
from ..sim.simulator import Simulator

# -- the checkpointed closed loop ----------------------------------------------------------------


def _segment_length(n: int, segment: int) -> int:
    target = segment if segment > 0 else max(1, int(round(math.sqrt(n))))
    target = min(target, n)
    # The largest divisor of n not above the target (n = 5000 -> 50; 800 -> 25).
    return max(d for d in range(1, target + 1) if n % d == 0)


def rollout(
    plant: PlantParams,
    road: AbstractRoad,
    controller,
    reference: StepSequence,
    sim: Simulator,
    segment: int = 0,
    checkpoint: bool = True,
) -> Solution:
    """`simulate` with segment-wise `jax.checkpoint` (module docstring): the same loop
    (`avss_jax.sim.loop.run`), the same `Solution`; `x0` is the origin at rest."""
    m = _segment_length(sim.n_steps, segment) if checkpoint else 0
    out = run(plant, road, controller, reference, sim, record=True, segment=m)
    return to_solution(road, reference, sim, controller, out)
