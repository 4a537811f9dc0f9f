"""Batched robustness sweeps: every controller of a config on thousands of scenarios, in one
vmapped, jit-compiled computation per chunk, sharded over every device JAX sees.

No file I/O here: `avss_jax._cli_sweep` reads the config, stores chunks and writes the results;
`avss_jax.plotting_sweep` draws them.

## The `[sweep]` config section

A sweep config is a complete `avss run` config plus a `[sweep]` table (`avss run` ignores it and
runs the base scenario; `--set` moves that scenario to any point of the sweep). Swept keys are
named exactly like `--set` keys: `plant.ms`, `model.ms`, `road.V`, `sim.travel_limit`,
`metrics.y_max`, `controllers.NAME.g_floor`.

Full grid (the Cartesian product; the last key varies fastest)::

    [sweep]
    mode = "grid"
    chunk_size = 256                      # optional, scenarios per chunk (default 256)
    [sweep.grid]
    "road.V" = [10.0, 20.0, 30.0]         # an explicit list ...
    "road.a" = { start = 0.02, stop = 0.14, num = 7 }   # ... or numpy.linspace(start, stop, num)

Random sampling over ranges (seeded, reproducible)::

    [sweep]
    mode = "random"
    method = "lhs"                        # "uniform" or "lhs" (Latin hypercube)
    n = 1000
    seed = 0
    [sweep.ranges]
    "plant.ms" = [250.0, 450.0]           # [low, high], low < high
    "road.V" = [10.0, 40.0]

Optional `plot = ["road.V", "road.a"]` picks the two swept keys of the heatmaps (default: the
first two).

**Which keys can be swept.** Any key whose config type is a number (float) and which the JAX core
traces: every `plant.*` and `model.*` field, the numeric fields of the base road kind,
`sim.travel_limit`, every `metrics.*`, and numeric controller keys (`fbl`: `prefilter_pole`,
`g_floor`, `u_max`; `pid`: `Kp`, `Ti`, `Td`, `alpha`, `u_max`). Static settings (`sim.t_final`,
`sim.Ts`, `saturate`, ...) set the compiled program and cannot be swept; `pid.direction` is a sign.

**Exactness.** A sweep row is the same computation as `avss run CONFIG --set k=v ...` of that
scenario. `plan_sweep` builds the base scenario with `config.build` (at the first scenario's
values) and then *discovers*, by building the scenario again at other values of each swept key,
which leaves of the `evaluate` arguments that key sets: `plant.ms` sets `plant.ms` and also the
design model's `ms` (in `Scenario.model` and inside an FBL controller) unless `[model]` pins it;
`plant.u_max` also sets `metrics.u_max` and the controllers' `u_max` unless those are given. A key
is accepted only if each leaf it sets equals the swept value (checked at three values) and
nothing static changes; inside the vmapped function those leaves are replaced by the scenario's
value. Swept ranges are validated before any work starts by resolving the config at each grid value
or at both ends of each range, so a non-physical value fails with one line naming the key.

## Execution

Scenarios are cut into chunks of `chunk_size` (the last one padded by repeating its last
scenario), so memory is bounded whatever the sweep size; each chunk has the same shape, so each
controller compiles once. Within a chunk the scenarios are `eqx.filter_vmap`-ed; the batch axis is
sharded over a 1-D `jax.sharding.Mesh` of `jax.devices()` with `NamedSharding(mesh, P("batch"))`
(the compiled chunk is padded up to a multiple of the device count). A failing scenario is a
status value in its row (`avss_jax.simulate.Status`); it never aborts the chunk.

**Several processes / hosts.** `avss sweep --coordinator HOST:PORT --num-processes N
--process-id I` (or no flags under SLURM's `srun` / Open MPI's `mpirun`) runs this same code in
N processes joined by `jax.distributed` (see `avss_jax._cli_sweep`): `jax.devices()` is then the
global device list, the mesh spans every process, inputs are built with
`jax.make_array_from_callback` (each process supplies its own shards of the same deterministic
scenario table) and results are gathered with `multihost_utils.process_allgather` (gloo on CPU).
Only process 0 writes files. From Python, call `jax.distributed.initialize()` *before*
`import avss_jax`: the import creates arrays (Module defaults), which starts a JAX backend, and
`initialize` must come before any backend. Tested with 2 processes on one machine
(`tests/test_sweep_processes.py`); not on several hosts or on GPUs.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..config import CONTROLLER_SCHEMAS, ROAD_SCHEMAS, SCHEMA, ConfigError, apply_set, build, resolve
from ..experiment import evaluate
from ..simulate import STATUS_NAMES

FORMAT_VERSION = 1
DEFAULT_CHUNK_SIZE = 256
MODES = ("grid", "random")
METHODS = ("uniform", "lhs")
_SPEC_KEYS = ("mode", "grid", "ranges", "method", "n", "seed", "chunk_size", "plot")
_NOT_SWEEPABLE = {"controllers.pid.direction": "it is the loop's sign, -1 or 1"}


# --------------------------------------------------------------------------------------------
# The spec


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed `[sweep]` section: the scenario table and how to run it.

    - `mode`: `"grid"` or `"random"`; `method`, `seed`: of random sampling (else None);
    - `keys`: the swept keys, named like `--set` keys; `values`: the scenarios, shape (n, k);
    - `bounds`: per key, the values to validate (every grid value, or a range's two ends);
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
    """Reject keys that are unknown, non-numeric or static, with a one-line message."""
    parts = key.split(".")
    where = f"{prefix}.{key}" if prefix else key
    generic = f"controllers.{_kind_of(cfg, parts[1])}.{parts[-1]}" if len(parts) == 3 else key
    if generic in _NOT_SWEEPABLE:
        raise ConfigError(f"{where}: not sweepable: {_NOT_SWEEPABLE[generic]}")
    if parts[0] == "controllers":
        if len(parts) != 3:
            raise ConfigError(f"{where}: expected controllers.NAME.key")
        kind = _kind_of(cfg, parts[1])
        if kind is None:
            names = ", ".join(c["name"] for c in cfg["controllers"])
            raise ConfigError(f"{where}: no controller named {parts[1]!r} (have: {names})")
        schema = CONTROLLER_SCHEMAS[kind]
    elif len(parts) != 2:
        raise ConfigError(f"{where}: expected section.key (or controllers.NAME.key)")
    elif parts[0] in ("plant", "model", "metrics"):
        schema = SCHEMA[parts[0]]
    elif parts[0] == "road":
        schema = ROAD_SCHEMAS[cfg["road"]["kind"]]
    elif parts[0] == "sim":
        if parts[1] in SCHEMA["sim"] and parts[1] != "travel_limit":
            raise ConfigError(
                f"{where}: not sweepable: static (it sets the compiled program); "
                "only sim.travel_limit is traced"
            )
        schema = SCHEMA["sim"]
    else:
        raise ConfigError(
            f"{where}: cannot sweep section {parts[0]!r} "
            "(sweepable: plant, model, road, sim, metrics, controllers)"
        )
    name = parts[-1]
    if name not in schema:
        raise ConfigError(f"{where}: unknown key (known: {', '.join(sorted(schema))})")
    if schema[name][0] is not float:
        raise ConfigError(f"{where}: not sweepable: only numeric (float) keys can be swept")


def _kind_of(cfg, name):
    for c in cfg["controllers"]:
        if c["name"] == name:
            return c["kind"]
    return None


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
        bounds = tuple(tuple(a) for a in axes.values())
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


# --------------------------------------------------------------------------------------------
# The plan: which leaves each swept key sets


def _eval_args(scen, name):
    return (scen.plant, scen.road, scen.controllers[name], scen.reference, scen.sim, scen.metrics)


@dataclasses.dataclass
class SweepPlan:
    """A validated sweep, ready to run.

    - `cfg`: the resolved config (with `[sweep]`); `spec`: the `SweepSpec`;
    - `controllers`: names, in config order;
    - `leaves[name]`, `treedefs[name]`: the flattened `evaluate` arguments of the base scenario
      (the first scenario) for that controller;
    - `slots[name]`: per swept key, the indices of the leaves it sets (possibly none: a
      controller's key does not touch the others);
    - `chunk_size`: scenarios per chunk (`min(spec.chunk_size, n)`);
    - `spec_hash`: identifies the sweep's results (config, scenario table, chunking, format).
    """

    cfg: dict
    spec: SweepSpec
    controllers: tuple[str, ...]
    leaves: dict[str, list]
    treedefs: dict[str, Any]
    slots: dict[str, tuple[tuple[int, ...], ...]]
    chunk_size: int
    spec_hash: str

    @property
    def keys(self) -> tuple[str, ...]:
        return self.spec.keys

    @property
    def values(self) -> np.ndarray:
        return self.spec.values

    @property
    def n_scenarios(self) -> int:
        return self.spec.values.shape[0]

    @property
    def n_chunks(self) -> int:
        return -(-self.n_scenarios // self.chunk_size)

    def chunk(self, i: int) -> np.ndarray:
        """The scenario values of chunk `i`, shape (m, k), `m <= chunk_size`."""
        return self.spec.values[i * self.chunk_size : (i + 1) * self.chunk_size]


def _resolve_at(cfg, spec, base_row, j, v):
    row = list(base_row)
    row[j] = v
    try:
        return scenario_config(cfg, spec.keys, row)
    except ConfigError as e:
        raise ConfigError(f"{spec.prefix(spec.keys[j])}: value {v!r} is invalid: {e}") from None


def plan_sweep(cfg: dict, chunk_size: int | None = None) -> SweepPlan:
    """Parse and validate the sweep of a resolved config and find what each key sets.

    Raises `ConfigError` (one line, naming the key) for a bad spec, a non-physical swept value,
    or a key that is not traced. See the module docstring.
    """
    spec = parse_spec(cfg, chunk_size)
    for j, key in enumerate(spec.keys):  # each key alone, so that the message names it
        for v in spec.bounds[j]:  # every grid value / both ends of a range
            try:
                scenario_config(cfg, [key], [v])
            except ConfigError as e:
                raise ConfigError(f"{spec.prefix(key)}: value {v!r} is invalid: {e}") from None
    base_row = spec.values[0]
    try:
        base_cfg = scenario_config(cfg, spec.keys, base_row)
    except ConfigError as e:
        raise ConfigError(f"sweep: the first scenario is invalid: {e}") from None
    base = build(base_cfg)
    names = tuple(base.controllers)
    flat = {n: jax.tree_util.tree_flatten_with_path(_eval_args(base, n)) for n in names}
    leaves = {n: [leaf for _, leaf in flat[n][0]] for n in names}
    treedefs = {n: flat[n][1] for n in names}
    slots = {n: [] for n in names}
    for j, key in enumerate(spec.keys):
        where = spec.prefix(key)
        col = spec.values[:, j]
        others = np.unique(col[col != base_row[j]])
        if others.size == 0:  # a one-value axis: the base scenario already has it
            for n in names:
                slots[n].append(())
            continue
        probes = [others[np.argmax(np.abs(others - base_row[j]))], others[others.size // 2]]
        found = {n: None for n in names}
        for v in probes:
            scen = build(_resolve_at(cfg, spec, base_row, j, float(v)))
            for n in names:
                fl, td = jax.tree_util.tree_flatten_with_path(_eval_args(scen, n))
                if td != treedefs[n]:
                    raise ConfigError(f"{where}: not sweepable: it changes a static setting of {n}")
                changed = []
                for i, ((path, new), old) in enumerate(zip(fl, leaves[n])):
                    a, b = np.asarray(new), np.asarray(old)
                    if a.dtype == object or b.dtype == object:  # a function leaf (an MLP's activation)
                        if new is old or new == old:
                            continue
                        raise ConfigError(f"{where}: not sweepable: it changes a static setting of {n}")
                    if a.shape == b.shape and np.array_equal(a, b, equal_nan=True):
                        continue
                    if a.shape != () or float(a) != float(v) or float(b) != float(base_row[j]):
                        raise ConfigError(
                            f"{where}: not sweepable: it sets {n}{jax.tree_util.keystr(path)} "
                            "to a derived value, not to the swept value"
                        )
                    changed.append(i)
                if found[n] is not None and found[n] != changed:
                    raise ConfigError(f"{where}: not sweepable: its effect on {n} is not uniform")
                found[n] = changed
        if not any(found.values()):
            raise ConfigError(f"{where}: has no effect on any controller's scenario")
        for n in names:
            slots[n].append(tuple(found[n]))
    for n in names:
        seen = {}
        for key, idx in zip(spec.keys, slots[n]):
            for i in idx:
                if i in seen:
                    path = jax.tree_util.keystr(flat[n][0][i][0])
                    raise ConfigError(
                        f"{spec.prefix(key)}: sets {n}{path}, which {seen[i]} also sets; "
                        "sweep only one of them"
                    )
                seen[i] = key
    cs = min(spec.chunk_size, spec.values.shape[0])
    return SweepPlan(
        cfg=cfg,
        spec=spec,
        controllers=names,
        leaves=leaves,
        treedefs=treedefs,
        slots={n: tuple(s) for n, s in slots.items()},
        chunk_size=cs,
        spec_hash=spec_hash(cfg, spec, cs),
    )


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


# --------------------------------------------------------------------------------------------
# Execution


def _scalar_mask(leaves) -> tuple[bool, ...]:
    """Which leaves travel as batch columns: every float64 scalar (the swept ones and the rest)."""
    return tuple(np.asarray(x).shape == () and np.asarray(x).dtype == np.float64 for x in leaves)


_COMPILED: dict = {}


def _static_leaves(leaves) -> tuple:
    """`(index, leaf)` of the leaves that are not arrays (an MLP's activation function): they are
    part of the program, not of its inputs."""
    return tuple((i, x) for i, x in enumerate(leaves) if np.asarray(x).dtype == object)


def _batched(treedef, mask: tuple[bool, ...], mesh: Mesh, statics: tuple = ()):
    """`jit(filter_vmap(evaluate))` over one chunk, sharded over `mesh`.

    Every scalar float leaf of the `evaluate` arguments is a column of the batch (shape
    (chunk, n_scalars)), swept or not; the other leaves (poles, step times, ...) are replicated.
    So the compiled program depends only on the structure (controller kind, static settings,
    mesh), not on which keys are swept: sweeps of different keys with the same controllers share
    it (cached here, per process).
    """
    key = (treedef, mask, statics, mesh.devices.shape, tuple(d.id for d in mesh.devices.flat))
    if key not in _COMPILED:
        fixed = dict(statics)

        def one(scalars, others):
            it_s, it_o = iter(range(scalars.shape[0])), iter(others)
            leaves = [
                fixed[i] if i in fixed else scalars[next(it_s)] if m else next(it_o)
                for i, m in enumerate(mask)
            ]
            _, metrics = evaluate(*jax.tree_util.tree_unflatten(treedef, leaves))
            return metrics

        vm = eqx.filter_vmap(one, in_axes=(0, None))

        def chunk(scalars, others):
            return vm(scalars, others)

        _COMPILED[key] = jax.jit(
            chunk,
            in_shardings=(NamedSharding(mesh, P("batch", None)), NamedSharding(mesh, P())),
            out_shardings=NamedSharding(mesh, P("batch")),
        )
    return _COMPILED[key]


def _global(x: np.ndarray, sharding) -> jax.Array:
    """A global array from host data that every process holds in full (multi-host safe)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def to_host(a: jax.Array) -> np.ndarray:
    """A (possibly multi-host) sharded array, gathered to NumPy on every process."""
    if getattr(a, "is_fully_addressable", True):
        return np.asarray(a)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))


class ChunkRunner:
    """Runs chunks of a `SweepPlan` on a 1-D device mesh.

    `runner(values)` takes the (m, k) values of one chunk (`m <= plan.chunk_size`), pads it to
    `runner.shape` (the chunk size rounded up to a multiple of the device count) by repeating
    its last scenario, and returns `{controller: {metric: jax.Array of shape (runner.shape,)}}`,
    sharded along the batch axis. `runner.host(out, m)` gathers the first `m` rows to NumPy.
    """

    def __init__(self, plan: SweepPlan, devices=None):
        devices = list(jax.devices() if devices is None else devices)
        self.plan = plan
        self.devices = devices
        self.mesh = Mesh(np.asarray(devices), ("batch",))
        nd = len(devices)
        self.shape = -(-plan.chunk_size // nd) * nd
        rep = NamedSharding(self.mesh, P())
        self.batch_sharding = NamedSharding(self.mesh, P("batch", None))
        self.fns, self.base, self.columns, self.others = {}, {}, {}, {}
        for n in plan.controllers:
            leaves = plan.leaves[n]
            mask = _scalar_mask(leaves)
            statics = _static_leaves(leaves)
            self.fns[n] = _batched(plan.treedefs[n], mask, self.mesh, statics)
            self.base[n] = np.array([float(x) for x, m in zip(leaves, mask) if m], dtype=np.float64)
            col = np.cumsum(mask) - 1  # leaf index -> column index
            self.columns[n] = [np.array([col[i] for i in idx], dtype=int) for idx in plan.slots[n]]
            fixed = {i for i, _ in statics}
            self.others[n] = [
                _global(np.asarray(x), rep)
                for i, (x, m) in enumerate(zip(leaves, mask))
                if not m and i not in fixed
            ]

    def __call__(self, values: np.ndarray) -> dict[str, dict[str, jax.Array]]:
        values = np.asarray(values, dtype=np.float64)
        m = values.shape[0]
        if values.ndim != 2 or values.shape[1] != len(self.plan.keys) or not 1 <= m <= self.shape:
            raise ValueError(f"a chunk is (1..{self.shape}, {len(self.plan.keys)}), got {values.shape}")
        padded = np.concatenate([values, np.repeat(values[-1:], self.shape - m, axis=0)])
        out = {}
        for n in self.plan.controllers:
            table = np.tile(self.base[n], (self.shape, 1))
            for j, cols in enumerate(self.columns[n]):
                table[:, cols] = padded[:, j : j + 1]
            out[n] = self.fns[n](_global(table, self.batch_sharding), self.others[n])
        return out

    @staticmethod
    def host(out: dict, m: int) -> dict[str, dict[str, np.ndarray]]:
        return {n: {k: to_host(v)[:m] for k, v in ms.items()} for n, ms in out.items()}


# --------------------------------------------------------------------------------------------
# Results


def assemble(plan: SweepPlan, chunks: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, np.ndarray]:
    """The sweep table, column-wise: one row per (scenario, controller), scenario-major.

    Columns: `scenario` (index), the swept keys, `controller`, then every metric in the order of
    `metrics.json`, with `status` as its name (`ok`, `travel_limit`, ...).
    """
    names = plan.controllers
    nc = len(names)
    first = chunks[0][names[0]]
    cols: dict[str, np.ndarray] = {}
    n = plan.n_scenarios
    cols["scenario"] = np.repeat(np.arange(n), nc)
    for j, k in enumerate(plan.keys):
        cols[k] = np.repeat(plan.values[:, j], nc)
    cols["controller"] = np.tile(np.array(names), n)
    for metric in first:
        per = np.stack([np.concatenate([c[name][metric] for c in chunks]) for name in names], 1)
        if per.shape[0] != n:
            raise ValueError(f"chunks hold {per.shape[0]} scenarios, the sweep has {n}")
        col = per.reshape(-1)
        if metric == "status":
            lut = np.array([STATUS_NAMES[i] for i in range(max(STATUS_NAMES) + 1)])
            col = lut[col.astype(int)]
        cols[metric] = col
    return cols


PERCENTILES = (5, 50, 95, 99)
# Metrics summarised (worst = largest; "meets_*" are counted instead).
SUMMARY_METRICS = (
    "J",
    "rise_time_s",
    "overshoot_pct",
    "steady_state_error_pct",
    "control_peak_pct",
    "body_acc_rms",
    "body_acc_peak",
    "travel_max",
    "tyre_deflection_rms",
    "tyre_load_ratio_peak",
    "body_acc_wk_rms",
    "tyre_load_rms_ratio",
    "time_off_ground_s",
    "travel_rms",
)
# issue 17: with a passive controller in the sweep, each controller's ratio to it, per scenario.
RATIO_METRICS = (
    "body_acc_wk_rms",
    "body_acc_rms",
    "tyre_load_rms_ratio",
    "tyre_load_ratio_peak",
    "travel_rms",
)


def summarize(plan: SweepPlan, cols: dict[str, np.ndarray]) -> dict:
    """Per controller: scenario and failure counts (by status), requirement pass counts, and for
    each metric of `SUMMARY_METRICS` over the runs with status `ok`: the worst case (largest
    value, with its scenario and swept values), mean and percentiles `PERCENTILES` of the finite
    values. NaN means "not measured" (a step outside the horizon) and is left out (`n` counts the
    measured runs); an infinite value (a rise time that never reached 90 %) counts in
    `n_infinite` and ranks as the worst (`worst` is then null, as in `metrics.json`)."""
    out = {
        "n_scenarios": plan.n_scenarios,
        "keys": list(plan.keys),
        "mode": plan.spec.mode,
        "spec_hash": plan.spec_hash,
        "controllers": {},
    }
    for name in plan.controllers:
        sel = cols["controller"] == name
        status = cols["status"][sel]
        ok = status == "ok"
        d = {
            "n": int(sel.sum()),
            "n_failed": int((~ok).sum()),
            "failures": {s: int((status == s).sum()) for s in STATUS_NAMES.values() if s != "ok"},
            "n_meets_requirements": int(cols["meets_requirements"][sel].sum()),
            "n_meets_rise": int(cols["meets_rise"][sel].sum()),
            "n_meets_overshoot": int(cols["meets_overshoot"][sel].sum()),
            "metrics": {},
        }
        scen = cols["scenario"][sel]
        for metric in SUMMARY_METRICS:
            if metric not in cols:
                continue
            v = np.asarray(cols[metric][sel], dtype=float)[ok]
            s = scen[ok]
            fin = np.isfinite(v)
            measured = ~np.isnan(v)
            entry = {"n": int(measured.sum()), "n_infinite": int(np.isinf(v).sum())}
            if measured.any():
                iw = int(np.argmax(np.where(measured, v, -np.inf)))
                i = int(s[iw])
                entry["worst"] = _num(v[iw])
                entry["worst_scenario"] = i
                entry["worst_at"] = {k: float(plan.values[i, j]) for j, k in enumerate(plan.keys)}
            if fin.any():
                entry["mean"] = float(np.mean(v[fin]))
                for p in PERCENTILES:
                    entry[f"p{p}"] = float(np.percentile(v[fin], p))
            d["metrics"][metric] = entry
        out["controllers"][name] = d
    passive = [c["name"] for c in plan.cfg["controllers"] if c["kind"] == "passive"]
    if passive:
        out["ratio_to_passive"] = ratios_to_passive(plan, cols, passive[0])
    return out


def ratios_to_passive(plan: SweepPlan, cols: dict[str, np.ndarray], passive: str) -> dict:
    """Per controller and metric of `RATIO_METRICS`, the ratio to the passive controller's value
    on the same scenario, over the scenarios where both runs have status `ok` and finite,
    positive values: `n`, `median`, `min`, `max` (with its swept values) and `n_below_1` (the
    scenarios where the controller beats passive). Below 1 is better for every one of them."""
    out = {"reference": passive}
    ref = cols["controller"] == passive
    ref_ok = cols["status"][ref] == "ok"
    for name in plan.controllers:
        sel = cols["controller"] == name
        ok = ref_ok & (cols["status"][sel] == "ok")
        d = {}
        for metric in RATIO_METRICS:
            if metric not in cols:
                continue
            a = np.asarray(cols[metric][sel], dtype=float)
            b = np.asarray(cols[metric][ref], dtype=float)
            good = ok & np.isfinite(a) & np.isfinite(b) & (b > 0)
            r = a[good] / b[good]
            entry = {"n": int(good.sum())}
            if r.size:
                i = int(cols["scenario"][sel][good][np.argmax(r)])
                entry.update(
                    median=float(np.median(r)),
                    min=float(r.min()),
                    max=float(r.max()),
                    max_at={k: float(plan.values[i, j]) for j, k in enumerate(plan.keys)},
                    n_below_1=int((r < 1).sum()),
                )
            d[metric] = entry
        out[name] = d
    return out


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def status_counts(out_host: dict) -> dict[str, int]:
    """Failing runs in one chunk's host results, per controller (for progress lines)."""
    return {n: int(np.sum(np.asarray(ms["status"]) != 0)) for n, ms in out_host.items()}


__all__ = [
    "SweepSpec",
    "SweepPlan",
    "ChunkRunner",
    "parse_spec",
    "plan_sweep",
    "sample",
    "scenario_config",
    "set_args",
    "assemble",
    "summarize",
    "ratios_to_passive",
    "to_host",
]
