"""Batched robustness sweeps: every controller of a config on thousands of scenarios, in one
vmapped, jit-compiled computation per chunk, sharded over every device JAX sees.

No file I/O here: `avss_jax.cli.sweep` reads the config, stores chunks and writes the results;
`avss_jax.cli.plotting_sweep` draws them. One concept per module:

- `spec`: the `[sweep]` section below, parsed into a `SweepSpec` and its scenario table;
- `plan`: `plan_sweep`, which leaves of the `evaluate` arguments each swept key sets (and why
  a sweep row is exactly `avss run --set` of that scenario);
- `run`: `ChunkRunner`, one compiled, vmapped program per controller run chunk by chunk, sharded
  over every device (and process), and `assemble`, the table of its chunks;
- `summary`: `summarize`, the per-controller statistics of that table.

## The `[sweep]` config section

A sweep config is a complete `avss run` config plus a `[sweep]` table (`avss run` ignores it and
runs the base scenario; `--set` moves that scenario to any point of the sweep). Swept keys are
named exactly like `--set` keys: `plant.ms`, `model.ms`, `road.V`, `sim.travel_limit`,
`metrics.y_max`, `controllers.NAME.g_floor`.

Full grid (the Cartesian product; the last key varies fastest)::

    [sweep]
    mode = "grid"
    chunk_size = 4096                     # optional, scenarios per chunk (default 4096)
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
"""

from .plan import SweepPlan as SweepPlan
from .plan import plan_sweep as plan_sweep
from .run import ChunkRunner as ChunkRunner
from .run import assemble as assemble
from .run import to_host as to_host
from .spec import SweepSpec as SweepSpec
from .spec import parse_spec as parse_spec
from .spec import sample as sample
from .spec import scenario_config as scenario_config
from .spec import set_args as set_args
from .spec import spec_hash as spec_hash
from .summary import passive_ratio_summary as passive_ratio_summary
from .summary import status_counts as status_counts
from .summary import summarize as summarize

__all__ = [
    "SweepSpec",
    "SweepPlan",
    "ChunkRunner",
    "parse_spec",
    "plan_sweep",
    "sample",
    "scenario_config",
    "set_args",
    "spec_hash",
    "assemble",
    "summarize",
    "passive_ratio_summary",
    "status_counts",
    "to_host",
]
