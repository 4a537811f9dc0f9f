"""The `avss` command line. Edge code: parses arguments, reads and writes files, draws figures.

Every user error (bad config, missing or corrupt file, unusable `--out`, bad arguments) is one
line on stderr and exit code 2, with no traceback and no output folder left behind. SIGINT exits
130 ("avss: interrupted"), SIGTERM and SIGHUP 128 + the signal number ("avss: terminated"), and
the temporary folder is removed on every exit that Python sees.

Output folders (`AtomicDir`): everything is written into `.avss-tmp-PID-XXXX/` beside `--out`,
which becomes `--out` only when complete. A folder written by avss carries a `.avss` marker file;
`avss run`, `identify` and `tune` refuse an `--out` that is a file, lies under a file, is not
writable, is empty, or is a non-empty folder without that marker, before any work (`check_out`),
and replace a marked folder as a whole (the old one is removed after the new one is complete). A
`.avss-tmp-PID-*` folder whose process is dead (a SIGKILL) is removed by the next run into the
same parent.
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import tomllib

import numpy as np
import tomli_w

from .config import ConfigError, absolutize_paths, apply_set, resolve_build


class UserError(Exception):
    """A one-line error for the user (exit code 2)."""


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM/SIGHUP, so that `with` blocks clean up as for SIGINT."""


def read_config(path: str, sets: list[str] | None = None, *, scenario: bool = False):
    """Read a TOML config, apply `--set` overrides and validate it (`ConfigError`/`UserError`).
    With `scenario = True`, return `(cfg, Scenario)`: the scenario that validation built.

    Relative paths in the file (e.g. `controllers.NAME.model_file`) are taken relative to the
    config file's folder; relative paths given by `--set` relative to the working directory. The
    resolved config holds them as absolute paths, so it runs from anywhere.
    """
    if not os.path.isfile(path):
        raise UserError(f"{path}: no such config file")
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: invalid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read: {e}") from None
    if not raw:
        raise UserError(f"{path}: empty config (write at least one section; see configs/)")
    raw = absolutize_paths(raw, os.path.dirname(os.path.abspath(path)))
    for s in sets or []:
        raw = apply_set(raw, s, _parse_value)
    cfg, scen = resolve_build(absolutize_paths(raw, os.getcwd()))
    return (cfg, scen) if scenario else cfg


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


MARKER = ".avss"  # in every folder avss writes: such a folder may be replaced by a new run
TMP_PREFIX = ".avss-tmp-"  # + PID + "-": the writing process, so a dead one's folder is stale
_STALE = re.compile(re.escape(TMP_PREFIX) + r"(\d+)-")
_CHECKED: set[str] = set()  # output folders `check_out` accepted (replaced as a whole)
_LIVE: set[str] = set()  # temporary folders of this process, removed at exit


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists
        return True
    return True


def clean_stale(parent: str) -> list[str]:
    """Remove the `.avss-tmp-PID-*` folders in `parent` whose process is dead (left by SIGKILL,
    or by a crash of the machine); a name without a PID (written before issue 14) is stale too.
    **Returns:** the removed paths."""
    removed = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    for name in names:
        if not name.startswith(TMP_PREFIX):
            continue
        m = _STALE.match(name)
        if m and _pid_alive(int(m.group(1))):
            continue
        path = os.path.join(parent, name)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


@atexit.register
def _remove_live():
    for tmp in list(_LIVE):
        shutil.rmtree(tmp, ignore_errors=True)


class AtomicDir:
    """Write an output folder atomically (module docstring).

    `with AtomicDir(path) as tmp:` yields `.avss-tmp-PID-XXXX/` beside `path`; on success the
    `.avss` marker is written and the folder becomes `path`; on any exception (SIGINT and
    SIGTERM included) it is removed and `path` is untouched.

    - `replace`: `True`: an existing `path` is replaced as a whole (renamed aside, the new folder
      renamed in, then the old one removed: no stale files, and `path` always holds a complete
      output except between two renames). `False`: the new files are moved into an existing
      `path`, keeping the others (what `avss sweep` needs for its `chunks/` store). `None`
      (default): replace exactly when `check_out` accepted `path`, i.e. for the commands that
      `main` checks (all but `sweep`).
    """

    def __init__(self, path: str, replace: bool | None = None):
        self.path = os.path.realpath(path)
        self.replace = self.path in _CHECKED if replace is None else replace

    def __enter__(self) -> str:
        parent = os.path.dirname(self.path)
        self._made = []
        d = parent
        while not os.path.isdir(d):
            self._made.append(d)
            d = os.path.dirname(d)
        os.makedirs(parent, exist_ok=True)
        clean_stale(parent)
        self.tmp = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-", dir=parent)
        _LIVE.add(self.tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
                for d in self._made:  # the parents this run created, innermost first
                    try:
                        os.rmdir(d)
                    except OSError:
                        break
                return False
            with open(os.path.join(self.tmp, MARKER), "w") as f:
                f.write(f"written by avss {_version()}\n")
            if self.replace or not os.path.isdir(self.path):
                self._swap()
            else:
                self._merge()
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)
            _LIVE.discard(self.tmp)
        return False

    def _swap(self):
        old = self.tmp + "-old"  # a `.avss-tmp-PID-` name: removed as stale if we die here
        signals = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
        in_main = threading.current_thread() is threading.main_thread()
        if in_main:  # no signal between the renames; one that arrives waits until after them
            signal.pthread_sigmask(signal.SIG_BLOCK, signals)
        try:
            had_old = os.path.lexists(self.path)
            if had_old:
                os.rename(self.path, old)
            os.rename(self.tmp, self.path)
        finally:
            if in_main:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, signals)
        if had_old:
            shutil.rmtree(old, ignore_errors=True)

    def _merge(self):
        for root, _, files in os.walk(self.tmp):
            rel = os.path.relpath(root, self.tmp)
            dest = os.path.normpath(os.path.join(self.path, rel))
            os.makedirs(dest, exist_ok=True)
            for f in files:
                os.replace(os.path.join(root, f), os.path.join(dest, f))


def _probe_writable(folder: str, out: str) -> None:
    """Refuse (`UserError` naming `out`) unless a folder can be created in `folder`. `os.access`
    alone is not enough: it says yes to root for any mode bits and knows nothing of read-only
    mounts, so the probe creates and removes a folder."""
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"{out}: cannot write in {folder} (permission denied)")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-probe-", dir=folder))
    except OSError as e:
        raise UserError(f"{out}: cannot write in {folder} ({e.strerror or e})") from None


def check_out(out: str) -> str:
    """Check an `--out` folder before any work; raises `UserError` (one line, naming it).

    Refused: an empty path; an existing file; a path under a file; a broken symbolic link; a
    location that cannot be written; a non-empty folder without the `.avss` marker (not written
    by avss). Accepted folders are replaced as a whole by `AtomicDir`. Also removes stale
    temporary folders beside it. **Returns:** the resolved path.
    """
    if not out or not out.strip():
        raise UserError("--out: empty path (name an output folder)")
    if os.path.islink(out) and not os.path.exists(out):
        raise UserError(f"{out}: a broken symbolic link")
    path = os.path.realpath(out)
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise UserError(f"{out}: exists and is not a folder")
        try:
            names = os.listdir(path)
        except OSError as e:
            raise UserError(f"{out}: cannot read the folder ({e.strerror or e})") from None
        if names and MARKER not in names:
            raise UserError(
                f"{out}: a non-empty folder that avss did not write (no {MARKER} marker); "
                "choose another --out or remove it"
            )
        _probe_writable(os.path.dirname(path), out)
    else:
        anc = os.path.dirname(path)
        while not os.path.exists(anc):
            anc = os.path.dirname(anc)
        if not os.path.isdir(anc):
            raise UserError(f"{out}: {anc} is a file, not a folder")
        _probe_writable(anc, out)
    if os.path.isdir(os.path.dirname(path)):
        clean_stale(os.path.dirname(path))
    _CHECKED.add(path)
    return path


def _version() -> str:
    import importlib.metadata as md

    try:
        return md.version("avss_jax")
    except md.PackageNotFoundError:
        return "unknown"


def write_toml(path: str, cfg: dict):
    with open(path, "wb") as f:
        tomli_w.dump(cfg, f)


def cmd_run(args) -> int:
    import jax

    from .ensemble import evaluate_members, perturb, spread
    from .experiment import evaluate_jit
    from .metrics import step_metrics
    from .report import table4_markdown

    step_metrics = jax.jit(step_metrics)  # one cached executable, not ~400 eager ops (issue 15)

    sets = list(args.set) + ([f"ensemble.n={args.ensemble}"] if args.ensemble is not None else [])
    cfg, scen = read_config(args.config, sets, scenario=True)
    ens = cfg["ensemble"]
    members = perturb(scen.plant, ens["n"], ens["rel"], ens["seed"]) if ens["n"] > 0 else None
    results = {}
    for name, ctrl in scen.controllers.items():
        sol, m = evaluate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
        mm = metrics_to_json(m)
        if members is not None:
            mem = evaluate_members(*members, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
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
        results[name] = (sol, mm)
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
    if passive:  # issue 17: comfort and road holding relative to the passive baseline
        from .metrics import ratios_to_passive

        base = results[passive[0]][1]
        for name, (_, mm) in results.items():
            ratio = ratios_to_passive({k: v for k, v in mm.items() if v is not None}, base)
            mm["ratio_to_passive"] = {"passive": passive[0], **{k: to_jsonable(v) for k, v in ratio.items()}}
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
        from .plotting import write_run_figures  # matplotlib loads only to draw (issue 15)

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


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2): `avss: error: avss sweep: argument ...`.
    Subparsers inherit the class (`add_subparsers` defaults `parser_class` to it)."""

    def error(self, message):
        message = " ".join(str(message).split())
        self.exit(2, f"avss: error: {self.prog}: {message} (see {self.prog} --help)\n")


def make_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avss", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"avss {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run a config's scenario for each of its controllers")
    add_config_args(p, "TOML config file", "results/run", "controllers.NAME.KEY for controllers")
    p.add_argument(
        "--ensemble",
        type=int,
        metavar="N",
        help="also run each controller under N perturbations of the plant and initial state "
        "(ensemble.rel, default 1e-9 relative) and report each metric's spread (= --set ensemble.n=N)",
    )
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


# Commands whose `--out` `main` checks before any work; `sweep` checks its own (it resumes
# into an existing folder).
CHECK_OUT = ("run", "identify", "tune")


def _preload_plotting():
    try:
        from . import plotting  # noqa: F401
    except Exception:  # the import in `cmd_run` reports it
        pass


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def main(argv: list[str] | None = None) -> int:
    """The `avss` entry point. **Returns:** the exit code (0, 2 for a user error, 130 for
    SIGINT, 128 + N for SIGTERM/SIGHUP); `--help`, `--version` and argument errors return
    argparse's code instead of raising `SystemExit`."""
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGHUP):
            handlers[s] = signal.signal(s, _raise_terminated)
    try:
        from . import _runtime

        if _runtime.STATE.get("error"):
            raise UserError(_runtime.STATE["error"])
        if _runtime.is_cli():  # not for `main([...])` called from Python: its JAX is the caller's
            _runtime.configure_cache()
        if args.command in CHECK_OUT and hasattr(args, "out"):
            check_out(args.out)
        if args.command != "sweep":  # `avss sweep` says it once its processes have joined
            print(f"[avss {args.command}] {_runtime.describe()}", flush=True)
        if args.command == "run" and _runtime.is_cli():
            # matplotlib takes ~1 s to import: load it beside the JAX work (which releases the
            # GIL while it compiles, loads and runs); `cmd_run`'s own import then finds it.
            threading.Thread(target=_preload_plotting, daemon=True).start()
        return COMMANDS[args.command](args)
    except (ConfigError, UserError) as e:
        print(f"avss: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("avss: interrupted", file=sys.stderr)
        return 130
    except Terminated as e:
        print(f"avss: terminated ({signal.Signals(e.args[0]).name})", file=sys.stderr)
        return 128 + e.args[0]
    except OSError as e:  # e.g. the disk filled up while writing: one line, not a traceback
        print(f"avss: error: {e}", file=sys.stderr)
        return 1
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
