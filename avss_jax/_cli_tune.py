"""`avss tune CONFIG --out DIR`: gradient-based retuning of an FBL controller's poles (issue 6).

Edge code: validates the `[tune]` section, runs `avss_jax.tune.tune`, re-checks before and after
on the exact plant with hard guards, and writes `tuned.toml`, `history.csv`, `metrics.json` and
`figures/` atomically.

The `[tune]` section (every key optional):

    controller = "fbl"            # the [[controllers]] entry to tune (kind "fbl")
    factors = ["pair", "pair"]    # pole structure, avss_jax.poles ("real" / "pair")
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

import numpy as np

from .cli import AtomicDir, add_config_args, metrics_to_json, read_config, write_toml
from .config import ConfigError, _check_value, build

_SETTINGS_FLOATS = (
    "w_model",
    "model_pole",
    "w_speed",
    "s_min",
    "w_rise",
    "w_overshoot",
    "w_guard",
    "w_saturation",
    "w_travel",
    "w_comfort",
    "w_tyre",
    "beta",
    "kappa_rise",
    "kappa_overshoot",
    "kappa_guard",
    "softmax_temperature",
    "cvar_alpha",
    "eps_v",
    "rise_target",
    "overshoot_target",
)
_NONNEG = tuple(k for k in _SETTINGS_FLOATS if k.startswith("w_")) + (
    "model_pole",
    "s_min",
    "rise_target",
    "overshoot_target",
)
TUNE_SCHEMA = {
    "controller": (str, None),
    "factors": ("strs", ["pair", "pair"]),
    "s_max": (float, 0.0),
    "iterations": (int, 100),
    "optimizer": (str, "adam"),
    "learning_rate": (float, 0.1),
    "clip": (float, 1.0),
    "aggregate": (str, "mean"),
    "gradient": (str, "forward"),
    "segment": (int, 0),
    "schedule": (str, "cosine"),
    "patience": (int, 0),
    "prefilter": (bool, True),
    "sky": (bool, False),  # fbl_sky: tune its sky gain too (log-parameterised, from its value)
    "members": (int, 1),
    "jitter_t_start": (float, 0.005),
    "jitter_V": (float, 0.01),
    "validate_members": (int, 8),
    "seed": (int, 0),
    "scenarios": ("grid", {}),
    "holdout": ("grid", {}),
    **{k: (float, None) for k in _SETTINGS_FLOATS},
}
GRID_KEYS = ("V", "a", "ms")


def _check(key, kind, value):
    if kind == "strs":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{key}: expected a list of strings, got {value!r}")
        return list(value)
    if kind == "grid":
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table with keys {', '.join(GRID_KEYS)}")
        out = {}
        for k, v in value.items():
            if k not in GRID_KEYS:
                raise ConfigError(f"{key}.{k}: unknown key (known: {', '.join(GRID_KEYS)})")
            vals = _check_value(f"{key}.{k}", "floats", v)
            if not vals or any(x <= 0 for x in vals):
                raise ConfigError(f"{key}.{k}: expected a non-empty list of numbers > 0")
            out[k] = vals
        return out
    return _check_value(key, kind, value)


def resolve_tune(cfg: dict) -> dict:
    """Validate `cfg["tune"]` strictly and fill in defaults. Raises `ConfigError` naming
    `tune.<key>`."""
    from .poles import FACTORS
    from .tune import AGGREGATES, OPTIMIZERS, SCHEDULES

    raw = cfg.get("tune", {})
    if not isinstance(raw, dict):
        raise ConfigError("tune: expected a table")
    t = {}
    for k, v in raw.items():
        if k not in TUNE_SCHEMA:
            raise ConfigError(f"tune.{k}: unknown key (known: {', '.join(sorted(TUNE_SCHEMA))})")
        t[k] = _check(f"tune.{k}", TUNE_SCHEMA[k][0], v)
    for k, (_, default) in TUNE_SCHEMA.items():
        if k not in t and default is not None:
            t[k] = copy.deepcopy(default)
    fbls = [c for c in cfg["controllers"] if c["kind"] in ("fbl", "fbl_sky")]
    if "controller" not in t:
        if len(fbls) != 1:
            raise ConfigError("tune.controller: name the fbl controller to tune")
        t["controller"] = fbls[0]["name"]
    if t["controller"] not in [c["name"] for c in fbls]:
        raise ConfigError(f"tune.controller: no fbl controller named {t['controller']!r}")
    kind = next(c for c in fbls if c["name"] == t["controller"])
    if t["sky"] and kind["kind"] != "fbl_sky":
        raise ConfigError(f"tune.sky: tunes a fbl_sky controller's sky gain; {t['controller']!r} is fbl")
    if t["sky"] and not kind["sky"] > 0:
        raise ConfigError(
            f"tune.sky: the starting sky gain must be > 0 (log-parameterised), got {kind['sky']}"
        )
    if not t["factors"] or any(f not in FACTORS for f in t["factors"]):
        raise ConfigError(f"tune.factors: each must be one of {', '.join(FACTORS)}")
    if sum(1 if f == "real" else 2 for f in t["factors"]) != 4:
        raise ConfigError(f"tune.factors: must give 4 poles (relative degree 4), got {t['factors']}")
    if t["s_max"] < 0:
        raise ConfigError(f"tune.s_max: must be >= 0, got {t['s_max']}")
    if t["iterations"] < 0:
        raise ConfigError(f"tune.iterations: must be >= 0, got {t['iterations']}")
    if t["optimizer"] not in OPTIMIZERS:
        raise ConfigError(f"tune.optimizer: must be one of {', '.join(OPTIMIZERS)}")
    if not t["learning_rate"] > 0:
        raise ConfigError(f"tune.learning_rate: must be > 0, got {t['learning_rate']}")
    if t["aggregate"] not in AGGREGATES:
        raise ConfigError(f"tune.aggregate: must be one of {', '.join(AGGREGATES)}")
    if t["gradient"] not in ("forward", "reverse"):
        raise ConfigError("tune.gradient: must be 'forward' or 'reverse'")
    for k in ("segment", "patience", "seed"):
        if t[k] < 0:
            raise ConfigError(f"tune.{k}: must be >= 0, got {t[k]}")
    for k in ("members", "validate_members"):
        if not 0 <= t[k] <= 64 or (k == "members" and t[k] < 1):
            raise ConfigError(f"tune.{k}: must be in {0 if k != 'members' else 1}..64, got {t[k]}")
    for k in ("jitter_t_start", "jitter_V", "clip"):
        if t[k] < 0:
            raise ConfigError(f"tune.{k}: must be >= 0, got {t[k]}")
    if t["schedule"] not in SCHEDULES:
        raise ConfigError(f"tune.schedule: must be one of {', '.join(SCHEDULES)}")
    for k in _SETTINGS_FLOATS:
        if k in t and (t[k] < 0 if k in _NONNEG else t[k] <= 0):
            raise ConfigError(f"tune.{k}: must be {'>= 0' if k in _NONNEG else '> 0'}")
    if "cvar_alpha" in t and t["cvar_alpha"] > 1:
        raise ConfigError(f"tune.cvar_alpha: must be in (0, 1], got {t['cvar_alpha']}")
    uses_road = any(k in g for g in (t["scenarios"], t["holdout"]) for k in ("V", "a"))
    if uses_road and cfg["road"]["kind"] != "bump":
        raise ConfigError("tune.scenarios: V and a need road.kind = 'bump'")
    return t


def add_parser(subparsers):
    p = subparsers.add_parser("tune", help="retune an FBL controller's poles by gradient descent")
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


def run(args) -> int:
    import jax.numpy as jnp

    from .plotting import control_figure, travel_figure
    from .poles import PoleParam
    from .tune import (
        Problem,
        TuneSettings,
        Validation,
        evaluate_set,
        jitter,
        make_optimizer,
        make_scenarios,
        trajectory,
        tune,
        validate,
    )

    cfg = read_config(args.config, args.set)
    t = resolve_tune(cfg)
    scen = build(cfg)
    cdict = next(c for c in cfg["controllers"] if c["name"] == t["controller"])
    ctrl = scen.controllers[t["controller"]]
    param = PoleParam(tuple(t["factors"]), s_max=t["s_max"] or None, Ts=scen.sim.Ts)
    settings = TuneSettings(
        **{k: t[k] for k in _SETTINGS_FLOATS if k in t},
        aggregate=t["aggregate"],
        gradient=t["gradient"],
        segment=t["segment"],
    )
    plants, roads, rows = make_scenarios(scen.plant, scen.road, **t["scenarios"])
    members = t["members"]
    jp, jr = jitter(plants, roads, members, t["jitter_t_start"], t["jitter_V"], t["seed"])
    problem = Problem(
        param, ctrl, jp, jr, scen.reference, scen.sim, scen.metrics, t["prefilter"], members, t["sky"]
    )
    try:
        theta0 = problem.theta0(cdict["poles"])
    except ValueError as e:
        raise ConfigError(f"tune.factors: the starting poles do not fit: {e}") from None
    validation = None
    if t["validate_members"] > 0:
        validation = Validation.make(plants, roads, t["validate_members"], seed=t["seed"] + 1)
    hold = None
    if t["holdout"]:
        hold = make_scenarios(scen.plant, scen.road, **t["holdout"])
    opt = make_optimizer(t["optimizer"], t["learning_rate"], t["clip"], t["schedule"], t["iterations"])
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
        pf += f"  sky {math.exp(row['theta'][-1]):.4g} s" if t["sky"] else ""
        val = ""
        if "val_feasible" in row:
            val = (
                f"  exact: J {row['val_J_mean']:.4g} rise {row['val_rise_max']:.3g} s "
                f"over {row['val_overshoot_max']:.3g} % {'ok' if row['val_feasible'] else '--'}"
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
    base = Problem(
        param, ctrl, plants, roads, scen.reference, scen.sim, scen.metrics, t["prefilter"], tune_sky=t["sky"]
    )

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
    tuned = copy.deepcopy(cfg)
    for c in tuned["controllers"]:
        if c["name"] == name:
            c["poles"] = after["poles"]
            c["prefilter_pole"] = after["prefilter_pole"]
            if "sky" in after:
                c["sky"] = after["sky"]
            if c.get("u_max") is None:
                c.pop("u_max", None)
    for sec in ("model", "metrics"):  # resolve() fills None defaults: leave them implicit
        tuned[sec] = {k: v for k, v in tuned[sec].items() if v is not None}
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
        _write_history(os.path.join(tmp, "history.csv"), res.history, param, sky=t["sky"])
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump({"before": before, "after": after, "selection": selection}, f, indent=2)
        fig_dir = os.path.join(tmp, "figures")
        os.makedirs(fig_dir)
        _loss_figure(res.history, os.path.join(fig_dir, "loss.png"), res.best_iteration)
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
            float(ctrl.u_max),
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
    print(f"[avss tune] wrote {args.out}/ (tuned.toml, history.csv, metrics.json, figures/)")
    return 0


def _fmt(v):
    return "n/a" if v is None else f"{v:.4g}"


def _poles_text(poles) -> str:
    return (
        "["
        + ", ".join(f"{p:.4g}" if not isinstance(p, list) else f"{p[0]:.4g}{p[1]:+.4g}j" for p in poles)
        + "]"
    )


def _write_history(path, history, param, sky=False):
    import jax.numpy as jnp

    keys = [k for k in history[0] if k != "theta"]
    n = param.n_poles
    n_extra = len(history[0]["theta"]) - param.n_params
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        extra = (["prefilter_pole"] if n_extra > int(sky) else []) + (["sky"] if sky else [])
        w.writerow(keys + [f"pole{i}_re" for i in range(n)] + [f"pole{i}_im" for i in range(n)] + extra)
        for row in history:
            re, im = param.poles(jnp.asarray(row["theta"][: param.n_params]))
            pf = [math.exp(v) for v in row["theta"][param.n_params :]] if n_extra else []
            w.writerow([row[k] for k in keys] + [float(v) for v in re] + [float(v) for v in im] + pf)


def _loss_figure(history, path, selected=None):
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(it, [r["loss"] for r in history], label="objective")
    ax.semilogy(it, [r["J"] for r in history], label="J (smooth plant)")
    if "val_J_mean" in history[0]:
        ax.semilogy(it, [r["val_J_mean"] for r in history], label="J (exact plant, validation mean)")
    if selected is not None:
        ax.axvline(selected, color="k", ls=":", lw=1, label=f"selected (iteration {selected})")
    ax.set(xlabel="iteration", ylabel="loss", title="Tuning history")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
