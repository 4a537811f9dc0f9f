"""The metrics of `avss_jax.sim.metrics`, accumulated sample by sample in the closed loop's carry.

`compute_metrics` measures a stored trajectory. The loop (`avss_jax.sim.loop`) measures the same
quantities as it runs, so that a batch stores nothing per sample and its memory does not grow
with the horizon: sums and maxima over the valid samples, the ISO 2631 Wk filter's state
(`avss_jax.model.comfort.wk_sos`, the same cascade as `wk_filter`), and for every reference step
its first 10 % and 90 % crossing, its largest progress and the sums of its tail. The windows are
those of `metrics.step_windows` and `metrics.settle_window`, known before the loop starts (a
step's tail starts `0.1 (t1 - t0)` before the window's last sample), except the start of the
settling window, which follows the last change of the road seen so far.

Every array here has the shape of the batch (`()` for one run, `(B,)` for a component-major
batch), with a leading axis of the reference's steps for the per-step ones. `init` builds the
accumulators and the loop-invariant context, `update` adds one sample, `finish` returns the dict
of `compute_metrics` (the same keys, order, dtypes and values to rounding: the sums are
sequential here, pairwise there; `tests/test_loop.py`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from ..model.comfort import wk_sos
from ..model.plant import tyre_force
from .metrics import step_windows, verdicts
from .simulator import Status

_EPS = 1e-12  # the window edges' tolerance of `metrics.step_metrics`


def _per_step(a, nb: int):
    """A reference array `(k,)` (shared) or `(B, k)` (batched) as `(k, 1...)` or `(k, B)`."""
    a = jnp.asarray(a)
    return a.reshape(a.shape + (1,) * nb) if a.ndim == 1 else jnp.moveaxis(a, -1, 0)


def init(reference, settings, plant, sim, batch_shape: tuple[int, ...], road_shape: tuple[int, ...] = ()):
    """The loop-invariant context and the zeroed accumulators of a run (module docstring);
    `road_shape`: the shape of the road's height at a sample (`()` unless the road is batched)."""
    nb = len(batch_shape)
    n, Ts = sim.n_steps, sim.Ts
    t_final = n * Ts
    times, levels = _per_step(reference.times, nb), _per_step(reference.levels, nb)
    t0, t1, y0, y1 = step_windows(times, levels, t_final, settings.step_window)
    # The window's first and last samples: the smallest k with k Ts >= t0 - eps, and the largest
    # k < n with k Ts < t1 - eps (so that, the valid samples being those before k_fail, whether
    # a window has any and whether its last one is valid follow from k_fail alone, in `finish`).
    a = jnp.ceil((t0 - _EPS) / Ts)
    a = jnp.where((a - 1) * Ts >= t0 - _EPS, a - 1, a)
    a = jnp.where(a * Ts < t0 - _EPS, a + 1, a)
    c = jnp.ceil((t1 - _EPS) / Ts) - 1
    c = jnp.where((c + 1) * Ts < t1 - _EPS, c + 1, c)
    c = jnp.minimum(jnp.where(c * Ts >= t1 - _EPS, c - 1, c), n - 1)
    t_last = c * Ts
    size = y1 - y0
    mag = jnp.abs(size)
    ctx = {
        "t0": t0,
        "t1": t1,
        "y0": y0,
        "y1": y1,
        "sgn": jnp.where(size >= 0, 1.0, -1.0),
        "mag": jnp.where(mag > 0, mag, 1.0),
        "ok": (mag > 0) & (t0 < t_final) & (a <= c),
        "first": a,
        "last": c,
        "tail_from": t_last - 0.1 * (t1 - t0),
        "times": times,
        "sos": wk_sos(t_final / n),  # the sample time `weighted_rms` is given
        "static": (plant.ms + plant.mu) * 9.81,
        "t_final": t_final,
        "dt": t_final / n,
    }
    dtype = jnp.result_type(float)
    zero = jnp.zeros(batch_shape, dtype)
    steps = jnp.zeros(jnp.broadcast_shapes(t0.shape, batch_shape), dtype)
    acc = {
        "bad": jnp.zeros(batch_shape, bool),
        "k_bad": jnp.zeros(batch_shape, jnp.int32),
        "sum": jnp.zeros((len(SUMS),) + batch_shape, dtype),
        "peak": jnp.zeros((len(PEAKS),) + batch_shape, dtype),
        "wk": jnp.zeros((4, 2) + batch_shape, dtype),
        # The window open now (index `j`, -1 before the first), then each step's, filled when
        # its window closes (`_commit`).
        "j": jnp.full(t0.shape[1:], -1, jnp.int32),
        **{f"w_{k}": v for k, v in _open(zero).items()},
        **_open(steps),
        "w_prev": jnp.zeros(road_shape, dtype),
        "t_move": jnp.full(road_shape, -jnp.inf, dtype),
        "dev": zero - jnp.inf,
        "settle_any": zero > 0,
    }
    return ctx, acc


SUMS = ("J", "u2", "acc2", "defl2", "y2", "load2", "aw2", "off")  # rows of acc["sum"]
_CHECKED = 4  # the sums whose overflow marks a run nonfinite (`metrics.nonfinite_from`)
PEAKS = ("u_peak", "acc_peak", "y_peak", "load_peak")  # rows of acc["peak"]
_WINDOW = ("t10", "t90", "pmax", "tail_sum", "tail_n")


def _open(zero):
    """The accumulators of a window with no sample yet (`_WINDOW`), shaped like `zero`."""
    n = jnp.zeros(zero.shape, jnp.int32)
    return dict(zip(_WINDOW, (zero + jnp.inf, zero + jnp.inf, zero - jnp.inf, zero, n)))


def _commit(acc, close):
    """`acc` with the open window's accumulators stored in its step's row where `close`."""
    rows = jnp.arange(acc["t10"].shape[0]).reshape((-1,) + (1,) * (acc["t10"].ndim - 1))
    put = close & (rows == acc["j"])
    return {**acc, **{k: jnp.where(put, acc[f"w_{k}"], acc[k]) for k in _WINDOW}}


def _move(acc, moved):
    """`_commit` where the open window changed, and a fresh one opened there."""
    acc = _commit(acc, moved)
    fresh = _open(jnp.zeros_like(acc["w_t10"]))
    return {**acc, **{f"w_{k}": jnp.where(moved, fresh[k], acc[f"w_{k}"]) for k in _WINDOW}}


def _wk(sos, z, x):
    """One sample through the Wk cascade (transposed direct form II, as `comfort.wk_filter`)."""
    rows = []
    for i in range(sos.shape[0]):
        b0, b1, b2, _, a1, a2 = (float(v) for v in sos[i])
        y = b0 * x + z[i, 0]
        rows.append(jnp.stack([b1 * x - a1 * y + z[i, 1], b2 * x - a2 * y]))
        x = y
    return jnp.stack(rows), x


def update(ctx, acc, settings, plant, k, t, sim_valid, x, y, r, u, w, body_acc):
    """`acc` with sample `k` added (at time `t`, state `x`, travel `y`, reference `r`, applied
    input `u`, road `w`, body acceleration `body_acc`: the plant's `vector_field` at `x`, third
    component). `sim_valid`: the sample is before the loop's first failure. A sample whose
    squares make a running sum non-finite marks the run `nonfinite` from it (`metrics.nonfinite_from`)
    and is not counted, nor is any after it."""
    defl = x[1] - w
    ratio = jnp.abs(tyre_force(defl, plant)) / ctx["static"]
    # The filter runs on every sample (as `wk_filter` on the whole trajectory); only the valid
    # ones count.
    wk, aw = _wk(ctx["sos"], acc["wk"], body_acc)
    err = ((y - r) / settings.y_max) ** 2 + (u / settings.u_max) ** 2
    off = (-plant.kt * defl < -ctx["static"]).astype(body_acc.dtype)
    # One array of sums and one of peaks (`SUMS`, `PEAKS`): one kernel each, not one per metric.
    sums = jnp.stack(jnp.broadcast_arrays(err, u**2, body_acc**2, defl**2, y**2, ratio**2, aw**2, off))
    peaks = jnp.stack(jnp.broadcast_arrays(jnp.abs(u), jnp.abs(body_acc), jnp.abs(y), ratio))
    live = sim_valid & ~acc["bad"]
    cand = acc["sum"][:_CHECKED] + jnp.where(live, sums[:_CHECKED], 0.0)
    finite = jnp.isfinite(y) & jnp.all(jnp.isfinite(cand), axis=0)
    valid = live & finite
    newly_bad = live & ~finite
    new = dict(acc)
    new["bad"] = acc["bad"] | newly_bad
    new["k_bad"] = jnp.where(newly_bad, k, acc["k_bad"]).astype(jnp.int32)
    new["sum"] = acc["sum"] + jnp.where(valid, sums, 0.0)
    new["peak"] = jnp.where(valid, jnp.maximum(acc["peak"], peaks), acc["peak"])
    new["wk"] = wk

    # The reference steps' windows: they are disjoint (the step times increase), so one is open
    # at a time, `j`, the last step at or before t; its accumulators are moved to its row when
    # it closes (`_commit`: at the few samples where `j` changes, so under `lax.cond`).
    j = jnp.sum(t >= ctx["t0"] - _EPS, axis=0, dtype=jnp.int32) - 1
    moved = j != acc["j"]
    keys = ("j", *_WINDOW, *(f"w_{k}" for k in _WINDOW))
    part = lax.cond(jnp.any(moved), lambda a: _move(a, moved), lambda a: a, {k: acc[k] for k in keys})
    new.update(part, j=j)
    acc = {**acc, **part}

    def at(key):  # the open window's entry of a per-step context array
        return jnp.take_along_axis(ctx[key], jnp.maximum(j, 0)[None], axis=0)[0]

    win = valid & (j >= 0) & (t < at("t1") - _EPS)
    prog = at("sgn") * (y - at("y0")) / at("mag")
    new["w_t10"] = jnp.where(win & (prog >= 0.1), jnp.minimum(acc["w_t10"], t), acc["w_t10"])
    new["w_t90"] = jnp.where(win & (prog >= 0.9), jnp.minimum(acc["w_t90"], t), acc["w_t90"])
    new["w_pmax"] = jnp.where(win, jnp.maximum(acc["w_pmax"], prog), acc["w_pmax"])
    tail = win & (t >= at("tail_from"))
    new["w_tail_sum"] = acc["w_tail_sum"] + jnp.where(tail, y, 0.0)
    new["w_tail_n"] = acc["w_tail_n"] + tail

    # The settling window starts `settle_delay` after the road last moved (at any sample, valid
    # or not, as `metrics.settle_window` reads the whole road).
    moving = (k > 0) & (w != acc["w_prev"])
    t_move = jnp.where(moving, t, acc["t_move"])
    dev = jnp.where(moving, -jnp.inf, acc["dev"])
    settle_any = jnp.where(moving, False, acc["settle_any"])
    s0 = t_move + settings.settle_delay
    later = jnp.where(ctx["times"] >= s0 - _EPS, ctx["times"], jnp.inf)
    s1 = jnp.minimum(jnp.min(later, axis=0), ctx["t_final"])
    inside = valid & (t >= s0 - _EPS) & (t < s1 - _EPS)
    new["dev"] = jnp.where(inside, jnp.maximum(dev, jnp.abs(y - r)), dev)
    new["settle_any"] = settle_any | inside
    new["t_move"] = t_move
    new["w_prev"] = w
    return new


def _nanmax(a):
    return jnp.where(jnp.all(jnp.isnan(a), axis=0), jnp.nan, jnp.nanmax(a, axis=0))


def finish(ctx, acc, settings, status, k_fail, counters):
    """The metrics dict of `compute_metrics` from the accumulators and the loop's final `status`
    and `k_fail`."""
    acc = {**_commit(acc, True), **dict(zip(SUMS, acc["sum"])), **dict(zip(PEAKS, acc["peak"]))}
    status = jnp.where(acc["bad"], Status.NONFINITE, status).astype(status.dtype)
    k_fail = jnp.where(acc["bad"], acc["k_bad"], k_fail).astype(k_fail.dtype)
    cnt = k_fail  # the valid samples are those before k_fail
    some = cnt > 0

    def mean(s):
        return jnp.where(some, s / jnp.maximum(cnt, 1), jnp.nan)

    def peak(v):
        return jnp.where(some, v, jnp.nan)

    nan = jnp.nan
    ok_step = ctx["ok"] & (ctx["first"] < k_fail)  # some valid sample in the window
    rise = jnp.where(ok_step, acc["t90"] - jnp.where(jnp.isfinite(acc["t10"]), acc["t10"], ctx["t0"]), nan)
    over = jnp.where(ok_step, 100 * jnp.maximum(acc["pmax"] - 1.0, 0.0), nan)
    tail_mean = acc["tail_sum"] / jnp.maximum(acc["tail_n"], 1)
    reached = ctx["last"] < k_fail  # the window's last sample is valid
    sse = jnp.where(ok_step & reached, 100 * jnp.abs(tail_mean - ctx["y1"]) / ctx["mag"], nan)
    rise_w, over_w, sse_w = _nanmax(rise), _nanmax(over), _nanmax(sse)
    y_peak = peak(acc["y_peak"])
    m = {
        "J": mean(acc["J"]),
        "J_partial": status != 0,
        "rise_time_s": rise_w,
        "overshoot_pct": over_w,
        "steady_state_error_pct": sse_w,
        "control_peak_pct": 100 * peak(acc["u_peak"]) / settings.u_max,
        "control_rms": jnp.sqrt(mean(acc["u2"])),
        "body_acc_rms": jnp.sqrt(mean(acc["acc2"])),
        "body_acc_peak": peak(acc["acc_peak"]),
        "travel_max": y_peak,
        "tyre_deflection_rms": jnp.sqrt(mean(acc["defl2"])),
        "tyre_load_ratio_peak": peak(acc["load_peak"]),
        "body_acc_wk_rms": jnp.sqrt(mean(acc["aw2"])),
        "tyre_load_rms_ratio": jnp.sqrt(mean(acc["load2"])),
        "time_off_ground_s": ctx["dt"] * acc["off"],
        "travel_rms": jnp.sqrt(mean(acc["y2"])),
        "travel_limit_use": y_peak / settings.y_max,
        "settle_dev": jnp.where(acc["settle_any"], acc["dev"], nan),
        **verdicts(rise_w, over_w, settings, status, k_fail),
    }
    for key in ("n_g_floor", "n_saturated"):
        m[key] = jnp.broadcast_to(jnp.asarray(counters.get(key, 0)), status.shape)
    return m
