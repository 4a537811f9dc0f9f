"""`avss tune CONFIG --out DIR`: gradient-based retuning of an FBL controller's poles (a `preview`
controller is tuned for the ride instead: `avss_jax.cli.tune_comfort`).

Edge code: validates the `[tune]` section, runs `avss_jax.studies.tune.tune`, re-checks before and after
on the exact plant with hard guards, and writes `tuned.toml`, `history.csv`, `metrics.json` and
`figures/` atomically.

The `[tune]` section (every key optional):

    controller = "fbl"            # the [[controllers]] entry to tune (kind "fbl")
    factors = ["pair", "pair"]    # pole structure, avss_jax.model.poles ("real" / "pair")
    s_max = 0.0                   # speed bound |p| < s_max in rad/s (0: none)
    iterations = 100
    optimizer = "adam"            # adam, adamw, sgd, rmsprop, adabelief
    learning_rate = 0.1           # on log-speeds and angle parameters
    clip = 1.0                    # global-norm gradient clipping (0: off)
    aggregate = "mean"            # mean, softmax, cvar (over the scenarios)
    softmax_temperature = 0.05
    cvar_alpha = 0.25
    w_rise = 1.0 ...              # and the other TuneSettings fields
    [tune.scenarios]              # tuning grid V x a x ms (needs road.kind = "bump")
    V = [20.0, 30.0]
    a = [0.08, 0.11]
    ms = [290.0]
    [tune.holdout]                # held-out grid, evaluated before and after, never tuned on
    V = [25.0, 35.0]
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ConfigError
from ..controllers.fbl import lie_derivatives
from ..model.poles import PoleParam
from ..model.schema import construct, esc, keys_of, read
from ..nn.model_io_lie import model_paths, save_lie
from ..nn.nn_lie import fit_report
from ..studies.tune import make_optimizer, tune
from ..studies.tune_objective import Problem
from ..studies.tune_scenarios import jitter, make_scenarios
from ..studies.tune_settings import TuneConfig, TuneSettings
from ..studies.tune_validation import Validation, evaluate_set, trajectory, validate
from .common import AtomicDir, add_config_args, metrics_to_json, read_config, tuned_config, write_toml
from .tune_comfort import run_comfort


def resolve_tune(cfg: dict) -> dict:
    """Validate `cfg["tune"]` strictly and fill in defaults: the keys of `TuneConfig` and of
    `TuneSettings` (one table). Raises `ConfigError` naming `tune.<key>`."""

    raw = cfg.get("tune", {})
    if not isinstance(raw, dict):
        raise ConfigError("tune: expected a table")
    known = {**keys_of(TuneConfig), **keys_of(TuneSettings)}
    for k in raw:
        if k not in known:
            raise ConfigError(f"tune.{k}: unknown key (known: {', '.join(sorted(known))})")
    parts = [(cls, {k: v for k, v in raw.items() if k in keys_of(cls)}) for cls in (TuneConfig, TuneSettings)]
    t = {}
    for cls, given in parts:
        values = read(cls, given, "tune")
        construct(cls, "tune", **copy.deepcopy(values))  # its __check_init__ validates
        t.update(values)
    fbls = [c for c in cfg["controllers"] if c["kind"] in TUNABLE]
    if "controller" not in t:
        if len(fbls) != 1:
            raise ConfigError(f"tune.controller: name the controller to tune (kind {', '.join(TUNABLE)})")
        t["controller"] = fbls[0]["name"]
    if t["controller"] not in [c["name"] for c in fbls]:
        raise ConfigError(
            f"tune.controller: no controller named {t['controller']!r} of kind {', '.join(TUNABLE)}"
        )
    kind = next(c for c in fbls if c["name"] == t["controller"])
    if kind["kind"] == "preview":
        return _resolve_comfort(cfg, raw, t)
    if t["train"] and kind["kind"] != "nnfbl_2dof":
        raise ConfigError(
            f"tune.train: trains the Lie networks of an nnfbl_2dof controller; "
            f"{t['controller']!r} is {kind['kind']}"
        )
    if t["train"] and t["gradient"] != "reverse":
        raise ConfigError(
            "tune.gradient: training network weights needs 'reverse' (one tangent per weight forward)"
        )
    missing = sorted(set(t["train"]) - set(kind.get("networks", ())))
    if missing:
        raise ConfigError(
            f"tune.train: {missing} not in controllers.{t['controller']}.networks (the model's own terms)"
        )
    if t["sky"] and kind["kind"] not in ("fbl_sky", "fbl_2dof", "nnfbl_2dof"):
        raise ConfigError(f"tune.sky: tunes a fbl_sky controller's sky gain; {t['controller']!r} is fbl")
    if t["sky"] and not kind["sky"] > 0:
        raise ConfigError(
            f"tune.sky: the starting sky gain must be > 0 (log-parameterised), got {kind['sky']}"
        )
    uses_road = any(k in g for g in (t["scenarios"], t["holdout"]) for k in ("V", "a"))
    if uses_road and cfg["road"]["kind"] != "bump":
        raise ConfigError("tune.scenarios: V and a need road.kind = 'bump'")
    return t


TUNABLE = ("fbl", "fbl_sky", "fbl_2dof", "nnfbl_2dof", "preview")
# `[tune]` keys of the pole tuner that a `preview` controller's tuning does not read
_POLE_KEYS = (
    "factors",
    "s_max",
    "prefilter",
    "sky",
    "train",
    "net_step",
    "jitter_t_start",
    "jitter_V",
    "holdout",
)


def _resolve_comfort(cfg: dict, raw: dict, t: dict) -> dict:
    """The checks of `resolve_tune` for a `preview` controller (`avss_jax.studies.comfort_tune`)."""
    for k in _POLE_KEYS:
        if k in raw:
            raise ConfigError(f"tune.{k}: does not apply to a preview controller (tuned for the ride)")
    if cfg["road"]["kind"] != "iso8608":
        raise ConfigError("road.kind: tuning a preview controller needs random roads ('iso8608')")
    if any(k in t["scenarios"] for k in ("a", "ms")):
        raise ConfigError("tune.scenarios: a preview controller is tuned over road speeds V only")
    if t["validate_members"] < 1:
        raise ConfigError("tune.validate_members: a preview controller's selection needs >= 1 road")
    if t["gradient"] == "forward" and "gradient" not in raw:
        t["gradient"] = "reverse"  # one tangent per gain forward: reverse is the default here
    return t


def add_parser(subparsers):
    p = subparsers.add_parser(
        "tune", help="retune an FBL controller's poles (or a preview law's gains) by gradient descent"
    )
    add_config_args(p, "TOML config file with a [tune] section", "results/tune")
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress on stderr")


def _summary(m: dict, rows: list[dict]) -> dict:
    per = []
    for i, row in enumerate(rows):
        mi = metrics_to_json({k: np.asarray(v)[i] for k, v in m.items()})
        per.append({**row, **mi})
    Js = np.asarray(m["J"], dtype=float)
    ok = np.asarray(m["status"]) == 0
    worst = int(np.argmax(np.where(np.isfinite(Js), Js, np.inf)))
    return {
        "J_mean": float(np.mean(Js)),
        "J_worst": float(Js[worst]),
        "worst_scenario": rows[worst],
        "rise_time_s_worst": _finite_max(m["rise_time_s"]),
        "overshoot_pct_worst": _finite_max(m["overshoot_pct"]),
        "all_ok": bool(np.all(ok)),
        "all_meet_requirements": bool(np.all(np.asarray(m["meets_requirements"]))),
        "scenarios": per,
    }


def _finite_max(a):
    a = np.asarray(a, dtype=float)
    v = float(np.nanmax(a)) if not np.all(np.isnan(a)) else math.nan
    return v if math.isfinite(v) else None


def prepare(cfg: dict, scen) -> dict:
    """Everything `avss tune` builds from a resolved config before it runs: the `[tune]` keys
    (`t`), the `PoleParam`, the `TuneSettings`, the tuning grid (`plants`, `roads`, `rows`), the
    jittered `problem` and the unjittered `base`, the `validation` and `hold`-out sets, `theta0`
    and the optimiser (shared with `experiments.tune_vs_random` and the tests)."""

    t = resolve_tune(cfg)
    ctrl = scen.controllers[t["controller"]]
    param = PoleParam(tuple(t["factors"]), s_max=t["s_max"] or None, Ts=scen.sim.Ts)
    settings = TuneSettings(**{k: t[k] for k in keys_of(TuneSettings)})
    plants, roads, rows = make_scenarios(scen.plant, scen.road, **t["scenarios"])
    members = t["members"]
    jp, jr = jitter(plants, roads, members, t["jitter_t_start"], t["jitter_V"], t["seed"])
    problem = Problem(
        param, ctrl, jp, jr, scen.reference, scen.sim, scen.metrics, t["prefilter"], members, t["sky"]
    ).with_train(t["train"], t["net_step"])
    try:
        theta0 = problem.theta0()
    except ValueError as e:
        raise ConfigError(f"tune.factors: the starting poles do not fit: {e}") from None
    validation = None
    if t["validate_members"] > 0:
        validation = Validation.make(plants, roads, t["validate_members"], seed=t["seed"] + 1)
    hold = None
    if t["holdout"]:
        hold = make_scenarios(scen.plant, scen.road, **t["holdout"])
    opt = make_optimizer(t["optimizer"], t["learning_rate"], t["clip"], t["schedule"], t["iterations"])
    base = Problem(
        param, ctrl, plants, roads, scen.reference, scen.sim, scen.metrics, t["prefilter"], tune_sky=t["sky"]
    ).with_train(t["train"], t["net_step"])
    return dict(
        t=t,
        param=param,
        settings=settings,
        plants=plants,
        roads=roads,
        rows=rows,
        problem=problem,
        base=base,
        theta0=theta0,
        validation=validation,
        hold=hold,
        opt=opt,
    )


def run(args) -> int:
    # matplotlib loads only when the command runs, not at the parser's start-up
    from .plotting import control_figure, loss_figure, travel_figure

    cfg, scen = read_config(args.config, args.set, scenario=True)
    t = resolve_tune(cfg)
    if next(c for c in cfg["controllers"] if c["name"] == t["controller"])["kind"] == "preview":
        return run_comfort(args, cfg, scen, t)
    prep = prepare(cfg, scen)
    t, param, settings, rows = prep["t"], prep["param"], prep["settings"], prep["rows"]
    problem, theta0, validation, hold, opt = (
        prep[k] for k in ("problem", "theta0", "validation", "hold", "opt")
    )
    members = t["members"]
    rise_t, over_t = (float(v) for v in settings.targets(scen.metrics))

    name = t["controller"]
    print(
        f"[avss tune] {name}: {len(rows)} tuning scenario(s) x {members} jittered member(s), "
        f"validated on {t['validate_members']} perturbed member(s) each against rise <= {rise_t:g} s "
        f"and overshoot <= {over_t:g} %, {0 if hold is None else len(hold[2])} held out, "
        f"{t['iterations']} iterations ({t['optimizer']}, lr {t['learning_rate']} {t['schedule']}, "
        f"{t['aggregate']}, {t['gradient']} mode)",
        file=sys.stderr,
        flush=True,
    )
    t_start = time.perf_counter()

    def progress(row):
        if args.quiet:
            return
        re, im = param.poles(jnp.asarray(row["theta"][: param.n_params]))
        poles = ", ".join(f"{r:.3g}{'' if abs(i) < 1e-9 else f'{i:+.3g}j'}" for r, i in zip(re, im))
        pf = f"  prefilter {math.exp(row['theta'][param.n_params]):.3g}" if t["prefilter"] else ""
        pf += f"  sky {math.exp(row['theta'][problem.n_scalars - 1]):.4g} s" if t["sky"] else ""
        if t["train"]:
            d = np.asarray(row["theta"][problem.n_scalars :])
            pf += f"  |dw| {problem.net_step * np.linalg.norm(d):.3g}"
        val = ""
        if "val_feasible" in row:
            val = (
                f"  exact: J {row['val_J_mean']:.4g} rise {row['val_rise_max']:.3g} s "
                f"over {row['val_overshoot_max']:.3g} %"
                + (f" settle {1e3 * row['val_settle_max']:.3g} mm" if "val_settle_max" in row else "")
                + f" {'ok' if row['val_feasible'] else '--'}"
            )
        print(
            f"[avss tune] it {row['iteration']:4d}  loss {row['loss']:.5g}{val}  "
            f"poles [{poles}]{pf}  ({time.perf_counter() - t_start:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    res = tune(
        problem,
        theta0,
        settings,
        opt,
        t["iterations"],
        callback=progress,
        validation=validation,
        patience=t["patience"],
    )
    base = prep["base"]

    def check(theta):
        c = base.controller_at(jnp.asarray(theta))
        out = {"poles": param.as_list(theta[: param.n_params]), "prefilter_pole": float(c.prefilter.pole)}
        if t["sky"]:
            out["sky"] = float(c.sky)
        out["tuning"] = _summary(evaluate_set(base, theta), rows)
        if validation is not None:
            out["validation"] = validate(base, theta, validation, settings)
        if hold is not None:
            m = evaluate_set(base, theta, hold[0], hold[1])
            out["holdout"] = _summary(m, hold[2])
        return out

    before, after = check(res.theta0), check(res.theta)
    if t["train"]:
        nets = {
            k: base.controller_at(jnp.asarray(th)).nets
            for k, th in (("before", res.theta0), ("after", res.theta))
        }
        states = np.asarray(trajectory(base, res.theta0).x)
        fits = {k: network_fit(n, base.controller.model, states) for k, n in nets.items()}
        after["networks"] = {
            "trained": list(t["train"]),
            "fit_on_identified_loop": fits,
            "model_file": "networks",
        }
    keys = {"poles": after["poles"], "prefilter_pole": after["prefilter_pole"]}
    if "sky" in after:
        keys["sky"] = after["sky"]
    if t["train"]:
        keys["model_file"] = "networks"  # beside tuned.toml (relative paths: the config's folder)
    tuned = tuned_config(cfg, name, keys)
    selection = {
        "iteration": res.best_iteration,
        "iterations_run": len(res.history) - 1,
        "stopped": res.stopped,
        "rule": (
            "validated: meets the targets on every validation member, then lowest mean J"
            + (" + w_comfort a_w + w_tyre tyre load RMS ratio" if settings.comfort_active else "")
            if validation is not None
            else "lowest objective"
        ),
        "targets": {"rise_time_s": rise_t, "overshoot_pct": over_t},
    }

    with AtomicDir(args.out) as tmp:
        write_toml(os.path.join(tmp, "tuned.toml"), tuned)
        _write_history(os.path.join(tmp, "history.csv"), res.history, param, problem.n_scalars, sky=t["sky"])
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump({"before": before, "after": after, "selection": selection}, f, indent=2)
        if t["train"]:
            src = next(c for c in cfg["controllers"] if c["name"] == name)["model_file"]
            with open(model_paths(src)[1]) as f:  # the identified networks' sidecar, read at the build
                src_sha = json.load(f)["model_sha256"]
            info = {"tuned_by": "avss tune", "train": list(t["train"]), "tuned_from_model_sha256": src_sha}
            save_lie(os.path.join(tmp, "networks"), nets["after"], config=info)
        fig_dir = os.path.join(tmp, "figures")
        os.makedirs(fig_dir)
        loss_figure(res.history, os.path.join(fig_dir, "loss.png"), res.best_iteration)
        sols = {"before": trajectory(base, res.theta0), "after": trajectory(base, res.theta)}
        tt = np.asarray(sols["before"].t)
        travel_figure(
            tt,
            np.asarray(sols["before"].y_ref),
            {k: np.asarray(s.y) for k, s in sols.items()},
            os.path.join(fig_dir, "travel_before_after.png"),
            title=f"Travel, {name} before/after tuning (V={rows[0]['V']:g} m/s, a={rows[0]['a']:g} m)",
        )
        control_figure(
            tt,
            {k: np.asarray(s.u) for k, s in sols.items()},
            float(problem.controller.u_max),
            os.path.join(fig_dir, "control_before_after.png"),
            title=f"Control input, {name} before/after tuning",
        )
    for label, d in (("before", before), ("after", after)):
        line = (
            f"[avss tune] {label:>6s}: poles {_poles_text(d['poles'])} prefilter {d['prefilter_pole']:.4g}  "
            + (f"sky {d['sky']:.4g} s  " if "sky" in d else "")
            + f"tuning J worst {d['tuning']['J_worst']:.4g} "
            f"rise worst {_fmt(d['tuning']['rise_time_s_worst'])} s "
            f"overshoot worst {_fmt(d['tuning']['overshoot_pct_worst'])} %"
        )
        if "validation" in d:
            v = d["validation"]
            line += f"  validation: {v['n_meet']}/{v['n']} meet the requirements"
        if "holdout" in d:
            line += f"  holdout J worst {d['holdout']['J_worst']:.4g}"
        print(line)
    print(
        f"[avss tune] selected iteration {res.best_iteration} of {len(res.history) - 1} "
        f"({selection['rule']}; stopped: {res.stopped})"
    )
    print(f"[avss tune] wrote {esc(args.out)}/ (tuned.toml, history.csv, metrics.json, figures/)")
    return 0


def network_fit(nets, model, states) -> dict:
    """`nn_lie.fit_report` of the Lie networks against the design model's exact `Lf^4 h` and
    `Lg Lf^3 h` (`fbl.lie_derivatives`) on `states` (n, 6)."""
    X = jnp.asarray(states)
    L, G = jax.vmap(lambda x: lie_derivatives(x, model))(X)
    return {k: float(v) for k, v in fit_report(nets, X, L[:, 4], G).items()}


def _fmt(v):
    return "n/a" if v is None else f"{v:.4g}"


def _poles_text(poles) -> str:
    return (
        "["
        + ", ".join(f"{p:.4g}" if not isinstance(p, list) else f"{p[0]:.4g}{p[1]:+.4g}j" for p in poles)
        + "]"
    )


def _write_history(path, history, param, n_scalars, sky=False):
    """`history.csv`: a row per iteration with the poles, prefilter pole and sky gain (trained
    network weights are not written here: the selected ones are in `networks/`)."""
    keys = [k for k in history[0] if k != "theta"]
    n = param.n_poles
    n_extra = n_scalars - param.n_params
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        extra = (["prefilter_pole"] if n_extra > int(sky) else []) + (["sky"] if sky else [])
        w.writerow(keys + [f"pole{i}_re" for i in range(n)] + [f"pole{i}_im" for i in range(n)] + extra)
        for row in history:
            re, im = param.poles(jnp.asarray(row["theta"][: param.n_params]))
            pf = [math.exp(v) for v in row["theta"][param.n_params : n_scalars]] if n_extra else []
            w.writerow([row[k] for k in keys] + [float(v) for v in re] + [float(v) for v in im] + pf)
