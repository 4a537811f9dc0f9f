"""The tuner's objective: the smooth, differentiable loss of the closed-loop poles. Core: no file I/O.

`objective` differentiates through the whole sampled closed loop (5000 samples for the 5 s
scenario) and returns one scalar per scenario:

    L = J (eq (17)) + w_rise * sum_steps sp(rise_i / rise_max - 1)
                    + w_overshoot * sum_steps sp(overshoot_i / overshoot_max - 1)
                    + w_guard * (fraction of samples with the g floor active)
                    + w_saturation * (fraction of samples with u saturated)
                    + w_travel * mean sp(|y| / travel_limit - 1)
                    + w_comfort * a_w + w_tyre * RMS(|kt (x2 - w)| / ((ms + mu) g))

with `sp(x) = softplus(beta x) / beta` (a smooth hinge: zero well inside the requirement, slope 1
outside). The pieces are smooth surrogates of the hard metrics of `avss_jax.sim.metrics`, measured on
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
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from ..controllers.fbl import FBL
from ..controllers.fbl_sky import SkyFBL
from ..controllers.nnfbl_2dof import NNTwoDOF
from ..model.comfort import weighted_rms
from ..model.params import PlantParams
from ..model.plant import outputs
from ..model.poles import PoleParam
from ..model.reference import Prefilter, StepSequence
from ..model.roads import AbstractRoad
from ..sim.metrics import MetricSettings, performance_index, settle_window
from ..sim.simulator import Simulator
from .tune_rollout import rollout
from .tune_settings import AGGREGATES, TuneSettings
from .tune_surrogates import _hinge, soft_step_metrics


class Problem(eqx.Module):
    """One tuning problem: what is held fixed while `theta` moves.

    - `param`: the `PoleParam` of `theta`;
    - `controller`: the FBL to tune (its poles are replaced by `param.poles(theta)`);
    - `plants`, `roads`: the scenarios, batched along a leading axis (`make_scenarios`);
    - `reference`, `sim`, `metrics`: as in `avss run`;
    - `tune_prefilter`: `theta` has one more entry, the log of the prefilter pole (rad/s);
    - `tune_sky`: `theta` has one more entry (after the prefilter pole's), the log of a `SkyFBL`'s
      `sky` gain (s);
    - `n_members`: the scenarios are `n_members` consecutive jittered copies of each tuning
      scenario (`jitter`); the objective averages over each scenario's members first.
    - `train`: the Lie networks of an `NNTwoDOF` whose weights `theta` also holds (a subset of
      `"f"`, `"g"`; `with_train` sets it up): the tail of `theta` is `delta`, the weights being
      `w0 + net_step * delta` (`delta` = 0 at the start), so that the optimiser's step on them
      is `net_step` times its step on the log-poles.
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
    train: tuple[str, ...] = eqx.field(static=True, default=())
    w0: Float[Array, " n"] | None = None
    net_step: float = 1e-2
    unravel: Callable | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.tune_sky and not isinstance(self.controller, SkyFBL):
            raise ValueError("tune_sky needs a SkyFBL controller (kind fbl_sky)")
        if self.train and (not isinstance(self.controller, NNTwoDOF) or self.unravel is None):
            raise ValueError("train needs an NNTwoDOF controller, set up by `with_train`")

    def with_train(self, train, net_step: float = 1e-2) -> Problem:
        """The same problem with the weights of the networks `train` (`"f"`, `"g"`) in `theta`."""
        train = tuple(sorted(train))
        if not train:
            return self
        if not isinstance(self.controller, NNTwoDOF):
            raise ValueError("train needs an NNTwoDOF controller (kind nnfbl_2dof)")
        w0, unravel = ravel_pytree(_trained(self.controller.nets, train))
        return dataclasses.replace(self, train=train, w0=w0, net_step=net_step, unravel=unravel)

    @property
    def n_scalars(self) -> int:
        """The entries of `theta` before the network weights: poles, prefilter pole, sky gain."""
        return self.param.n_params + int(self.tune_prefilter) + int(self.tune_sky)

    @property
    def n_params(self) -> int:
        return self.n_scalars + (0 if self.w0 is None else int(self.w0.shape[0]))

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
        if self.w0 is not None:
            th.extend([0.0] * int(self.w0.shape[0]))
        return np.asarray(th)

    def controller_at(self, theta) -> FBL | SkyFBL:
        """The controller with the poles (and prefilter pole, sky gain) of `theta`."""
        i = self.param.n_params
        ctrl = with_poles(self.controller, self.param, theta[:i])
        if self.tune_prefilter:
            ctrl = eqx.tree_at(lambda c: c.prefilter, ctrl, Prefilter(jnp.exp(theta[i])))
            i += 1
        if self.tune_sky:
            ctrl = eqx.tree_at(lambda c: c.sky, ctrl, jnp.exp(theta[i]))
            i += 1
        if self.w0 is not None:
            new = self.unravel(self.w0 + self.net_step * theta[i:])
            nets = eqx.combine(new, eqx.filter(ctrl.nets, _trained_mask(ctrl.nets, self.train), inverse=True))
            ctrl = eqx.tree_at(lambda c: c.nets, ctrl, nets)
        return ctrl

    @property
    def n_scenarios(self) -> int:
        return int(jnp.shape(self.plants.ms)[0])


def _trained_mask(nets, train):
    """The filter spec of the inexact arrays of the networks `train` of a `LieNetworks`."""
    spec = jax.tree_util.tree_map(lambda _: False, nets)
    for name in train:
        net = getattr(nets, name)
        spec = eqx.tree_at(
            lambda n: getattr(n, name), spec, jax.tree_util.tree_map(eqx.is_inexact_array, net)
        )
    return spec


def _trained(nets, train):
    """The trained part of `nets`: its other leaves `None` (`eqx.filter`)."""
    return eqx.filter(nets, _trained_mask(nets, train))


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


def _s_min(problem: Problem, settings: TuneSettings):
    return settings.s_min if settings.s_min > 0 else problem.controller.prefilter.pole
