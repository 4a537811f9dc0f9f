"""The summary of a sweep table (`run.assemble`): per controller, failure and requirement
counts, the worst case, mean and percentiles of each metric, and with a passive controller in
the sweep, every controller's ratios to it scenario by scenario. Written to
`summary.json` by `avss_jax.cli.sweep`.
"""

from __future__ import annotations

import math

import numpy as np

from ...sim.metrics import passive_ratio
from ...sim.simulator import STATUS_NAMES
from .plan import SweepPlan

PERCENTILES = (5, 50, 95, 99)
# Metrics summarised (worst = largest; "meets_*" are counted instead).
SUMMARY_METRICS = (
    "J",
    "rise_time_s",
    "overshoot_pct",
    "steady_state_error_pct",
    "control_peak_pct",
    "body_acc_rms",
    "body_acc_peak",
    "travel_max",
    "tyre_deflection_rms",
    "tyre_load_ratio_peak",
    "body_acc_wk_rms",
    "tyre_load_rms_ratio",
    "time_off_ground_s",
    "travel_rms",
    "settle_dev",
)
# With a passive controller in the sweep, each controller's ratio to it, per scenario.
RATIO_METRICS = (
    "body_acc_wk_rms",
    "body_acc_rms",
    "tyre_load_rms_ratio",
    "tyre_load_ratio_peak",
    "travel_rms",
)


def summarize(plan: SweepPlan, cols: dict[str, np.ndarray]) -> dict:
    """Per controller: scenario and failure counts (by status), requirement pass counts, and for
    each metric of `SUMMARY_METRICS` over the runs with status `ok`: the worst case (largest
    value, with its scenario and swept values), mean and percentiles `PERCENTILES` of the finite
    values. NaN means "not measured" (a step outside the horizon) and is left out (`n` counts the
    measured runs); an infinite value (a rise time that never reached 90 %) counts in
    `n_infinite` and ranks as the worst (`worst` is then null, as in `metrics.json`)."""
    out = {
        "n_scenarios": plan.n_scenarios,
        "keys": list(plan.keys),
        "mode": plan.spec.mode,
        "spec_hash": plan.spec_hash,
        "controllers": {},
    }
    for name in plan.controllers:
        sel = cols["controller"] == name
        status = cols["status"][sel]
        ok = status == "ok"
        d = {
            "n": int(sel.sum()),
            "n_failed": int((~ok).sum()),
            "failures": {s: int((status == s).sum()) for s in STATUS_NAMES.values() if s != "ok"},
            "n_meets_requirements": int(cols["meets_requirements"][sel].sum()),
            "n_meets_rise": int(cols["meets_rise"][sel].sum()),
            "n_meets_overshoot": int(cols["meets_overshoot"][sel].sum()),
            "metrics": {},
        }
        scen = cols["scenario"][sel]
        for metric in SUMMARY_METRICS:
            if metric not in cols:
                continue
            v = np.asarray(cols[metric][sel], dtype=float)[ok]
            s = scen[ok]
            fin = np.isfinite(v)
            measured = ~np.isnan(v)
            entry = {"n": int(measured.sum()), "n_infinite": int(np.isinf(v).sum())}
            if measured.any():
                iw = int(np.argmax(np.where(measured, v, -np.inf)))
                i = int(s[iw])
                entry["worst"] = _num(v[iw])
                entry["worst_scenario"] = i
                entry["worst_at"] = {k: float(plan.values[i, j]) for j, k in enumerate(plan.keys)}
            if fin.any():
                entry["mean"] = float(np.mean(v[fin]))
                for p in PERCENTILES:
                    entry[f"p{p}"] = float(np.percentile(v[fin], p))
            d["metrics"][metric] = entry
        out["controllers"][name] = d
    passive = [c["name"] for c in plan.cfg["controllers"] if c["kind"] == "passive"]
    if passive:
        out["ratio_to_passive"] = passive_ratio_summary(plan, cols, passive[0])
    return out


def passive_ratio_summary(plan: SweepPlan, cols: dict[str, np.ndarray], passive: str) -> dict:
    """Per controller and metric of `RATIO_METRICS`, the statistics of its ratio to the passive
    controller's value on the same scenario, over the scenarios where both runs have status `ok`
    and finite, positive values: `n`, `median`, `min`, `max` (with its swept values) and
    `n_below_1` (the scenarios where the controller beats passive). Below 1 is better for every
    one of them.

    Each ratio is `metrics.passive_ratio`, the rule of `metrics.ratios_to_passive`; this is a
    summary over the sweep's scenarios of those per-scenario ratios, not the ratios themselves,
    hence its own name."""
    out = {"reference": passive}
    ref = cols["controller"] == passive
    ref_ok = cols["status"][ref] == "ok"
    for name in plan.controllers:
        sel = cols["controller"] == name
        ok = ref_ok & (cols["status"][sel] == "ok")
        d = {}
        for metric in RATIO_METRICS:
            if metric not in cols:
                continue
            a = np.asarray(cols[metric][sel], dtype=float)
            b = np.asarray(cols[metric][ref], dtype=float)
            good = ok & np.isfinite(a) & np.isfinite(b) & (b > 0)
            r = passive_ratio(a[good], b[good], np)
            entry = {"n": int(good.sum())}
            if r.size:
                i = int(cols["scenario"][sel][good][np.argmax(r)])
                entry.update(
                    median=float(np.median(r)),
                    min=float(r.min()),
                    max=float(r.max()),
                    max_at={k: float(plan.values[i, j]) for j, k in enumerate(plan.keys)},
                    n_below_1=int((r < 1).sum()),
                )
            d[metric] = entry
        out[name] = d
    return out


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def status_counts(out_host: dict) -> dict[str, int]:
    """Failing runs in one chunk's host results, per controller (for progress lines)."""
    return {n: int(np.sum(np.asarray(ms["status"]) != 0)) for n, ms in out_host.items()}
