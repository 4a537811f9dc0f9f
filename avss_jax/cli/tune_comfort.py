"""`avss tune CONFIG --out DIR` for a `preview` controller: its gains tuned for the ride.

Edge code: builds the tuning and validation roads (ISO 8608, `members` and `validate_members`
phases from `tune.seed`, at each speed of `tune.scenarios.V`), optionally starts from the fit
to the bound's inputs (`tune.start = "bound"`), runs `avss_jax.studies.comfort_tune.tune` and
writes `tuned.toml`, `history.csv`, `metrics.json` and `figures/` atomically.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..config import build_road
from ..model.schema import esc, keys_of
from ..studies import bound as bound_study
from ..studies import comfort_tune
from ..studies.tune import make_optimizer
from ..studies.tune_scenarios import _stack
from ..studies.tune_settings import TuneSettings
from .common import AtomicDir, tuned_config, write_toml

VALIDATION_SEED_OFFSET = 1000  # validation phases: seeds `seed + 1000 + j`, never tuned on


def _roads(road_cfg: dict, seeds, speeds):
    """The ISO 8608 roads of the config's class at every speed, one per seed, batched."""
    roads = [build_road({**road_cfg, "seed": int(s), "V": float(v)}) for v in speeds for s in seeds]
    return _stack(roads), [{"V": float(v), "seed": int(s)} for v in speeds for s in seeds]


def run_comfort(args, cfg: dict, scen, t: dict) -> int:
    # matplotlib loads only when the command runs, not at the parser's start-up
    from .plotting import comfort_tune_figure

    settings = TuneSettings(**{k: t[k] for k in keys_of(TuneSettings)})
    name = t["controller"]
    ctrl = scen.controllers[name]
    speeds = t["scenarios"].get("V") or [cfg["road"]["V"]]
    seed = t["seed"]
    roads, rows = _roads(cfg["road"], range(seed, seed + t["members"]), speeds)
    first = seed + VALIDATION_SEED_OFFSET
    val_roads, val_rows = _roads(cfg["road"], range(first, first + t["validate_members"]), speeds)
    t0 = time.perf_counter()
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    start = {"kind": t["start"]}
    if t["start"] == "bound":
        road0 = jax.tree.map(lambda a: a[0], roads)
        problem = bound_study.Scenario(scen.plant, road0, scen.reference, scen.sim, scen.metrics)
        log(
            f"[avss tune] {name}: the bound on tuning road 0 ({t['bound_iterations']} L-BFGS iterations), "
            "then the law fitted to its inputs"
        )
        res = bound_study.solve(problem, settings=bound_study.BoundSettings(iterations=t["bound_iterations"]))
        sol = bound_study.replay(jnp.asarray(res.u), problem)
        ctrl = comfort_tune.imitate(ctrl, [(sol.t, sol.x, sol.u, road0)], scen.plant.u_max)
        start.update(bound_a_w=res.value, bound_iteration=res.best_iteration)
        log(f"[avss tune] bound a_w {res.value:.4g} m/s^2 ({time.perf_counter() - t0:.0f} s)")
    problem = comfort_tune.ComfortProblem.make(
        ctrl, scen.plant, roads, val_roads, scen.reference, scen.sim, scen.metrics
    )
    opt = make_optimizer(t["optimizer"], t["learning_rate"], t["clip"], t["schedule"], t["iterations"])
    log(
        f"[avss tune] {name}: {len(rows)} tuning road(s), {len(val_rows)} validation road(s) (class "
        f"{cfg['road']['road_class']}, V {', '.join(f'{v:g}' for v in speeds)} m/s), {t['iterations']} "
        f"iterations ({t['optimizer']}, lr {t['learning_rate']} {t['schedule']}, {t['gradient']} mode)"
    )

    def progress(row):
        log(
            f"[avss tune] it {row['iteration']:4d}  loss {row['loss']:.5g}  "
            f"a_w/passive {row['aw_ratio']:.4g} tyre/passive {row['tyre_ratio']:.4g}  "
            f"exact: a_w/passive {row['val_aw_ratio_mean']:.4g} "
            f"tyre worst {row['val_tyre_ratio_max']:.4g} {'ok' if row['val_feasible'] else '--'}  "
            f"({time.perf_counter() - t0:.0f} s)"
        )

    res = comfort_tune.tune(problem, settings, opt, t["iterations"], progress, t["patience"])
    before = comfort_tune.validate(problem, res.theta0, settings)
    after = res.validation
    tuned_ctrl = problem.controller_at(jnp.asarray(res.theta))
    gains = {k: [float(v) for v in np.asarray(getattr(tuned_ctrl, k))] for k in ("gains", "taps")}
    tuned = tuned_config(cfg, name, gains)
    selection = {
        "iteration": res.best_iteration,
        "iterations_run": len(res.history) - 1,
        "stopped": res.stopped,
        "rule": (
            "every validation road ok"
            + (f" with tyre load <= {settings.tyre_target:g} x passive" if settings.tyre_target > 0 else "")
            + ", then lowest mean w_comfort a_w/passive + w_tyre tyre/passive"
        ),
    }
    out = {
        "before": before,
        "after": after,
        "start": start,
        "selection": selection,
        "roads": {"tuning": rows, "validation": val_rows},
    }
    with AtomicDir(args.out) as tmp:
        write_toml(os.path.join(tmp, "tuned.toml"), tuned)
        keys = ["iteration", "loss", "aw_ratio", "tyre_ratio", "p_travel"]
        keys += ["val_feasible", "val_score", "val_aw_ratio_mean", "val_tyre_ratio_max"]
        with open(os.path.join(tmp, "history.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(keys)
            for r in res.history:
                w.writerow([r[k] for k in keys])
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump(out, f, indent=2)
        fig_dir = os.path.join(tmp, "figures")
        os.makedirs(fig_dir)
        comfort_tune_figure(res.history, os.path.join(fig_dir, "loss.png"), res.best_iteration)
    for label, d in (("before", before), ("after", after)):
        print(
            f"[avss tune] {label:>6s}: validation a_w/passive mean {d['aw_ratio_mean']:.4g} worst "
            f"{d['aw_ratio_max']:.4g}, tyre/passive worst {d['tyre_ratio_max']:.4g}, travel use "
            f"{d['travel_use_max']:.3g} ({'feasible' if d['feasible'] else 'infeasible'}, {d['n']} roads)"
        )
    print(
        f"[avss tune] selected iteration {res.best_iteration} of {len(res.history) - 1} "
        f"({selection['rule']}; stopped: {res.stopped})"
    )
    print(f"[avss tune] wrote {esc(args.out)}/ (tuned.toml, history.csv, metrics.json, figures/)")
    return 0
