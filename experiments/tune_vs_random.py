"""Gradient tuning against random search with the same budget and the same validation.

    python -m experiments.tune_vs_random [CONFIG] [--seeds N] [--json OUT]

Runs `avss tune CONFIG` (default `configs/tune_fbl_2dof.toml`) in-process with its own set-up
(`avss_jax.cli.tune.prepare`), then draws, for each of `--seeds` seeds, as many parameter vectors
as the tuner validated iterates, uniformly in the box of parameter space that the tuner's path
spanned (its own neighbourhood), and validates each exactly as the tuner validates its iterates:
the exact plant with the hard guards, the nominal scenarios and the same perturbed members,
against the same targets. A search "finds" a result when some draw is feasible; its result is
the feasible draw of lowest mean J, as the tuner's selection rule picks.

**Returns** (`run`): a dict with the tuner's loss curve summary and selection, and per seed the
number of feasible draws and the best feasible mean J (None when none is feasible).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CONFIG = os.path.join(ROOT, "configs", "tune_fbl_2dof.toml")


def run(config: str = DEFAULT_CONFIG, seeds: int = 5, log=None) -> dict:
    import jax.numpy as jnp

    from avss_jax.cli.common import read_config
    from avss_jax.cli.tune import prepare
    from avss_jax.studies.tune import tune
    from avss_jax.studies.tune_validation import validate

    prep = prepare(*read_config(config, [], scenario=True))
    t, settings = prep["t"], prep["settings"]
    res = tune(
        prep["problem"],
        prep["theta0"],
        settings,
        prep["opt"],
        t["iterations"],
        validation=prep["validation"],
        patience=t["patience"],
    )
    losses = np.array([r["loss"] for r in res.history], dtype=float)
    thetas = np.stack([np.asarray(r["theta"], dtype=float) for r in res.history])
    lo, hi = thetas.min(axis=0), thetas.max(axis=0)
    budget = len(res.history)
    sel = res.validation or validate(prep["base"], jnp.asarray(res.theta), prep["validation"], settings)
    out = {
        "config": os.path.relpath(config, ROOT),
        "budget": budget,
        "tuner": {
            "loss_first": float(losses[0]),
            "loss_last5_mean": float(np.mean(losses[-5:])),
            "ratio": float(np.mean(losses[-5:]) / losses[0]),
            "n_feasible": int(sum(bool(r.get("val_feasible")) for r in res.history)),
            "selected_iteration": int(res.best_iteration),
            "feasible": bool(sel["feasible"]),
            "J_mean": float(sel["J_mean"]),
        },
        "random": [],
    }
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        draws = lo + (hi - lo) * rng.uniform(size=(budget, lo.shape[0]))
        vals = [validate(prep["base"], jnp.asarray(th), prep["validation"], settings) for th in draws]
        feas = [v["J_mean"] for v in vals if v["feasible"]]
        out["random"].append(
            {"seed": seed, "n_feasible": len(feas), "best_J_mean": min(feas) if feas else None}
        )
        if log is not None:
            log(f"random search seed {seed}: {len(feas)} of {budget} feasible")
    return out


def markdown(r: dict) -> str:
    """The `tunerandom` block of docs/reproducing.md#tuning: the tuner's row, then one row per
    random-search seed."""
    tu = r["tuner"]
    lines = [
        f"`{r['config']}`; budget {r['budget']} validated iterates each.",
        "",
        "| search | feasible iterates | result: validated mean J | loss: first, last-5 mean |",
        "|---|---|---|---|",
        f"| gradient (Adam) | {tu['n_feasible']} of {r['budget']} | "
        + (f"{tu['J_mean']:.4g}" if tu["feasible"] else "none feasible")
        + f" | {tu['loss_first']:.4g}, {tu['loss_last5_mean']:.4g} ({tu['ratio']:.2f}x) |",
    ]
    for s in r["random"]:
        best = "none feasible" if s["best_J_mean"] is None else f"{s['best_J_mean']:.4g}"
        lines.append(f"| random, seed {s['seed']} | {s['n_feasible']} of {r['budget']} | {best} | |")
    n_found = sum(s["best_J_mean"] is not None for s in r["random"])
    beat = sum(
        s["best_J_mean"] is not None and (not tu["feasible"] or s["best_J_mean"] < tu["J_mean"])
        for s in r["random"]
    )
    lines += [
        "",
        f"Random search found a feasible point in {n_found} of {len(r['random'])} seeds and beat the "
        f"tuner's selection in {beat}.",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=DEFAULT_CONFIG)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    r = run(a.config, a.seeds, log=lambda m: print(m, file=sys.stderr, flush=True))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)
    print(markdown(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
