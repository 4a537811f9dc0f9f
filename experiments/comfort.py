"""Ride comfort and road holding against the passive baseline:
`python -m experiments.comfort` prints the comfort block of docs/reproducing.md#comfort
(configs/comfort.toml on the eq (5) bump, configs/comfort_iso.toml on ISO 8608 class C at 20 m/s)
and the valve budget that limits every controller of this actuator on the ISO road."""

from __future__ import annotations

import os

import numpy as np

from avss_jax.cli import read_config
from avss_jax.config import build
from avss_jax.sim.experiment import evaluate_jit
from avss_jax.sim.metrics import ratios_to_passive

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = (("bump (eq 5)", "configs/comfort.toml"), ("ISO 8608 C, 20 m/s", "configs/comfort_iso.toml"))
COLS = (
    ("body_acc_wk_rms", "a_w (Wk) RMS"),
    ("tyre_load_rms_ratio", "RMS tyre load"),
    ("tyre_load_ratio_peak", "peak tyre load"),
    ("travel_rms", "RMS travel"),
)


def run(path):
    scen = build(read_config(os.path.join(HERE, path)))
    out = {}
    for name, c in scen.controllers.items():
        sol, m = evaluate_jit(scen.plant, scen.road, c, scen.reference, scen.sim, scen.metrics)
        out[name] = (sol, {k: float(v) for k, v in m.items() if np.ndim(v) == 0})
    return scen, out


def markdown() -> str:
    lines = [
        "| road | controller | status | "
        + " | ".join(f"{t} (x passive)" for _, t in COLS)
        + " | peak tyre load / static | time off ground [s] | travel limit use |",
        "|---" * (len(COLS) + 6) + "|",
    ]
    budget = ""
    best = []  # per road: the active entry with the lowest a_w ratio, the lowest peak tyre load
    fsky = {}
    for label, path in CONFIGS:
        scen, res = run(path)
        base = res["passive"][1]
        active = {n: ratios_to_passive(m, base) for n, (_, m) in res.items() if n != "passive"}
        n_aw = min(active, key=lambda n: float(active[n]["body_acc_wk_rms"]))
        n_pk = min(active, key=lambda n: res[n][1]["tyre_load_ratio_peak"])
        best.append(
            f"{label}: lowest a_w {float(active[n_aw]['body_acc_wk_rms']):.2g}x passive's ({n_aw}"
            f"{', which fails' if res[n_aw][1]['status'] != 0 else ''}), lowest peak tyre load "
            f"{res[n_pk][1]['tyre_load_ratio_peak']:.2g}x static ({n_pk}; passive "
            f"{base['tyre_load_ratio_peak']:.2g}x)"
        )
        if "fbl_sky" in res and "fbl_fast" in res and "bump" in label:
            fsky = {
                n: (res[n][1]["time_off_ground_s"], float(active[n]["body_acc_wk_rms"]))
                for n in ("fbl_fast", "fbl_sky")
            }
        for name, (_, m) in res.items():
            r = ratios_to_passive(m, base)
            status = "ok" if m["status"] == 0 else "failed (partial)"
            cells = " | ".join(f"{float(r[k]):.3g}" for k, _ in COLS)
            lines.append(
                f"| {label} | {name} | {status} | {cells} | {m['tyre_load_ratio_peak']:.3g} | "
                f"{m['time_off_ground_s']:.3g} | {m['travel_limit_use']:.3g} |"
            )
        if "ISO" in label:  # what it would take to let the strut move like the passive one
            p = scen.plant
            x = np.asarray(res["passive"][0].x)
            v = x[:, 3] - x[:, 2]
            need = float(p.alpha * p.A) / (float(p.gamma) * np.sqrt(float(p.Ps))) * v
            budget = (
                f"\nOn {label} the passive strut moves at {np.sqrt(np.mean(v**2)):.3g} m/s RMS "
                f"({np.max(np.abs(v)):.3g} m/s peak). For the actuator to let it move so without "
                f"building pressure (zero hydraulic force), eq (3) needs a spool opening "
                f"x6 = alpha A v / (gamma sqrt(Ps)) of {1e3 * np.sqrt(np.mean(need**2)):.3g} mm RMS, "
                f"beyond the 1 mm valve limit in {100 * np.mean(np.abs(need) > float(p.x6_max)):.3g} % "
                f"of the samples, through a valve lag of tau = {float(p.tau) * 1e3:.3g} ms "
                f"(|1/(1 + j 2 pi f tau)| = {abs(1 / (1 + 2j * np.pi * 4 * float(p.tau))):.2f} at 4 Hz, "
                f"{abs(1 / (1 + 2j * np.pi * 8 * float(p.tau))):.2f} at 8 Hz, the band Wk weights most). "
                "Otherwise the oil column is a spring of alpha A^2 = "
                f"{float(p.alpha * p.A**2) / 1e6:.3g} MN/m "
                f"in parallel with the {float(p.ks_lin) / 1e3:.3g} kN/m suspension spring.\n"
            )
    summary = "\nActive entries against passive, " + "; ".join(best) + "."
    if fsky:
        (t0, a0), (t1, a1) = fsky["fbl_fast"], fsky["fbl_sky"]
        summary += (
            f" On the bump `fbl_sky` against `fbl_fast`: time off the ground {t0:.3g} s → {t1:.2g} s, "
            f"a_w {a0:.3g}x → {a1:.2g}x passive's."
        )
    return "\n".join(lines) + "\n" + summary + "\n" + budget


if __name__ == "__main__":
    print(markdown())
