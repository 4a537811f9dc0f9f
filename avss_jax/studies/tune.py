"""Gradient-based retuning of the closed-loop poles: the optimiser loop (`tune`). Core: no file I/O.

The pieces: the settings (`avss_jax.studies.tune_settings`), the checkpointed closed loop
(`avss_jax.studies.tune_rollout`), the smooth surrogates of the step metrics
(`avss_jax.studies.tune_surrogates`), the objective (`avss_jax.studies.tune_objective`, which describes the
loss), the scenario sets (`avss_jax.studies.tune_scenarios`) and the exact-plant validation
(`avss_jax.studies.tune_validation`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._x64 import require_x64
from .tune_objective import Problem, _s_min, value_and_grad
from .tune_settings import OPTIMIZERS, SCHEDULES, TuneSettings
from .tune_surrogates import _hinge
from .tune_validation import Validation, _score, validate


@functools.lru_cache(maxsize=32)
def make_optimizer(
    name: str = "adam",
    learning_rate: float = 0.05,
    clip: float = 1.0,
    schedule: str = "constant",
    iterations: int = 100,
):
    """An optax optimiser with global-norm clipping (`clip <= 0` disables it) and a step-size
    schedule: `"constant"`, or `"cosine"` (from `learning_rate` down to a tenth of it over
    `iterations`). Cached, so that equal settings give the same object and `tune`'s jitted step
    compiles once per process."""
    if name not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {name!r}")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    lr = learning_rate
    if schedule == "cosine":
        lr = optax.cosine_decay_schedule(learning_rate, max(iterations, 1), alpha=0.1)
    opt = getattr(optax, name)(lr)
    return optax.chain(optax.clip_by_global_norm(clip), opt) if clip > 0 else opt


def _warmup(problem: Problem, theta, settings: TuneSettings, steps: int = 500):
    """Phase 1: gradient descent on the bandwidth floor alone (no simulation: microseconds a
    step) until every pole is faster than `s_min`. Phase 2 (`tune`) then starts where the closed
    loop is well behaved (the `w_speed` docstring of `TuneSettings`)."""
    s_min = float(_s_min(problem, settings))
    n = problem.param.n_params
    speeds = lambda th: jnp.hypot(*problem.param.continuous(th[:n]))  # noqa: E731
    floor = lambda th: jnp.sum(_hinge(jnp.log(1.05 * s_min / speeds(th)), settings.beta))  # noqa: E731
    opt = optax.adam(0.1)
    state = opt.init(theta)
    grad = jax.jit(jax.grad(floor))
    for _ in range(steps):
        if float(jnp.min(speeds(theta))) >= 1.05 * s_min:
            break
        updates, state = opt.update(grad(theta), state, theta)
        theta = optax.apply_updates(theta, updates)
    return theta


@eqx.filter_jit
def _step(theta, state, problem, settings, optimizer):
    (loss, parts), grad = value_and_grad(theta, problem, settings)
    grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
    updates, state = optimizer.update(grad, state, theta)
    return optax.apply_updates(theta, updates), state, loss, parts


@dataclasses.dataclass
class TuneResult:
    theta0: np.ndarray
    theta: np.ndarray  # the selected iterate (validated, `tune`), or the best by loss without one
    history: list[dict]  # one row per iteration: iteration, loss, parts, validation, theta
    best_iteration: int
    validation: dict | None = None  # `validate` of the selected iterate
    stopped: str = "iterations"  # why the loop ended: "iterations" or "patience"


def tune(
    problem: Problem,
    theta0,
    settings: TuneSettings = TuneSettings(),
    optimizer: optax.GradientTransformation | None = None,
    iterations: int = 100,
    callback: Callable[[dict], None] | None = None,
    validation: Validation | None = None,
    patience: int = 0,
) -> TuneResult:
    """Minimise `objective` over `theta` from `theta0` with `optimizer` (Adam, lr 0.05, by
    default), after the bandwidth warm-up `_warmup` when `settings.w_speed > 0`.

    **Selection**. The smooth objective on the smoothed plant is a surrogate: its
    minimum is not where the exact plant meets the requirements best, and through the chaotic
    bump response its value jumps between iterates. With a `validation`, every iterate is
    checked on the exact plant with the hard guards (`validate`) and the result is the first by
    `_score`: an iterate that meets `settings.targets` on every validation member, with the lowest
    mean J; the loss only drives the descent. Without one, the result is the iterate of lowest
    loss. The loop stops after `iterations` steps, or once an iterate is feasible and `patience`
    (> 0) further iterations have not improved the selection.

    `callback(row)` is called after each evaluation (for progress); `row` has `iteration`,
    `loss`, the mean of each part, `theta` and, with a validation, `val_*` entries.

    **Arguments:**

    - `problem`: the `Problem` (controller, scenarios, reference, simulator, metrics).
    - `theta0`: the starting parameters (`problem.param`, e.g. log pole magnitudes).
    - `settings`: the objective's `TuneSettings`.
    - `optimizer`: an optax transformation (default `make_optimizer()`).
    - `iterations`, `patience`: when to stop (above).
    - `callback`: called with each history row.
    - `validation`: the exact-plant check that selects the result (above).

    **Returns:** a `TuneResult`: `theta0`, the selected `theta`, the `history` rows,
    `best_iteration`, the selected iterate's `validation` and why the loop `stopped`.
    """
    require_x64("tune.tune")
    optimizer = optimizer or make_optimizer()
    theta = jnp.asarray(theta0, dtype=float)
    if settings.w_speed > 0:
        theta = _warmup(problem, theta, settings)
    state = optimizer.init(theta)
    rise_t, over_t = (float(v) for v in settings.targets(problem.metrics))
    history, best, best_key, best_i, best_v = [], theta, (2, np.inf), 0, None
    stopped, since = "iterations", 0
    for i in range(iterations + 1):
        new, new_state, loss, parts = _step(theta, state, problem, settings, optimizer)
        row = {"iteration": i, "loss": float(loss)}
        row.update({k: float(jnp.mean(v)) for k, v in parts.items() if k != "loss"})
        v = None
        if validation is not None:
            v = validate(problem, theta, validation, settings)
            row.update(
                {f"val_{k}": v[k] for k in ("feasible", "J_mean", "rise_max", "overshoot_max", "n_meet")}
            )
            if "settle_max" in v:
                row["val_settle_max"] = v["settle_max"]
            key = _score(v, rise_t, over_t)
        else:
            key = (0, row["loss"]) if np.isfinite(row["loss"]) else (2, np.inf)
        row["theta"] = np.asarray(theta).tolist()
        history.append(row)
        if callback is not None:
            callback(row)
        since += 1
        if key < best_key:
            best, best_key, best_i, best_v, since = theta, key, i, v, 0
        if patience > 0 and best_key[0] == 0 and since >= patience:
            stopped = "patience"
            break
        if i < iterations:  # the last pass only scores the final iterate
            theta, state = new, new_state
    return TuneResult(np.asarray(theta0), np.asarray(best), history, best_i, best_v, stopped)
