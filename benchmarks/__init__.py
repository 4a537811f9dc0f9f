"""Benchmarks of avss_jax: `python -m benchmarks.run --quick`.

Every figure is measured next to its baseline in the same process and reported as a ratio,
because absolute times on a shared machine drift. Timings are medians over repeats, with min and
max; compile time is always reported apart from run time.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import time

from avss_jax import _runtime

# the process the `avss` command sets up: XLA's flags before the JAX backend starts, float64
_runtime.configure_xla()
_runtime.enable_x64()

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def json_line(stdout: str, stderr: str) -> dict:
    """The dict a child process printed as its last `JSON{...}` line; its stderr's tail if none."""
    lines = [ln for ln in stdout.splitlines() if ln.startswith("JSON")]
    if not lines:
        raise RuntimeError(stderr[-3000:])
    return json.loads(lines[-1][4:])


def run_child(code: str, *args: str, env: dict | None = None, timeout: float = 3000) -> dict:
    """`json_line` of `python -c code *args`, run in the repository root."""
    cmd = [sys.executable, "-c", code, *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=timeout)
    return json_line(proc.stdout, proc.stderr)


def isa_env(isa: str, *flags: str) -> dict:
    """The environment of a child process that imports avss_jax at the instruction-set setting
    `isa`: `"native"` (the default: XLA compiles for this CPU) or `"sse4_2"`
    (`AVSS_XLA_ISA=SSE4_2`: XLA's CPU code capped at SSE4.2, no FMA). The setting acts when the
    process sets up XLA (`_runtime.configure_xla`), so a `--xla_cpu_max_isa` inherited in
    `XLA_FLAGS` is removed, as is
    any flag of the same name as one of `flags`, which are appended; every core is a host device
    unless `XLA_FLAGS` names a count."""
    env = dict(os.environ)
    names = ("--xla_cpu_max_isa", *(f.split("=", 1)[0] for f in flags))
    kept = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(names)]
    if not any("xla_force_host_platform_device_count" in f for f in kept):
        kept.append(f"--xla_force_host_platform_device_count={os.cpu_count()}")
    env["XLA_FLAGS"] = " ".join(kept + list(flags))
    env.pop("AVSS_XLA_ISA", None)
    if isa == "sse4_2":
        env["AVSS_XLA_ISA"] = "SSE4_2"
    return env


def timed(fn, repeats: int, warmup: int = 0) -> dict:
    """Wall-clock statistics of `fn()` over `repeats` calls (s): median, min, max, n."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median": statistics.median(ts), "min": min(ts), "max": max(ts), "n": len(ts)}


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def target(name: str, value: float, goal: float, higher_is_better: bool = True) -> dict:
    met = bool(value >= goal) if higher_is_better else bool(value <= goal)
    return {"name": name, "value": float(value), "target": float(goal), "met": met}


def main_quick(run) -> None:
    """`python -m benchmarks.MODULE [--quick]`: print the rows and targets of `run(quick)`."""
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    out = run(ap.parse_args().quick)
    for r in out["rows"]:
        print(*r, sep="  ")
    for t in out.get("targets", []):
        print(t)
