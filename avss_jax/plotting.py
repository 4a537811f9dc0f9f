"""Figures (matplotlib, Agg). Edge code: reads what the core returns, writes PNGs."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def road_figure(t, w, path):
    """The road profile (the paper's Fig. 3)."""
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(t, 1e2 * np.asarray(w), "k")
    ax.set(xlabel="time [s]", ylabel="road height w [cm]", title="Road profile (Fig. 3)")
    ax.grid(alpha=0.3)
    _save(fig, path)


def travel_figure(t, y_ref, ys: dict, path, title="Suspension travel (Figs 6, 7)"):
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, 1e2 * np.asarray(y_ref), "k--", lw=1, label="reference")
    for name, y in ys.items():
        ax.plot(t, 1e2 * np.asarray(y), lw=1.2, label=name)
    ax.set(xlabel="time [s]", ylabel="travel y = x2 - x1 [cm]", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def control_figure(t, us: dict, u_max, path, title="Control input (Figs 8, 9)"):
    n = max(len(us), 1)
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n), sharex=True, squeeze=False)
    for ax, (name, u) in zip(axes[:, 0], us.items()):
        ax.plot(t, 1e3 * np.asarray(u), lw=0.8)
        ax.axhline(1e3 * u_max, color="r", lw=0.6, ls=":")
        ax.axhline(-1e3 * u_max, color="r", lw=0.6, ls=":")
        ax.set(ylabel=f"{name}\nu [mm spool]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("time [s]")
    _save(fig, path)


def write_run_figures(out_dir, t, w, y_ref, ys, us, u_max):
    fig_dir = os.path.join(out_dir, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    road_figure(t, w, os.path.join(fig_dir, "road.png"))
    travel_figure(t, y_ref, ys, os.path.join(fig_dir, "travel.png"))
    control_figure(t, us, u_max, os.path.join(fig_dir, "control.png"))
    for name in ys:
        travel_figure(
            t,
            y_ref,
            {name: ys[name]},
            os.path.join(fig_dir, f"travel_{name}.png"),
            title=f"Suspension travel: {name}",
        )
