"""Workload: the gradient of the tuning objective against one forward simulation.

    python -m benchmarks.bench_grad --quick

Measured in one process, next to its baseline:

- **forward**: the smooth objective of `avss_jax.studies.tune` (one closed-loop run plus the metrics),
  jitted, for one trajectory;
- **gradient**: `avss_jax.studies.tune_objective.value_and_grad` in its default forward mode
  (`jacfwd`, one tangent
  per pole parameter, 4 here), same scenario; reported as a multiple of the forward time;
- **memory**: XLA's own accounting (`jit(...).lower(...).compile().memory_analysis()`:
  temporaries + outputs + arguments) of both, for one trajectory and for a batch of 256
  scenarios (the batch is compiled, not run: a 256-scenario gradient takes minutes on 2 cores),
  plus this process's peak RSS.

Reverse mode (`gradient = "reverse"`, segment-checkpointed `rollout`) is measured with
`--reverse` only: XLA's CPU compile of the reverse pass of the FBL loop (every sample's
closed-form Lie derivatives and RK stages, transposed) is long next to the forward one's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import equinox as eqx
import jax
import jax.numpy as jnp

from . import peak_rss_mb, target, timed


def _problem(t_final: float, n: int = 1):
    from avss_jax.config import build, resolve
    from avss_jax.model.poles import PoleParam
    from avss_jax.studies.tune_objective import Problem
    from avss_jax.studies.tune_scenarios import make_scenarios

    sc = build(resolve({"sim": {"t_final": t_final}, "controllers": [{"name": "fbl", "kind": "fbl"}]}))
    param = PoleParam(("pair", "pair"))
    V = list(jnp.linspace(20.0, 40.0, n).tolist()) if n > 1 else None
    plants, roads, _ = make_scenarios(sc.plant, sc.road, V=V)
    prob = Problem(param, sc.controllers["fbl"], plants, roads, sc.reference, sc.sim, sc.metrics)
    return prob, param.from_poles([-60.0, -60.0, -69.0, -69.0])


def _stats(ts) -> dict:
    return {"median": statistics.median(ts), "min": min(ts), "max": max(ts), "n": len(ts)}


def _memory(compiled) -> dict:
    compiled = getattr(compiled, "compiled", compiled)  # equinox wraps jax's Compiled
    m = compiled.memory_analysis()
    if m is None:
        return {}
    out = {
        k: int(getattr(m, k))
        for k in ("temp_size_in_bytes", "output_size_in_bytes", "argument_size_in_bytes")
        if hasattr(m, k)
    }
    out["total_mib"] = sum(out.values()) / 2**20
    return out


def run(quick: bool = True, reverse: bool = False) -> dict:
    from avss_jax.studies.tune_objective import objective, value_and_grad
    from avss_jax.studies.tune_settings import TuneSettings

    t_final = 1.0 if quick else 5.0
    modes = ["forward"] + (["reverse"] if reverse else [])
    raw = {"t_final": t_final, "n_steps": int(round(t_final / 1e-3))}
    rows = []
    prob, theta = _problem(t_final)
    fwd = eqx.filter_jit(lambda th, p: objective(th, p, TuneSettings())[0])
    t0 = time.perf_counter()
    c_fwd = fwd.lower(theta, prob).compile() if hasattr(fwd, "lower") else None
    raw["forward_compile_s"] = time.perf_counter() - t0
    jax.block_until_ready(fwd(theta, prob))
    if c_fwd is not None:
        raw["forward_memory"] = _memory(c_fwd)
    # Forward and gradient calls alternate, and the ratio is the median of the per-pair ratios:
    # on this shared machine the speed drifts by 2x over a minute, which separate blocks of
    # repeats turn into a 2x error on the ratio.
    reps = 15 if quick else 30
    fwd_call = lambda: jax.block_until_ready(fwd(theta, prob))  # noqa: E731
    fwd_times = []
    for mode in modes:
        s = TuneSettings(gradient=mode)
        g = eqx.filter_jit(lambda th, p, s=s: value_and_grad(th, p, s))
        t0 = time.perf_counter()
        c = g.lower(theta, prob).compile()
        raw[f"grad_{mode}_compile_s"] = time.perf_counter() - t0
        jax.block_until_ready(g(theta, prob))
        pairs = [
            (timed(fwd_call, 1)["median"], timed(lambda: jax.block_until_ready(g(theta, prob)), 1)["median"])
            for _ in range(reps)
        ]
        fwd_times += [a for a, _ in pairs]
        raw[f"grad_{mode}_s"] = _stats([b for _, b in pairs])
        raw[f"grad_{mode}_memory"] = _memory(c)
        ratio = statistics.median(b / a for a, b in pairs)
        raw[f"grad_{mode}_over_forward"] = ratio
        rows.append(("grad", f"{mode} gradient / forward", f"{ratio:.2f}x",
                     f"{t_final} s horizon; median of {reps} interleaved pairs"))  # fmt: skip
    raw["forward_s"] = _stats(fwd_times)
    # memory of a batch of 256 (compiled only)
    big, theta = _problem(t_final, 256)
    t0 = time.perf_counter()
    raw["forward_memory_b256"] = _memory(fwd.lower(theta, big).compile())
    for mode in modes:
        s = TuneSettings(gradient=mode)
        g = eqx.filter_jit(lambda th, p, s=s: value_and_grad(th, p, s))
        raw[f"grad_{mode}_memory_b256"] = _memory(g.lower(theta, big).compile())
    raw["b256_compile_s"] = time.perf_counter() - t0
    raw["peak_rss_mib"] = peak_rss_mb()
    for key, label in (("forward_memory", "forward"), ("grad_forward_memory", "grad (forward mode)")):
        for suffix, n in (("", 1), ("_b256", 256)):
            mem = raw.get(key + suffix, {})
            if "total_mib" in mem:
                rows.append(("grad", f"XLA memory {label}, batch {n}", f"{mem['total_mib']:.1f} MiB", ""))
    rows.append(("grad", "forward run", f"{raw['forward_s']['median'] * 1e3:.1f} ms", "median"))
    rows.append(("grad", "peak RSS (process)", f"{raw['peak_rss_mib']:.0f} MiB", ""))
    targets = [target("d.grad_forward_over_forward_run", raw["grad_forward_over_forward"], 4.0, False)]
    mem = raw.get("grad_forward_memory_b256", {})
    if "total_mib" in mem:
        targets.append(target("d.grad_memory_batch256_mib", mem["total_mib"], 2048.0, False))
    return {"rows": rows, "targets": targets, "raw": raw}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 s horizon instead of 5 s")
    ap.add_argument("--reverse", action="store_true", help="also time reverse mode (slow compile)")
    args = ap.parse_args(argv)
    out = run(args.quick, args.reverse)
    for r in out["rows"]:
        print("  ".join(str(c) for c in r))
    print(json.dumps(out["raw"], indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
