"""Benchmarks of avss_jax (issue 7): `python -m benchmarks.run --quick`.

Every figure is measured next to its baseline in the same process and reported as a ratio,
because absolute times on a shared machine drift. Timings are medians over repeats, with min and
max; compile time is always reported apart from run time.
"""

from __future__ import annotations

import resource
import statistics
import time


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
