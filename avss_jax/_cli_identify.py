"""`avss identify CONFIG --out DIR`: NNIOL identification (eq (43), Table 3, issue 4).

Edge code: validates the `[identify]` section, generates data on the simulated `[plant]`,
trains by Levenberg-Marquardt with progress on stdout, validates, and writes atomically

- `model.eqx` + `model.json` (the model; its sidecar `config` holds `Ts_model` and this section),
- `identification.json` (fits, costs, LM outcome, data summary),
- `figures/`: `loss.png`, `one_step.png`, `free_run.png`, `residuals.png`.

The `[identify]` section (every key optional; defaults are Table 3):

    seed = 0                  # data and initial weights
    n_samples = 5000          # model-rate samples (Table 3: 5000)
    hold = 1                  # model sample time = hold * sim.Ts (Table 3: 1 ms)
    signal = "multilevel"     # or "prbs"
    amplitude = 5e-4          # excitation amplitude (<= plant.u_max)
    hold_min = 5              # excitation hold range, model samples (prbs: hold_min)
    hold_max = 50
    mode = "closed"           # "closed" (stabilising PID + excitation) or "open"
    with_road = false         # drive the config's [road] during data generation
    base_Kp = 0.767 ...       # the stabilising PID (base_Ti, base_Td), ZN re-tune by default
    ref_amplitude = 0.02      # random step reference of the base PID, +-ref_amplitude (m)
    ref_period = 0.4          # s between its steps
    train_fraction = 0.7
    n_af = 2 ...              # NNIOLStructure (n_bf, n_ag, n_bg, delay, hidden_f, hidden_g)
    max_iter = 500
    n_restarts = 4
    weight_decay = 0.0
    corr_lags = 25
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from .cli import AtomicDir, UserError, add_config_args, read_config, to_jsonable

IDENTIFY_SCHEMA = {
    "seed": (int, 0),
    "n_samples": (int, 5000),
    "hold": (int, 1),
    "signal": (str, "multilevel"),
    "amplitude": (float, 5e-4),
    "hold_min": (int, 5),
    "hold_max": (int, 50),
    "mode": (str, "closed"),
    "with_road": (bool, False),
    "base_Kp": (float, 0.767),
    "base_Ti": (float, 0.026),
    "base_Td": (float, 0.0065),
    "ref_amplitude": (float, 0.02),
    "ref_period": (float, 0.4),
    "train_fraction": (float, 0.7),
    "n_af": (int, 2),
    "n_bf": (int, 2),
    "n_ag": (int, 1),
    "n_bg": (int, 1),
    "delay": (int, 1),
    "hidden_f": (int, 5),
    "hidden_g": (int, 3),
    "max_iter": (int, 500),
    "n_restarts": (int, 4),
    "weight_decay": (float, 0.0),
    "corr_lags": (int, 25),
}
_POSITIVE_INTS = (
    "n_samples",
    "hold",
    "hold_min",
    "hold_max",
    "n_af",
    "n_bf",
    "n_ag",
    "n_bg",
    "delay",
    "hidden_f",
    "hidden_g",
    "max_iter",
    "n_restarts",
    "corr_lags",
)
MAX_ITER = 100_000  # identify.max_iter
MAX_LM_BYTES = 4 * 2**30  # the LM Jacobians of all restarts (estimate in resolve_identify)


def resolve_identify(section: dict, u_max: float) -> dict:
    """Validate `[identify]` strictly and fill defaults; raises `UserError` naming `identify.<key>`."""
    from .config import ConfigError, _check_value

    if not isinstance(section, dict):
        raise UserError("identify: expected a table")
    out = {}
    for k, v in section.items():
        if k not in IDENTIFY_SCHEMA:
            raise UserError(f"identify.{k}: unknown key (known: {', '.join(sorted(IDENTIFY_SCHEMA))})")
        try:
            out[k] = _check_value(f"identify.{k}", IDENTIFY_SCHEMA[k][0], v)
        except ConfigError as e:
            raise UserError(str(e)) from None
    for k, (_, default) in IDENTIFY_SCHEMA.items():
        out.setdefault(k, default)
    from .config import MAX_SAMPLES

    for k in _POSITIVE_INTS:
        if out[k] < 1:
            raise UserError(f"identify.{k}: must be >= 1, got {out[k]}")
    if out["seed"] < 0:
        raise UserError(f"identify.seed: must be >= 0, got {out['seed']}")
    if out["max_iter"] > MAX_ITER:
        raise UserError(f"identify.max_iter: at most {MAX_ITER}, got {out['max_iter']}")
    if out["n_samples"] * out["hold"] > MAX_SAMPLES:
        raise UserError(
            f"identify.n_samples: {out['n_samples']} x identify.hold {out['hold']} simulated samples, "
            f"more than the maximum {MAX_SAMPLES} (config.MAX_SAMPLES)"
        )
    if out["hold_max"] < out["hold_min"]:
        raise UserError(f"identify.hold_max: must be >= identify.hold_min, got {out['hold_max']}")
    if out["signal"] not in ("multilevel", "prbs"):
        raise UserError(f"identify.signal: must be 'multilevel' or 'prbs', got {out['signal']!r}")
    if out["mode"] not in ("closed", "open"):
        raise UserError(f"identify.mode: must be 'closed' or 'open', got {out['mode']!r}")
    if not 0 < out["amplitude"] <= u_max:
        raise UserError(
            f"identify.amplitude: must be in (0, plant.u_max = {u_max:g}], got {out['amplitude']}"
        )
    if not 0 < out["train_fraction"] < 1:
        raise UserError(f"identify.train_fraction: must be in (0, 1), got {out['train_fraction']}")
    for k in ("base_Ti", "ref_period"):
        if out[k] <= 0:
            raise UserError(f"identify.{k}: must be > 0, got {out[k]}")
    for k in ("base_Kp", "base_Td", "ref_amplitude", "weight_decay"):
        if out[k] < 0:
            raise UserError(f"identify.{k}: must be >= 0, got {out[k]}")
    n_model = out["n_samples"]
    lag = max(out["n_af"], out["n_ag"], out["delay"] + out["n_bf"] - 1, out["delay"] + out["n_bg"] - 1)
    if min(out["train_fraction"], 1 - out["train_fraction"]) * n_model <= lag + out["corr_lags"] + 2:
        raise UserError(f"identify.n_samples: {n_model} is too few for the lags and the split")
    # LM holds one (rows x parameters) float64 Jacobian per restart, plus its working copies.
    n_phi_f = out["n_af"] + out["n_bf"] - 1
    n_phi_g = out["n_ag"] + out["n_bg"] - 1
    n_par = out["hidden_f"] * (n_phi_f + 2) + 1 + out["hidden_g"] * (n_phi_g + 2) + 1
    est = 3 * 8 * out["n_restarts"] * out["n_samples"] * out["train_fraction"] * n_par
    if est > MAX_LM_BYTES:
        raise UserError(
            f"identify.n_samples: {out['n_samples']} samples x {n_par} parameters x "
            f"identify.n_restarts {out['n_restarts']} need ~{est / 2**30:.3g} GiB for Levenberg-Marquardt, "
            f"more than {MAX_LM_BYTES / 2**30:.0f} GiB (lower n_samples, n_restarts or hidden_f/hidden_g)"
        )
    return out


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("identify", help="generate data, train an NNIOL model by LM, validate")
    add_config_args(
        p,
        "TOML config file with [plant], [sim] and [identify]",
        "results/identify",
        "e.g. identify.max_iter=50",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures")


def run(args) -> int:
    cfg = read_config(args.config, args.set)
    if isinstance(cfg.get("identify"), dict) and cfg["identify"].get("kind", "nniol") == "lie":
        from ._cli_identify_lie import run_lie  # issue 12: the Lie-derivative networks

        return run_lie(args, cfg)
    u_max = cfg["plant"]["u_max"]
    idc = resolve_identify(cfg.get("identify", {}), u_max)

    import jax.random as jr

    from .config import build
    from .identification import identify_solver, run_identification
    from .params import ParameterError

    scen = build(cfg)
    Ts = cfg["sim"]["Ts"]
    t_start = time.time()

    def progress(n, cost, lam):
        print(
            f"[avss identify] iter {int(n):4d}  cost {float(cost):.6e}  lambda {float(lam):.3g}", flush=True
        )

    try:  # the LM settings of the section, built once
        solver = identify_solver(idc, callback=progress, callback_every=max(1, idc["max_iter"] // 10))
    except ParameterError as e:
        raise UserError(f"identify.{e.field}: {str(e).split(' ', 1)[1]}") from None
    print(
        f"[avss identify] {idc['n_samples']} samples at Ts_model = {idc['hold'] * Ts:g} s, "
        f"{idc['mode']} loop, {idc['n_restarts']} restarts x {idc['max_iter']} LM iterations",
        flush=True,
    )
    out = run_identification(
        scen.plant,
        idc,
        Ts=Ts,
        road=scen.road if idc["with_road"] else None,
        key=jr.PRNGKey(idc["seed"]),
        solver=solver,
    )
    if out["data_status"] != 0:
        raise UserError(
            f"identify: data generation failed (simulator status {out['data_status']}); "
            "lower identify.amplitude or use mode = 'closed'"
        )
    v = out["validation"]
    print(
        f"[avss identify] validation: one-step fit {100 * v['fit_one_step']:.3f} %, increment fit "
        f"{100 * v['fit_increment']:.2f} %, free-run fit {100 * v['fit_free_run']:.2f} % "
        f"({time.time() - t_start:.0f} s)",
        flush=True,
    )
    from .model_io import save_model

    summary = out["summary"]
    with AtomicDir(args.out) as tmp:
        save_model(
            tmp,
            out["model"],
            training_data=out["train"],
            config={"Ts_model": idc["hold"] * Ts, "identify": idc, "plant": cfg["plant"]},
        )
        with open(os.path.join(tmp, "identification.json"), "w") as f:
            json.dump(to_jsonable_tree(summary), f, indent=2)
        if not args.no_figures:
            from .plotting_identify import write_identify_figures

            write_identify_figures(os.path.join(tmp, "figures"), out)
    print(
        f"[avss identify] wrote {args.out}/ (model.eqx, model.json, identification.json"
        f"{'' if args.no_figures else ', figures/'})"
    )
    return 0


def to_jsonable_tree(x):
    if isinstance(x, dict):
        return {k: to_jsonable_tree(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable_tree(v) for v in x]
    if isinstance(x, str) or x is None:
        return x
    return to_jsonable(np.asarray(x))


if __name__ == "__main__":
    from .cli import main

    sys.exit(main(["identify", *sys.argv[1:]]))
