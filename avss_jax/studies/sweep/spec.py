"""The sweep spec: the `[sweep]` section of a config (format: the `avss_jax.studies.sweep` docstring),
parsed and checked into a `SweepSpec`, the scenario table it describes (grid axes or random
samples), the resolved config of one scenario, and the hash that names a sweep's results.

The only module of the package that reads config schemas: `_check_key` decides from the config
classes which keys may be swept (float fields that are not static), before any scenario is built.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
from typing import Any

import jax
import numpy as np

from ...config import ConfigError, apply_set, key_class, resolve
from ...model.schema import keys_of

FORMAT_VERSION = 1  # of the stored chunks; part of `spec_hash`
DEFAULT_CHUNK_SIZE = 4096  # a chunk stores no trajectory: its memory is small
MODES = ("grid", "random")
METHODS = ("uniform", "lhs")
_SPEC_KEYS = ("mode", "grid", "ranges", "method", "n", "seed", "chunk_size", "plot")
_NOT_SWEEPABLE = {"controllers.pid.direction": "it is the loop's sign, -1 or 1"}
SWEEPABLE_SECTIONS = ("plant", "model", "road", "sim", "metrics", "controllers")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed `[sweep]` section: the scenario table and how to run it.

    - `mode`: `"grid"` or `"random"`; `method`, `seed`: of random sampling (else None);
    - `keys`: the swept keys, named like `--set` keys; `values`: the scenarios, shape (n, k);
    - `bounds`: per key, the values to validate: every grid value of an axis of at most
      `CHECK_ALL` values, else its smallest and largest (a parameter's checks are intervals), or
      a range's two ends;
    - `chunk_size`: scenarios per chunk; `plot`: the two keys of the heatmaps (or fewer).
    """

    mode: str
    keys: tuple[str, ...]
    values: np.ndarray
    bounds: tuple[tuple[float, ...], ...]
    chunk_size: int
    method: str | None = None
    seed: int | None = None
    plot: tuple[str, ...] = ()

    def prefix(self, key: str) -> str:
        """The config path of a swept key, for messages (`sweep.grid.road.V`)."""
        return f"sweep.{'grid' if self.mode == 'grid' else 'ranges'}.{key}"


def _number(key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{key}: expected a finite number, got {v!r}")
    return float(v)


def _int(key, v, lo):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"{key}: expected an integer >= {lo}, got {v!r}")
    return v


def _grid_axis(key, v) -> list[float]:
    if isinstance(v, list):
        if not v:
            raise ConfigError(f"{key}: expected a non-empty list of numbers")
        vals = [_number(f"{key}[{i}]", x) for i, x in enumerate(v)]
        if len(set(vals)) != len(vals):
            raise ConfigError(f"{key}: repeated values in {vals}")
        return vals
    if isinstance(v, dict):
        extra = set(v) - {"start", "stop", "num"}
        if extra or len(v) != 3:
            raise ConfigError(f"{key}: expected {{start, stop, num}}, got keys {sorted(v)}")
        start, stop = _number(f"{key}.start", v["start"]), _number(f"{key}.stop", v["stop"])
        num = _int(f"{key}.num", v["num"], 1)
        if num > 1 and start == stop:
            raise ConfigError(f"{key}: start == stop with num = {num} repeats one value")
        return [float(x) for x in np.linspace(start, stop, num)]
    raise ConfigError(f"{key}: expected a list of numbers or {{start, stop, num}}, got {v!r}")


def _check_key(cfg: dict, prefix: str, key: str) -> None:
    """Reject keys that are unknown, non-numeric or static, with a one-line message. What a key
    is comes from its config class (`avss_jax.config.key_class`): a float field, not static."""
    parts = key.split(".")
    where = f"{prefix}.{key}" if prefix else key
    if parts[0] not in SWEEPABLE_SECTIONS:
        raise ConfigError(
            f"{where}: cannot sweep section {parts[0]!r} (sweepable: {', '.join(SWEEPABLE_SECTIONS)})"
        )
    try:
        cls, name = key_class(cfg, key)
    except ConfigError as e:
        raise ConfigError(f"{prefix + '.' if prefix else ''}{e}") from None
    kind = {c["name"]: c["kind"] for c in cfg["controllers"]}.get(parts[1]) if len(parts) == 3 else None
    generic = f"controllers.{kind}.{name}" if kind else key
    if generic in _NOT_SWEEPABLE:
        raise ConfigError(f"{where}: not sweepable: {_NOT_SWEEPABLE[generic]}")
    keys = keys_of(cls)
    if name not in keys:
        raise ConfigError(f"{where}: unknown key (known: {', '.join(sorted(keys))})")
    if next(f for f in dataclasses.fields(cls) if f.name == name).metadata.get("static", False):
        raise ConfigError(f"{where}: not sweepable: static (it sets the compiled program)")
    if keys[name].kind is not float:
        raise ConfigError(f"{where}: not sweepable: only numeric (float) keys can be swept")


def parse_spec(cfg: dict[str, Any], chunk_size: int | None = None) -> SweepSpec:
    """Validate `cfg["sweep"]` (a resolved config's pass-through section) and build the scenario
    table. Raises `ConfigError` with a one-line message naming the key.

    **Arguments:**

    - `cfg`: a resolved config (`config.resolve`) with a `sweep` table.
    - `chunk_size`: overrides `sweep.chunk_size`.

    **Returns:** a `SweepSpec`.
    """
    sw = cfg.get("sweep")
    if not isinstance(sw, dict):
        raise ConfigError("sweep: the config has no [sweep] table")
    for k in sw:
        if k not in _SPEC_KEYS:
            raise ConfigError(f"sweep.{k}: unknown key (known: {', '.join(_SPEC_KEYS)})")
    mode = sw.get("mode", "grid")
    if mode not in MODES:
        raise ConfigError(f"sweep.mode: must be one of {', '.join(MODES)}, got {mode!r}")
    cs = sw.get("chunk_size", DEFAULT_CHUNK_SIZE) if chunk_size is None else chunk_size
    cs = _int("sweep.chunk_size", cs, 1)
    method = seed = None
    if mode == "grid":
        for k in ("ranges", "method", "n", "seed"):
            if k in sw:
                raise ConfigError(f"sweep.{k}: only for mode = 'random' (this sweep is a grid)")
        table = sw.get("grid")
        if not isinstance(table, dict) or not table:
            raise ConfigError("sweep.grid: expected a table of key = [values] (at least one key)")
        axes = {}
        for key, v in table.items():
            _check_key(cfg, "sweep.grid", key)
            axes[key] = _grid_axis(f"sweep.grid.{key}", v)
        keys = tuple(axes)
        n = math.prod(len(a) for a in axes.values())
        if n > 10_000_000:
            raise ConfigError(f"sweep.grid: {n} scenarios is more than 1e7")
        values = np.array(list(itertools.product(*axes.values())), dtype=np.float64)
        bounds = tuple(_to_check(a) for a in axes.values())
    else:
        if "grid" in sw:
            raise ConfigError("sweep.grid: only for mode = 'grid' (this sweep is random)")
        method = sw.get("method", "lhs")
        if method not in METHODS:
            raise ConfigError(f"sweep.method: must be one of {', '.join(METHODS)}, got {method!r}")
        if "n" not in sw:
            raise ConfigError("sweep.n: required for mode = 'random' (the number of scenarios)")
        n = _int("sweep.n", sw["n"], 1)
        if n > 10_000_000:
            raise ConfigError(f"sweep.n: {n} scenarios is more than 1e7")
        seed = _int("sweep.seed", sw.get("seed", 0), 0)
        table = sw.get("ranges")
        if not isinstance(table, dict) or not table:
            raise ConfigError("sweep.ranges: expected a table of key = [low, high] (at least one)")
        lo, hi = [], []
        for key, v in table.items():
            _check_key(cfg, "sweep.ranges", key)
            where = f"sweep.ranges.{key}"
            if not isinstance(v, list) or len(v) != 2:
                raise ConfigError(f"{where}: expected [low, high], got {v!r}")
            a, b = _number(f"{where}[0]", v[0]), _number(f"{where}[1]", v[1])
            if not a < b:
                raise ConfigError(f"{where}: need low < high, got [{a}, {b}]")
            lo.append(a)
            hi.append(b)
        keys = tuple(table)
        values = sample(method, n, np.array(lo), np.array(hi), seed)
        bounds = tuple((a, b) for a, b in zip(lo, hi))
    plot = sw.get("plot", list(keys[:2]))
    if not isinstance(plot, list) or not all(isinstance(p, str) for p in plot) or len(plot) > 2:
        raise ConfigError(f"sweep.plot: expected a list of up to two swept keys, got {plot!r}")
    for p in plot:
        if p not in keys:
            raise ConfigError(f"sweep.plot: {p!r} is not a swept key (swept: {', '.join(keys)})")
    return SweepSpec(mode, keys, values, bounds, cs, method, seed, tuple(plot))


CHECK_ALL = 64  # grid axes with more values are validated at their ends only


def _to_check(axis) -> tuple[float, ...]:
    """The values of a grid axis to validate (see `SweepSpec.bounds`)."""
    axis = tuple(axis)
    return axis if len(axis) <= CHECK_ALL else (min(axis), max(axis))


def sample(method: str, n: int, lo: np.ndarray, hi: np.ndarray, seed: int) -> np.ndarray:
    """`n` points in the box `[lo, hi]` (shape (n, k)): i.i.d. uniform, or a Latin hypercube
    (each of the `n` equal strata of every axis holds exactly one point, jittered uniformly
    inside it, strata paired by independent random permutations). NumPy `default_rng(seed)`."""
    rng = np.random.default_rng(seed)
    k = len(lo)
    if method == "uniform":
        u = rng.random((n, k))
    else:
        u = np.empty((n, k))
        for j in range(k):
            u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return lo + (hi - lo) * u


def scenario_config(cfg: dict, keys, row) -> dict:
    """The resolved config of one scenario: `cfg` with `--set key=value` for each swept key.

    Exactly what `avss run CONFIG --set k=repr(v) ...` resolves (repr round-trips a float)."""
    raw = copy.deepcopy(cfg)
    for k, v in zip(keys, row):
        raw = apply_set(raw, f"{k}={float(v)!r}", float)
    return resolve(raw)


def set_args(keys, row) -> list[str]:
    """The `--set` arguments that move the base scenario to this row."""
    return [f"{k}={float(v)!r}" for k, v in zip(keys, row)]


def spec_hash(cfg: dict, spec: SweepSpec, chunk_size: int) -> str:
    """SHA-256 of everything a chunk's numbers depend on: the resolved config, the scenario
    table (bit for bit), the chunking and the storage format."""
    h = hashlib.sha256()
    h.update(
        json.dumps(
            {"cfg": cfg, "chunk_size": chunk_size, "format": FORMAT_VERSION}, sort_keys=True, default=str
        ).encode()
    )
    h.update(json.dumps(spec.keys).encode())
    h.update(np.ascontiguousarray(spec.values, dtype="<f8").tobytes())
    h.update(f"jax {jax.__version__}, x64 {jax.config.jax_enable_x64}".encode())
    return h.hexdigest()
