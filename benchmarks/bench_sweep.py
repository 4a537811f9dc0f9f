"""Sweep throughput: scenario-controller runs per second through `avss_jax.studies.sweep` at
chunk (batch) sizes 1 .. 16384, on 1 vs 2 host devices, and the peak memory and wall time of a
100k-scenario `avss sweep`.

    python -m benchmarks.bench_sweep [--quick]

- **Throughput.** `configs/sweep_random.toml` (PID and exact FBL, 7 random parameters), planned
  with `chunk_size = B`; each device count runs in its own subprocess with
  `XLA_FLAGS=--xla_force_host_platform_device_count=N` (the chunk is sharded over a 1-D mesh by
  `ChunkRunner`). Sizes 1, 16, 256, 1024, 4096, 16384 (full) or 1, 256, 4096 (quick). Per size:
  the first chunk (compile + run) and the median of the next ones
  (steady state); runs/s = B x 2 controllers / steady chunk time. The horizon is shortened (1 s
  full, 0.2 s quick) to keep the run short; runs/s scale as 1/horizon (a chunk stores no
  trajectory, so its memory does not depend on the horizon).
- **Memory.** `avss sweep configs/sweep_random.toml --set sweep.n=100000` in a fresh process;
  peak RSS from `resource.getrusage(RUSAGE_CHILDREN)` of a wrapper that runs only it. Full mode
  uses the full 5 s horizon (tens of minutes on 2 cores); quick mode 0.05 s.

`run(quick) -> dict` (for `benchmarks.run`): `rows` `(workload, metric, value, note)`, `raw`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from . import ROOT, json_line

CONFIG = os.path.join(ROOT, "configs", "sweep_random.toml")

_CHILD = r"""
import json, resource, statistics, sys, time
import numpy as np
import benchmarks  # the avss command's process set-up (float64, XLA flags)
from avss_jax import cli, sweep as S
sizes, t_final, repeats = json.loads(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
out = {}
for B in sizes:
    n = B * (repeats + 1)
    cfg = cli.read_config(sys.argv[4], [f"sweep.n={n}", f"sim.t_final={t_final}"])
    plan = S.plan_sweep(cfg, B)
    runner = S.ChunkRunner(plan)
    nc = len(plan.controllers)
    ts, J = [], []
    for i in range(plan.n_chunks):
        t0 = time.perf_counter()
        host = runner.host(runner(plan.chunk(i)), B)
        ts.append(time.perf_counter() - t0)
        J.append(np.stack([host[c]["J"] for c in plan.controllers]))
    steady = statistics.median(ts[1:])
    out[B] = {
        "first_chunk_s": ts[0], "steady_chunk_s": steady, "steady_min_s": min(ts[1:]),
        "runs_per_s": B * nc / steady, "scenarios_per_s": B / steady,
        "compiled_shape": runner.shape, "devices": len(runner.devices),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "J_first_chunk": np.asarray(J[0]).tolist() if B <= 256 else None,
    }
    print(B, f"{out[B]['runs_per_s']:.0f} runs/s", file=sys.stderr, flush=True)
print("JSON" + json.dumps(out))
"""

_MEASURE = r"""
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.run(sys.argv[1:], capture_output=True, text=True)
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print("JSON" + json.dumps({"rc": p.returncode, "wall_s": wall, "peak_rss_mib": ru.ru_maxrss / 1024,
                           "cpu_s": ru.ru_utime + ru.ru_stime, "stderr_tail": p.stderr[-1500:]}))
"""


def throughput(n_devices: int, sizes, t_final: float, repeats: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_devices}"
    ).strip()
    p = subprocess.run(
        [sys.executable, "-c", _CHILD, json.dumps(list(sizes)), str(t_final), str(repeats), CONFIG],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=7200,
    )
    return {int(k): v for k, v in json_line(p.stdout, p.stderr).items()}


def memory_100k(t_final: float, n: int = 100_000, chunk_size: int = 4096) -> dict:
    """Peak RSS and wall time of `avss sweep` over `n` random scenarios (fresh process)."""
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as d:
        cmd = [
            sys.executable, "-m", "avss_jax.cli", "sweep", CONFIG, "--out", os.path.join(d, "out"),
            "--set", f"sweep.n={n}", "--set", f"sim.t_final={t_final}", "--chunk-size", str(chunk_size),
        ]  # fmt: skip
        p = subprocess.run(
            [sys.executable, "-c", _MEASURE, *cmd], capture_output=True, text=True, cwd=ROOT, timeout=7200
        )
        res = json_line(p.stdout, p.stderr)
        res.update(n=n, t_final=t_final, chunk_size=chunk_size, command=" ".join(cmd[1:]))
        out = os.path.join(d, "out", "sweep_info.json")
        if os.path.exists(out):
            with open(out) as f:
                info = json.load(f)
            res["runs_per_s"] = info["runs_per_s"]
        return res


def run(quick: bool = True) -> dict:
    if quick:
        sizes, t_final, repeats, t_mem = [1, 256, 4096], 0.2, 2, 0.05
    else:
        sizes, t_final, repeats, t_mem = [1, 16, 256, 1024, 4096, 16384], 1.0, 3, 5.0
    res = {nd: throughput(nd, sizes, t_final, repeats) for nd in (1, 2)}
    rows = []
    for B in sizes:
        a, b = res[1][B], res[2][B]
        note = (
            f"x{b['runs_per_s'] / a['runs_per_s']:.2f} on 2 dev; first chunk (compile) "
            f"{a['first_chunk_s']:.0f} | {b['first_chunk_s']:.0f} s; peak RSS {a['peak_rss_mib']:.0f} MiB"
        )
        rows.append(("sweep", f"B={B} runs/s (1 dev | 2 dev), {t_final:g} s horizon",
                     f"{a['runs_per_s']:.0f} | {b['runs_per_s']:.0f}", note))  # fmt: skip
    same = None
    for B in sizes:
        ja, jb = res[1][B].get("J_first_chunk"), res[2][B].get("J_first_chunk")
        if ja is not None and jb is not None:
            import numpy as np

            ja, jb = np.asarray(ja), np.asarray(jb)
            same = max(same or 0.0, float(np.nanmax(np.abs(ja - jb) / np.maximum(np.abs(ja), 1e-300))))
    mem = memory_100k(t_mem)
    rows.append(_memory_row(mem))
    return {"rows": rows, "raw": {"throughput": res, "max_rel_diff_J_1_vs_2_dev": same, "memory_100k": mem}}


def _memory_row(mem: dict) -> tuple:
    return (
        "sweep",
        f"100k scenarios x 2 controllers, {mem['t_final']:g} s horizon: peak RSS",
        f"{mem['peak_rss_mib']:.0f} MiB",
        f"wall {mem['wall_s']:.0f} s, rc {mem['rc']}, chunk {mem['chunk_size']}",
    )


def _memory_only(args) -> int:
    import datetime

    load0 = os.getloadavg()
    mem = memory_100k(0.05 if args.quick else 5.0)
    print("  ".join(_memory_row(mem)))
    if args.json:
        with open(args.json) as f:
            out = json.load(f)
        previous = out["raw"].get("memory_100k")
        out["raw"]["memory_100k"] = mem
        out["rows"] = [r for r in out["rows"] if not r[1].startswith("100k")] + [list(_memory_row(mem))]
        out["raw"].setdefault("merged", []).append(
            {
                "command": "python -m benchmarks.bench_sweep --memory-only"
                + (" --quick" if args.quick else "")
                + f" --json {os.path.relpath(args.json, ROOT)}",
                "date": datetime.datetime.now().isoformat(timespec="seconds"),
                "load_avg_start": load0,
                "load_avg_end": os.getloadavg(),
                "replaced": "memory_100k",
                "previous_wall_s": previous and previous.get("wall_s"),
                "previous_peak_rss_mib": previous and previous.get("peak_rss_mib"),
            }
        )
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=1)
        os.replace(tmp, args.json)
    return 0 if mem.get("rc") == 0 else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes, shorter horizons")
    ap.add_argument("--json", help="also write the raw results here")
    ap.add_argument(
        "--memory-only",
        action="store_true",
        help="only the 100k-scenario sweep; with --json FILE (existing), replace its 100k row and "
        "raw['memory_100k'] there and record the replacement in raw['merged'], keeping the rest",
    )
    args = ap.parse_args(argv)
    if args.memory_only:
        return _memory_only(args)
    out = run(quick=args.quick)
    widths = [max(len(str(r[i])) for r in out["rows"]) for i in range(3)]
    for r in out["rows"]:
        print("  ".join(str(r[i]).ljust(widths[i]) for i in range(3)) + "  " + r[3])
    print(f"max relative difference of J, 1 vs 2 devices: {out['raw']['max_rel_diff_J_1_vs_2_dev']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
