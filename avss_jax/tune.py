"""Gradient-based retuning of the closed-loop poles. Core: no file I/O.

`objective` differentiates through the whole sampled closed loop (5000 samples for the 5 s
scenario) and returns one scalar per scenario:

    L = J (eq (17)) + w_rise * sum_steps sp(rise_i / rise_max - 1)
                    + w_overshoot * sum_steps sp(overshoot_i / overshoot_max - 1)
                    + w_guard * (fraction of samples with the g floor active)
                    + w_saturation * (fraction of samples with u saturated)
                    + w_travel * mean sp(|y| / travel_limit - 1)
                    + w_comfort * a_w + w_tyre * RMS(|kt (x2 - w)| / ((ms + mu) g))

with `sp(x) = softplus(beta x) / beta` (a smooth hinge: zero well inside the requirement, slope 1
outside). The pieces are smooth surrogates of the hard metrics of `avss_jax.metrics`, measured on
the same per-step windows (from each reference step to the next):

- **rise time**: a *soft first-crossing time*. "Not yet reached level `l`" at sample `k` is
  `n_k = prod_{j <= k} sigmoid((l - prog_j) / kappa)`, so `Ts sum_k n_k` is a smooth estimate of
  the first time the step's progress `prog` reaches `l`, and `rise = Ts sum_k (n90_k - n10_k)`.
  The product makes it a *first* crossing, like the hard metric: later dips (the eq (5) bump
  sits inside the first step's window) do not count. We chose this over a reference-model
  tracking penalty because it measures the quantity that the requirement is stated in (10-90 %
  rise) on the same windows: a reference model would impose one particular response shape, and
  the prefilter alone already has a 10-90 % rise of 0.082 s and a 90 % time of 0.111 s, so an
  envelope model strict enough to guarantee rise <= 0.1 s is infeasible for any poles.
- **overshoot**: a soft maximum `kappa_o logsumexp(prog / kappa_o)` of the progress over the
  window (bias at most `kappa_o ln(N)`, 0.4 % of the step at the defaults).
- **guards**: the soft fraction of samples with `|Lg Lf^3 h| < g_floor |g0|` (Lie derivative of
  the design model along the trajectory) and with `|u| > u_max` (through the `tanh` soft
  saturation, `|u| > u_max tanh(1)` is where the hard clip would act).

The objective runs on `plant.smoothed()` and with the controller's `soft=True` guards: a hard
clip has zero gradient where it acts. The travel limit is lifted to 1 km (a run that would be
stopped is penalised by `w_travel` instead of frozen, which would make J discontinuous in the
poles). Every reported result is re-checked on the exact plant with hard guards (`evaluate_set`).

**Memory.** `simulate` is one `lax.scan`, so reverse mode stores every sample's residuals (the
closed-form Lie derivatives' intermediate terms, RK stages). `rollout` is the same loop as
`simulate`, sample for sample, but as a scan over segments of a scan over samples with
`jax.checkpoint` around each segment: only the segment boundaries are stored and each segment is
recomputed on the backward pass, so memory is O(n / segment + segment) instead of O(n) for about
one extra forward pass. (diffrax adjoints do not apply: the loop is a `lax.scan` over sampled
control, not one `diffeqsolve`.)
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from ._x64 import require_x64
from .comfort import weighted_rms
from .controllers.fbl import FBL
from .controllers.fbl_sky import SkyFBL
from .ensemble import perturb
from .experiment import evaluate
from .metrics import (
    MetricSettings,
    compute_metrics,
    performance_index,
    settle_window,
    step_metrics,
    step_windows,
)
from .params import ParameterError, PlantParams
from .plant import outputs
from .poles import PoleParam
from .reference import Prefilter, StepSequence
from .roads import AbstractRoad, Bump
from .simulate import Simulator, Solution, initial_carry, loop_body, scan_inputs, simulate, to_solution

AGGREGATES = ("mean", "softmax", "cvar")
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief")


_NONNEG_SETTINGS = ("model_pole", "s_min", "rise_target", "overshoot_target", "settle_target")


class TuneSettings(eqx.Module):
    """Weights and smoothing scales of the objective, and its aggregation over scenarios.

    - `w_model`: weight of the reference-model term: the mean square of `(y - y_m) / step`,
      `y_m` the reference through a 4th-order critically damped model with pole `model_pole`
      (rad/s; 0: the controller's own prefilter pole, i.e. the error `e` of eq (40) itself).
    - `w_speed`, `s_min`: a bandwidth floor, `w_speed sum_i sp(ln(s_min / |p_i|))` (0 once every
      pole is faster than `s_min` rad/s; `s_min = 0`: the starting controller's prefilter pole,
      so that the error dynamics of eq (42) are at least as fast as the reference they track).
      It is what lets the tuner leave the paper's poles (39): there the loop hits the travel
      limit at the bump, the smooth loss is flat in the rise penalty (90 % is never reached) and
      noisy elsewhere, and its local gradient points to *slower* poles (less control effort):
      without this term Adam walks the poles towards 0. The default floor is the prefilter pole,
      not `2.2 / rise_max` (22 rad/s): a floor that low starts the descent where the post-bump
      loss is chaotic, and Adam drifts from there to slow poles again.
    - `w_rise`, `w_overshoot`, `w_guard`, `w_saturation`, `w_travel`: penalty weights (J is 1).
    - `w_comfort`, `w_tyre`: weights of ride comfort, the ISO 2631-1 Wk-weighted RMS
      body acceleration `a_w` in m/s^2 (`avss_jax.comfort.weighted_rms`: a 4-biquad scan, cheap
      next to the closed loop under forward mode), and of road holding, the RMS dynamic tyre load
      over the static load, both on the objective's smoothed plant. With either > 0 the validated
      selection ranks feasible iterates by mean `J + w_comfort a_w + w_tyre tyre` on the exact
      plant instead of mean J. Both 0 (the default) leave the objective, its compiled program and
      the selection exactly as without them.
    - `w_settle`, `settle_target` (m): the settling term, `w_settle` x the mean square of `(y -
      r) / settle_target` on the window of `metrics.settle_dev` (from `metrics.settle_delay`
      after the bump to the next step), and, with `settle_target > 0`, the validation's bound on
      `settle_dev` (every member within it). Both 0 (the default) leave the objective, its
      program and the selection as without them.
    - `beta`: sharpness of the smooth hinges (a transition ~ `1/beta` wide, relative).
    - `kappa_rise`: width of the soft crossing, as a fraction of the step.
    - `kappa_overshoot`: temperature of the soft maximum, as a fraction of the step.
    - `kappa_guard`: width of the soft guard/saturation indicators (relative).
    - `aggregate`: `"mean"`, `"softmax"` (`T logsumexp(L / T)`, `T = softmax_temperature`) or
      `"cvar"` (the mean of the worst `ceil(cvar_alpha N)` scenarios).
    - `eps_v`: the damper smoothing scale (m/s) of the objective's plant *and* of the
      controller's design model inside the objective (at least this). The 4th Lie derivative
      holds the 3rd derivative of the `sqrt|v|` damper term, ~`eps_v^-2.5`, so with
      `plant.smoothed()`'s 1 mm/s the tangents blow up at every zero crossing of the strut
      velocity and swamp the gradient; the default of a few cm/s keeps it of moderate size.
      Results are re-checked with the configured model and exact plant.
    - `gradient`: `"forward"` (forward mode, `jacfwd`: one tangent per parameter, memory
      independent of the horizon; the default, since a pole set has only 4 parameters) or
      `"reverse"` (reverse mode through the segment-checkpointed `rollout`).
    - `segment`: samples per checkpointed segment for `"reverse"` (0: about `sqrt(n)`).
    - `rise_target`, `overshoot_target`: the requirements the tuner aims at, tighter than
      `metrics.rise_max` / `metrics.overshoot_max` (0: those). They replace the requirements in
      the rise and overshoot penalties and in the validation that selects the result (`tune`), so
      that the exact plant meets the real requirements with room to spare.
    """

    w_model: float = 1.0
    model_pole: float = 0.0
    w_speed: float = 1.0
    s_min: float = 0.0
    w_rise: float = 1.0
    w_overshoot: float = 1.0
    w_guard: float = 0.1
    w_saturation: float = 0.1
    w_travel: float = 10.0
    w_comfort: float = 0.0
    w_tyre: float = 0.0
    beta: float = 20.0
    kappa_rise: float = 0.02
    kappa_overshoot: float = 5e-4
    kappa_guard: float = 0.05
    aggregate: str = eqx.field(static=True, default="mean")
    softmax_temperature: float = 0.05
    cvar_alpha: float = 0.25
    eps_v: float = 0.05
    gradient: str = eqx.field(static=True, default="forward")
    segment: int = eqx.field(static=True, default=0)
    rise_target: float = 0.0
    overshoot_target: float = 0.0
    w_settle: float = 0.0
    settle_target: float = 0.0

    def __check_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or f.name == "segment":
                continue
            nonneg = f.name.startswith("w_") or f.name in _NONNEG_SETTINGS
            if v < 0 if nonneg else v <= 0:
                raise ParameterError(f.name, f"must be {'>= 0' if nonneg else '> 0'}, got {v}")
        if self.cvar_alpha > 1:
            raise ParameterError("cvar_alpha", f"must be in (0, 1], got {self.cvar_alpha}")
        if self.aggregate not in AGGREGATES:
            raise ParameterError(
                "aggregate", f"must be one of {', '.join(AGGREGATES)}, got {self.aggregate!r}"
            )
        if self.gradient not in ("forward", "reverse"):
            raise ParameterError("gradient", f"must be 'forward' or 'reverse', got {self.gradient!r}")
        if self.segment < 0:
            raise ParameterError("segment", f"must be >= 0, got {self.segment}")

    @property
    def comfort_active(self) -> bool:
        """Whether the comfort or tyre-load term is in the objective (decided at trace time: the
        settings are static under `_step`'s `filter_jit`)."""
        return any(not (isinstance(w, (int, float)) and w == 0) for w in (self.w_comfort, self.w_tyre))

    def targets(self, ms: MetricSettings):
        """`(rise, overshoot)` aimed at: the targets, or the requirements where a target is 0."""
        rise = self.rise_target if self.rise_target > 0 else ms.rise_max
        over = self.overshoot_target if self.overshoot_target > 0 else ms.overshoot_max
        return rise, over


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


# -- smooth surrogates of the metrics ----------------------------------------------------------


def _hinge(x, beta):
    return jax.nn.softplus(beta * x) / beta


def soft_step_metrics(
    t, y, reference: StepSequence, t_final: float, Ts: float, s: TuneSettings, step_window=jnp.inf
):
    """Smooth per-step rise time (s) and overshoot (%) on the windows of `step_metrics`
    (`metrics.step_windows`, the same `step_window`).

    **Returns:** `(rise, overshoot, valid)`, one entry per step of `reference`.
    """
    times, ends, prev, levels = step_windows(reference, t_final, step_window)

    def one(t0, t1, y0, y1):
        size = y1 - y0
        mag = jnp.abs(size)
        valid = (mag > 0) & (t0 < t_final)
        sgn = jnp.where(size >= 0, 1.0, -1.0)
        win = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        prog = sgn * (y - y0) / jnp.where(mag > 0, mag, 1.0)

        def not_yet(level):
            logs = jnp.where(win, jax.nn.log_sigmoid((level - prog) / s.kappa_rise), 0.0)
            return jnp.where(win, jnp.exp(jnp.cumsum(logs)), 0.0)

        rise = Ts * jnp.sum(not_yet(0.9) - not_yet(0.1))
        z = jnp.where(win, prog / s.kappa_overshoot, -jnp.inf)
        peak = s.kappa_overshoot * jax.nn.logsumexp(z)
        over = 100 * (peak - 1.0)
        return jnp.where(valid, rise, 0.0), jnp.where(valid, over, 0.0), valid

    return jax.vmap(one)(times, ends, prev, levels)


class Problem(eqx.Module):
    """One tuning problem: what is held fixed while `theta` moves.

    - `param`: the `PoleParam` of `theta`;
    - `controller`: the FBL to tune (its poles are replaced by `param.poles(theta)`);
    - `plants`, `roads`: the scenarios, batched along a leading axis (`make_scenarios`);
    - `reference`, `sim`, `metrics`: as in `avss run`;
    - `tune_prefilter`: `theta` has one more entry, the log of the prefilter pole (rad/s);
    - `tune_sky`: `theta` has one more entry (the last), the log of a `SkyFBL`'s `sky` gain (s);
    - `n_members`: the scenarios are `n_members` consecutive jittered copies of each tuning
      scenario (`jitter`); the objective averages over each scenario's members first.
    """

    param: PoleParam
    controller: FBL | SkyFBL
    plants: PlantParams
    roads: AbstractRoad
    reference: StepSequence
    sim: Simulator
    metrics: MetricSettings
    tune_prefilter: bool = eqx.field(static=True, default=False)
    n_members: int = eqx.field(static=True, default=1)
    tune_sky: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.tune_sky and not isinstance(self.controller, SkyFBL):
            raise ValueError("tune_sky needs a SkyFBL controller (kind fbl_sky)")

    @property
    def n_params(self) -> int:
        return self.param.n_params + int(self.tune_prefilter) + int(self.tune_sky)

    def theta0(self, poles=None) -> np.ndarray:
        """`theta` of `poles` (default: the controller's own), the controller's prefilter pole
        (if tuned) and its sky gain (if tuned; it must be > 0)."""
        if poles is None:
            c = self.controller
            poles = [(float(r), float(i)) for r, i in zip(np.asarray(c.poles_re), np.asarray(c.poles_im))]
        th = list(np.asarray(self.param.from_poles(poles)))
        if self.tune_prefilter:
            th.append(math.log(float(self.controller.prefilter.pole)))
        if self.tune_sky:
            th.append(math.log(float(self.controller.sky)))
        return np.asarray(th)

    def controller_at(self, theta) -> FBL | SkyFBL:
        """The controller with the poles (and prefilter pole, sky gain) of `theta`."""
        ctrl = with_poles(self.controller, self.param, theta[: self.param.n_params])
        if self.tune_prefilter:
            i = -2 if self.tune_sky else -1
            ctrl = eqx.tree_at(lambda c: c.prefilter, ctrl, Prefilter(jnp.exp(theta[i])))
        if self.tune_sky:
            ctrl = eqx.tree_at(lambda c: c.sky, ctrl, jnp.exp(theta[-1]))
        return ctrl

    @property
    def n_scenarios(self) -> int:
        return int(jnp.shape(self.plants.ms)[0])


def with_poles(controller: FBL | SkyFBL, param: PoleParam, theta) -> FBL | SkyFBL:
    re, im = param.poles(theta)
    return eqx.tree_at(lambda c: (c.poles_re, c.poles_im), controller, (re, im))


def scenario_loss(theta, problem: Problem, plant, road, settings: TuneSettings):
    """The smooth objective on one scenario (module docstring). **Returns:** `(L, parts)`."""
    ctrl = dataclasses.replace(problem.controller_at(theta), soft=True)
    model = ctrl.model
    ctrl = eqx.tree_at(lambda c: c.model.eps_v, ctrl, jnp.maximum(model.eps_v, settings.eps_v))
    sim = dataclasses.replace(problem.sim, travel_limit=1e3)
    sp = plant.smoothed(eps_v=settings.eps_v)
    sol = rollout(sp, road, ctrl, problem.reference, sim, settings.segment, settings.gradient == "reverse")
    ms = problem.metrics
    t_final = sim.n_steps * sim.Ts
    J = performance_index(sol.t, sol.y, sol.y_ref, sol.u, ms.y_max, ms.u_max)
    rise, over, valid = soft_step_metrics(
        sol.t, sol.y, problem.reference, t_final, sim.Ts, settings, ms.step_window
    )
    b = settings.beta
    rise_t, over_t = settings.targets(ms)
    p_rise = jnp.sum(jnp.where(valid, _hinge(rise / rise_t - 1.0, b), 0.0))
    p_over = jnp.sum(jnp.where(valid, _hinge(over / over_t - 1.0, b), 0.0))
    # `Lg Lf^3 h` of the controller's own output (`AbstractFBL.lie`), as the loop computes it
    g = jax.vmap(lambda x: ctrl.lie(x, 0.0)[2])(sol.x)
    g0 = ctrl.lie(jnp.zeros(6), 0.0)[2]
    kg = settings.kappa_guard
    p_guard = jnp.mean(jax.nn.sigmoid((ctrl.g_floor - jnp.abs(g / g0)) / kg))
    p_sat = jnp.mean(jax.nn.sigmoid((jnp.abs(sol.u) / ctrl.u_max - math.tanh(1.0)) / kg))
    p_travel = jnp.mean(_hinge(jnp.abs(sol.y) / problem.sim.travel_limit - 1.0, b))
    pf = Prefilter(jnp.where(settings.model_pole > 0, settings.model_pole, ctrl.prefilter.pole))
    _, _, Ad, Bd = pf.matrices(sim.Ts)
    _, y_m = jax.lax.scan(lambda z, r: (Ad @ z + Bd * r, z[0]), jnp.zeros(4), sol.y_ref)
    levels = problem.reference.levels
    step = jnp.max(jnp.abs(jnp.diff(jnp.concatenate([jnp.zeros(1), levels]))))
    p_model = jnp.mean(((sol.y - y_m) / jnp.where(step > 0, step, ms.y_max)) ** 2)
    speeds = jnp.hypot(*problem.param.continuous(theta[: problem.param.n_params]))
    s_min = _s_min(problem, settings)
    p_speed = jnp.sum(_hinge(jnp.log(s_min / speeds), b))
    L = (
        J
        + settings.w_model * p_model
        + settings.w_speed * p_speed
        + settings.w_rise * p_rise
        + settings.w_overshoot * p_over
        + settings.w_guard * p_guard
        + settings.w_saturation * p_sat
        + settings.w_travel * p_travel
    )
    extra = {}
    if not (isinstance(settings.w_settle, (int, float)) and settings.w_settle == 0):
        win = settle_window(sol.t, sol.w, problem.reference, t_final, ms.settle_delay)
        tol = settings.settle_target if settings.settle_target > 0 else 1e-3
        dev2 = jnp.where(win, ((sol.y - sol.y_ref) / tol) ** 2, 0.0)
        p_settle = jnp.sum(dev2) / jnp.maximum(jnp.sum(win), 1)
        L = L + settings.w_settle * p_settle
        extra["p_settle"] = p_settle
    if settings.comfort_active:  # absent at weight 0, so that program stays the same
        out = outputs(sol.x, sol.w, sp)
        p_comfort = weighted_rms(out["body_acc"], sim.Ts)
        p_tyre = jnp.sqrt(jnp.mean(out["tyre_load_ratio"] ** 2))
        L = L + settings.w_comfort * p_comfort + settings.w_tyre * p_tyre
        extra.update(p_comfort=p_comfort, p_tyre=p_tyre)
    L = jnp.where(jnp.isfinite(L), L, 1e3)  # a diverged run is a bad run, not a NaN gradient
    parts = {
        "J": J,
        "rise_soft": jnp.max(jnp.where(valid, rise, -jnp.inf)),
        "overshoot_soft": jnp.max(jnp.where(valid, over, -jnp.inf)),
        "p_model": p_model,
        "p_speed": p_speed,
        "p_rise": p_rise,
        "p_overshoot": p_over,
        "p_guard": p_guard,
        "p_saturation": p_sat,
        "p_travel": p_travel,
        **extra,
    }
    return L, parts


def value_and_grad(theta, problem: Problem, settings: TuneSettings):
    """`((loss, parts), grad)` of `objective`, in the mode `settings.gradient`."""
    if settings.gradient == "reverse":
        return jax.value_and_grad(objective, has_aux=True)(theta, problem, settings)
    if settings.gradient != "forward":
        raise ValueError(f"gradient must be 'forward' or 'reverse', got {settings.gradient!r}")

    def f(th):
        loss, parts = objective(th, problem, settings)
        return loss, (loss, parts)

    grad, (loss, parts) = jax.jacfwd(f, has_aux=True)(theta)
    return (loss, parts), grad


def aggregate(losses: Float[Array, " n"], settings: TuneSettings) -> Float[Array, ""]:
    """Mean, soft maximum (`T logsumexp(L / T)`) or CVaR (mean of the worst `ceil(alpha n)`)."""
    if settings.aggregate == "mean":
        return jnp.mean(losses)
    if settings.aggregate == "softmax":
        T = settings.softmax_temperature
        return T * jax.nn.logsumexp(losses / T)
    if settings.aggregate == "cvar":
        n = losses.shape[0]
        k = max(1, math.ceil(settings.cvar_alpha * n))
        return jnp.mean(jax.lax.top_k(losses, k)[0])
    raise ValueError(f"aggregate must be one of {AGGREGATES}, got {settings.aggregate!r}")


def objective(theta, problem: Problem, settings: TuneSettings):
    """The aggregated smooth objective over the problem's scenarios.

    **Returns:** `(loss, parts)`, `parts` holding per-scenario arrays.
    """
    losses, parts = jax.vmap(lambda p, r: scenario_loss(theta, problem, p, r, settings))(
        problem.plants, problem.roads
    )
    parts = dict(parts, loss=losses)
    per_scenario = jnp.mean(losses.reshape(-1, problem.n_members), axis=1)
    return aggregate(per_scenario, settings), parts


# -- scenarios -------------------------------------------------------------------------------------


def _stack(xs):
    return jax.tree.map(lambda *a: jnp.stack(a), *xs)


def make_scenarios(plant: PlantParams, road: Bump, V=None, a=None, ms=None):
    """The grid `V x a x ms` (each a list; `None` keeps the base value) as batched `(plants,
    roads)` PyTrees, plus the list of `{"V", "a", "ms"}` rows. The controller's design model is
    *not* moved with `ms`: a car does not know its load."""
    Vs = [float(road.V)] if V is None else [float(v) for v in V]
    As = [float(road.a)] if a is None else [float(v) for v in a]
    Ms = [float(plant.ms)] if ms is None else [float(v) for v in ms]
    rows = [{"V": v, "a": h, "ms": m} for v in Vs for h in As for m in Ms]
    plants = [dataclasses.replace(plant, ms=jnp.asarray(r["ms"])) for r in rows]
    roads = [dataclasses.replace(road, V=jnp.asarray(r["V"]), a=jnp.asarray(r["a"])) for r in rows]
    return _stack(plants), _stack(roads), rows


def jitter(plants: PlantParams, roads: Bump, n: int, t_start: float, V: float, seed: int = 0):
    """Each scenario repeated `n` times, consecutively: member 0 as given, the others with the
    bump's start moved by `U(-t_start, t_start)` s and its speed scaled by `1 + U(-V, V)`.

    The objective's ensemble: through the bump the saturated loop is chaotic, so the
    loss of one scenario is a noisy function of the poles whose local gradient can point anywhere;
    the mean over nearby bumps is smoother, and its minimiser does not hang on the last bit."""
    rep = lambda a: jnp.repeat(a, n, axis=0)  # noqa: E731
    plants, roads = jax.tree.map(rep, plants), jax.tree.map(rep, roads)
    if n == 1:
        return plants, roads
    m = roads.V.shape[0]
    kt, kv = jax.random.split(jax.random.key(seed))
    first = (jnp.arange(m) % n) == 0
    dt = jnp.where(first, 0.0, t_start * jax.random.uniform(kt, (m,), minval=-1, maxval=1))
    dv = jnp.where(first, 0.0, V * jax.random.uniform(kv, (m,), minval=-1, maxval=1))
    roads = dataclasses.replace(roads, t_start=roads.t_start + dt, V=roads.V * (1 + dv))
    return plants, roads


class Validation(eqx.Module):
    """The exact-plant check that selects the tuner's result, with hard guards and the configured
    travel limit: the tuning scenarios as given (`nominal_*`, one batch: the same compiled
    evaluation as the reported "after" metrics), and each of them again as given and under `n`
    members of `avss_jax.ensemble.perturb` (1e-9 relative noise in the plant and initial state),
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


def _eval_one(ctrl, plant, road, x0, reference, sim, metrics):
    sol = simulate(plant, road, ctrl, reference, sim, x0)
    m = compute_metrics(sol, plant, reference, metrics, sim.n_steps * sim.Ts)
    valid = jnp.arange(sim.n_steps) < sol.k_fail  # measured up to a failure only
    rise, over, _ = step_metrics(sol.t, sol.y, reference, sim.n_steps * sim.Ts, valid=valid)
    return dict(m, rise_time_s_steps=rise, overshoot_pct_steps=over)


# Module level, so that before/after, validation and held-out sets of one size share one compile.
_eval_batch = eqx.filter_jit(eqx.filter_vmap(_eval_one, in_axes=(None, 0, 0, 0, None, None, None)))
_trajectory = eqx.filter_jit(lambda c, p, r, ref, sim, ms: evaluate(p, r, c, ref, sim, ms)[0])


def evaluate_set(problem: Problem, theta, plants=None, roads=None, x0=None) -> dict[str, Array]:
    """Exact metrics (the plant as given, hard guards, the configured travel limit) of the
    controller of `theta` on a batch of scenarios (default: the problem's own): `evaluate` under
    `vmap`, plus the per-step `rise_time_s_steps` and `overshoot_pct_steps` (the headline values
    are the worst step)."""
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


# -- the optimiser ---------------------------------------------------------------------------------

SCHEDULES = ("constant", "cosine")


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


def _s_min(problem: Problem, settings: TuneSettings):
    return settings.s_min if settings.s_min > 0 else problem.controller.prefilter.pole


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


# -- the `[tune]` config section ------------------------------------------------------------------


class ScenarioGrid(eqx.Module):
    """`[tune.scenarios]` / `[tune.holdout]`: the grid `V x a x ms` of `make_scenarios` (each a
    list of values > 0; absent: the config's own value)."""

    V: tuple[float, ...] | None = None
    a: tuple[float, ...] | None = None
    ms: tuple[float, ...] | None = None

    def __check_init__(self):
        for k in ("V", "a", "ms"):
            v = getattr(self, k)
            if v is not None and (not v or any(x <= 0 for x in v)):
                raise ParameterError(k, "expected a non-empty list of numbers > 0")


class TuneConfig(eqx.Module):
    """The `[tune]` keys of `avss tune` besides the objective's own (`TuneSettings`, whose fields
    are keys of the same table):

    - `controller`: the `fbl` or `fbl_sky` controller to tune (default: the only one);
    - `factors`, `s_max`: the `PoleParam` of the poles (its start: the controller's poles);
    - `iterations`, `optimizer`, `learning_rate`, `clip`, `schedule` (`make_optimizer`),
      `patience` (`tune`'s stopping rule, 0: none);
    - `prefilter`, `sky`: tune the prefilter pole / the `fbl_sky` gain too;
    - `members`, `jitter_t_start`, `jitter_V`, `seed`: the objective's jittered ensemble (`jitter`);
    - `validate_members`: the exact-plant validation ensemble (`Validation`, seed `seed + 1`);
    - `scenarios`, `holdout`: the tuning and held-out grids.
    """

    controller: str | None = None
    factors: tuple[str, ...] = ("pair", "pair")
    s_max: float = 0.0
    iterations: int = 100
    optimizer: str = "adam"
    learning_rate: float = 0.1
    clip: float = 1.0
    schedule: str = "cosine"
    patience: int = 0
    prefilter: bool = True
    sky: bool = False  # fbl_sky: tune its sky gain too (log-parameterised, from its value)
    members: int = 1
    jitter_t_start: float = 0.005
    jitter_V: float = 0.01
    validate_members: int = 8
    seed: int = 0
    scenarios: ScenarioGrid = ScenarioGrid()
    holdout: ScenarioGrid = ScenarioGrid()

    def __check_init__(self):
        from .poles import FACTORS

        if not self.factors or any(f not in FACTORS for f in self.factors):
            raise ParameterError("factors", f"each must be one of {', '.join(FACTORS)}")
        if sum(1 if f == "real" else 2 for f in self.factors) != 4:
            raise ParameterError(
                "factors", f"must give 4 poles (relative degree 4), got {list(self.factors)}"
            )
        if self.optimizer not in OPTIMIZERS:
            raise ParameterError("optimizer", f"must be one of {', '.join(OPTIMIZERS)}")
        if self.schedule not in SCHEDULES:
            raise ParameterError("schedule", f"must be one of {', '.join(SCHEDULES)}")
        if not self.learning_rate > 0:
            raise ParameterError("learning_rate", f"must be > 0, got {self.learning_rate}")
        for k in ("s_max", "iterations", "patience", "seed", "jitter_t_start", "jitter_V", "clip"):
            if getattr(self, k) < 0:
                raise ParameterError(k, f"must be >= 0, got {getattr(self, k)}")
        if not 1 <= self.members <= 64:
            raise ParameterError("members", f"must be in 1..64, got {self.members}")
        if not 0 <= self.validate_members <= 64:
            raise ParameterError("validate_members", f"must be in 0..64, got {self.validate_members}")
