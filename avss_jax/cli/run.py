"""`avss run CONFIG`: every controller of a config on its scenario (and its ensemble), with
Table 4, the metrics, the trajectories and the figures."""

from __future__ import annotations

import json
import os
import threading
from functools import partial

import jax
import numpy as np

from .. import _runtime
from ..model.schema import esc
from ..sim.ensemble import evaluate_members, members_metrics, perturb, spread
from ..sim.experiment import evaluate, evaluate_jit
from ..sim.metrics import ratios_to_passive, step_metrics
from .common import AtomicDir, add_config_args, metrics_to_json, read_config, to_jsonable, write_toml
from .figure_jobs import controller_figure_job, summary_figure_jobs
from .figure_workers import MIN_AXES, FigureWorkers
from .programs import for_this_process
from .report import table4_markdown


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("run", help="run a config's scenario for each of its controllers")
    add_config_args(p, "TOML config file", "results/run", "controllers.NAME.KEY for controllers")
    p.add_argument(
        "--ensemble",
        type=int,
        metavar="N",
        help="also run each controller under N perturbations of the plant and initial state "
        "(ensemble.rel, default 1e-9 relative) and report each metric's spread (= --set ensemble.n=N)",
    )


def run(args) -> int:
    sets = list(args.set) + ([f"ensemble.n={args.ensemble}"] if args.ensemble is not None else [])
    cfg, scen = read_config(args.config, sets, scenario=True)
    ens = cfg["ensemble"]
    members = perturb(scen.plant, ens["n"], ens["rel"], ens["seed"]) if ens["n"] > 0 else None
    programs, calls = _programs(scen, members)
    workers = None
    if _runtime.is_cli():  # the figures' matplotlib loads beside the JAX work
        if 3 + 2 * len(scen.controllers) >= MIN_AXES:
            workers = FigureWorkers(min(_runtime.cores(), 4))
        else:
            threading.Thread(target=_preload_plotting, daemon=True).start()
    try:
        return _run(args, cfg, scen, members, programs, workers, *calls)
    finally:
        if workers is not None:
            workers.close()
        if programs is not None:
            programs.close()


def _programs(scen, members):
    """`(programs, (evaluate, evaluate_members, step_metrics))`: through `cli.programs` (kept on
    disk, their entries read in background threads from now on) for the `avss` command with its
    cache on; else jitted in this process."""

    programs = for_this_process()
    if programs is None:  # one cached executable for step_metrics, not ~400 eager ops
        return None, (evaluate_jit, evaluate_members, jax.jit(step_metrics))
    for ctrl in scen.controllers.values():
        args = (scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
        programs.prefetch(evaluate, scen.plant, *args)
        if members is not None:
            programs.prefetch(members_metrics, *members, *args)
    calls = (partial(programs.call, f) for f in (evaluate, members_metrics, step_metrics))
    return programs, tuple(calls)


def _preload_plotting():
    try:
        from . import plotting  # noqa: F401
    except Exception:  # the import in `_run` reports it
        pass


def _run(args, cfg, scen, members, programs, workers, evaluate_jit, evaluate_members, step_metrics) -> int:
    ens = cfg["ensemble"]
    # The output folder is opened first, so that figure workers can draw each controller's
    # figure as soon as it has run (`cli.figure_workers`); a failure still leaves no folder.
    with AtomicDir(args.out) as tmp:
        fig_dir = os.path.join(tmp, "figures")
        os.makedirs(fig_dir)
        results, arrays = {}, {}  # metrics (JSON) and trajectories (NumPy) by controller
        for name, ctrl in scen.controllers.items():
            sol, m = evaluate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
            m = jax.device_get(m)  # one transfer, not one per metric
            mm = metrics_to_json(m)
            if members is not None:
                mem = evaluate_members(*members, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
                mem = jax.device_get(mem)
                mm["ensemble"] = dict(
                    spread(mem, bool(m["meets_requirements"])), rel=ens["rel"], seed=ens["seed"]
                )
            rise, over, sse = step_metrics(
                sol.t,
                sol.y,
                scen.reference,
                scen.sim.n_steps * scen.sim.Ts,
                scen.metrics.step_window,
                valid=np.arange(sol.t.shape[0]) < int(sol.k_fail),
            )
            mm["per_step"] = {
                "t": to_jsonable(scen.reference.times),
                "level": to_jsonable(scen.reference.levels),
                "rise_time_s": to_jsonable(rise),
                "overshoot_pct": to_jsonable(over),
                "steady_state_error_pct": to_jsonable(sse),
            }
            results[name] = mm
            if not arrays:  # shared by every controller
                arrays.update(t=np.asarray(sol.t), w=np.asarray(sol.w), y_ref=np.asarray(sol.y_ref))
            for k in ("x", "y", "u"):
                arrays[f"{name}.{k}"] = np.asarray(getattr(sol, k))
            if members is not None:  # the chaos figure: member 0's plant (its parameters only)
                plant0 = jax.tree.map(lambda a: a[0], members[0])
                sol0, _ = evaluate_jit(plant0, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
                dy = np.abs(np.asarray(sol0.y) - np.asarray(sol.y))
                arrays[f"{name}.dy_member0"] = dy
                mm["ensemble"]["travel_change_member0"] = float(np.max(dy))
            if workers is not None:
                job = controller_figure_job(fig_dir, arrays["t"], arrays["y_ref"], name, arrays[f"{name}.y"])
                workers.submit(job)
            print(
                f"[avss run] {name:>12s}: status={mm['status']:<18s} J={_fmt(mm['J'])} "
                f"rise={_fmt(mm['rise_time_s'])} s overshoot={_fmt(mm['overshoot_pct'])} % "
                f"peak|u|={_fmt(mm['control_peak_pct'])} %",
                flush=True,
            )
            if members is not None:
                e = mm["ensemble"]
                rng = lambda k: f"{_fmt(e[k]['min']).strip()}..{_fmt(e[k]['max']).strip()}"  # noqa: E731
                print(
                    f"[avss run] {'':>12s}  ensemble of {e['n']} (rel {e['rel']:g}): J {rng('J')}, "
                    f"rise {rng('rise_time_s')} s, overshoot {rng('overshoot_pct')} %, "
                    f"{e['n_meet']}/{e['n']} meet the requirements: {e['verdict']}",
                    flush=True,
                )
        passive = [c["name"] for c in cfg["controllers"] if c["kind"] == "passive"]
        if passive:  # comfort and road holding relative to the passive baseline
            base = results[passive[0]]
            for mm in results.values():
                ratio = ratios_to_passive({k: v for k, v in mm.items() if v is not None}, base)
                ratio = {k: to_jsonable(v) for k, v in ratio.items()}
                mm["ratio_to_passive"] = {"passive": passive[0], **ratio}
        write_toml(os.path.join(tmp, "config.toml"), cfg)
        np.savez(os.path.join(tmp, "trajectories.npz"), **arrays)
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump(results, f, indent=2)
        with open(os.path.join(tmp, "table4.md"), "w") as f:
            f.write(table4_markdown(results, cfg))
        figures = (
            fig_dir,
            arrays["t"],
            arrays["w"],
            arrays["y_ref"],
            {n: arrays[f"{n}.y"] for n in results},
            {n: arrays[f"{n}.u"] for n in results},
            float(scen.metrics.u_max),
            {n: arrays[f"{n}.dy_member0"] for n in results if f"{n}.dy_member0" in arrays},
            ens["rel"],
        )
        if workers is not None:  # the figures of all controllers; each one's is drawn already
            for job in summary_figure_jobs(*figures):
                workers.submit(job)
            workers.finish()
        else:
            from .plotting import write_run_figures  # matplotlib loads only to draw

            write_run_figures(*figures)
    if programs is not None:
        print(f"[avss run] {programs.describe()}")
    files = "config.toml, trajectories.npz, metrics.json, table4.md, figures/"
    print(f"[avss run] wrote {esc(args.out)}/ ({files})")
    return 0


def _fmt(v):
    return "   n/a" if v is None else f"{v:.4g}"
