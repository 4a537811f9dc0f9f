"""What every `avss` command shares: reading a config, one-line user errors, JSON of metrics,
and the atomic output folders (`AtomicDir`, see `avss_jax.cli`)."""

from __future__ import annotations

import atexit
import contextlib
import copy
import math
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
import tomllib
import uuid

import numpy as np
import tomli_w

from .. import _signals
from ..config import absolutize_paths, apply_set, resolve_build
from ..model.schema import ConfigError, esc
from ..sim.simulator import STATUS_NAMES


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
    name = esc(path)
    if not os.path.isfile(path):
        raise UserError(f"{name}: no such config file")
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except RecursionError:  # tomllib recurses once per level of nesting
        raise UserError(f"{name}: {_TOO_DEEP}") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{name}: invalid TOML: {esc(e)}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{name}: cannot read: {esc(e)}") from None
    except ValueError as e:  # an integer of over 4300 digits (Python's limit on int("..."))
        raise UserError(f"{name}: invalid TOML: {esc(e)}") from None
    if not raw:
        raise UserError(f"{name}: empty config (write at least one section; see configs/)")
    if _depth(raw) > MAX_DEPTH:
        raise UserError(f"{name}: {_TOO_DEEP}")
    raw = absolutize_paths(raw, os.path.dirname(os.path.abspath(path)))
    for s in sets or []:
        raw = apply_set(raw, s, _parse_value)
    cfg, scen = resolve_build(absolutize_paths(raw, os.getcwd()))
    return (cfg, scen) if scenario else cfg


# Arrays and tables nest at most this deep in a config (its own tables count: `[tune.holdout]` is
# 2, a pole pair in `[[controllers]]` 4), so that copying, checking and writing it never meets
# Python's recursion limit.
MAX_DEPTH = 32
_TOO_DEEP = f"arrays or tables nested more than {MAX_DEPTH} levels deep"


def _depth(value) -> int:
    """How deep lists and dicts nest in `value` (a scalar: 0), without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        children = v.values() if isinstance(v, dict) else v if isinstance(v, list) else None
        if children is None:
            continue
        deepest = max(deepest, d)
        if d <= MAX_DEPTH:  # deeper is refused anyway: no need to walk all of it
            stack.extend((c, d + 1) for c in children)
    return deepest


def _parse_value(text: str):
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except RecursionError:
        raise ConfigError(_TOO_DEEP) from None
    except tomllib.TOMLDecodeError:
        return text  # a bare string
    except ValueError as e:  # an integer of over 4300 digits
        raise ConfigError(f"invalid value: {esc(e)}") from None
    if _depth(value) > MAX_DEPTH - 3:  # its deepest place: a key of a [[controllers]] entry
        raise ConfigError(_TOO_DEEP)
    return value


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
    out = {k: to_jsonable(v) for k, v in m.items()}
    out["status"] = STATUS_NAMES[int(m["status"])]
    return out


MARKER = ".avss"  # in every folder avss writes: such a folder may be replaced by a new run
TMP_PREFIX = ".avss-tmp-"  # + PID + "-": the writing process, so a dead one's folder is stale
_STALE = re.compile(re.escape(TMP_PREFIX) + r"(\d+)-")
# The marker's content: the tool, its version and a random id of the run (versions before the
# id wrote the first part only). A `.avss` that is a folder, a link or anything else is not it.
_MARKER_TEXT = re.compile(r"written by avss [!-~]{1,64}(, run [0-9a-f]{32})?\n")
_MARKER_MAX = 256  # bytes: a longer file is not avss's marker
NAME_MAX = 255  # bytes in one file name (every common filesystem)
_CHECKED: set[str] = set()  # output folders `check_out` accepted (replaced as a whole)
_LIVE: set[str] = set()  # temporary folders of this process, removed at exit


def _write_marker(folder: str) -> None:
    with open(os.path.join(folder, MARKER), "w") as f:
        f.write(f"written by avss {_version()}, run {uuid.uuid4().hex}\n")


def has_marker(folder: str) -> bool:
    """`folder` holds avss's marker: a regular file `.avss` (not a folder, a link or a FIFO)
    whose content is what avss writes in it. Nothing is followed or created."""
    try:
        fd = os.open(os.path.join(folder, MARKER), os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        data = os.read(fd, _MARKER_MAX + 1)
    except OSError:
        return False
    finally:
        os.close(fd)
    return _MARKER_TEXT.fullmatch(data.decode("ascii", "replace")) is not None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OverflowError:  # no process has it; avss never wrote it: kept, like a live one
        return True
    except OSError:  # EPERM: it exists
        return True
    return True


def _is_stale(path: str) -> bool:
    """`path` is a temporary folder that a dead avss process left: its name is
    `.avss-tmp-PID-...` with that process gone, it is a real folder (not a link) and it holds
    avss's marker (`AtomicDir` writes it first). Anything else is not avss's to remove."""
    m = _STALE.match(os.path.basename(path))
    if m is None or os.path.islink(path) or not os.path.isdir(path):
        return False
    return not _pid_alive(int(m.group(1))) and has_marker(path)


def clean_stale(parent: str) -> list[str]:
    """Remove the temporary folders in `parent` that dead avss processes left (`_is_stale`:
    left by SIGKILL, or by a crash of the machine). **Returns:** the removed paths."""
    removed = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    for name in names:
        path = os.path.join(parent, name)
        if name.startswith(TMP_PREFIX) and _is_stale(path):
            _LIVE.add(path)  # a signal now: the handler finishes the removal (its marker may be gone)
            shutil.rmtree(path, ignore_errors=True)
            _LIVE.discard(path)
            removed.append(path)
    return removed


@atexit.register
def _remove_live():
    for tmp in list(_LIVE):
        shutil.rmtree(tmp, ignore_errors=True)


_signals.register(_remove_live)  # a signal ends the `avss` command without running atexit

_SIGNALS = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}


@contextlib.contextmanager
def _signals_held():
    """Steps that must not be cut in two: SIGINT, SIGTERM and SIGHUP wait until the block is done
    (then the command's handler ends the process, or `KeyboardInterrupt`/`Terminated` is raised
    there). Main thread only: elsewhere signals reach the main thread anyway."""
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    try:
        yield
    finally:
        if in_main:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _SIGNALS)


def _check_names(out: str, path: str) -> None:
    """Refuse (`UserError` naming `out`) an output path with a component too long to be a file
    name, or one named like avss's temporary folders (the cleanup of a later run could take it
    for a stale one)."""
    for part in (os.path.abspath(out) + os.sep + path).split(os.sep):
        if len(os.fsencode(part)) > NAME_MAX:
            raise UserError(
                f"{esc(out)}: a path component of {len(os.fsencode(part))} bytes "
                f"(at most {NAME_MAX} in a file name): {esc(part[:40])}..."
            )
    for name in (os.path.basename(os.path.abspath(out)), os.path.basename(path)):
        if name.startswith(TMP_PREFIX):
            raise UserError(
                f"{esc(out)}: a name starting with {TMP_PREFIX} is kept for avss's temporary "
                "folders; choose another --out"
            )


class AtomicDir:
    """Write an output folder atomically (module docstring).

    `with AtomicDir(path) as tmp:` yields `.avss-tmp-PID-XXXX/` beside `path`, with the `.avss`
    marker written first (so that a run killed by SIGKILL leaves a folder that the next one
    recognises as stale); on success the folder becomes `path`; on any exception (SIGINT and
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
        _check_names(path, self.path)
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
        self.tmp = None
        try:
            with _signals_held():  # no folder of ours that is not recorded in `_LIVE`
                self.tmp = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-", dir=parent)
                _LIVE.add(self.tmp)
                _write_marker(self.tmp)
        except BaseException:
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
                _LIVE.discard(self.tmp)
            raise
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
            if not has_marker(self.tmp):  # the command removed or rewrote it
                _write_marker(self.tmp)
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
        with _signals_held():  # no signal between the renames; one that arrives waits until after them
            had_old = os.path.lexists(self.path)
            if had_old:
                os.rename(self.path, old)
            os.rename(self.tmp, self.path)
            if had_old:
                _LIVE.add(old)  # a signal during its removal: the handler or atexit finishes it
        if had_old:
            shutil.rmtree(old, ignore_errors=True)
            _LIVE.discard(old)

    def _merge(self):
        for root, _, files in os.walk(self.tmp):
            rel = os.path.relpath(root, self.tmp)
            dest = os.path.normpath(os.path.join(self.path, rel))
            os.makedirs(dest, exist_ok=True)
            for f in files:
                os.replace(os.path.join(root, f), os.path.join(dest, f))


def probe_writable(folder: str, out: str) -> None:
    """Refuse (`UserError` naming `out`) unless a folder can be created in `folder`. `os.access`
    alone is not enough: it says yes to root for any mode bits and knows nothing of read-only
    mounts, so the probe creates and removes a folder."""
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"{esc(out)}: cannot write in {esc(folder)} (permission denied)")
    try:
        with _signals_held():  # the probe folder is never left behind
            os.rmdir(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-probe-", dir=folder))
    except OSError as e:
        raise UserError(f"{esc(out)}: cannot write in {esc(folder)} ({esc(e.strerror or e)})") from None


def _probe_replaceable(path: str, out: str) -> None:
    """Refuse (`UserError` naming `out`) an existing output folder that `AtomicDir` could not
    move aside when it replaces it (an immutable folder, a mount point): the probe renames it
    beside itself and back, signals held, so the refusal comes before the work, not after it."""
    probe = os.path.join(os.path.dirname(path), f"{TMP_PREFIX}{os.getpid()}-probe-move")
    with _signals_held():
        try:
            os.rename(path, probe)
        except OSError as e:
            raise UserError(f"{esc(out)}: cannot be replaced ({esc(e.strerror or e)})") from None
        os.rename(probe, path)


def out_path(out: str) -> tuple[str, list[str] | None, str]:
    """The checks every command's `--out` gets, before any work (`UserError`, one line naming
    it): an empty path, a broken symbolic link, a path component longer than a file name can
    be, a name starting with `.avss-tmp-` (avss's temporary folders), an existing file, an
    unreadable folder, a path under a file.

    **Returns:** `(path, names, parent)`: the resolved path, the names in it if it is an existing
    folder (else None), and the nearest existing folder that holds it."""
    if not out or not out.strip():
        raise UserError("--out: empty path (name an output folder)")
    shown = esc(out)
    if os.path.islink(out) and not os.path.exists(out):
        raise UserError(f"{shown}: a broken symbolic link")
    path = os.path.realpath(out)
    _check_names(out, path)
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise UserError(f"{shown}: exists and is not a folder")
        try:
            names = os.listdir(path)
        except OSError as e:
            raise UserError(f"{shown}: cannot read the folder ({esc(e.strerror or e)})") from None
        return path, names, os.path.dirname(path)
    anc = os.path.dirname(path)
    while not os.path.exists(anc):
        anc = os.path.dirname(anc)
    if not os.path.isdir(anc):
        raise UserError(f"{shown}: {esc(anc)} is a file, not a folder")
    return path, None, anc


def check_out(out: str) -> str:
    """Check the `--out` folder of `avss run`, `identify` and `tune` before any work; raises
    `UserError` (one line, naming it).

    Refused: what `out_path` refuses; a location that cannot be written; a non-empty folder
    without avss's `.avss` marker file (`has_marker`: not written by avss); a folder that cannot
    be moved aside (`_probe_replaceable`). Accepted folders are replaced as a whole by
    `AtomicDir`. Also removes stale temporary folders beside it. **Returns:** the resolved path.
    """
    path, names, parent = out_path(out)
    if names is not None:
        if names and not has_marker(path):
            raise UserError(
                f"{esc(out)}: a non-empty folder that avss did not write (no {MARKER} marker file "
                "of avss's); choose another --out or remove it"
            )
        probe_writable(parent, out)
        _probe_replaceable(path, out)
    else:
        probe_writable(parent, out)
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


def tuned_config(cfg: dict, name: str, keys: dict) -> dict:
    """`tuned.toml`'s content: the resolved `cfg` with the controller `name`'s `keys` replaced,
    and the `None` defaults that `resolve` filled in (`u_max`, `[model]`, `[metrics]`) left out."""
    tuned = copy.deepcopy(cfg)
    for c in tuned["controllers"]:
        if c["name"] == name:
            c.update(keys)
            if c.get("u_max") is None:
                c.pop("u_max", None)
    for sec in ("model", "metrics"):
        tuned[sec] = {k: v for k, v in tuned[sec].items() if v is not None}
    return tuned
