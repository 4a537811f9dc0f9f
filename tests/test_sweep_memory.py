"""A sweep's memory does not grow with the horizon or with the number of scenarios: a chunk
accumulates its metrics in the loop's carry and stores no trajectory (`avss_jax.sim.loop`), and
the chunks are written as they finish. The 100k-scenario sweep of `benchmarks/bench_sweep.py`
at a size CI affords, in fresh processes, peak RSS measured by the kernel."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, "configs", "sweep_random.toml")

_MEASURE = r"""
import json, resource, subprocess, sys
p = subprocess.run(sys.argv[1:], capture_output=True, text=True)
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print("JSON" + json.dumps({"rc": p.returncode, "rss_mib": rss, "err": p.stderr[-2000:]}))
"""


def _sweep(tmp_path, tag: str, n: int, t_final: float) -> dict:
    out = tmp_path / tag
    cmd = [sys.executable, "-m", "avss_jax.cli", "sweep", CONFIG, "--out", str(out), "--no-figures"]
    cmd += ["--set", f"sweep.n={n}", "--set", f"sim.t_final={t_final}", "--chunk-size", "1024"]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    p = subprocess.run(
        [sys.executable, "-c", _MEASURE, *cmd], capture_output=True, text=True, env=env, cwd=ROOT
    )
    res = json.loads([ln for ln in p.stdout.splitlines() if ln.startswith("JSON")][-1][4:])
    assert res["rc"] == 0, res["err"]
    with open(out / "sweep_info.json") as f:
        res["info"] = json.load(f)
    return res


@pytest.mark.slow
def test_sweep_memory_bounded_in_horizon_and_size(tmp_path):
    short = _sweep(tmp_path, "short", 2048, 0.1)
    long = _sweep(tmp_path, "long", 2048, 1.0)  # 10x the samples per scenario
    more = _sweep(tmp_path, "more", 8192, 0.1)  # 4x the scenarios
    # A stored trajectory costs at least 80 B a sample a scenario (state, travel, input, road,
    # reference): the 900 more samples of a 1024-scenario chunk would add over 70 MiB.
    assert long["rss_mib"] - short["rss_mib"] < 40, (short["rss_mib"], long["rss_mib"])
    assert more["rss_mib"] - short["rss_mib"] < 60, (short["rss_mib"], more["rss_mib"])
    assert more["info"]["chunks_computed"] == 8
    assert long["rss_mib"] < 900  # the 100k sweep's budget
