"""`avss identify CONFIG --out DIR`: NNIOL identification (eq (43), Table 3).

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

import jax.random as jr
import numpy as np

from ..config import build
from ..model.params import ParameterError
from ..model.schema import ConfigError, construct, esc, read
from ..nn.model_io import save_model
from ..studies.identification import IdentifySettings, identify_solver, run_identification
from .common import AtomicDir, UserError, add_config_args, read_config, to_jsonable


def resolve_identify(section: dict, u_max: float) -> dict:
    """Validate `[identify]` strictly and fill defaults (the fields of
    `identification.IdentifySettings`); raises `UserError` naming `identify.<key>`."""

    try:
        out = read(IdentifySettings, section, "identify")
        construct(IdentifySettings, "identify", **out)
    except ConfigError as e:
        raise UserError(str(e)) from None
    if not out["amplitude"] <= u_max:
        raise UserError(
            f"identify.amplitude: must be in (0, plant.u_max = {u_max:g}], got {out['amplitude']}"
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
        from .identify_lie import run_lie  # the Lie-derivative networks

        return run_lie(args, cfg)
    u_max = cfg["plant"]["u_max"]
    idc = resolve_identify(cfg.get("identify", {}), u_max)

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
            # matplotlib loads only to draw, not at the command's start-up
            from .plotting_identify import write_identify_figures

            write_identify_figures(os.path.join(tmp, "figures"), out)
    print(
        f"[avss identify] wrote {esc(args.out)}/ (model.eqx, model.json, identification.json"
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
    from . import main

    sys.exit(main(["identify", *sys.argv[1:]]))
