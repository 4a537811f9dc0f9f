"""`avss bound CONFIG --out DIR`: the best that any controller of this actuator could do on the
config's scenario (`avss_jax.studies.bound`): the open-loop optimal input with full knowledge of
the road, found by L-BFGS through the differentiable simulator, scored on the exact plant.

Edge code: runs every `[[controllers]]` entry of the config on the exact plant (the `passive`
car among them, where present), starts the descent from the recorded input of `--start` (a
controller's name; default the zero input), and writes `bound.json` (the bound, each
controller's value and their ratios to the passive car), `history.csv`, `input.npz` (t, u) and
`figures/` (`loss.png`, `bound.png`) atomically.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time

import numpy as np

from ..model.plant import outputs
from ..model.schema import esc
from ..sim.experiment import evaluate_jit
from ..studies.bound import BoundSettings, Scenario, replay, solve
from .common import AtomicDir, UserError, add_config_args, metrics_to_json, read_config

KEYS = ("body_acc_wk_rms", "tyre_load_rms_ratio", "travel_max", "J", "time_off_ground_s", "control_rms")


def _finite(v):
    """`v` with every non-finite float replaced by None (JSON has no inf): an infeasible start."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _plateau(history) -> float | None:
    ex = [r["exact"] for r in history]
    if len(ex) < 11 or not (math.isfinite(ex[-11]) and math.isfinite(min(ex[-11:]))):
        return None
    return (ex[-11] - min(ex[-11:])) / ex[-11]


def add_parser(subparsers):
    p = subparsers.add_parser("bound", help="the optimal-control bound of any controller on a scenario")
    add_config_args(p, "TOML config file (its scenario and the controllers to compare)", "results/bound")
    p.add_argument(
        "--objective", choices=("comfort", "J"), default="comfort", help="a_w (default) or J of eq (17)"
    )
    p.add_argument(
        "--start",
        default=None,
        help="controller whose recorded input starts the descent, or 'best' (the active controller "
        "with the lowest objective); default the zero input",
    )
    p.add_argument("--iterations", type=int, default=200, help="L-BFGS iterations (default 200)")
    p.add_argument("--no-contact", action="store_true", help="let the tyre leave the road")
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress on stderr")


def run(args) -> int:
    if args.iterations < 0:
        raise UserError(f"--iterations: must be >= 0, got {args.iterations}")
    # matplotlib loads only when the command runs, not at the parser's start-up
    from .plotting import bound_figure, bound_loss_figure

    cfg, scen = read_config(args.config, args.set, scenario=True)
    if args.start not in (None, "best") and args.start not in scen.controllers:
        raise UserError(f"--start: no controller named {esc(args.start)} in {esc(args.config)}")
    if (
        args.start not in (None, "best")
        and scen.controllers[args.start].acting_on(scen.plant) is not scen.plant
    ):
        raise UserError(f"--start: {esc(args.start)} runs another plant (the actuator bypassed)")
    key = "body_acc_wk_rms" if args.objective == "comfort" else "J"
    runs, metrics = {}, {}
    for name, c in scen.controllers.items():
        sol, m = evaluate_jit(scen.plant, scen.road, c, scen.reference, scen.sim, scen.metrics)
        runs[name], metrics[name] = sol, {k: np.asarray(v) for k, v in m.items()}
    # the controllers of this actuator (not the passive car's bypassed one) that ran to the end
    active = {
        n: float(m[key])
        for n, m in metrics.items()
        if scen.controllers[n].acting_on(scen.plant) is scen.plant and int(m["status"]) == 0
    }
    best = min(active, key=active.get) if active else None
    if args.start == "best":
        if best is None:
            raise UserError("--start best: no controller of this actuator runs this scenario to the end")
        args.start = best
    settings = BoundSettings(
        objective=args.objective, iterations=args.iterations, w_contact=0.0 if args.no_contact else 10.0
    )
    problem = Scenario(scen.plant, scen.road, scen.reference, scen.sim, scen.metrics)
    u0 = None if args.start is None else np.asarray(runs[args.start].u)
    t0 = time.perf_counter()

    def progress(row):
        if not args.quiet and (row["iteration"] % 10 == 0 or row["iteration"] == settings.iterations):
            print(
                f"[avss bound] it {row['iteration']:4d}  loss {row['loss']:.5g}  exact {row['exact']:.5g}  "
                f"({time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

    print(
        f"[avss bound] {args.objective}: {scen.sim.n_steps} inputs, {args.iterations} L-BFGS iterations from "
        f"{'the zero input' if args.start is None else args.start + chr(39) + 's input'}",
        file=sys.stderr,
        flush=True,
    )
    res = solve(problem, u0, settings, callback=progress)
    passive = metrics.get("passive")

    def entry(m):
        e = {k: float(m[k]) for k in KEYS if k in m}
        e["status"] = metrics_to_json({"status": m["status"]})["status"]
        if passive is not None:
            e["ratio_to_passive"] = {
                k: float(m[k]) / float(passive[k])
                for k in ("body_acc_wk_rms", "tyre_load_rms_ratio", "travel_max")
            }
        return e

    controllers = {n: entry(m) for n, m in metrics.items()}
    active = {
        n: v[key] for n, v in controllers.items() if n != "passive" and controllers[n]["status"] == "ok"
    }
    best = min(active, key=active.get) if active else None
    out = {
        "objective": args.objective,
        "bound": {**entry(res.metrics), "value": res.value, "iteration": res.best_iteration},
        "start": {"controller": args.start, "value": res.start_value},
        "best_controller": best,
        "controllers": controllers,
        "below_every_controller": bool(all(res.value <= v for v in active.values())),
        "iterations": args.iterations,
        # the plateau: relative decrease of the exact value over the last 10 iterations
        "last10_rel_change": _plateau(res.history),
    }
    with AtomicDir(args.out) as tmp:
        with open(os.path.join(tmp, "bound.json"), "w") as f:
            json.dump(_finite(out), f, indent=2, allow_nan=False)
        with open(os.path.join(tmp, "history.csv"), "w", newline="") as f:
            w = csv.writer(f)
            keys = list(res.history[0])
            w.writerow(keys)
            w.writerows([[r[k] for k in keys] for r in res.history])
        t = np.asarray(runs[next(iter(runs))].t)
        np.savez(os.path.join(tmp, "input.npz"), t=t, u=res.u)
        fig = os.path.join(tmp, "figures")
        os.makedirs(fig)
        bound_loss_figure(res.history, os.path.join(fig, "loss.png"), res.best_iteration, key)
        shown = {"bound": (replay(res.u, problem), scen.plant)}
        for n in ([best] if best else []) + (["passive"] if passive is not None else []):
            shown[n] = (runs[n], scen.controllers[n].acting_on(scen.plant))
        acc = {n: np.asarray(outputs(s.x, s.w, p)["body_acc"]) for n, (s, p) in shown.items()}
        us = {n: np.asarray(s.u) for n, (s, _) in shown.items() if n != "passive"}
        bound_figure(t, acc, us, float(scen.plant.u_max), os.path.join(fig, "bound.png"))
    ratio = "" if passive is None else f" ({res.value / float(passive[key]):.3g}x passive)"
    print(
        f"[avss bound] bound {key} {res.value:.4g}{ratio}, iteration {res.best_iteration}; best controller "
        f"{best}: {'n/a' if best is None else f'{active[best]:.4g}'}"
    )
    print(f"[avss bound] wrote {esc(args.out)}/ (bound.json, history.csv, input.npz, figures/)")
    return 0 if math.isfinite(res.value) else 1
