"""The tuner's exact-plant checks: every reported result re-run on the exact plant with hard
guards (`evaluate_set`, `validate`, `trajectory`) and the score that picks the best iterate.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..model.params import PlantParams
from ..model.roads import AbstractRoad
from ..sim.ensemble import perturb
from ..sim.experiment import batch_axes, evaluate, evaluate_batch
from ..sim.loop import no_axes
from ..sim.simulate import Solution
from .tune_objective import Problem
from .tune_settings import TuneSettings


class Validation(eqx.Module):
    """The exact-plant check that selects the tuner's result, with hard guards and the configured
    travel limit: the tuning scenarios as given (`nominal_*`, one batch: the same compiled
    evaluation as the reported "after" metrics), and each of them again as given and under `n`
    members of `avss_jax.sim.ensemble.perturb` (1e-9 relative noise in the plant and initial state),
    `n + 1` runs per scenario in a second batch.

    Both batches count: in these chaotic loops the "same" nominal run compiled for another batch
    size is another draw (the overshoot of one nominal run can fall on either side of the 5 %
    requirement, depending on the batch it ran in).
    """

    nominal_plants: PlantParams
    nominal_roads: AbstractRoad
    plants: PlantParams
    roads: AbstractRoad
    x0: Array
    n: int = eqx.field(static=True)

    @classmethod
    def make(cls, plants, roads, n: int = 8, rel: float = 1e-9, seed: int = 1) -> Validation:
        m = int(jnp.shape(plants.ms)[0])
        ps, x0s = [], []
        for i in range(m):
            nominal = jax.tree.map(lambda a: a[i], plants)
            p, x0 = perturb(nominal, n, rel, seed + i)
            ps.append(jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), nominal, p))
            x0s.append(jnp.concatenate([jnp.zeros((1, 6)), x0]))
        cat = lambda *a: jnp.concatenate(a)  # noqa: E731
        rep = jax.tree.map(lambda a: jnp.repeat(a, n + 1, 0), roads)
        return cls(plants, roads, jax.tree.map(cat, *ps), rep, cat(*x0s), n)


def _eval_batch(ctrl, plants, roads, x0, reference, sim, metrics):
    n = int(jnp.shape(x0)[0])
    every = lambda tree: batch_axes(tree, lambda a: a)  # noqa: E731
    axes = (every(plants), every(roads), no_axes(ctrl), no_axes(reference))
    return evaluate_batch(plants, roads, ctrl, reference, sim, metrics, x0, batch=n, axes=axes)


# Module level, so that before/after, validation and held-out sets of one size share one compile.
_eval_batch = eqx.filter_jit(_eval_batch)
_trajectory = eqx.filter_jit(lambda c, p, r, ref, sim, ms: evaluate(p, r, c, ref, sim, ms)[0])


def evaluate_set(problem: Problem, theta, plants=None, roads=None, x0=None) -> dict[str, Array]:
    """Exact metrics (the plant as given, hard guards, the configured travel limit) of the
    controller of `theta` on a batch of scenarios (default: the problem's own): one batch of
    `evaluate_batch`."""
    ctrl = dataclasses.replace(problem.controller_at(jnp.asarray(theta)), soft=False)
    plants = problem.plants if plants is None else plants
    roads = problem.roads if roads is None else roads
    x0 = jnp.zeros((int(jnp.shape(plants.ms)[0]), 6)) if x0 is None else x0
    return _eval_batch(ctrl, plants, roads, x0, problem.reference, problem.sim, problem.metrics)


def validate(problem: Problem, theta, validation: Validation, settings: TuneSettings) -> dict:
    """Score `theta` on the exact plant (`Validation`: both batches, `n` runs in all). **Returns** a
    dict: `feasible` (every run ok and within `settings.targets`), `J_mean`, `J_max`, `rise_max`,
    `overshoot_max` (worst run), `n_meet` (runs meeting the *requirements*
    `metrics.rise_max/overshoot_max`) and `n`."""
    m0 = evaluate_set(problem, theta, validation.nominal_plants, validation.nominal_roads)
    m = evaluate_set(problem, theta, validation.plants, validation.roads, validation.x0)
    m = {k: np.concatenate([np.asarray(m0[k]), np.asarray(m[k])]) for k in m}
    rise_t, over_t = (float(v) for v in settings.targets(problem.metrics))
    rise = np.nan_to_num(np.asarray(m["rise_time_s"], dtype=float), nan=np.inf)
    over = np.nan_to_num(np.asarray(m["overshoot_pct"], dtype=float), nan=np.inf)
    ok = np.asarray(m["status"]) == 0
    J = np.asarray(m["J"], dtype=float)
    feasible = ok & (rise <= rise_t + 1e-12) & (over <= over_t)
    if settings.settle_target > 0:
        settle = np.nan_to_num(np.asarray(m["settle_dev"], dtype=float), nan=np.inf)
        feasible &= settle <= settings.settle_target
        extra = {"settle_max": float(np.max(settle)), "settle_target": float(settings.settle_target)}
    else:
        extra = {}
    out = {
        "feasible": bool(np.all(feasible)),
        "J_mean": float(np.mean(J)),
        "J_max": float(np.max(J)),
        "rise_max": float(np.max(rise)),
        "overshoot_max": float(np.max(over)),
        "n_meet": int(np.sum(np.asarray(m["meets_requirements"]))),
        "n": int(J.shape[0]),
        **extra,
    }
    if settings.comfort_active:  # the selection ranks by the weighted sum (`_score`)
        aw = float(np.mean(np.asarray(m["body_acc_wk_rms"], dtype=float)))
        tyre = float(np.mean(np.asarray(m["tyre_load_rms_ratio"], dtype=float)))
        out.update(
            body_acc_wk_rms_mean=aw,
            tyre_load_rms_ratio_mean=tyre,
            score=out["J_mean"] + float(settings.w_comfort) * aw + float(settings.w_tyre) * tyre,
        )
    return out


def _score(v: dict, rise_t: float, over_t: float) -> tuple:
    """Selection order: feasible before infeasible; then lowest mean J (feasible; with comfort
    weights, the weighted `score` of `validate`) or lowest worst violation of the targets
    (infeasible)."""
    if v["feasible"]:
        return (0, v.get("score", v["J_mean"]))
    violation = max(v["rise_max"] / rise_t, v["overshoot_max"] / over_t)
    if "settle_max" in v:  # `settle_target` set: its bound counts too
        violation = max(violation, v["settle_max"] / v["settle_target"])
    return (1, violation)


def trajectory(problem: Problem, theta, i: int = 0) -> Solution:
    """The exact, hard-guard trajectory of scenario `i` (for figures)."""
    ctrl = dataclasses.replace(problem.controller_at(jnp.asarray(theta)), soft=False)
    p = jax.tree.map(lambda a: a[i], problem.plants)
    r = jax.tree.map(lambda a: a[i], problem.roads)
    return _trajectory(ctrl, p, r, problem.reference, problem.sim, problem.metrics)
