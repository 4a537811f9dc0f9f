"""The `avss` command line. Edge code: parses arguments, reads and writes files, draws figures.

Every user error (bad config, missing or corrupt file) is one line on stderr and exit code 2,
with no traceback and no output folder left behind.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import tomllib

import numpy as np
import tomli_w

from .config import ConfigError, apply_set, build, resolve


class UserError(Exception):
    """A one-line error for the user (exit code 2)."""


def read_config(path: str, sets: list[str] | None = None) -> dict:
    """Read a TOML config, apply `--set` overrides and validate it (`ConfigError`/`UserError`)."""
    if not os.path.isfile(path):
        raise UserError(f"{path}: no such config file")
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: invalid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read: {e}") from None
    for s in sets or []:
        raw = apply_set(raw, s, _parse_value)
    return resolve(raw)


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare string


def to_jsonable(v):
    """Arrays and NumPy scalars to JSON values; non-finite floats become null."""
    a = np.asarray(v)
    if a.ndim > 0:
        return [to_jsonable(x) for x in a]
    if a.dtype == bool:
        return bool(a)
    if np.issubdtype(a.dtype, np.integer):
        return int(a)
    f = float(a)
    return f if math.isfinite(f) else None


def metrics_to_json(m: dict) -> dict:
    from .simulate import STATUS_NAMES

    out = {k: to_jsonable(v) for k, v in m.items()}
    out["status"] = STATUS_NAMES[int(m["status"])]
    return out


class AtomicDir:
    """Write into a temporary folder beside `path`, then move the files in on success only."""

    def __init__(self, path: str):
        self.path = os.path.abspath(path)

    def __enter__(self) -> str:
        parent = os.path.dirname(self.path)
        os.makedirs(parent, exist_ok=True)
        self.tmp = tempfile.mkdtemp(prefix=".avss-tmp-", dir=parent)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        os.makedirs(self.path, exist_ok=True)
        for root, _, files in os.walk(self.tmp):
            rel = os.path.relpath(root, self.tmp)
            dest = os.path.normpath(os.path.join(self.path, rel))
            os.makedirs(dest, exist_ok=True)
            for f in files:
                os.replace(os.path.join(root, f), os.path.join(dest, f))
        shutil.rmtree(self.tmp, ignore_errors=True)
        return False


def write_toml(path: str, cfg: dict):
    with open(path, "wb") as f:
        tomli_w.dump(cfg, f)


def cmd_run(args) -> int:
    from .experiment import evaluate_jit
    from .metrics import step_metrics
    from .plotting import write_run_figures
    from .report import table4_markdown

    cfg = read_config(args.config, args.set)
    scen = build(cfg)
    results = {}
    for name, ctrl in scen.controllers.items():
        sol, m = evaluate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
        mm = metrics_to_json(m)
        rise, over, sse = step_metrics(
            sol.t, sol.y, scen.reference, scen.sim.n_steps * scen.sim.Ts, scen.metrics.step_window
        )
        mm["per_step"] = {
            "t": to_jsonable(scen.reference.times),
            "level": to_jsonable(scen.reference.levels),
            "rise_time_s": to_jsonable(rise),
            "overshoot_pct": to_jsonable(over),
            "steady_state_error_pct": to_jsonable(sse),
        }
        results[name] = (sol, mm)
        print(
            f"[avss run] {name:>12s}: status={mm['status']:<18s} J={_fmt(mm['J'])} "
            f"rise={_fmt(mm['rise_time_s'])} s overshoot={_fmt(mm['overshoot_pct'])} % "
            f"peak|u|={_fmt(mm['control_peak_pct'])} %",
            flush=True,
        )
    first = next(iter(results.values()))[0]
    with AtomicDir(args.out) as tmp:
        write_toml(os.path.join(tmp, "config.toml"), cfg)
        arrays = {
            "t": np.asarray(first.t),
            "w": np.asarray(first.w),
            "y_ref": np.asarray(first.y_ref),
        }
        for name, (sol, _) in results.items():
            arrays[f"{name}.x"] = np.asarray(sol.x)
            arrays[f"{name}.y"] = np.asarray(sol.y)
            arrays[f"{name}.u"] = np.asarray(sol.u)
        np.savez(os.path.join(tmp, "trajectories.npz"), **arrays)
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump({n: m for n, (_, m) in results.items()}, f, indent=2)
        with open(os.path.join(tmp, "table4.md"), "w") as f:
            f.write(table4_markdown({n: m for n, (_, m) in results.items()}, cfg))
        write_run_figures(
            tmp,
            arrays["t"],
            arrays["w"],
            arrays["y_ref"],
            {n: arrays[f"{n}.y"] for n in results},
            {n: arrays[f"{n}.u"] for n in results},
            float(scen.metrics.u_max),
        )
    print(f"[avss run] wrote {args.out}/ (config.toml, trajectories.npz, metrics.json, table4.md, figures/)")
    return 0


def _fmt(v):
    return "   n/a" if v is None else f"{v:.4g}"


COMMANDS = {"run": cmd_run}


def add_config_args(p, config_help: str, default_out: str, set_note: str = "") -> None:
    """The `CONFIG --out DIR --set SECTION.KEY=VALUE` arguments every subcommand shares."""
    p.add_argument("config", help=config_help)
    p.add_argument("--out", default=default_out, help=f"output folder (default {default_out})")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value (repeatable)" + (f"; {set_note}" if set_note else ""),
    )


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avss", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run a config's scenario for each of its controllers")
    add_config_args(p, "TOML config file", "results/run", "controllers.NAME.KEY for controllers")
    for name, module in _plugins().items():
        module.add_parser(sub)
        COMMANDS[name] = module.run
    return parser


def _plugins() -> dict:
    """The other subcommands, one module each: `avss_jax/_cli_<name>.py` defines
    `add_parser(subparsers)` and `run(args) -> int` (and raises `UserError`/`ConfigError`)."""
    import importlib

    found = {}
    for name in ("identify", "sweep", "tune"):
        try:
            found[name] = importlib.import_module(f"avss_jax._cli_{name}")
        except ModuleNotFoundError as e:
            if e.name != f"avss_jax._cli_{name}":
                raise
    return found


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, UserError) as e:
        print(f"avss: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("avss: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
