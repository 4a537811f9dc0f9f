"""Per-kernel profile of the vmapped closed loop (the profile behind docs/performance.md#design).

    XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true python -m benchmarks.profile_loop pid 1024 [batch]

Runs the workload-b closed loop (`bench_trajectory.scenario`, J per sprung mass) for a batch of
`B` on a 0.5 s horizon under `jax.profiler.trace`, then prints the XLA kernels (thunks) by total
time: the `while` is the whole loop, the fusions inside it are the per-step kernels. With `batch`,
the loop is `evaluate_batch` (component-major state, the metrics in the carry; J kept) instead
of `vmap(simulate)`. Every parameter is a traced argument, as in a sweep. A loop small enough for
XLA's small-loop call (`avss_jax._runtime.configure_loops`: one trajectory, a batch of up to a
few hundred) shows as one `call`; add
`--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024` to `XLA_FLAGS` to see
its kernels. `benchmarks/profile_isa.py` says how XLA emitted them.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import sys
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp

import avss_jax as av

from .bench_trajectory import mass_batch, mass_J, scenario


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    name, B, loop = (list(argv) + ["pid", "1024", "simulate"][len(argv) :])[:3]
    plant, road, ref, _, ctrls = scenario()
    c, sim = ctrls[name], av.Simulator(t_final=0.5)

    # Every parameter an argument of the jitted function (traced, as in a sweep), not a
    # constant XLA could fold into the program.
    def one(ms, plant, road, c, ref):
        return mass_J(ms, plant, road, c, ref, sim)

    def batch(ms, plant, road, c, ref):
        m = mass_batch(ms, plant, road, c, ref, sim)
        return m["J"], m["status"]

    vmapped = jax.vmap(one, in_axes=(0, None, None, None, None))
    fn = eqx.filter_jit(batch if loop == "batch" else vmapped)
    ms = jnp.linspace(250.0, 330.0, int(B))
    f = lambda: fn(ms, plant, road, c, ref)  # noqa: E731
    jax.block_until_ready(f())
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(f())
        events = json.load(gzip.open(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    agg = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "ThunkExecutor", "end:")):
            agg[e["name"]][0] += 1
            agg[e["name"]][1] += e.get("dur", 0)
    print(f"{name}, batch {B}, {sim.n_steps} steps, {loop}: kernel, calls, total ms")
    for k, (n, us) in sorted(agg.items(), key=lambda kv: -kv[1][1])[:25]:
        print(f"{us / 1e3:9.1f} ms {n:7d}  {k[:90]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
