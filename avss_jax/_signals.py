"""The `avss` command's signal handling (installed by `avss_jax._entry.main`). Standard library
only, and no module of the package: `import avss_jax.cli` imports it at start-up.

Python's own SIGINT handler raises `KeyboardInterrupt` wherever the main thread happens to be: in
the middle of importing JAX (a half-imported module: ImportErrors, aborts, segfaults), or inside
a callback whose exceptions the interpreter swallows (JAX's `_xla_gc_callback`: "Exception
ignored in ...", and the run went on to exit 0). A handler raising `Terminated` for SIGTERM and
SIGHUP met the same fate. So the command's handlers never raise:

- SIGINT, SIGTERM and SIGHUP (one the parent ignored stays ignored, as under `nohup`) go to
  `_handler`, installed before any heavy import. The first signal to arrive decides (read from
  the wakeup pipe, `_first_arrived`): every later one is ignored (`SIG_IGN`) while the process
  ends.
- It ends the process there and then: child processes (figure workers) are killed, the
  registered clean-ups run (`register`: `cli.common` removes its temporary output folders), the
  buffered output is flushed, one line goes to stderr (`avss: interrupted`, or
  `avss: terminated (SIGTERM)` / `(SIGHUP)`) and `os._exit(128 + signum)`: 130, 143, 129.
  Nothing is raised, so no callback can swallow it and no `finally` can print a second traceback.
- The few steps that must not be cut in two (creating a temporary folder and recording it, the
  two renames that swap an output folder in) block the signals (`pthread_sigmask`, in
  `cli.common`); a signal that arrives then is acted on when they are done.

A signal during the work therefore ends the command the same way wherever it arrives (exit 130
or 128 + N, the temporary folder removed, an earlier output folder untouched), and so does one
during start-up. Only the interpreter's own start-up, before `main` runs and installs the
handlers, keeps Python's default behaviour. `cli.main([...])` called from Python (no `install`) keeps raising
`KeyboardInterrupt` / `Terminated`, for its caller to handle.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_STATE: dict = {"installed": False, "signum": None}
_CLEANUPS: list = []  # called by `_handler` before the process ends, last registered first


def install() -> bool:
    """Install `_handler` for SIGINT, SIGTERM and SIGHUP (those not ignored). Only in the main
    thread, once. **Returns:** whether the handlers are installed."""
    if _STATE["installed"]:
        return True
    if threading.current_thread() is not threading.main_thread():
        return False
    for s in SIGNALS:
        if signal.getsignal(s) is not signal.SIG_IGN:
            signal.signal(s, _handler)
    try:  # the C-level handler writes each signal's number here, in the order they arrive
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        _STATE["wakeup"] = r
    except (OSError, ValueError):
        pass
    _STATE["installed"] = True
    return True


def _first_arrived(signum: int) -> int:
    """The signal that arrived first. CPython runs the Python handlers of signals that are
    pending together in the order of their numbers, not of their arrival (a SIGTERM and a SIGINT
    5 ms later, both during a long compile, run SIGINT's handler first); the wakeup pipe has the
    arrival order."""
    try:
        data = os.read(_STATE["wakeup"], 64)
    except (KeyError, OSError):
        return signum
    for b in data:
        if b in SIGNALS:
            return b
    return signum


def installed() -> bool:
    """The command's handlers are in place: signals end the process, nothing is raised."""
    return _STATE["installed"]


def register(fn) -> None:
    """Call `fn()` when a signal ends the process (its exceptions are ignored)."""
    if fn not in _CLEANUPS:
        _CLEANUPS.append(fn)


def message(signum: int) -> str:
    """The one line the command prints for signal `signum`."""
    if signum == signal.SIGINT:
        return "avss: interrupted"
    try:
        name = signal.Signals(signum).name
    except ValueError:
        name = f"signal {signum}"
    return f"avss: terminated ({name})"


def _handler(signum, frame, _exit=os._exit, _write=os.write):
    # `_exit` and `_write` are bound here: at interpreter teardown module globals may be gone.
    if _STATE["signum"] is not None:
        return
    signum = _first_arrived(signum)
    _STATE["signum"] = signum
    try:
        try:
            for s in SIGNALS:  # later signals: ignored by the kernel from now on
                signal.signal(s, signal.SIG_IGN)
        except BaseException:
            pass
        _kill_children()
        for fn in reversed(_CLEANUPS):
            try:
                fn()
            except BaseException:
                pass
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except BaseException:  # a closed pipe, or the main thread was inside this write
                pass
        try:
            _write(2, (message(signum) + "\n").encode())
        except BaseException:
            pass
    finally:
        _exit(128 + signum)


def _kill_children() -> None:
    """SIGKILL this process's live children (figure workers), as the normal exit's `close` does:
    a worker must not draw into a folder being removed. Linux (`/proc/self/task/*/children`);
    elsewhere nothing is done."""
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/children") as f:
                pids = [int(p) for p in f.read().split()]
        except (OSError, ValueError):
            continue
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
