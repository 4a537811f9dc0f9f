"""Sharded execution of a `SweepPlan`, chunk by chunk, and the table its chunks make.

Scenarios are cut into chunks of `chunk_size` (the last one padded by repeating its last
scenario), so memory is bounded whatever the sweep size; each chunk has the same shape, so each
controller compiles once. Within a chunk the batch axis is sharded over a 1-D `jax.sharding.Mesh` of
`jax.devices()` with `NamedSharding(mesh, P("batch"))` (the compiled chunk is padded up to a
multiple of the device count), and each device runs its rows as one component-major batch with
the metrics accumulated online (`avss_jax.sim.experiment.evaluate_batch`), so a chunk stores no
trajectory. A failing scenario is a
status value in its row (`avss_jax.sim.simulate.Status`); it never aborts the chunk.

**Several processes / hosts.** `avss sweep --coordinator HOST:PORT --num-processes N
--process-id I` (or no flags under SLURM's `srun` / Open MPI's `mpirun`) runs this same code in
N processes joined by `jax.distributed` (see `avss_jax.cli.sweep`): `jax.devices()` is then the
global device list, the mesh spans every process, inputs are built with
`jax.make_array_from_callback` (each process supplies its own shards of the same deterministic
scenario table) and results are gathered with `multihost_utils.process_allgather` (gloo on CPU).
Only process 0 writes files. From Python, call `jax.distributed.initialize()` before any JAX
computation (`import avss_jax` starts no backend; building a scenario does). Tested with 2
processes on one machine (`tests/test_sweep_processes.py`); not on several hosts or on GPUs.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..._x64 import require_x64
from ...sim.experiment import evaluate_batch
from ...sim.simulator import STATUS_NAMES
from .plan import SweepPlan

_COMPILED: dict = {}


def _batched(treedef, swept: tuple[int, ...], n_leaves: int, mesh: Mesh, static=None):
    """The compiled chunk: `evaluate_batch` of each device's rows, under `shard_map` over `mesh`.

    The swept leaves (indices `swept` of the array part of the `evaluate` arguments) are the
    columns of the batch, shape (chunk, len(swept)); every other array leaf (the rest of the
    plant, the poles, the step times, ...) is replicated, shared by the rows, and `static`, the
    non-array part (`eqx.partition`: an MLP's activation function), is part of the program. Each
    device runs its rows as one component-major batch (`avss_jax.sim.loop`), with the swept
    leaves `(rows,)` arrays and the rest scalars. Compiled once per structure (controller kind,
    static settings, swept leaves, mesh; cached here, per process).
    """
    static_leaves, static_def = jax.tree_util.tree_flatten(static)
    key = (
        treedef,
        swept,
        n_leaves,
        static_def,
        tuple(static_leaves),
        mesh.devices.shape,
        tuple(d.id for d in mesh.devices.flat),
    )
    if key not in _COMPILED:
        col = {i: j for j, i in enumerate(swept)}

        def local(columns, others):
            rows = columns.shape[0]
            it = iter(others)
            leaves = [columns[:, col[i]] if i in col else next(it) for i in range(n_leaves)]
            marks = [0 if i in col else None for i in range(n_leaves)]
            plant, road, ctrl, ref, sim, settings = eqx.combine(
                jax.tree_util.tree_unflatten(treedef, leaves), static
            )
            axes = jax.tree_util.tree_unflatten(treedef, marks)[:4]
            return evaluate_batch(plant, road, ctrl, ref, sim, settings, batch=rows, axes=axes)

        fn = jax.shard_map(
            local, mesh=mesh, in_specs=(P("batch", None), P()), out_specs=P("batch"), check_vma=False
        )
        _COMPILED[key] = jax.jit(
            fn,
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

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))


class ChunkRunner:
    """Runs chunks of a `SweepPlan` on a 1-D device mesh.

    `runner(values)` takes the (m, k) values of one chunk (`m <= plan.chunk_size`), pads it to
    `runner.shape` (the chunk size rounded up to a multiple of the device count) by repeating
    its last scenario, and returns `{controller: {metric: jax.Array of shape (runner.shape,)}}`,
    sharded along the batch axis. `runner.host(out, m)` gathers the first `m` rows to NumPy.
    """

    def __init__(self, plan: SweepPlan, devices=None):
        require_x64("sweep.ChunkRunner")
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
            swept = tuple(sorted({i for idx in plan.slots[n] for i in idx}))
            self.fns[n] = _batched(plan.treedefs[n], swept, len(leaves), self.mesh, plan.statics[n])
            self.base[n] = np.array([float(leaves[i]) for i in swept], dtype=np.float64)
            col = {i: j for j, i in enumerate(swept)}  # leaf index -> column index
            self.columns[n] = [np.array([col[i] for i in idx], dtype=int) for idx in plan.slots[n]]
            self.others[n] = [_global(np.asarray(x), rep) for i, x in enumerate(leaves) if i not in col]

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
