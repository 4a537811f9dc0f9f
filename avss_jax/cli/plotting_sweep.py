"""Sweep figures (matplotlib, Agg). Edge code: reads the table that `avss_jax.studies.sweep.assemble`
returns and writes PNGs.

- `heatmap_<metric>.png`: J, the tracking metrics (rise time, overshoot), comfort (body
  acceleration RMS) and travel over the two plot keys (`sweep.plot`), one panel per controller on
  a shared colour scale. A grid sweep is drawn cell by cell (the worst value over any other swept
  keys); a random sweep as points coloured by the metric, or, above `SCATTER_MAX` points a
  panel, as a `BINS` x `BINS` image of the worst value in each cell. Runs that failed (diverged, travel
  limit, ...) are marked with a black cross. With one swept key the "heatmaps" are curves.
- `heatmap_pass_fail.png`: meets the requirements (rise time and overshoot), misses them, or the
  run failed; for a grid with other swept keys, the fraction of passing scenarios in the cell.
- `heatmap_body_acc_wk_rms.png`, `heatmap_tyre_load_rms_ratio.png` (when the table has
  them): ISO 2631 Wk-weighted body acceleration RMS and RMS dynamic tyre load over static, drawn
  as above; with a passive controller in the sweep, as ratios to passive on the same scenario.
- `comfort_scatter.png`: comfort against road holding, one point per controller and
  scenario: x the Wk-weighted body acceleration RMS (its ratio to passive when the sweep has a
  passive controller), y the RMS and (second panel) peak dynamic tyre load over static.
- `distributions.png`: per controller, the distribution of each metric, and the status counts.
- `side_by_side.png`: the controllers on the same scenarios: J of each against the first
  controller's, box plots, and pass/fail counts.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap, LogNorm  # noqa: E402

from ..model.roads import iso8608_class_of  # noqa: E402

HEAT_METRICS = (
    ("J", "J, eq (17)"),
    ("rise_time_s", "rise time [s]"),
    ("overshoot_pct", "overshoot [%]"),
    ("body_acc_rms", "comfort: body acc. RMS [m/s^2]"),
    ("travel_max", "max |travel| [m]"),
)
DIST_METRICS = HEAT_METRICS + (("control_peak_pct", "peak |u| [% of u_max]"),)
COMFORT_METRICS = (
    ("body_acc_wk_rms", "comfort: Wk-weighted body acc. RMS [m/s^2]"),
    ("tyre_load_rms_ratio", "road holding: RMS dynamic tyre load / static"),
)


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _finite(a):
    a = np.asarray(a, dtype=float)
    return a[np.isfinite(a)]


def _norm(values, metric):
    v = _finite(values)
    if metric == "J" and v.size and v.min() > 0 and v.max() / v.min() > 50:
        return LogNorm(v.min(), v.max())
    if v.size == 0:
        return None
    lo, hi = float(v.min()), float(v.max())
    return plt.Normalize(lo, hi if hi > lo else lo + 1e-12)


def _pass_code(cols, sel):
    """0 = run failed, 1 = misses the requirements, 2 = meets them."""
    ok = cols["status"][sel] == "ok"
    meets = np.asarray(cols["meets_requirements"][sel], dtype=bool)
    return np.where(~ok, 0, np.where(meets, 2, 1))


PASS_CMAP = ListedColormap(["#c0392b", "#f0b429", "#2e8b57"])
PASS_LABELS = ("run failed", "misses requirements", "meets requirements")


def _grid_cells(cols, sel, kx, ky, values, reduce):
    """Aggregate `values` (one per selected row) on the (kx, ky) grid: returns xs, ys, Z."""
    x, y = cols[kx][sel], cols[ky][sel]
    xs, ys = np.unique(x), np.unique(y)
    Z = np.full((ys.size, xs.size), np.nan)
    ix, iy = np.searchsorted(xs, x), np.searchsorted(ys, y)
    for a in range(xs.size):
        for b in range(ys.size):
            m = (ix == a) & (iy == b)
            if m.any():
                Z[b, a] = reduce(values[m])
    return xs, ys, Z


SCATTER_MAX = 20_000  # more points than this a panel: binned, not scattered (Agg draws each one)
BINS = 64


def _binned(x, y, v, worst: bool = True):
    """The worst (largest, or smallest with `worst=False`) finite value of `v` in each cell of a
    `BINS` x `BINS` grid over the range of `x` and `y`: `(Z, extent)` for `imshow`."""
    x, y, v = (np.asarray(a, dtype=float) for a in (x, y, v))
    edges = [(a.min(), a.max()) if a.size else (0.0, 1.0) for a in (x, y)]
    idx = [
        np.clip(((a - lo) / ((hi - lo) or 1.0) * BINS).astype(int), 0, BINS - 1)
        for a, (lo, hi) in zip((x, y), edges)
    ]
    Z = np.full((BINS, BINS), np.nan)
    (np.fmax if worst else np.fmin).at(Z, (idx[1], idx[0]), v)
    return Z, (*edges[0], *edges[1])


def _worst(v):
    v = np.asarray(v, dtype=float)
    v = v[~np.isnan(v)]
    return np.max(v) if v.size else np.nan


def _tick_label(key, v):
    if key == "road.Gd0":  # roughness: name the ISO 8608 class it falls in
        c = iso8608_class_of(float(v))
        return f"{c} ({v:.3g})" if c else f"{v:.3g}"
    return f"{v:.4g}"


def _ticks(ax, xs, ys, kx, ky):
    step_x = max(1, xs.size // 8)
    step_y = max(1, ys.size // 8)
    ax.set_xticks(np.arange(xs.size)[::step_x], [_tick_label(kx, v) for v in xs[::step_x]], fontsize=7)
    ax.set_yticks(np.arange(ys.size)[::step_y], [_tick_label(ky, v) for v in ys[::step_y]], fontsize=7)
    ax.set(xlabel=kx, ylabel=ky)


def heatmap(cols, plan, metric, label, path):
    """One metric over the two plot keys, a panel per controller (module docstring)."""
    names = plan.controllers
    kx, ky = plan.spec.plot
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names) + 0.8, 3.8), squeeze=False)
    ok_all = cols["status"] == "ok"
    raw = np.asarray(cols[metric], dtype=float)
    shown = np.where(ok_all & np.isfinite(raw), raw, np.nan)
    norm = _norm(shown, metric)
    mappable = None
    for ax, name in zip(axes[0], names):
        sel = cols["controller"] == name
        failed = ~ok_all[sel]
        if plan.spec.mode == "grid":
            xs, ys, Z = _grid_cells(cols, sel, kx, ky, shown[sel], _worst)
            _, _, F = _grid_cells(cols, sel, kx, ky, failed.astype(float), np.max)
            mappable = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis", norm=norm)
            fy, fx = np.nonzero(F > 0)
            ax.plot(fx, fy, "kx", ms=6, label="run failed")
            never = _grid_cells(cols, sel, kx, ky, np.isinf(raw[sel]).astype(float), np.max)[2]
            ny, nx = np.nonzero((never > 0) & ~(F > 0))
            ax.plot(nx, ny, "w+", ms=6, label="never reached")
            _ticks(ax, xs, ys, kx, ky)
        else:
            x, y, v = cols[kx][sel], cols[ky][sel], shown[sel]
            good = np.isfinite(v)
            if x.size > SCATTER_MAX:
                Z, ext = _binned(x, y, v)
                mappable = ax.imshow(Z, origin="lower", aspect="auto", extent=ext, cmap="viridis", norm=norm)
            else:
                mappable = ax.scatter(x[good], y[good], c=v[good], s=9, cmap="viridis", norm=norm)
            ax.plot(x[failed], y[failed], "kx", ms=5, label="run failed")
            ax.set(xlabel=kx, ylabel=ky)
        ax.set_title(name, fontsize=10)
    for ax in axes[0][1:]:
        ax.set_ylabel("")  # the panels share the y key; a label between them overlaps
    if mappable is not None:
        fig.colorbar(mappable, ax=axes[0].tolist(), label=label, shrink=0.9)
    fig.suptitle(f"{label} over {kx} x {ky}", fontsize=10)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def pass_fail_heatmap(cols, plan, path):
    names = plan.controllers
    kx, ky = plan.spec.plot
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names) + 0.8, 3.8), squeeze=False)
    req = plan.cfg["metrics"]
    for ax, name in zip(axes[0], names):
        sel = cols["controller"] == name
        code = _pass_code(cols, sel)
        if plan.spec.mode == "grid":
            xs, ys, Z = _grid_cells(cols, sel, kx, ky, code.astype(float), np.min)
            if len(plan.keys) > 2:
                _, _, frac = _grid_cells(cols, sel, kx, ky, (code == 2).astype(float), np.mean)
                im = ax.imshow(frac, origin="lower", aspect="auto", cmap="RdYlGn", vmin=0, vmax=1)
                ax.plot(*np.nonzero((Z == 0).T), "kx", ms=6)
            else:
                im = ax.imshow(Z, origin="lower", aspect="auto", cmap=PASS_CMAP, vmin=-0.5, vmax=2.5)
            _ticks(ax, xs, ys, kx, ky)
        else:
            x, y = cols[kx][sel], cols[ky][sel]
            if x.size > SCATTER_MAX:  # the worst outcome in each cell
                Z, ext = _binned(x, y, code, worst=False)
                im = ax.imshow(
                    Z, origin="lower", aspect="auto", extent=ext, cmap=PASS_CMAP, vmin=-0.5, vmax=2.5
                )
            else:
                im = ax.scatter(x, y, c=code, s=9, cmap=PASS_CMAP, vmin=-0.5, vmax=2.5)
            ax.set(xlabel=kx, ylabel=ky)
        ax.set_title(f"{name}: {int((code == 2).sum())}/{code.size} pass", fontsize=10)
    for ax in axes[0][1:]:
        ax.set_ylabel("")
    if plan.spec.mode == "grid" and len(plan.keys) > 2:
        fig.colorbar(im, ax=axes[0].tolist(), label="fraction meeting requirements (x: a run failed)")
    else:
        cb = fig.colorbar(im, ax=axes[0].tolist(), ticks=[0, 1, 2], shrink=0.9)
        cb.ax.set_yticklabels(PASS_LABELS, fontsize=8)
    fig.suptitle(
        f"Requirements (rise <= {req['rise_max']:g} s, overshoot <= {req['overshoot_max']:g} %)",
        fontsize=10,
    )
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def curves(cols, plan, path):
    """One swept key: each metric against it, the controllers on the same axes."""
    k = plan.spec.plot[0]
    mets = HEAT_METRICS + (("meets_requirements", "meets requirements"),)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), squeeze=False)
    for ax, (metric, label) in zip(axes.flat, mets):
        for name in plan.controllers:
            sel = cols["controller"] == name
            x = cols[k][sel]
            v = np.asarray(cols[metric][sel], dtype=float)
            failed = cols["status"][sel] != "ok"
            order = np.argsort(x, kind="stable")
            style = "-" if plan.spec.mode == "grid" and len(plan.keys) == 1 else "."
            vv = np.where(failed, np.nan, v)
            (line,) = ax.plot(x[order], vv[order], style, ms=3, label=name)
            if failed.any():  # failed runs: crosses along the bottom edge
                ax.plot(
                    x[failed],
                    np.full(failed.sum(), 0.03),
                    "x",
                    color=line.get_color(),
                    transform=ax.get_xaxis_transform(),
                )
        ax.set(xlabel=k, ylabel=label)
        jv = _finite(np.where(cols["status"] == "ok", np.asarray(cols[metric], dtype=float), np.nan))
        if metric == "J" and jv.size and jv.min() > 0:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"Metrics against {k} (x on the axis: a failed run)", fontsize=10)
    _save(fig, path)


def distributions(cols, plan, path):
    names = plan.controllers
    fig, axes = plt.subplots(2, 4, figsize=(15, 6.5))
    for ax, (metric, label) in zip(axes.flat, DIST_METRICS):
        data = []
        for name in names:
            sel = (cols["controller"] == name) & (cols["status"] == "ok")
            data.append(_finite(cols[metric][sel]))
        allv = np.concatenate(data) if data else np.array([])
        if allv.size == 0:
            ax.set_title(f"{label}: no finite values", fontsize=9)
            continue
        log = metric == "J" and allv.min() > 0 and allv.max() / allv.min() > 50
        lo, hi = allv.min(), allv.max()
        if hi - lo <= 1e-9 * max(abs(hi), 1e-300):  # one value (e.g. every run at the rail)
            pad = max(abs(lo) * 1e-3, 1e-12)
            lo, hi = lo - pad, hi + pad
        bins = np.geomspace(lo, hi, 40) if log else np.linspace(lo, hi, 40)
        for name, d in zip(names, data):
            if d.size:
                ax.hist(d, bins=bins, histtype="step", lw=1.4, label=f"{name} (n={d.size})")
        if log:
            ax.set_xscale("log")
        else:
            ax.ticklabel_format(axis="x", useOffset=False)
        ax.set(xlabel=label, ylabel="runs")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(DIST_METRICS) : -1]:
        ax.set_visible(False)
    ax = axes.flat[-1]
    statuses = sorted(set(cols["status"].tolist()) | {"ok"})
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        sel = cols["controller"] == name
        counts = [int((cols["status"][sel] == s).sum()) for s in statuses]
        ax.bar(np.arange(len(statuses)) + i * width, counts, width, label=name)
    ax.set_xticks(np.arange(len(statuses)) + 0.4 - width / 2, statuses, rotation=20, fontsize=8)
    ax.set(ylabel="runs", title="status")
    ax.legend(fontsize=7)
    fig.suptitle(f"Distributions over {plan.n_scenarios} scenarios (runs with status ok)", fontsize=10)
    _save(fig, path)


def side_by_side(cols, plan, path):
    names = plan.controllers
    ref = names[0]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    sel0 = cols["controller"] == ref
    j0 = np.asarray(cols["J"][sel0], dtype=float)
    ok0 = cols["status"][sel0] == "ok"
    if len(names) > 1:
        shown = []
        for name in names[1:]:
            sel = cols["controller"] == name
            j = np.asarray(cols["J"][sel], dtype=float)
            both = ok0 & (cols["status"][sel] == "ok") & (j0 > 0) & (j > 0) & np.isfinite(j0 * j)
            better = int((j < j0)[both].sum())
            ax.plot(j0[both], j[both], ".", ms=3, label=f"{name}: better on {better}/{int(both.sum())}")
            shown += [j0[both], j[both]]
        v = np.concatenate(shown)
        if v.size:
            ax.plot([v.min(), v.max()], [v.min(), v.max()], "k--", lw=0.8)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.tick_params(axis="x", which="both", labelrotation=30, labelsize=7)
        ax.set(xlabel=f"J of {ref}", ylabel="J of the other controller", title="same scenarios")
        ax.legend(fontsize=8)
    else:
        ax.set_title("one controller: nothing to compare", fontsize=9)
    ax.grid(alpha=0.3)
    ax = axes[1]
    data = [_finite(cols["J"][(cols["controller"] == n) & (cols["status"] == "ok")]) for n in names]
    ax.boxplot([d if d.size else np.array([np.nan]) for d in data], tick_labels=list(names))
    if all(d.size and d.min() > 0 for d in data):
        ax.set_yscale("log")
    ax.set(ylabel="J", title="J per controller (status ok)")
    ax.grid(alpha=0.3)
    ax = axes[2]
    counts = np.array(
        [[int((_pass_code(cols, cols["controller"] == n) == c).sum()) for c in (2, 1, 0)] for n in names]
    )
    bottom = np.zeros(len(names))
    for c, (lab, col) in enumerate(zip(PASS_LABELS[::-1], PASS_CMAP.colors[::-1])):
        ax.bar(list(names), counts[:, c], bottom=bottom, color=col, label=lab)
        bottom += counts[:, c]
    ax.set(ylabel="scenarios", title="requirements")
    ax.legend(fontsize=8)
    fig.suptitle("Controllers side by side", fontsize=10)
    _save(fig, path)


def _passive_name(plan):
    names = [c["name"] for c in plan.cfg["controllers"] if c["kind"] == "passive"]
    return names[0] if names else None


def _ratio_column(cols, metric, passive):
    """`metric` of every row over the passive controller's value on the same scenario (NaN where
    passive failed or is not positive)."""
    v = np.asarray(cols[metric], dtype=float)
    ref = cols["controller"] == passive
    ok = (cols["status"][ref] == "ok") & (np.asarray(cols[metric][ref], dtype=float) > 0)
    base = np.full(int(cols["scenario"].max()) + 1, np.nan)
    base[cols["scenario"][ref][ok]] = v[ref][ok]
    return v / base[cols["scenario"]]


def comfort_scatter(cols, plan, path):
    """Comfort against road holding, one point per controller and scenario (module docstring)."""
    passive = _passive_name(plan)
    if passive is not None:
        x = _ratio_column(cols, "body_acc_wk_rms", passive)
        xlabel = f"Wk-weighted body acc. RMS / {passive}'s (same scenario)"
    else:
        x = np.asarray(cols["body_acc_wk_rms"], dtype=float)
        xlabel = "Wk-weighted body acc. RMS [m/s^2]"
    panels = (
        ("tyre_load_rms_ratio", "RMS dynamic tyre load / static"),
        ("tyre_load_ratio_peak", "peak tyre load / static"),
    )
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    ok = cols["status"] == "ok"
    for ax, (metric, ylabel) in zip(axes, panels):
        y = np.asarray(cols[metric], dtype=float)
        for name in plan.controllers:
            sel = cols["controller"] == name
            good = sel & ok & np.isfinite(x) & np.isfinite(y)
            bad = sel & ~ok & np.isfinite(x) & np.isfinite(y)
            (pts,) = ax.plot(x[good], y[good], "o", ms=4, alpha=0.8, label=f"{name} ({int(good.sum())})")
            if bad.any():
                ax.plot(x[bad], y[bad], "x", color=pts.get_color(), ms=5)
        if metric == "tyre_load_ratio_peak":
            ax.axhline(1.0, color="k", lw=0.6, ls=":")  # past the static load: the tyre lifts off
            ax.axhline(2.0, color="k", lw=0.6, ls="--")
        if passive is not None:
            ax.axvline(1.0, color="k", lw=0.6, ls="--")
        xv = _finite(x[ok])
        if xv.size and xv.min() > 0 and xv.max() / xv.min() > 20:
            ax.set_xscale("log")
        ax.set(xlabel=xlabel, ylabel=ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, title="controller (runs ok)", title_fontsize=8)
    keys = " x ".join(plan.keys)
    fig.suptitle(
        f"Comfort against road holding over {plan.n_scenarios} scenarios ({keys}); x: a failed run, "
        "measured up to its failure; lower left is better",
        fontsize=10,
    )
    _save(fig, path)


def write_sweep_figures(fig_dir: str, plan, cols: dict) -> list[str]:
    """All the sweep figures into `fig_dir`; returns the paths written."""
    os.makedirs(fig_dir, exist_ok=True)
    paths = []
    if len(plan.spec.plot) == 2:
        for metric, label in HEAT_METRICS:
            p = os.path.join(fig_dir, f"heatmap_{metric}.png")
            heatmap(cols, plan, metric, label, p)
            paths.append(p)
        passive = _passive_name(plan)
        for metric, label in COMFORT_METRICS:
            if metric not in cols:
                continue
            shown = cols
            if passive is not None:
                shown = {**cols, metric: _ratio_column(cols, metric, passive)}
                label = f"{label.split(' [')[0]} / {passive}'s"
            p = os.path.join(fig_dir, f"heatmap_{metric}.png")
            heatmap(shown, plan, metric, label, p)
            paths.append(p)
        p = os.path.join(fig_dir, "heatmap_pass_fail.png")
        pass_fail_heatmap(cols, plan, p)
        paths.append(p)
    if "body_acc_wk_rms" in cols and "tyre_load_rms_ratio" in cols:
        p = os.path.join(fig_dir, "comfort_scatter.png")
        comfort_scatter(cols, plan, p)
        paths.append(p)
    elif len(plan.spec.plot) == 1:
        p = os.path.join(fig_dir, "metrics_vs_" + plan.spec.plot[0].replace(".", "_") + ".png")
        curves(cols, plan, p)
        paths.append(p)
    for fn, name in ((distributions, "distributions.png"), (side_by_side, "side_by_side.png")):
        p = os.path.join(fig_dir, name)
        fn(cols, plan, p)
        paths.append(p)
    return paths
