"""One closed-loop trajectory, stored: `simulate` runs `avss_jax.sim.loop.run` with `record=True`
and returns the `Solution`. Failures are values, never exceptions (`Status`): after the first
failure the state is frozen at its last finite value and `u = 0`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._x64 import require_x64
from ..controllers import AbstractController
from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from .loop import LoopOutput, run
from .simulator import Simulator


class Solution(eqx.Module):
    """What `simulate` returns. Arrays are sampled at `t_k = k Ts` (before the step at `t_k`).

    - `t` (n,), `x` (n, 6), `y` (n,), `u` (n,) (held over `[t_k, t_k+Ts)`), `w` (n,), `y_ref` (n,);
    - `x_final` (6,): the state at `t_final`;
    - `status`: a `Status` code; `k_fail`: the first failing sample (or n);
    - `counters`: the controller's guard/saturation counts.
    """

    t: Float[Array, " n"]
    x: Float[Array, "n 6"]
    y: Float[Array, " n"]
    u: Float[Array, " n"]
    w: Float[Array, " n"]
    y_ref: Float[Array, " n"]
    x_final: Float[Array, " 6"]
    status: Int[Array, ""]
    k_fail: Int[Array, ""]
    counters: dict


def simulate(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator | None = None,
    x0: Float[Array, " 6"] | None = None,
) -> Solution:
    """Run the sampled closed loop of eqs (6)-(16) under `road`, tracking `reference`.

    Pure and traceable: wrap in `eqx.filter_jit`, `eqx.filter_vmap` or `jax.grad` freely (use the
    jitted `simulate_jit` for repeated calls). Every numeric field of `plant`, `road`,
    `controller`, `reference` and `sim.travel_limit` is traced.

    **Arguments:**

    - `plant`: the true plant (`PlantParams`; use `plant.smoothed()` for gradients).
    - `road`: the disturbance `w(t)`.
    - `controller`: any `AbstractController`.
    - `reference`: the desired travel `y_ref(t)`.
    - `sim`: horizon, sample time, solver (default `Simulator()`: 5 s at 1 ms, RK4).
    - `x0`: initial state (default: at rest at the origin).

    **Returns:** a `Solution`.

    Needs float64 (`jax.config.update("jax_enable_x64", True)`): a one-line `RuntimeError` says
    so otherwise.
    """
    require_x64("simulate")
    sim = Simulator() if sim is None else sim
    return to_solution(
        road, reference, sim, controller, run(plant, road, controller, reference, sim, x0=x0, record=True)
    )


def to_solution(road, reference, sim: Simulator, controller, out: LoopOutput) -> Solution:
    """The `Solution` of a recorded `loop.run` (`t`, `w` and `y_ref` computed for all samples)."""
    xs, ys, us = out.outs
    t = jnp.arange(sim.n_steps) * sim.Ts
    return Solution(
        t=t,
        x=xs,
        y=ys,
        u=us,
        w=jax.vmap(road)(t),
        y_ref=jax.vmap(reference)(t),
        x_final=out.x_final,
        status=out.status,
        k_fail=out.k_fail,
        counters=controller.counters(out.cstate),
    )


simulate_jit = eqx.filter_jit(simulate)
