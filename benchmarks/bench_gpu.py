"""Batch throughput on whatever JAX runs on (for `benchmarks/gpu.sh`): `batch_loop.batch_metrics`
for PID and FBL at batch B (default 1e5), the 5 s bump scenario of `bench_trajectory`, one
sprung mass per trajectory, sharded over every device.

    python -m benchmarks.bench_gpu [B] [--json PATH]

Prints one JSON object: devices, compile and run seconds (median of 3 after a warm-up),
trajectories/s, and the 2-core CPU figure of `benchmarks/results.json` (`bench_numba`) beside it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import sys
import time


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out_path = argv[argv.index("--json") + 1] if "--json" in argv else None
    pos = [a for i, a in enumerate(argv) if not a.startswith("--") and (i == 0 or argv[i - 1] != "--json")]
    B = int(float(pos[0])) if pos else 100_000
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import avss_jax as av
    from avss_jax.sim.batch_loop import batch_axes, batch_metrics

    from .bench_trajectory import scenario

    plant, road, ref, sim, ctrls = scenario()
    st = av.MetricSettings()
    devs = jax.devices()
    B = (B + len(devs) - 1) // len(devs) * len(devs)
    ms = jax.device_put(
        jnp.linspace(250.0, 330.0, B), NamedSharding(Mesh(np.array(devs), ("b",)), PartitionSpec("b"))
    )
    res = {"devices": [str(d) for d in devs], "B": B}
    try:
        with open(os.path.join(os.path.dirname(__file__), "results.json")) as f:
            cpu = json.load(f)["workloads"]["bench_numba"]["raw"]
        res["cpu_reference"] = {k: cpu[f"batch/{k}"]["traj_per_s"] for k in ("pid", "fbl")}
    except (OSError, KeyError, ValueError):
        res["cpu_reference"] = None
    for name, c in ctrls.items():

        def f(ms, name=name, c=c):
            p = dataclasses.replace(plant, ms=ms)
            if name == "pid":
                cc, ca = c, None
            else:
                cc, ca = dataclasses.replace(c, model=p.smoothed()), batch_axes(c, lambda q: q.model.ms)
            m = batch_metrics(
                p, road, cc, ref, sim, st, axes=(batch_axes(plant, lambda q: q.ms), None, ca), batch=B
            )
            return m["J"], m["status"]

        t0 = time.perf_counter()
        comp = jax.jit(f).lower(ms).compile()
        tc = time.perf_counter() - t0
        jax.block_until_ready(comp(ms))
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            J, status = jax.block_until_ready(comp(ms))
            ts.append(time.perf_counter() - t0)
        med = statistics.median(ts)
        res[name] = {
            "compile_s": tc,
            "run_s": ts,
            "traj_per_s": B / med,
            "n_ok": int(np.sum(np.asarray(status) == 0)),
            "J_median": float(np.nanmedian(np.asarray(J))),
        }
        print(name, f"{B / med:.0f} traj/s", file=sys.stderr, flush=True)
    print(json.dumps(res, indent=1))
    if out_path:
        with open(out_path, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
