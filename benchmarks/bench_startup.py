"""Commands that answer in seconds: warm `avss run` against `python -c "import jax"`.

    python -m benchmarks.bench_startup [--quick]

Every timing is the wall time of a fresh process (`subprocess.run`), with its own empty
compilation cache folder (`XDG_CACHE_HOME` in a temporary folder): the first `avss run` of a
config fills it (cold), the later ones load from it (warm). The commands are interleaved
(import jax, import avss_jax.cli, open loop, paper, paper --ensemble 0, import jax, ...) so they
share the load; the ratios are ratios of medians (`import avss_jax.cli` is reported, for what the
package adds to JAX's import, and is in no ratio):

- `open_loop_over_import_jax`: warm `avss run configs/open_loop.toml` / `python -c "import jax"`
  (target <= 2);
- `paper_over_open_loop`: warm `avss run configs/paper.toml` / warm open loop (target <= 2), for
  the config as shipped (its `[ensemble]` runs 8 perturbed members per controller) and with
  `--ensemble 0` (one run per controller). The target is
  quoted on `--ensemble 0`; both are reported.
- `open_loop_no_cache`: the open loop with `AVSS_JAX_CACHE=0` (every run compiles).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

from . import target

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _avss() -> list[str]:
    exe = os.path.join(os.path.dirname(sys.executable), "avss")
    return [exe] if os.path.exists(exe) else [sys.executable, "-m", "avss_jax.cli"]


def _timed(cmd, env) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}: {proc.stderr[-2000:]}")
    return dt


def run(quick: bool = True) -> dict:
    reps = 3 if quick else 7
    with tempfile.TemporaryDirectory() as d:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "AVSS_", "JAX_"))}
        env["XDG_CACHE_HOME"] = os.path.join(d, "cache")
        out = os.path.join(d, "out")
        cmds = {
            "import_jax": [sys.executable, "-c", "import jax"],
            "import_avss": [sys.executable, "-c", "import avss_jax.cli"],
            "open_loop": _avss() + ["run", "configs/open_loop.toml", "--out", out],
            "paper": _avss() + ["run", "configs/paper.toml", "--out", out],
            "paper_ensemble0": _avss() + ["run", "configs/paper.toml", "--out", out, "--ensemble", "0"],
        }
        cold = {k: _timed(c, env) for k, c in cmds.items() if not k.startswith("import_")}
        nocache = dict(env, AVSS_JAX_CACHE="0")
        ts = {k: [] for k in list(cmds) + ["open_loop_no_cache"]}
        for _ in range(reps):
            for k, c in cmds.items():
                ts[k].append(_timed(c, env))
            ts["open_loop_no_cache"].append(_timed(cmds["open_loop"], nocache))
    med = {k: statistics.median(v) for k, v in ts.items()}
    r_open = med["open_loop"] / med["import_jax"]
    r_paper0 = med["paper_ensemble0"] / med["open_loop"]
    r_paper = med["paper"] / med["open_loop"]
    rows = [
        (
            "startup",
            "warm wall s: import jax | import avss_jax.cli | open loop | paper --ensemble 0 | paper",
            f"{med['import_jax']:.2f} | {med['import_avss']:.2f} | {med['open_loop']:.2f} | "
            f"{med['paper_ensemble0']:.2f} | {med['paper']:.2f}",
            f"open/import x{r_open:.2f}; paper(ens 0)/open x{r_paper0:.2f}, paper/open x{r_paper:.2f}; "
            f"cold open {cold['open_loop']:.1f} s, paper {cold['paper']:.1f} s; "
            f"open loop without cache {med['open_loop_no_cache']:.2f} s",
        )
    ]
    targets = [
        target("startup.open_loop_over_import_jax", r_open, 2.0, False),
        target("startup.paper_ensemble0_over_open_loop", r_paper0, 2.0, False),
    ]
    raw = {
        "wall_s": ts,
        "median_s": med,
        "cold_s": cold,
        "paper_over_open_loop_with_ensemble": r_paper,
        "load_avg": os.getloadavg(),
    }
    return {"rows": rows, "targets": targets, "raw": raw}


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    res = run(ap.parse_args().quick)
    for r in res["rows"]:
        print(*r, sep="  ")
    for t in res["targets"]:
        print(t)
