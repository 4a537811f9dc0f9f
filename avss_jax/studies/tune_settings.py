"""The tuner's settings: the objective's weights and smoothing (`TuneSettings`) and the `[tune]`
config section (`TuneConfig`, `ScenarioGrid`). Core: no file I/O.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx

from ..model.params import ParameterError
from ..model.poles import FACTORS
from ..sim.metrics import MetricSettings

AGGREGATES = ("mean", "softmax", "cvar")
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief")


_NONNEG_SETTINGS = ("model_pole", "s_min", "rise_target", "overshoot_target", "settle_target", "tyre_target")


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
      body acceleration `a_w` in m/s^2 (`avss_jax.model.comfort.weighted_rms`: a 4-biquad scan, cheap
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
    - `tyre_target`: for the comfort law (kind `preview`, `avss_jax.studies.comfort_tune`), the
      validation's bound on every run's RMS dynamic tyre load as a ratio to the passive car's
      (0: none).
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
    tyre_target: float = 0.0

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


# -- the optimiser ---------------------------------------------------------------------------------

SCHEDULES = ("constant", "cosine")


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

    - `controller`: the `fbl`, `fbl_sky`, `fbl_2dof`, `nnfbl_2dof` or `preview` controller to tune
      (default: the only one). A `preview` controller is tuned for the ride on random roads
      (`avss_jax.studies.comfort_tune`): `members` tuning roads and `validate_members` validation
      roads, their phases from `seed`; the pole, prefilter, sky, network and jitter keys do not
      apply;
    - `start`, `bound_iterations`: a `preview` controller's start: its configured gains
      (`"config"`) or their fit to the bound's inputs on the first tuning road (`"bound"`,
      `bound_iterations` L-BFGS iterations of `avss_jax.studies.bound.solve`);
    - `factors`, `s_max`: the `PoleParam` of the poles (its start: the controller's poles);
    - `iterations`, `optimizer`, `learning_rate`, `clip`, `schedule` (`make_optimizer`),
      `patience` (`tune`'s stopping rule, 0: none);
    - `prefilter`, `sky`: tune the prefilter pole / the `fbl_sky` gain too;
    - `members`, `jitter_t_start`, `jitter_V`, `seed`: the objective's jittered ensemble (`jitter`);
    - `validate_members`: the exact-plant validation ensemble (`Validation`, seed `seed + 1`);
    - `scenarios`, `holdout`: the tuning and held-out grids;
    - `train`, `net_step`: an `nnfbl_2dof` controller's Lie networks whose weights are tuned too
      (`"f"`, `"g"`; empty: none), and the scale of their step relative to the poles'
      (`tune_objective.Problem`). Training weights needs `gradient = "reverse"`.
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
    train: tuple[str, ...] = ()
    net_step: float = 1e-2
    start: str = "config"
    bound_iterations: int = 100

    def __check_init__(self):
        if any(n not in ("f", "g") for n in self.train) or len(set(self.train)) != len(self.train):
            raise ParameterError("train", f"must be a subset of ['f', 'g'], got {list(self.train)}")
        if self.start not in ("config", "bound"):
            raise ParameterError("start", f"must be 'config' or 'bound', got {self.start!r}")
        if self.bound_iterations < 1:
            raise ParameterError("bound_iterations", f"must be >= 1, got {self.bound_iterations}")
        if not self.net_step > 0:
            raise ParameterError("net_step", f"must be > 0, got {self.net_step}")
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
