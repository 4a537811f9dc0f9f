"""The tuner's checkpointed closed loop: `rollout` is `simulate`'s loop, sample for sample, as a
scan over `jax.checkpoint`-ed segments (memory O(n / segment + segment) on the backward pass;
see `avss_jax.studies.tune_objective`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from ..sim.simulate import Simulator, Solution, initial_carry, loop_body, scan_inputs, to_solution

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
    """`simulate` with segment-wise `jax.checkpoint` (module docstring). Same arithmetic, same
    `Solution`; `x0` is the origin at rest."""
    body = loop_body(plant, road, controller, reference, sim)
    n = sim.n_steps
    m = _segment_length(n, segment)

    def seg(carry, ks):
        return jax.lax.scan(body, carry, ks)

    if checkpoint:
        seg = jax.checkpoint(seg)
    ks, rs = scan_inputs(reference, sim)
    xs = (ks.reshape(n // m, m), rs.reshape(n // m, m))
    carry, outs = jax.lax.scan(seg, initial_carry(plant, controller, sim, jnp.zeros(6)), xs)
    return to_solution(controller, road, sim, carry, tuple(o.reshape(n, *o.shape[2:]) for o in outs), rs)
