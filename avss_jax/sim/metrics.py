"""Performance metrics: the index J of eq (17), the Table 4 tracking metrics, comfort and road
holding. Pure `jnp`, so they run inside `vmap` for sweeps and under `grad` for tuning.

Conventions (stated once, used everywhere):

- **J**, eq (17): `J = (1/t_f) sum_k Ts [((y_k - r_k)/y_max)^2 + (u_k/u_max)^2]` over the samples
  `t_k = k Ts`, `t_f = n Ts`. The rectangle rule is exact for the held input `u` and is what
  `trajectories.npz` lets anyone recompute.
- **Per-step metrics** are measured on each step of the reference, in the window from that step to
  the next one, the end, or `step_window` seconds after it, whichever comes first (default 0.7 s,
  so that the default steps at 0.5 s and 2.5 s are judged before and after the eq (5) bump at
  1.25-1.5 s, not on it: the bump's travel excursion is a disturbance, measured by `travel_max`
  and J, not an overshoot): rise time 10-90 % of the step, overshoot past the new level as % of
  the step size, and steady-state error as % of the step size, from the mean of the last 10 % of
  the window (NaN for a step whose window a failure cut short). The headline value is the worst
  step. A step that never reaches 90 % has an
  infinite rise time.
- **Requirements** (Section 3): rise time <= 0.1 s and overshoot <= 5 %.
- **Settling** (`settle_dev`, m): the largest `|y - r|` from `settle_delay` (default 1 s) after the
  road last moves (the end of the eq (5) bump) to the next reference step (or the end). It is
  what a loop that rings after the disturbance shows; NaN when the road moves until the end (a
  random road) or never moves, or when no valid sample lies in that window.
- **Failed runs** (`status != ok`): after the first failure, at sample `k_fail`, the simulator
  freezes the state. Every metric covers only the samples `k < k_fail`: J is their mean (and
  `J_partial` is true), a step that starts at or after `t_{k_fail}` reports NaN (`null` in
  `metrics.json`), and a step in progress is measured on its window up to the failure.
  A run whose J or a state-derived metric (`travel_max`, `control_rms`, `body_acc_rms`,
  `tyre_deflection_rms`) would not be finite (an input or a state so large that its square
  overflows, while the state itself stays finite) has failed too: status `nonfinite`, `k_fail`
  the first sample at which one of their running sums stops being finite (`nonfinite_from`).
  Metrics that are NaN by definition (a step after the failure or never reached, `settle_dev`
  without a window) do not count.
- **Comfort and road holding**, over the same valid samples: `body_acc_wk_rms`, the
  ISO 2631-1 weighted RMS body acceleration `a_w` (Wk, `avss_jax.model.comfort`; m/s^2);
  `tyre_load_rms_ratio` and `tyre_load_ratio_peak`, the RMS and peak dynamic tyre load
  (`model.plant.tyre_force`: `|kt (x2 - w)|` for the linear tyre) over the static load `(ms + mu)
  g`; `time_off_ground_s`, the time with `kt (x2 - w) > (ms + mu) g` (the linear tyre would pull on
  the road, the unilateral one carries nothing: the wheel has lifted off); `travel_rms`;
  `travel_limit_use`, `travel_max` over the stroke `metrics.y_max` (eq (17)'s `y_max`, 10 cm, also
  the default `sim.travel_limit`).
  `ratios_to_passive` divides each by the passive baseline's (`avss_jax.controllers.Passive`).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model.comfort import weighted_rms
from ..model.params import PlantParams, _f, check_positive
from ..model.plant import outputs
from ..model.reference import StepSequence
from .simulator import Status


class MetricSettings(eqx.Module):
    """The `[metrics]` config section: J's normalisers and the paper's requirements."""

    y_max: Float[Array, ""] = eqx.field(converter=_f, default=0.1)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    rise_max: Float[Array, ""] = eqx.field(converter=_f, default=0.1)
    overshoot_max: Float[Array, ""] = eqx.field(converter=_f, default=5.0)
    step_window: Float[Array, ""] = eqx.field(converter=_f, default=0.7)
    settle_delay: Float[Array, ""] = eqx.field(converter=_f, default=1.0)

    # `u_max` defaults to `plant.u_max` in a config (`avss_jax.config`)
    CONTEXT_KEYS: ClassVar[tuple[str, ...]] = ("u_max",)

    def __check_init__(self):
        check_positive(self, ("y_max", "u_max", "rise_max", "overshoot_max", "step_window", "settle_delay"))


def performance_index(t, y, y_ref, u, y_max, u_max) -> Float[Array, ""]:
    """J of eq (17) by the rectangle rule on the samples (module docstring)."""
    del t
    return jnp.mean(((y - y_ref) / y_max) ** 2 + (u / u_max) ** 2)


def step_windows(times, levels, t_final: float, step_window=jnp.inf):
    """The window of each reference step (module docstring): from the step to the next one, the
    end, or `step_window` seconds after it, whichever comes first. Used by `step_metrics`, by the
    loop's online metrics and by the tuner's smooth surrogates, so all judge the same samples.

    **Arguments:** `times`, `levels`: a `StepSequence`'s, the steps along axis 0 (trailing axes
    broadcast against `step_window`); `t_final`: the horizon (s).

    **Returns:** `(starts, ends, previous levels, levels)`, one entry per step along axis 0.
    """
    prev = jnp.concatenate([jnp.zeros_like(levels[:1]), levels[:-1]])
    ends = jnp.minimum(jnp.concatenate([times[1:], jnp.full_like(times[:1], t_final)]), times + step_window)
    return jnp.broadcast_arrays(times, ends, prev, levels)


def step_metrics(t, y, reference: StepSequence, t_final: float, step_window=jnp.inf, *, valid=None):
    """Rise time (s), overshoot (%) and steady-state error (%) for each step of `reference`.

    `valid` (bool per sample, default all) restricts every window to the valid samples (those
    before a failure, module docstring).

    **Returns:** three arrays, one value per step (NaN for a step of zero size, outside the
    horizon, or without a valid sample in its window).
    """
    valid = jnp.ones(jnp.shape(t), bool) if valid is None else valid
    times, ends, prev, levels = step_windows(reference.times, reference.levels, t_final, step_window)

    def one(t0, t1, y0, y1):
        size = y1 - y0
        sgn = jnp.where(size >= 0, 1.0, -1.0)
        mag = jnp.abs(size)
        nominal = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        win = nominal & valid
        ok = (mag > 0) & (t0 < t_final) & jnp.any(win)
        prog = sgn * (y - y0) / jnp.where(mag > 0, mag, 1.0)  # 0 at start, 1 at the new level
        big = jnp.inf
        t10 = jnp.min(jnp.where(win & (prog >= 0.1), t, big))
        t90 = jnp.min(jnp.where(win & (prog >= 0.9), t, big))
        rise = t90 - jnp.where(jnp.isfinite(t10), t10, t0)
        over = 100 * jnp.maximum(jnp.max(jnp.where(win, prog, -big)) - 1.0, 0.0)
        t_last = jnp.max(jnp.where(nominal, t, -big))  # the window's last sample
        tail = win & (t >= t_last - 0.1 * (t1 - t0))
        mean_tail = jnp.sum(jnp.where(tail, y, 0.0)) / jnp.maximum(jnp.sum(tail), 1)
        sse = 100 * jnp.abs(mean_tail - y1) / jnp.where(mag > 0, mag, 1.0)
        reached = jnp.any(win & (t >= t_last - 1e-12))  # the window's end came before a failure
        nan = jnp.nan
        return jnp.where(ok, rise, nan), jnp.where(ok, over, nan), jnp.where(ok & reached, sse, nan)

    return jax.vmap(one)(times, ends, prev, levels)


def settle_window(t, w, reference: StepSequence, t_final, delay):
    """The samples of `settle_dev` (module docstring): from `delay` after the last sample at which
    the road height `w` changed to the first reference step at or after that (or `t_final`)."""
    moving = jnp.concatenate([jnp.zeros(1, bool), w[1:] != w[:-1]])
    t0 = jnp.max(jnp.where(moving, t, -jnp.inf)) + delay
    t1 = jnp.minimum(jnp.min(jnp.where(reference.times >= t0 - 1e-12, reference.times, jnp.inf)), t_final)
    return (t >= t0 - 1e-12) & (t < t1 - 1e-12)


def settle_deviation(t, y, y_ref, w, reference: StepSequence, t_final, delay, *, valid=None):
    """`settle_dev` (module docstring): the largest `|y - y_ref|` on `settle_window`."""
    win = settle_window(t, w, reference, t_final, delay)
    win = win if valid is None else win & valid
    dev = jnp.max(jnp.where(win, jnp.abs(y - y_ref), -jnp.inf))
    return jnp.where(jnp.any(win), dev, jnp.nan)


def _nanmax(a):
    return jnp.where(jnp.all(jnp.isnan(a)), jnp.nan, jnp.nanmax(a))


def _masked_mean(a, valid):
    n = jnp.sum(valid)
    return jnp.where(n > 0, jnp.sum(jnp.where(valid, a, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def _masked_max(a, valid):
    return jnp.where(jnp.any(valid), jnp.max(jnp.where(valid, a, -jnp.inf)), jnp.nan)


def nonfinite_from(squares, y, k_fail):
    """The first sample `k < k_fail` from which the running sum of one of `squares` (per-sample
    arrays, >= 0), or `|y|`, is not finite; `len(y)` if none (module docstring, failed runs). For
    a run without such a sample the metrics' samples are those of the simulator, unchanged."""
    n = y.shape[0]
    valid = jnp.arange(n) < k_fail
    sums = jnp.cumsum(jnp.where(valid, jnp.stack(squares), 0.0), axis=-1)
    bad = valid & ~(jnp.all(jnp.isfinite(sums), axis=0) & jnp.isfinite(y))
    return jnp.where(jnp.any(bad), jnp.argmax(bad), n)


def verdicts(rise_w, over_w, settings, status, k_fail) -> dict:
    """The requirement verdicts of a run (rise and overshoot of its worst step against
    `settings`, false for a failed run), its `status` and `k_fail`: the last entries of the
    metrics dict, shared by `compute_metrics` and the loop's online metrics."""
    meets_rise = (rise_w <= settings.rise_max) & (status == 0)
    meets_over = (over_w <= settings.overshoot_max) & (status == 0)
    return {
        "meets_rise": meets_rise,
        "meets_overshoot": meets_over,
        "meets_requirements": meets_rise & meets_over,
        "status": status,
        "k_fail": k_fail,
    }


def compute_metrics(
    sol, plant: PlantParams, reference: StepSequence, settings: MetricSettings, t_final: float
) -> dict[str, Array]:
    """All metrics of one run (a `Solution`), as a flat dict of scalars (vmappable).

    **Arguments:**

    - `sol`: the run, a `Solution` of `simulate`.
    - `plant`: the plant it ran on (its masses give the static tyre load).
    - `reference`: the reference it tracked; its steps are the windows of rise time, overshoot
      and steady-state error.
    - `settings`: the `MetricSettings`: J's normalisers `y_max`, `u_max` (eq (17)) and the
      requirements (rise time, overshoot).
    - `t_final`: the horizon (s), `sim.n_steps * sim.Ts`.

    **Returns:** a dict of scalars. Keys: `J` (eq (17)), `J_partial` (true for a failed run: J
    covers only the samples before `k_fail`), `rise_time_s`, `overshoot_pct`,
    `steady_state_error_pct` (worst step), `control_peak_pct` (peak |u| as % of u_max),
    `control_rms`, `body_acc_rms`, `body_acc_peak`, `travel_max`, `tyre_deflection_rms`,
    `tyre_load_ratio_peak`, the comfort and road-holding metrics of the module docstring
    (`body_acc_wk_rms`, `tyre_load_rms_ratio`, `time_off_ground_s`, `travel_rms`,
    `travel_limit_use`), `settle_dev`, `meets_rise`, `meets_overshoot`, `meets_requirements`,
    `status`, `k_fail`, and the controller counters. Every metric covers only the samples before
    `k_fail` (module docstring).
    """
    out = outputs(sol.x, sol.w, plant)
    err = ((sol.y - sol.y_ref) / settings.y_max) ** 2 + (sol.u / settings.u_max) ** 2
    squares = (err, sol.u**2, out["body_acc"] ** 2, out["tyre_deflection"] ** 2)
    k_bad = nonfinite_from(squares, sol.y, sol.k_fail)
    k_fail = jnp.minimum(sol.k_fail, k_bad).astype(sol.k_fail.dtype)
    status = jnp.where(k_bad < sol.k_fail, Status.NONFINITE, sol.status).astype(sol.status.dtype)
    valid = jnp.arange(sol.t.shape[0]) < k_fail
    rise, over, sse = step_metrics(sol.t, sol.y, reference, t_final, settings.step_window, valid=valid)
    rise_w, over_w, sse_w = _nanmax(rise), _nanmax(over), _nanmax(sse)
    m = {
        "J": _masked_mean(err, valid),  # = performance_index on the valid samples
        "J_partial": status != 0,
        "rise_time_s": rise_w,
        "overshoot_pct": over_w,
        "steady_state_error_pct": sse_w,
        "control_peak_pct": 100 * _masked_max(jnp.abs(sol.u), valid) / settings.u_max,
        "control_rms": jnp.sqrt(_masked_mean(sol.u**2, valid)),
        "body_acc_rms": jnp.sqrt(_masked_mean(out["body_acc"] ** 2, valid)),
        "body_acc_peak": _masked_max(jnp.abs(out["body_acc"]), valid),
        "travel_max": _masked_max(jnp.abs(sol.y), valid),
        "tyre_deflection_rms": jnp.sqrt(_masked_mean(out["tyre_deflection"] ** 2, valid)),
        "tyre_load_ratio_peak": _masked_max(out["tyre_load_ratio"], valid),
        "body_acc_wk_rms": weighted_rms(out["body_acc"], t_final / sol.t.shape[0], valid),
        "tyre_load_rms_ratio": jnp.sqrt(_masked_mean(out["tyre_load_ratio"] ** 2, valid)),
        "time_off_ground_s": (t_final / sol.t.shape[0])
        * jnp.sum(valid & (plant.kt * out["tyre_deflection"] > (plant.ms + plant.mu) * 9.81)),
        "travel_rms": jnp.sqrt(_masked_mean(sol.y**2, valid)),
        "travel_limit_use": _masked_max(jnp.abs(sol.y), valid) / settings.y_max,
        "settle_dev": settle_deviation(
            sol.t, sol.y, sol.y_ref, sol.w, reference, t_final, settings.settle_delay, valid=valid
        ),
        **verdicts(rise_w, over_w, settings, status, k_fail),
    }
    for k in ("n_g_floor", "n_saturated"):
        m[k] = jnp.asarray(sol.counters.get(k, 0))
    return m


# The comfort and road-holding metrics that `ratios_to_passive` reports.
RATIO_KEYS = (
    "body_acc_wk_rms",
    "body_acc_rms",
    "tyre_load_rms_ratio",
    "tyre_load_ratio_peak",
    "travel_rms",
    "travel_max",
)


def ratios_to_passive(metrics: dict, passive: dict, keys=RATIO_KEYS) -> dict:
    """Each of `keys` of `metrics` divided by the passive baseline's (`passive`), elementwise (so
    it works on sweep columns too). Below 1 is better than passive. A zero or missing passive
    value gives NaN."""
    out = {}
    for k in keys:
        if k in metrics and k in passive:
            out[k] = passive_ratio(jnp.asarray(metrics[k], float), jnp.asarray(passive[k], float))
    return out


def passive_ratio(value, passive_value, xp=jnp):
    """`value / passive_value`, NaN where the passive value is not > 0: the ratio rule of
    `ratios_to_passive` and of the sweep's `passive_ratio_summary`. `xp`: `jax.numpy`, or
    `numpy` for host arrays."""
    return xp.where(passive_value > 0, value / xp.where(passive_value > 0, passive_value, 1.0), xp.nan)
