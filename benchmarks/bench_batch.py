"""Workload b: trajectories per second of a vmapped batch, PID and FBL, 1 vs 2 host devices.

Each trajectory is one sweep row: the 5 s closed loop under the eq (5) bump for its own sprung
mass `ms` (traced, so every batch element differs), reduced to J (eq (17)) and the status;
the plant, road, controller and reference are traced arguments too, as in a sweep.
Each device count runs in its own subprocess with
`XLA_FLAGS=--xla_force_host_platform_device_count=N`; the batch is laid out over a 1-d mesh with
`NamedSharding` (the jitted vmap is then partitioned by batch, one shard per device). Compile time
is measured apart (`lower().compile()`), and peak RSS is the process high-water mark.
"""

from __future__ import annotations

import json
import os

from . import run_child, target

_CHILD = r"""
import json, sys, time
import equinox as eqx, jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import avss_jax as av
from benchmarks import peak_rss_mb, timed
from benchmarks.bench_trajectory import mass_J, scenario
plan = json.loads(sys.argv[1])
plant, road, ref, sim, ctrls = scenario()
mesh = Mesh(np.array(jax.devices()), ("b",))
shard = NamedSharding(mesh, P("b"))
out = {"devices": len(jax.devices())}
for name, sizes in plan.items():
    c = ctrls[name]
    def batch(ms, plant, road, c, ref):  # every parameter traced, as in a sweep
        return jax.vmap(lambda m: mass_J(m, plant, road, c, ref, sim))(ms)
    f, args = eqx.filter_jit(batch), (plant, road, c, ref)
    for B in sizes:
        ms = jnp.linspace(250.0, 330.0, B)
        if B % len(jax.devices()) == 0:
            ms = jax.device_put(ms, shard)
        t0 = time.perf_counter(); comp = f.lower(ms, *args).compile(); tc = time.perf_counter() - t0
        reps = 1 if B >= 16384 else (2 if B >= 4096 else 3)
        st = timed(lambda: jax.block_until_ready(comp(ms, *args)), reps, warmup=1)
        J, status = comp(ms, *args)
        out[f"{name}/{B}"] = {"compile_s": tc, "time_s": st, "traj_per_s": B / st["median"],
                              "n_ok": int(np.sum(np.asarray(status) == 0)),
                              "peak_rss_mb": peak_rss_mb()}
        print(name, B, out[f"{name}/{B}"]["traj_per_s"], file=sys.stderr, flush=True)
print("JSON" + json.dumps(out))
"""


def _child(n_dev: int, plan: dict) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}").strip()
    return run_child(_CHILD, json.dumps(plan), env=env, timeout=1500)


def run(quick: bool = True) -> dict:
    sizes = [1, 16, 256, 1024, 4096, 16384]  # 1024: a `b/*` row of docs/performance.md#benchmarks
    # Quick mode skips the sizes that cost mostly compile time (each size is its own compile).
    plan = (
        {"pid": sizes, "fbl": sizes}
        if not quick
        else {"pid": [1, 256, 1024, 4096, 16384], "fbl": [1, 256, 1024, 4096]}
    )
    res = {n: _child(n, plan) for n in (1, 2)}
    rows, targets = [], []
    for name, bs in plan.items():
        for B in bs:
            a, b = res[1][f"{name}/{B}"], res[2][f"{name}/{B}"]
            rows.append(
                (
                    f"b/{name}",
                    f"batch {B} traj/s (1 dev | 2 dev)",
                    f"{a['traj_per_s']:.0f} | {b['traj_per_s']:.0f}",
                    f"x{b['traj_per_s'] / a['traj_per_s']:.2f} on 2 dev; compile {b['compile_s']:.1f} s; "
                    f"peak RSS {b['peak_rss_mb']:.0f} MiB; ok {b['n_ok']}/{B}",
                )
            )
        k = f"{name}/4096"
        goal = 4000.0 if name == "pid" else 1000.0
        targets.append(target(f"b.{name}.traj_per_s_4096_2dev", res[2][k]["traj_per_s"], goal))
        targets.append(
            target(
                f"b.{name}.speedup_2dev_vs_1dev_4096", res[2][k]["traj_per_s"] / res[1][k]["traj_per_s"], 1.7
            )
        )
    return {"rows": rows, "targets": targets, "raw": res}
