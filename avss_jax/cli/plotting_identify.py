"""Figures of `avss identify` (edge code): LM loss, one-step and free-run fits, residual tests."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .plotting import note_hidden, plottable  # noqa: E402


def write_identify_figures(folder: str, out: dict) -> None:
    """`loss.png`, `one_step.png`, `free_run.png`, `residuals.png` from `run_identification`'s dict."""
    os.makedirs(folder, exist_ok=True)
    v = out["validation"]
    Ts = out["summary"]["Ts_model"]

    fig, ax = plt.subplots(figsize=(6, 4))
    hist = np.asarray(out["result"].all_results.history)
    for i, h in enumerate(np.atleast_2d(hist)):
        h, _ = plottable(h)
        ax.semilogy(np.arange(h.shape[0]), np.where(h > 0, h, np.nan), lw=1, label=f"restart {i}")
    ax.set_xlabel("LM iteration")
    ax.set_ylabel("cost (scaled units)")
    ax.set_title("Levenberg-Marquardt training")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(folder, "loss.png"), dpi=110)
    plt.close(fig)

    t = np.arange(v["y"].shape[0]) * Ts
    for name, pred, label, fit in (
        ("one_step", v["yhat_one_step"], "one-step prediction", v["fit_one_step"]),
        ("free_run", v["y_free_run"], "free-run simulation", v["fit_free_run"]),
    ):
        fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        pred_mm, hidden = plottable(pred, 1e3)
        axs[0].plot(t, plottable(v["y"], 1e3)[0], "k", lw=1, label="data")
        axs[0].plot(t, pred_mm, "r--", lw=1, label=f"{label} (fit {100 * fit:.2f} %)")
        note_hidden(axs[0], hidden)
        axs[0].set_ylabel("y [mm]")
        axs[0].legend(fontsize=8)
        axs[1].plot(t, plottable(np.asarray(v["y"]) - np.asarray(pred), 1e3)[0], "b", lw=0.8)
        axs[1].set_ylabel("error [mm]")
        axs[1].set_xlabel("time in validation record [s]")
        if name == "one_step":
            axs[0].set_title(f"validation, increment fit {100 * v['fit_increment']:.2f} %")
        fig.tight_layout()
        fig.savefig(os.path.join(folder, f"{name}.png"), dpi=110)
        plt.close(fig)

    fig, axs = plt.subplots(2, 1, figsize=(7, 5))
    band = v["band"]
    axs[0].stem(v["lags_ee"], np.nan_to_num(plottable(v["r_ee"])[0]), basefmt=" ")
    axs[0].set_title("residual auto-correlation")
    axs[1].stem(v["lags_ue"], np.nan_to_num(plottable(v["r_ue"])[0]), basefmt=" ")
    axs[1].set_title("residual-input cross-correlation")
    axs[1].set_xlabel("lag [model samples]")
    for ax in axs:
        ax.axhline(band, color="r", ls="--", lw=1)
        ax.axhline(-band, color="r", ls="--", lw=1, label="95 % band")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(folder, "residuals.png"), dpi=110)
    plt.close(fig)
