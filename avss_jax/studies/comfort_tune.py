"""Tuning the road-preview comfort law (`controllers.preview.Preview`) for the ride. Core: no file
I/O.

Two stages, both on random roads (ISO 8608, phases from seeds) with no travel steps:

1. **Imitation of the bound** (`imitate`): the bound's optimal inputs (`studies.bound.solve`, open
   loop, full knowledge of the road) are regressed on the law's features and the road ahead along
   the bound's own exact-plant trajectory, in the law's `arctanh(u / u_max)` coordinates (ridge
   least squares). For a linear plant without saturation the optimal input *is* such a law (the
   structure of linear-quadratic preview control), so the fit is a good start; it is not the
   end, because along its own trajectory a law meets states the bound never visited.
2. **Closed-loop descent** (`tune`): gradient descent (optax, reverse mode through the
   checkpointed loop) of the mean over the tuning roads of

       L = w_comfort a_w / a_w,passive + w_tyre tyre / tyre_passive + w_travel mean sp(|y| / limit - 1)

   on the smoothed plant (damper scale `eps_v`), `a_w` the ISO 2631-1 Wk-weighted RMS body
   acceleration and `tyre` the RMS dynamic tyre load over the static one, each over the passive
   car's on the same road (exact plant): the weights of the tuner's comfort objective
   (`TuneSettings.w_comfort`, `w_tyre`), made dimensionless. Every iterate is scored on the exact
   plant on validation roads that the descent never sees; the result is the first feasible
   iterate (every validation run ok, within the travel limit and with its tyre-load ratio at
   most `tyre_target`) by mean `w_comfort a_w/a_w,passive + w_tyre tyre/tyre_passive`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from .._x64 import require_x64
from ..controllers.passive import Passive
from ..controllers.preview import ROAD_SCALE, Preview, features
from ..model.comfort import weighted_rms
from ..model.params import PlantParams
from ..model.plant import outputs
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from ..sim.experiment import batch_axes, evaluate_batch
from ..sim.loop import no_axes
from ..sim.metrics import MetricSettings
from ..sim.simulator import Simulator
from .tune_rollout import rollout
from .tune_surrogates import _hinge


class ComfortProblem(eqx.Module):
    """What the comfort descent holds fixed: the starting `controller`, the `plant`, the batched
    tuning `roads` and `validation` roads, the `reference` (no steps), `sim`, `metrics`, and the
    passive car's exact `a_w` and tyre-load ratio on each road (`passive`, `passive_val`: `(m,
    2)`)."""

    controller: Preview
    plant: PlantParams
    roads: AbstractRoad
    validation: AbstractRoad
    reference: StepSequence
    sim: Simulator
    metrics: MetricSettings
    passive: Float[Array, "m 2"]
    passive_val: Float[Array, "v 2"]

    @classmethod
    def make(cls, controller, plant, roads, validation, reference, sim, metrics) -> ComfortProblem:
        """The problem, with the passive car's metrics computed on every road."""
        return cls(
            controller,
            plant,
            roads,
            validation,
            reference,
            sim,
            metrics,
            _passive(plant, roads, reference, sim, metrics),
            _passive(plant, validation, reference, sim, metrics),
        )

    def theta0(self) -> Float[Array, " n"]:
        """`theta`: the gains `K` then the taps `F` of the starting controller."""
        return jnp.concatenate([self.controller.gains, self.controller.taps])

    def controller_at(self, theta) -> Preview:
        k = self.controller.gains.shape[0]
        return eqx.tree_at(lambda c: (c.gains, c.taps), self.controller, (theta[:k], theta[k:]))


def _n(roads) -> int:
    return int(jnp.shape(jax.tree.leaves(roads)[0])[0])


def _batch(plant, roads, ctrl, reference, sim, metrics):
    n = _n(roads)
    axes = (no_axes(plant), batch_axes(roads, lambda a: a), no_axes(ctrl), no_axes(reference))
    return evaluate_batch(plant, roads, ctrl, reference, sim, metrics, batch=n, axes=axes)


_batch = eqx.filter_jit(_batch)


def _passive(plant, roads, reference, sim, metrics):
    m = _batch(plant, roads, Passive(), reference, sim, metrics)
    return jnp.stack([m["body_acc_wk_rms"], m["tyre_load_rms_ratio"]], axis=1)


def road_loss(theta, problem: ComfortProblem, road, passive, settings):
    """The smooth loss on one road (module docstring). **Returns:** `(L, parts)`."""
    ctrl = problem.controller_at(theta)
    sp = problem.plant.smoothed(eps_v=settings.eps_v)
    sim = dataclasses.replace(problem.sim, travel_limit=1e3)  # penalised, not stopped
    sol = rollout(sp, road, ctrl, problem.reference, sim, settings.segment, settings.gradient == "reverse")
    out = outputs(sol.x, sol.w, sp)
    aw = weighted_rms(out["body_acc"], sim.Ts) / passive[0]
    tyre = jnp.sqrt(jnp.mean(out["tyre_load_ratio"] ** 2)) / passive[1]
    p_travel = jnp.mean(_hinge(jnp.abs(sol.y) / problem.sim.travel_limit - 1.0, settings.beta))
    L = settings.w_comfort * aw + settings.w_tyre * tyre + settings.w_travel * p_travel
    return jnp.where(jnp.isfinite(L), L, 1e3), {"aw_ratio": aw, "tyre_ratio": tyre, "p_travel": p_travel}


def objective(theta, problem: ComfortProblem, settings):
    """The mean of `road_loss` over the tuning roads. **Returns:** `(loss, parts)`."""
    losses, parts = jax.vmap(lambda r, p: road_loss(theta, problem, r, p, settings))(
        problem.roads, problem.passive
    )
    return jnp.mean(losses), parts


@eqx.filter_jit
def _step(theta, state, problem, settings, optimizer):
    if settings.gradient == "reverse":
        (loss, parts), grad = jax.value_and_grad(objective, has_aux=True)(theta, problem, settings)
    else:

        def f(th):
            loss, parts = objective(th, problem, settings)
            return loss, (loss, parts)

        grad, (loss, parts) = jax.jacfwd(f, has_aux=True)(theta)
    grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
    updates, state = optimizer.update(grad, state, theta)
    return optax.apply_updates(theta, updates), state, loss, parts


def validate(problem: ComfortProblem, theta, settings) -> dict:
    """The exact-plant score of `theta` on the validation roads (module docstring): `feasible`,
    `score`, the mean and worst `aw_ratio` and `tyre_ratio`, the worst `travel_use` and `n`."""
    ctrl = problem.controller_at(jnp.asarray(theta))
    m = _batch(problem.plant, problem.validation, ctrl, problem.reference, problem.sim, problem.metrics)
    aw = np.asarray(m["body_acc_wk_rms"]) / np.asarray(problem.passive_val[:, 0])
    tyre = np.asarray(m["tyre_load_rms_ratio"]) / np.asarray(problem.passive_val[:, 1])
    ok = (np.asarray(m["status"]) == 0) & np.isfinite(aw) & np.isfinite(tyre)
    if settings.tyre_target > 0:
        ok &= tyre <= settings.tyre_target
    score = np.mean(float(settings.w_comfort) * aw + float(settings.w_tyre) * tyre)
    return {
        "feasible": bool(np.all(ok)),
        "score": float(score) if np.isfinite(score) else float("inf"),
        "aw_ratio_mean": float(np.mean(aw)),
        "aw_ratio_max": float(np.max(aw)),
        "tyre_ratio_mean": float(np.mean(tyre)),
        "tyre_ratio_max": float(np.max(tyre)),
        "travel_use_max": float(np.max(np.asarray(m["travel_limit_use"]))),
        "n": int(aw.shape[0]),
    }


def imitate(
    controller: Preview,
    trajectories: list[tuple[Array, Array, Array, AbstractRoad]],
    u_max,
    t_skip: float = 0.5,
    ridge: float = 1e-3,
) -> Preview:
    """`controller` with the gains and taps that best explain recorded inputs (stage 1 of the
    module docstring): `trajectories` of `(t, x, u, road)` (times `(n,)`, states `(n, 6)`, inputs
    `(n,)`, the road), samples after `t_skip` s (the road's fade-in); ridge least squares of
    `arctanh(u / u_max)` (clipped to 0.995 of the limit) on the law's regressors."""
    offsets = jnp.asarray(controller.preview())
    X, Y = [], []
    for t, x, u, road in trajectories:
        t = jnp.asarray(t)
        w = jax.vmap(road)(t)
        ahead = jax.vmap(lambda tk: jax.vmap(road)(tk + offsets))(t)
        phi = jax.vmap(features)(jnp.asarray(x), w)
        A = np.concatenate([np.asarray(phi), np.asarray((ahead - w[:, None]) / ROAD_SCALE)], axis=1)
        keep = np.asarray(t) >= t_skip
        X.append(A[keep])
        Y.append(np.arctanh(np.clip(np.asarray(u)[keep] / float(u_max), -0.995, 0.995)))
    X, Y = np.concatenate(X), np.concatenate(Y)
    coef = np.linalg.solve(X.T @ X + ridge * len(Y) * np.eye(X.shape[1]), X.T @ Y)
    k = controller.gains.shape[0]
    return eqx.tree_at(
        lambda c: (c.gains, c.taps), controller, (jnp.asarray(coef[:k]), jnp.asarray(coef[k:]))
    )


@dataclasses.dataclass
class ComfortResult:
    theta0: np.ndarray
    theta: np.ndarray  # the selected iterate
    history: list[dict]  # per iteration: iteration, loss, parts, val_*, theta
    best_iteration: int
    validation: dict  # `validate` of the selected iterate
    stopped: str = "iterations"


def tune(
    problem: ComfortProblem,
    settings,
    optimizer: optax.GradientTransformation,
    iterations: int,
    callback: Callable[[dict], None] | None = None,
    patience: int = 0,
) -> ComfortResult:
    """Descend `objective` from `problem.theta0()` (stage 2 of the module docstring), validating
    every iterate; stop after `iterations` or `patience` iterations without a better feasible
    one. `settings` is a `TuneSettings` (`w_comfort`, `w_tyre`, `w_travel`, `tyre_target`, `beta`,
    `eps_v`, `gradient`, `segment`)."""
    require_x64("comfort_tune.tune")
    theta = problem.theta0()
    theta0 = np.asarray(theta)
    state = optimizer.init(theta)
    history, best, best_key, best_i, best_v, since, stopped = [], theta, (2, np.inf), 0, None, 0, "iterations"
    for i in range(iterations + 1):
        new, new_state, loss, parts = _step(theta, state, problem, settings, optimizer)
        v = validate(problem, theta, settings)
        row = {"iteration": i, "loss": float(loss), **{k: float(jnp.mean(p)) for k, p in parts.items()}}
        row.update({f"val_{k}": v[k] for k in ("feasible", "score", "aw_ratio_mean", "tyre_ratio_max")})
        row["theta"] = np.asarray(theta).tolist()
        history.append(row)
        if callback is not None:
            callback(row)
        key = (0, v["score"]) if v["feasible"] else (1, v["tyre_ratio_max"] + v["score"])
        since += 1
        if key < best_key:
            best, best_key, best_i, best_v, since = theta, key, i, v, 0
        if patience > 0 and best_key[0] == 0 and since >= patience:
            stopped = "patience"
            break
        if i < iterations:
            theta, state = new, new_state
    return ComfortResult(theta0, np.asarray(best), history, best_i, best_v, stopped)
