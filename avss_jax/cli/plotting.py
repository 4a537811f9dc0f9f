"""Figures (matplotlib, Agg). Edge code: reads what the core returns, writes PNGs."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .figure_jobs import run_figure_jobs

PLOT_LIMIT = 1e12  # in plotted units: beyond it (or non-finite) a sample is not drawn


def plottable(a, scale=1.0):
    """`scale * a` as float64 with non-finite values and values beyond `PLOT_LIMIT` set to NaN
    (not drawn): a diverged run (status `nonfinite`, e.g. `road.a = 1e308`) still gets its
    figures, where matplotlib's tick computation would fail on such a range.
    **Returns:** `(values, n_hidden)`."""
    with np.errstate(over="ignore", invalid="ignore"):
        v = scale * np.asarray(a, dtype=np.float64)
        bad = ~np.isfinite(v) | (np.abs(v) > PLOT_LIMIT)
    v = np.where(bad, np.nan, v)
    return v, int(np.sum(bad))


def note_hidden(ax, n_hidden: int) -> None:
    if n_hidden:
        ax.text(
            0.01,
            0.02,
            f"{n_hidden} samples not drawn (non-finite or beyond {PLOT_LIMIT:g})",
            transform=ax.transAxes,
            fontsize=7,
            color="r",
        )


# Fixed margins in inches around the axes of the run figures (faster to draw): `fig.tight_layout()`
# measured the text on every figure and made `savefig` draw twice, ~45 % of a figure's cost.
# These are tight_layout's own margins on the paper and open-loop figures (left at most 0.88 in,
# for tick labels such as "-0.75" and the two-line labels of `control_figure`; right 0.15,
# bottom 0.59, top 0.36 with the title), with room to spare for wider tick labels.
MARGINS_IN = {"left": 0.95, "right": 0.15, "bottom": 0.62, "top": 0.4}
GAP_IN = 0.2  # between the stacked axes of `control_figure` (their x tick labels are shared)


def _layout(fig):
    w, h = fig.get_size_inches()
    m = MARGINS_IN
    n = len(fig.axes)
    axes_h = (h - m["bottom"] - m["top"] - (n - 1) * GAP_IN) / n
    fig.subplots_adjust(
        left=m["left"] / w,
        right=1 - m["right"] / w,
        bottom=m["bottom"] / h,
        top=1 - m["top"] / h,
        hspace=GAP_IN / axes_h,
    )


def _save(fig, path):
    _layout(fig)
    # PNG compression level 1 (of 9; PIL's default 6): the same pixels, written in a fraction of
    # the time (the zlib encoder was ~15 % of a figure's cost), in somewhat larger files.
    fig.savefig(path, dpi=110, pil_kwargs={"compress_level": 1})
    plt.close(fig)


def road_figure(t, w, path):
    """The road profile (the paper's Fig. 3)."""
    fig, ax = plt.subplots(figsize=(6, 3))
    w, hidden = plottable(w, 1e2)
    ax.plot(t, w, "k")
    note_hidden(ax, hidden)
    ax.set(xlabel="time [s]", ylabel="road height w [cm]", title="Road profile (Fig. 3)")
    ax.grid(alpha=0.3)
    _save(fig, path)


def travel_figure(t, y_ref, ys: dict, path, title="Suspension travel (Figs 6, 7)"):
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, plottable(y_ref, 1e2)[0], "k--", lw=1, label="reference")
    hidden = 0
    for name, y in ys.items():
        y, h = plottable(y, 1e2)
        hidden += h
        ax.plot(t, y, lw=1.2, label=name)
    note_hidden(ax, hidden)
    ax.set(xlabel="time [s]", ylabel="travel y = x2 - x1 [cm]", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def control_figure(t, us: dict, u_max, path, title="Control input (Figs 8, 9)"):
    n = max(len(us), 1)
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n), sharex=True, squeeze=False)
    for ax, (name, u) in zip(axes[:, 0], us.items()):
        u, hidden = plottable(u, 1e3)
        ax.plot(t, u, lw=0.8)
        note_hidden(ax, hidden)
        ax.axhline(1e3 * u_max, color="r", lw=0.6, ls=":")
        ax.axhline(-1e3 * u_max, color="r", lw=0.6, ls=":")
        ax.set(ylabel=f"{name}\nu [mm spool]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("time [s]")
    _save(fig, path)


def chaos_figure(t, dys: dict, rel, path):
    """`|y_member - y|` against time for each controller: the travel change when the plant's
    parameters move by `rel` relative (an ensemble's first member). A loop that contracts stays
    near `rel` times the travel; a chaotic one grows to millimetres."""

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, dy in dys.items():
        ax.semilogy(t, np.maximum(np.nan_to_num(np.asarray(dy), nan=1.0), 1e-18), lw=1.0, label=name)
    ax.set(
        xlabel="time [s]",
        ylabel="|travel change| [m]",
        ylim=(1e-18, 1.0),
        title=f"Travel change under a {rel:g} relative perturbation of the plant",
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)


# The figures a `(figure, arguments, axes)` job of `cli.figure_workers` may name. The jobs name
# them as strings: the command builds and pickles them without importing matplotlib.
FIGURES = {f.__name__: f for f in (road_figure, travel_figure, control_figure, chaos_figure)}


def draw(jobs) -> None:
    """Draw `(figure, arguments, axes)` jobs (`cli.figure_workers`) in this process; `figure`
    is a key of `FIGURES`."""
    for name, args, _ in jobs:
        FIGURES[name](*args)


def write_run_figures(fig_dir, t, w, y_ref, ys, us, u_max, dys=None, rel=None):
    """Every figure of `avss run` in `fig_dir`: road (Fig. 3), travel (Figs 6, 7) of all and of
    each controller, control (Figs 8, 9), and the chaos figure with an ensemble."""

    draw(run_figure_jobs(fig_dir, t, w, y_ref, ys, us, u_max, dys, rel))


def serve() -> None:
    """A figure worker's life (`cli.figure_workers`): pickled jobs from stdin, drawn one by one
    until stdin closes."""
    import pickle
    import sys

    while True:
        try:
            job = pickle.load(sys.stdin.buffer)
        except EOFError:
            return
        draw([job])


def loss_figure(history, path, selected=None):
    """`avss tune`'s history: the objective, J on the smooth plant and the validation mean J on
    the exact plant per iteration, the selected iterate marked."""
    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(it, [r["loss"] for r in history], label="objective")
    ax.semilogy(it, [r["J"] for r in history], label="J (smooth plant)")
    if "val_J_mean" in history[0]:
        ax.semilogy(it, [r["val_J_mean"] for r in history], label="J (exact plant, validation mean)")
    _finish_history(fig, ax, path, selected, xlabel="iteration", ylabel="loss", title="Tuning history")


def comfort_tune_figure(history, path, selected=None):
    """`avss tune`'s history for a `preview` controller: the objective and the comfort and tyre
    ratios to passive, on the smoothed plant (tuning roads) and the exact plant (validation)."""
    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(it, [r["loss"] for r in history], label="objective")
    ax.plot(it, [r["aw_ratio"] for r in history], label="a_w / passive (tuning roads)")
    ax.plot(it, [r["val_aw_ratio_mean"] for r in history], label="a_w / passive (exact, validation)")
    ax.plot(it, [r["val_tyre_ratio_max"] for r in history], label="tyre load / passive (worst validation)")
    ax.axhline(1.0, color="k", lw=0.6)
    labels = dict(xlabel="iteration", ylabel="value", title="Comfort tuning history")
    _finish_history(fig, ax, path, selected, **labels)


def _finish_history(fig, ax, path, selected, **labels):
    """The end of a descent's figure (`loss_figure`, `bound_loss_figure`): the selected iterate
    marked, the labels, grid and legend, written to `path`."""
    if selected is not None:
        ax.axvline(selected, color="k", ls=":", lw=1, label=f"selected (iteration {selected})")
    ax.set(**labels)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _tight_save(fig, path)


def _tight_save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bound_loss_figure(history, path, selected, key):
    """`avss bound`'s descent: the smooth loss and the exact-plant objective per iteration."""
    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(it, [r["loss"] for r in history], label="loss (smoothed plant, penalties)")
    ex = [r["exact"] if np.isfinite(r["exact"]) else np.nan for r in history]
    ax.semilogy(it, ex, label=f"{'a_w [m/s^2]' if key != 'J' else 'J'} (exact plant)")
    labels = dict(xlabel="L-BFGS iteration", ylabel="value", title="Optimal-control bound: descent")
    _finish_history(fig, ax, path, selected, **labels)


def bound_figure(t, acc: dict, us: dict, u_max, path):
    """Body acceleration of the bound and the controllers it is compared with, and their inputs."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name, a in acc.items():
        a1.plot(t, a, lw=0.8 if name != "bound" else 1.2, label=name)
    a1.set(ylabel="body acceleration [m/s^2]", title="Optimal-control bound against the controllers")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    for name, u in us.items():
        a2.plot(t, 1e3 * np.asarray(u), lw=0.8, label=name)
    a2.axhline(1e3 * u_max, color="k", ls=":", lw=0.8)
    a2.axhline(-1e3 * u_max, color="k", ls=":", lw=0.8)
    a2.set(xlabel="t [s]", ylabel="u [mm]")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    _tight_save(fig, path)
