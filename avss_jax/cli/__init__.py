"""The `avss` command line. Edge code: parses arguments, reads and writes files, draws figures.

Every user error (bad config, missing or corrupt file, unusable `--out`, bad arguments) is one
line on stderr and exit code 2, with no traceback and no output folder left behind (keys and
paths in it have their control characters escaped, `avss_jax.model.schema.esc`). SIGINT exits
130 ("avss: interrupted"), SIGTERM and SIGHUP 128 + the signal number ("avss: terminated"), and
the temporary folder is removed; the first signal decides, later ones are ignored. The command's
handlers are installed before JAX is imported and never raise (avss_jax/_signals.py).

Importing this package imports the standard library only (`__getattr__` loads the rest on first
use): `python -m avss_jax.cli` imports it before its entry point installs the signal handlers.

Output folders (`AtomicDir`): everything is written into `.avss-tmp-PID-XXXX/` beside `--out`,
which becomes `--out` only when complete. A folder written by avss carries a `.avss` marker: a
regular file holding what avss wrote in it (its name and version and a random run id;
`has_marker` checks the content). `avss run`, `identify` and `tune` refuse an `--out` that is a
file, lies under a file, is not writable, is empty, has a component longer than a file name, is
named `.avss-tmp-*`, or is a non-empty folder without that marker, before any work
(`check_out`), and replace a marked folder as a whole (the old one is removed after the new one
is complete). A `.avss-tmp-PID-*` folder whose process is dead (a SIGKILL) and which holds the
marker is removed by the next run into the same parent; any other `.avss-tmp-*` is left alone.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import tempfile as tempfile  # noqa: F401  (the tests patch cli.tempfile.mkdtemp)
import threading

from .. import _signals

# The subcommands, one module each: `add_parser(subparsers)` and `run(args) -> int` (raising
# `UserError`/`ConfigError` for the user's mistakes). Imported by `make_parser`, not here:
# `python -m avss_jax.cli` imports this package before `_entry.main` installs the signal
# handlers, so it imports the standard library only (JAX, NumPy and the configs come later).
COMMAND_NAMES = ("run", "identify", "sweep", "tune", "bound")

# `cli.X` for the helpers of `cli.common`, loaded on first use (see `COMMAND_NAMES`).
_COMMON = ("UserError", "_version", "metrics_to_json", "read_config")


def __getattr__(name: str):
    if name in _COMMON:
        return getattr(importlib.import_module(".common", __name__), name)
    if name in (*COMMAND_NAMES, "common"):
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def commands() -> dict:
    """The subcommand modules by name (`COMMAND_NAMES`)."""
    return {n: importlib.import_module(f".{n}", __name__) for n in COMMAND_NAMES}


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2): `avss: error: avss sweep: argument ...`.
    Subparsers inherit the class (`add_subparsers` defaults `parser_class` to it)."""

    def error(self, message):
        message = " ".join(str(message).split())
        self.exit(2, f"avss: error: {self.prog}: {message} (see {self.prog} --help)\n")


def make_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avss", description=__doc__.splitlines()[0])
    from .common import _version  # this package is stdlib-only at import (module docstring)

    parser.add_argument("--version", action="version", version=f"avss {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in commands().values():
        module.add_parser(sub)
    return parser


# Commands whose `--out` `main` checks before any work; `sweep` checks its own (it resumes
# into an existing folder).
CHECK_OUT = ("run", "identify", "tune", "bound")


def _raise_terminated(signum, frame):
    from .common import Terminated  # this package is stdlib-only at import (module docstring)

    raise Terminated(signum)


def _quick_exit(rc: int) -> None:
    from .. import _runtime  # this package is stdlib-only at import (module docstring)

    if not _runtime.is_cli() or _other_threads() or sys.getprofile() or sys.gettrace():
        return  # a profiler or coverage tracer writes its results in the normal exit
    import atexit
    import os

    atexit._run_exitfuncs()
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:  # e.g. a closed pipe: the normal exit would not report it either
            pass
    os._exit(rc)


def _other_threads() -> bool:
    """A non-daemon thread besides this one (the normal exit would wait for it)."""
    return any(t is not threading.current_thread() and not t.daemon for t in threading.enumerate())


def main(argv: list[str] | None = None) -> int:
    """The `avss` entry point.

    **Arguments:**

    - `argv`: the arguments after `avss` (default: this process's command line).

    **Returns:** the exit code (0, 2 for a user error, 130 for SIGINT, 128 + N for
    SIGTERM/SIGHUP); `--help`, `--version` and argument errors return argparse's code instead of
    raising `SystemExit`.

    Sets up the process it runs in (`avss_jax._runtime`): the instruction set and small-loop
    threshold in `XLA_FLAGS` when JAX's backend has not started yet, and float64
    (`jax_enable_x64`), which the results need; as the `avss` command it also switches the
    compilation cache on. Called from Python, it leaves the devices, the compilation cache and
    the signal handlers to its caller (the `avss` command's entry point, `avss_jax._entry.main`,
    sets the devices and the handlers).

    A finished `avss run` process (the command itself, `argv` from its command line) ends at
    once after the `atexit` handlers: the interpreter's teardown of JAX's objects and modules was
    ~0.2 s of a ~3 s open-loop run, and nothing is left to write by then."""
    from .. import _runtime  # this package is stdlib-only at import (module docstring)

    _runtime.configure_xla()  # before the parser's imports; nothing if the entry point did it
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    # this package is stdlib-only at import (module docstring): JAX and NumPy load here
    from ..model.schema import ConfigError, esc
    from .common import Terminated, UserError, check_out

    handlers = {}
    # The `avss` command's own handlers (avss_jax/_signals.py) end the process on a signal without
    # raising; `main([...])` called from Python raises `KeyboardInterrupt` / `Terminated` instead.
    if not _signals.installed() and threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGHUP):
            handlers[s] = signal.signal(s, _raise_terminated)
    try:
        if _runtime.STATE.get("error"):
            raise UserError(_runtime.STATE["error"])
        _runtime.enable_x64()
        if _runtime.is_cli():  # not for `main([...])` called from Python: its JAX is the caller's
            _runtime.configure_cache()
        if args.command in CHECK_OUT and hasattr(args, "out"):
            check_out(args.out)
        if args.command != "sweep":  # `avss sweep` says it once its processes have joined
            print(f"[avss {args.command}] {_runtime.describe()}", flush=True)
        rc = commands()[args.command].run(args)
        if args.command == "run" and rc == 0 and argv is None:
            _quick_exit(rc)
        return rc
    except (ConfigError, UserError) as e:
        print(f"avss: error: {esc(e)}", file=sys.stderr)  # one line, whatever the message holds
        return 2
    except KeyboardInterrupt:
        print("avss: interrupted", file=sys.stderr)
        return 130
    except Terminated as e:
        print(f"avss: terminated ({signal.Signals(e.args[0]).name})", file=sys.stderr)
        return 128 + e.args[0]
    except OSError as e:  # e.g. the disk filled up while writing: one line, not a traceback
        print(f"avss: error: {esc(e)}", file=sys.stderr)
        return 1
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
