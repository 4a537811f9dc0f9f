"""The config schema, derived from the Modules it builds. No file I/O here.

A config table (`[sim]`, `[road]`, one `[[controllers]]` entry, ...) is read into a *config
class*: an `eqx.Module` (or dataclass) whose init fields are the table's keys. Each key's type
comes from the field's annotation and its default from the field's default, so a new field on a
Module is, with no other change, a key that TOML can set, `--set` can override, a sweep can vary
(if it is a traced float) and the class's `__check_init__` validates:

- `float`, `Float[Array, ""]` -> a finite number; `int`; `bool`; `str`;
- `Float[Array, " k"]` or `tuple[float, ...]` -> a list of numbers; `tuple[str, ...]` -> a list
  of strings; another config class -> a nested table (`[tune.holdout]`);
- `Poles` -> numbers or `[re, im]` pairs (`avss_jax.model.poles`); `ConfigPath` -> a file path,
  relative to the config file's folder;
- `X | None` with default `None` -> optional; where the default is filled from the scenario
  (a controller's `u_max` from `plant.u_max`) the class names the key in `CONTEXT_KEYS`.

A field is left out of the schema by `eqx.field(metadata={"config": False})` (settings that
are not user input, such as `Simulator.max_steps` or `FBL.soft`), or by not being an init field.

`__check_init__` is the only validator: it raises `avss_jax.model.params.ParameterError(field, msg)`
and `construct` turns it into a `ConfigError` whose message starts with the config key.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from typing import Annotated, Any

import jaxtyping

from .params import ParameterError

__all__ = [
    "ConfigError",
    "ConfigPath",
    "Poles",
    "Key",
    "keys_of",
    "check_value",
    "read",
    "construct",
    "esc",
    "show",
]


class ConfigError(ValueError):
    """An invalid config. The message names the key."""


def esc(text) -> str:
    """`text` (a key, a path, a message) with every non-printable character (newline, tab, other
    control characters, line separators, surrogates) escaped as `repr` writes it (`\\n`,
    `\\x1b`, `\\u2028`): a message built from it stays on one line. Printable text, backslashes
    included, is unchanged, so escaping twice changes nothing."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def show(value) -> str:
    """`repr(value)` for a message; an integer too long for Python to print (over 4300 digits,
    which TOML writes in hexadecimal) is named by its size instead."""
    try:
        return repr(value)
    except ValueError:
        return f"{type(value).__name__} holding an integer too long to print"


# Field annotations that name a config type beyond the plain Python ones.
ConfigPath = Annotated[str, "path"]
Poles = Annotated[tuple, "poles"]

_INT_RANGE = 2**63 - 1  # integers are int64 inside JAX
_FLOAT_MAX = sys.float_info.max  # an integer beyond it has no float (`float()` overflows)


@dataclasses.dataclass(frozen=True)
class Key:
    """One config key: its name, type (`float`, `int`, `bool`, `str`, `"floats"`, `"strs"`,
    `"poles"`, `"path"` or a config class) and default (`None`: optional or required, as the class says)."""

    name: str
    kind: Any
    default: Any


def _kind(hint) -> Any:
    if typing.get_origin(hint) is Annotated:
        return typing.get_args(hint)[1]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _kind(args[0])
    if isinstance(hint, type) and issubclass(hint, jaxtyping.AbstractArray):
        return float if hint.dim_str == "" else "floats"
    if typing.get_origin(hint) is tuple:
        return "strs" if typing.get_args(hint)[0] is str else "floats"
    if dataclasses.is_dataclass(hint):
        return hint  # a nested table, read into that class
    if hint in (float, int, bool, str):
        return hint
    raise TypeError(f"no config type for annotation {hint!r}")


_KEYS: dict = {}


def keys_of(cls) -> dict[str, Key]:
    """The config keys of a config class, in field order (module docstring)."""
    if cls not in _KEYS:
        hints = typing.get_type_hints(cls, include_extras=True)
        context = getattr(cls, "CONTEXT_KEYS", ())
        out = {}
        for f in dataclasses.fields(cls):
            if not f.init or not f.metadata.get("config", True):
                continue
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = None
            if f.name in context:
                default = None
            if dataclasses.is_dataclass(default):  # a nested table: its given keys
                default = {
                    k: getattr(default, k) for k in keys_of(type(default)) if getattr(default, k) is not None
                }
            if isinstance(default, tuple):
                default = [list(p) if isinstance(p, tuple) else p for p in default]
            out[f.name] = Key(f.name, _kind(hints[f.name]), default)
        _KEYS[cls] = out
    return _KEYS[cls]


def check_value(key: str, kind, value):
    """`value` checked against a config type; raises `ConfigError` naming `key`."""
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {type(value).__name__} {show(value)}")
        if isinstance(value, int) and not -_FLOAT_MAX <= value <= _FLOAT_MAX:  # exact, no float
            raise ConfigError(f"{key}: number out of range (|value| <= {_FLOAT_MAX:.4g}), got {_big(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {type(value).__name__} {show(value)}")
        if abs(value) > _INT_RANGE:
            raise ConfigError(f"{key}: integer out of range (|value| < 2^63), got {_big(value)}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {show(value)}")
        return value
    if kind is str or kind == "path":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {type(value).__name__} {show(value)}")
        if kind == "path" and not value.strip():
            raise ConfigError(f"{key}: expected a file path, got an empty string")
        return value
    if kind == "floats":
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list of numbers, got {show(value)}")
        return [check_value(f"{key}[{i}]", float, v) for i, v in enumerate(value)]
    if kind == "strs":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{key}: expected a list of strings, got {show(value)}")
        return list(value)
    if isinstance(kind, type):
        return read(kind, value, key)
    if kind == "poles":
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list of poles (numbers or [re, im] pairs)")
        out = []
        for i, p in enumerate(value):
            if isinstance(p, list):
                if len(p) != 2:
                    raise ConfigError(f"{key}[{i}]: a complex pole is [re, im], got {show(p)}")
                out.append([check_value(f"{key}[{i}]", float, v) for v in p])
            else:
                out.append(check_value(f"{key}[{i}]", float, p))
        return out
    raise AssertionError(kind)


def read(cls, given: Any, where: str, *, optional: bool = False) -> dict:
    """The table `given` checked against `keys_of(cls)`, with every default filled in (a
    `None` default stays out). `optional = True` makes every key default to absent (the
    `[model]` overrides of `PlantParams`). Raises `ConfigError` naming `where.key`."""
    if not isinstance(given, dict):
        raise ConfigError(f"{where}: expected a table, got {show(given)}")
    keys = keys_of(cls)
    out = {}
    for k, v in given.items():
        if k not in keys:
            raise ConfigError(f"{where}.{esc(k)}: unknown key (known: {', '.join(sorted(keys))})")
        out[k] = check_value(f"{where}.{k}", keys[k].kind, v)
    if not optional:
        for k, key in keys.items():
            if k not in out and key.default is not None:
                out[k] = _copy(key.default)
    return out


def _big(value: int) -> str:
    """An integer for a message: whole below 2^96 (29 digits), else by its size."""
    if value.bit_length() <= 96:
        return str(value)
    sign = "-" if value < 0 else ""
    return f"an integer of about {sign}10^{int(value.bit_length() * math.log10(2))}"


def _copy(v):
    return [_copy(x) for x in v] if isinstance(v, list) else v


def construct(cls, where: str, /, **values):
    """`cls(**values)`, its `ParameterError` turned into a `ConfigError` naming `where.field`
    (nested tables are built into their own classes first)."""
    keys = keys_of(cls)
    for k, v in values.items():
        if k in keys and isinstance(keys[k].kind, type) and isinstance(v, dict):
            values[k] = construct(keys[k].kind, f"{where}.{k}", **v)
    try:
        return cls(**values)
    except ParameterError as e:
        raise ConfigError(f"{where}.{e.field}: {e.detail}") from None
