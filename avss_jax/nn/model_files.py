"""Model files of the NN controllers, read for a config (the package's only file reading for
controllers; `avss_jax.controllers` never opens a file).

`load(kind, key, path)` is the `BuildContext.load` that `avss_jax.config.build` passes to the
controller configs: `kind` "nniol" (an `avss identify` NNIOL model, `avss_jax.nn.model_io`) or
"lie" (Lie networks, `avss_jax.nn.model_io_lie`); it returns `(model, Ts_model)` (`Ts_model`: the
sidecar's `config.Ts_model` in s, `None` if absent) and raises `ConfigError` naming `key`.
Results are cached per path and modification times, so a sweep or an ensemble that builds the
scenario again reads each file once.
"""

from __future__ import annotations

import errno
import math
import os

from ..model.schema import ConfigError, esc
from .model_io import ModelFileError, model_paths, read_model
from .model_io_lie import load_lie

_CACHE: dict = {}


def load(kind: str, key: str, path: str):
    """`(model, Ts_model)` of the model file at `path` (module docstring)."""
    read = load_lie if kind == "lie" else read_model

    if "\x00" in path:  # no file name holds one (os.stat raises ValueError, not OSError)
        raise ConfigError(f"{key}: {esc(path)}: a file path cannot hold a NUL character")
    eqx_path, json_path = model_paths(path)
    for p in (path, eqx_path, json_path):
        try:
            os.stat(p)
        except OSError as e:  # a missing file is the reader's to report
            if e.errno == errno.ELOOP:
                raise ConfigError(f"{key}: {esc(p)}: a loop of symbolic links") from None
    try:
        stamp = (kind, os.path.realpath(path), eqx_path.stat().st_mtime_ns, json_path.stat().st_mtime_ns)
    except OSError:
        stamp = None
    if stamp is not None and stamp in _CACHE:
        return _CACHE[stamp]
    try:
        model = read(path)
    except ModelFileError as e:
        raise ConfigError(f"{key}: {esc(e)}") from None
    except OSError as e:  # e.g. a folder where the file should be, or no permission to read
        raise ConfigError(f"{key}: {esc(e.filename or path)}: cannot read ({esc(e.strerror or e)})") from None
    if kind == "lie":
        out = (model, None)
    else:
        model, sidecar = model  # the sidecar `read_model` has parsed and verified
        Ts_model = sidecar_Ts_model(sidecar.get("config", {}))
        if isinstance(Ts_model, str):
            raise ConfigError(f"{key}: {esc(json_path)}: {Ts_model}")
        out = (model, Ts_model)
    if stamp is not None:
        _CACHE[stamp] = out
    return out


def sidecar_Ts_model(meta) -> float | None | str:
    """The sidecar's `config.Ts_model`, validated like a config key: `None` if absent (the model
    then runs at the loop's `sim.Ts`), else a finite number > 0; an error message otherwise."""
    if meta is None:
        return None
    if not isinstance(meta, dict):
        return f"config: expected an object, got {type(meta).__name__} {meta!r}"
    v = meta.get("Ts_model")
    if v is None:
        return None
    try:  # a 400-digit integer is too large for a float
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(float(v)) and v > 0
    except OverflowError:
        ok = False
    if not ok:
        shown = repr(v) if len(repr(v)) <= 60 else repr(v)[:57] + "..."
        return f"config.Ts_model: must be a finite number of seconds > 0, got {shown}"
    return float(v)
