"""The paper's Table 4 layout, with the paper's printed values next to ours (edge code)."""

from __future__ import annotations

# Table 4 of the paper as printed. Its "FBL" column is the NNFBL controller (Section 4).
PAPER_TABLE4 = {
    "overshoot_pct": ("Overshoot [%]", "<= 5", {"NNFBL": 0.0, "PID": 0.0}),
    "rise_time_s": ("Rise time [s]", "<= 0.1", {"NNFBL": 0.015, "PID": 0.033}),
    "steady_state_error_pct": ("Steady state error [%]", "0", {"NNFBL": 0.0, "PID": 0.0}),
    "control_peak_pct": ("Control input [% of max]", "<= 100", {"NNFBL": 0.017, "PID": 0.149}),
    "J": ("Performance index J", "min", {"NNFBL": 0.020, "PID": 0.432}),
}
# Rows of ours that the paper does not report.
EXTRA_ROWS = {
    "settle_dev": ("Settling: max abs(y - r) 1 s after the bump to the next step [m]", "<= 0.001"),
}


def _cell(v):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.4g}"


def _range(m: dict, key: str) -> str:
    """` [min, max]` of the metric over the run's ensemble (`avss_jax.sim.ensemble.spread`), if any."""
    e = (m.get("ensemble") or {}).get(key)
    return "" if e is None else f" [{_cell(e['min'])}, {_cell(e['max'])}]"


def _ensemble_note(ens) -> list[str]:
    e = next((e for e in ens if e), None)
    if e is None:
        return []
    return [
        f"[min, max]: over an ensemble of {e['n']} runs with the plant parameters and the initial "
        f"state perturbed by {e['rel']:g} relative (seed {e['seed']}); 'met' = the nominal run and "
        "every member meet rise and overshoot, 'fragile' = some do, 'not met' = none does."
    ]


def table4_markdown(metrics: dict[str, dict], cfg: dict) -> str:
    """Markdown: one row per Table 4 metric; paper columns, then one column per controller."""
    names = list(metrics)
    head = ["Metric", "Specified", "paper NNFBL", "paper PID", *names]
    lines = [
        "# Table 4: controller performance (paper values as printed, ours measured)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for key, (label, spec, paper) in PAPER_TABLE4.items():
        row = [label, spec, _cell(paper["NNFBL"]), _cell(paper["PID"])]
        row += [
            _cell(metrics[n].get(key))
            + (" (partial)" if key == "J" and metrics[n].get("J_partial") else "")
            + _range(metrics[n], key)
            for n in names
        ]
        lines.append("| " + " | ".join(row) + " |")
    for key, (label, spec) in EXTRA_ROWS.items():
        row = [label, spec, "", ""] + [_cell(metrics[n].get(key)) + _range(metrics[n], key) for n in names]
        lines.append("| " + " | ".join(row) + " |")
    for key, label in (("meets_requirements", "Meets rise & overshoot"), ("status", "Status")):
        row = [label, "", "", ""] + [
            str(_cell(metrics[n].get(key)) if key != "status" else metrics[n]["status"]) for n in names
        ]
        lines.append("| " + " | ".join(row) + " |")
    ens = [metrics[n].get("ensemble") for n in names]
    if any(ens):
        row = ["Ensemble: members meeting", "", "", ""]
        row += [f"{e['n_meet']}/{e['n']}: {e['verdict']}" if e else "" for e in ens]
        lines.append("| " + " | ".join(row) + " |")
    kinds = ", ".join(f"{c['name']} = {c['kind']}" for c in cfg["controllers"])
    lines += [
        "",
        f"Controllers: {kinds}. Road: {cfg['road']['kind']}. Reference steps at "
        f"{cfg['reference']['times']} s to {cfg['reference']['levels']} m.",
        "The paper's control input is a percentage of the 10 V maximum; ours is peak |u| as a "
        f"percentage of u_max = {cfg['metrics'].get('u_max') or cfg['plant']['u_max']:g}.",
        *_ensemble_note(ens),
        "A failed run (status not ok) is measured only up to its failure: its J is marked "
        "(partial), and a step after the failure is n/a.",
        "",
    ]
    return "\n".join(lines)
