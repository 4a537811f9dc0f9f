"""The physical bound: the best that any controller of this actuator could do on one scenario.

An open-loop optimal control problem with full knowledge of the road (single shooting through
the differentiable simulator). The decision is the whole input sequence `u_k`, `k < n`, held
over each sample as the loop holds a controller's input, parameterised as `u_k = u_max
tanh(theta_k)` so that `|u| <= u_max` holds by construction. The loss, on the smoothed plant
(`PlantParams.smoothed`, damper scale `eps_v`: the exact `sqrt|v|` term has an infinite slope at
zero strut velocity), is

    L = objective + w_travel mean sp(|y| / travel_limit - 1) + w_contact mean sp(-F_t / F_0 - 1)

with `objective` the ISO 2631-1 Wk-weighted RMS body acceleration `a_w` (`"comfort"`) or J of
eq (17) (`"J"`), `F_t = kt (w - x2)` the dynamic tyre load and `F_0 = (ms + mu) g` the static
one (the tyre leaves the road where `F_t < -F_0`), and `sp` the tuner's smooth hinge. Adam
descends it (`optax`), in reverse mode through the segment-checkpointed loop
(`tune_rollout.rollout`). Every iterate's input is replayed on the exact plant as a controller
would be run (`controllers.excited.Excited`, open loop) and scored there; the result is the
best feasible iterate (status ok, within the travel limit, never off the road where
`contact` is asked). Started from a controller's own recorded input, the first iterate *is*
that controller's run, so the bound is never above it. Core: no file I/O.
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
from ..controllers.excited import Excited
from ..model.comfort import weighted_rms
from ..model.params import PlantParams
from ..model.plant import outputs
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from ..sim.experiment import evaluate
from ..sim.metrics import MetricSettings, performance_index
from ..sim.simulator import Simulator
from .tune_rollout import rollout
from .tune_surrogates import _hinge

OBJECTIVES = ("comfort", "J")
G = 9.81


class BoundSettings(eqx.Module):
    """The bound's problem and optimiser (module docstring): `objective` (`"comfort"`: `a_w`;
    `"J"`: eq (17)), the penalty weights `w_travel`, `w_contact` (0: the tyre may leave the road),
    the hinges' sharpness `beta`, the damper smoothing `eps_v` (m/s) of the optimised plant,
    `iterations` of L-BFGS and its `memory`."""

    objective: str = eqx.field(static=True, default="comfort")
    w_travel: float = 10.0
    w_contact: float = 10.0
    beta: float = 20.0
    eps_v: float = 0.01
    iterations: int = eqx.field(static=True, default=200)
    memory: int = eqx.field(static=True, default=10)

    def __check_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.iterations < 0 or self.memory < 1 or not self.eps_v > 0:
            raise ValueError("iterations must be >= 0, memory >= 1 and eps_v > 0")


class Scenario(eqx.Module):
    """What the bound holds fixed: the exact `plant`, `road`, `reference`, `sim` and `metrics`."""

    plant: PlantParams
    road: AbstractRoad
    reference: StepSequence
    sim: Simulator
    metrics: MetricSettings


def inputs(theta: Float[Array, " n"], u_max) -> Float[Array, " n"]:
    """`u = u_max tanh(theta)`."""
    return u_max * jnp.tanh(theta)


def theta_of(u: Float[Array, " n"], u_max, margin: float = 0.99) -> Float[Array, " n"]:
    """The `theta` of an input sequence, clipped to `margin` of the limit (a saturated input's
    `theta` would be infinite)."""
    return jnp.arctanh(jnp.clip(jnp.asarray(u) / u_max, -margin, margin))


def _player(u, u_max) -> Excited:
    return Excited(excitation=u, base=None, u_max=jnp.asarray(u_max, dtype=float))


def loss(theta, scen: Scenario, settings: BoundSettings):
    """The smooth loss of the input `theta` (module docstring). **Returns:** `(L, parts)`."""
    u_max = scen.plant.u_max
    plant = scen.plant.smoothed(eps_v=settings.eps_v)
    sim = dataclasses.replace(scen.sim, travel_limit=1e3)  # penalised, not stopped
    sol = rollout(plant, scen.road, _player(inputs(theta, u_max), u_max), scen.reference, sim)
    out = outputs(sol.x, sol.w, plant)
    aw = weighted_rms(out["body_acc"], sim.Ts)
    ms = scen.metrics
    J = performance_index(sol.t, sol.y, sol.y_ref, sol.u, ms.y_max, ms.u_max)
    b = settings.beta
    p_travel = jnp.mean(_hinge(jnp.abs(sol.y) / scen.sim.travel_limit - 1.0, b))
    static = (plant.ms + plant.mu) * G
    # off the road where the tyre would pull: `kt (x2 - w)` beyond the static load
    p_contact = jnp.mean(_hinge(plant.kt * out["tyre_deflection"] / static - 1.0, b))
    obj = aw if settings.objective == "comfort" else J
    L = obj + settings.w_travel * p_travel + settings.w_contact * p_contact
    return jnp.where(jnp.isfinite(L), L, 1e3), {
        "a_w": aw,
        "J": J,
        "p_travel": p_travel,
        "p_contact": p_contact,
    }


def exact_metrics(u: Float[Array, " n"], scen: Scenario) -> dict[str, Array]:
    """The metrics (`compute_metrics`) of the input sequence `u` replayed on the exact plant."""
    require_x64("bound.exact_metrics")
    return _exact(u, scen)


def replay(u: Float[Array, " n"], scen: Scenario):
    """The exact-plant `Solution` of the input sequence `u` (the bound's trajectory)."""
    require_x64("bound.replay")
    return _replay(u, scen)


@eqx.filter_jit
def _replay(u, scen):
    return evaluate(
        scen.plant, scen.road, _player(u, scen.plant.u_max), scen.reference, scen.sim, scen.metrics
    )[0]


@eqx.filter_jit
def _exact(u, scen):
    return evaluate(
        scen.plant, scen.road, _player(u, scen.plant.u_max), scen.reference, scen.sim, scen.metrics
    )[1]


@eqx.filter_jit
def _step(theta, state, scen, settings, opt):
    value = lambda th: loss(th, scen, settings)[0]  # noqa: E731
    (L, parts), g = jax.value_and_grad(loss, has_aux=True)(theta, scen, settings)
    g = jnp.where(jnp.isfinite(g), g, 0.0)
    updates, state = opt.update(g, state, theta, value=L, grad=g, value_fn=value)
    return optax.apply_updates(theta, updates), state, L, parts


def _score(m: dict, settings: BoundSettings) -> float:
    """The exact-plant objective of a feasible run (`inf` otherwise)."""
    ok = int(m["status"]) == 0  # within the travel limit, no failure
    if settings.w_contact > 0 and float(m["time_off_ground_s"]) > 0:
        ok = False
    v = float(m["body_acc_wk_rms"] if settings.objective == "comfort" else m["J"])
    return v if ok and np.isfinite(v) else np.inf


@dataclasses.dataclass
class BoundResult:
    u: np.ndarray  # the best feasible iterate's input (exact plant)
    metrics: dict  # its exact-plant metrics
    value: float  # its exact objective: a_w (m/s^2) or J
    start_value: float  # the start's exact objective (a controller's own run when started from one)
    history: list[dict]  # per iteration: iteration, loss, the parts, exact value
    best_iteration: int


def solve(
    scen: Scenario,
    u0: Float[Array, " n"] | None = None,
    settings: BoundSettings = BoundSettings(),
    callback: Callable[[dict], None] | None = None,
) -> BoundResult:
    """Descend the bound's loss from the input `u0` (default: zero) and return the best feasible
    iterate on the exact plant (module docstring). `callback(row)` after each iteration."""
    require_x64("bound.solve")
    n = scen.sim.n_steps
    u_max = scen.plant.u_max
    u_start = jnp.zeros(n) if u0 is None else jnp.asarray(u0, dtype=float)
    theta = theta_of(u_start, u_max)
    # iterate 0 scores the start itself, unclipped (a controller's run, saturated samples too)
    opt = optax.lbfgs(memory_size=settings.memory)
    state = opt.init(theta)
    history, best, best_v, best_i = [], np.asarray(u_start), np.inf, 0
    best_m = None
    for i in range(settings.iterations + 1):
        u_i = u_start if i == 0 else inputs(theta, u_max)
        m = {k: np.asarray(v) for k, v in exact_metrics(u_i, scen).items()}
        v = _score(m, settings)
        new, new_state, L, parts = _step(theta, state, scen, settings, opt)
        row = {"iteration": i, "loss": float(L), **{k: float(p) for k, p in parts.items()}, "exact": v}
        history.append(row)
        if callback is not None:
            callback(row)
        if v < best_v or best_m is None:
            best, best_v, best_i, best_m = np.asarray(u_i), v, i, m
        theta, state = new, new_state
    start = history[0]["exact"]
    return BoundResult(best, best_m, best_v, start, history, best_i)
