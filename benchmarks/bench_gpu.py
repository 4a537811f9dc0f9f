"""Sweep throughput on whatever JAX runs on (for `benchmarks/gpu.sh`): the chunk of `avss sweep`
(`sweep.ChunkRunner`, every metric online, the chunk sharded over every device) for PID and FBL
at chunks of B scenarios (default 1e5; `1e5,1e6` for both), on the scenarios of
`bench_sweep_vs_numba` (sprung masses of the eq (5) bump, 5 s, the design model following).

    python -m benchmarks.bench_gpu [B[,B...]] [--json PATH]

Prints one JSON object: devices, per size and controller the compile and run seconds (median of
3 after the compiling call), scenarios/s, and the 2-core CPU figure of `benchmarks/results.json`
(`bench_sweep_vs_numba`, steady) beside it.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out_path = argv[argv.index("--json") + 1] if "--json" in argv else None
    pos = [a for i, a in enumerate(argv) if not a.startswith("--") and (i == 0 or argv[i - 1] != "--json")]
    sizes = [int(float(v)) for v in pos[0].split(",")] if pos else [100_000]
    import jax
    import numpy as np

    from avss_jax import sweep as S

    from .bench_sweep_vs_numba import _config

    res = {"devices": [str(d) for d in jax.devices()], "sizes": sizes}
    try:
        with open(os.path.join(os.path.dirname(__file__), "results.json")) as f:
            cpu = json.load(f)["workloads"]["bench_sweep_vs_numba"]["raw"]
        res["cpu_reference"] = {k: cpu[k]["steady_per_s"] for k in ("pid", "fbl")}
    except (OSError, KeyError, ValueError):
        res["cpu_reference"] = None
    with tempfile.TemporaryDirectory(prefix="bench_gpu_") as work:
        for B in sizes:
            for name in ("pid", "fbl"):
                cfg = _config(name, B, os.path.join(work, f"{name}.toml"))
                plan = S.plan_sweep(cfg, B)
                runner = S.ChunkRunner(plan)
                vals = plan.chunk(0)
                t0 = time.perf_counter()
                runner.host(runner(vals), B)  # compiles
                tc = time.perf_counter() - t0
                ts = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    host = runner.host(runner(vals), B)
                    ts.append(time.perf_counter() - t0)
                med = statistics.median(ts)
                res[f"{name}/{B}"] = {
                    "first_call_s": tc,
                    "run_s": ts,
                    "scenarios_per_s": B / med,
                    "n_ok": int(np.sum(host[name]["status"] == 0)),
                    "J_median": float(np.nanmedian(host[name]["J"])),
                }
                print(name, B, f"{B / med:.0f} scenarios/s", file=sys.stderr, flush=True)
    print(json.dumps(res, indent=1))
    if out_path:
        with open(out_path, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
