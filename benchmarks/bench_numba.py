"""The headline ratios: avss_jax against the same loop hand-written with Numba.

    python -m benchmarks.bench_numba [--quick]

The peer is `benchmarks/numba_peer.py` (PID and FBL, one trajectory with `@njit`, the batch
with `@njit(parallel=True)` and `prange`; the FBL's Lie derivatives in closed form). Both sides
run the default loop: 5 s, Ts = 1 ms, one RK4 step per sample, the exact plant, the eq (5) bump,
the FBL with the fast poles of `bench_trajectory`.

Everything runs in a child process that sees every core, one per XLA instruction-set setting
(`child`: the SSE4.2 cap, `AVSS_XLA_ISA=SSE4_2`, and avss_jax's native default): JAX with
`--xla_force_host_platform_device_count = os.cpu_count()` host devices (the batch sharded over
them), Numba with its default thread pool (one thread per core). Each timing is a median over
interleaved repeats (JAX, Numba, JAX, Numba, ...), and each ratio a ratio of those medians, so
both sides see the same load.

- **one trajectory**: `avss_jax.simulate_jit` (what `avss run` uses, trajectory stored) and
  `sim.loop.run` keeping J alone (no trajectory) against `numba_peer.pid_one` / `fbl_one`;
- **batch 4096** (one sprung mass per trajectory, 250-330 kg; the FBL's design model follows):
  `evaluate_batch` (the component-major loop a sweep chunk runs on each device), keeping J and
  the status as the peer does (XLA drops the accumulators nothing reads: the loop's own speed),
  and `vmap(simulate)` (a trajectory per row, stored) against `pid_batch` / `fbl_batch`. The
  product's figure, `avss sweep` with every metric, steady and end to end, is
  `bench_sweep_vs_numba`.

Every parameter (plant, road, controller, reference) is an argument of the jitted function,
traced as in `simulate_jit` and a sweep, never a constant that XLA could fold into the program
(the Numba loops read theirs at run time too). Closed over as constants they would let XLA
fold, mostly the exact plant's eps = 0 branches, and flatter the JAX side.

**Equal J.** The PID loop is not chaotic at these settings: J agrees to ~1e-13 for one run and
for every mass of the batch. The FBL loop under the bump is: in JAX alone, moving x0 by 1e-15 m
moves J by ~5e-2 (measured here, `fbl_chaos_dJ`), so no second implementation can match it
except bit for bit; its J is compared on the reference steps without the bump (road a = 0) and
with a half-height bump (a = 0.05 m), where the loop is not chaotic.
"""

from __future__ import annotations

import json

from . import isa_env, main_quick, run_child, target

_CHILD = r"""
import json, os, statistics, sys, time
import numpy as np
import equinox as eqx, jax, jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import avss_jax as av
from avss_jax.sim.loop import run
from benchmarks import numba_peer as N
from benchmarks.bench_trajectory import mass_J, mass_batch, scenario

quick, full_paths = json.loads(sys.argv[1]), json.loads(sys.argv[2])
from avss_jax import _runtime
B = 4096
reps1 = 15 if quick else 40
repsB = 3 if quick else 7
plant, road, ref, sim, ctrls = scenario()
st = av.MetricSettings()
Ts, n = sim.Ts, sim.n_steps
pid, fbl = ctrls["pid"], ctrls["fbl"]
peer = N.Peer(plant, road, ref, sim, pid, fbl)
out = {"devices": len(jax.devices()), "numba_threads": None, "B": B, "xla_isa": _runtime.STATE.get("isa"),
       "xla_flags": os.environ.get("XLA_FLAGS", "")}
import numba
out["numba_threads"] = numba.config.NUMBA_NUM_THREADS

def numba_one(name, rd=road):
    return peer.one(name, rd)

def jax_J(c, rd=road, x0=None):
    s = av.simulate_jit(plant, rd, c, ref, sim, x0)
    return float(av.compute_metrics(s, plant, ref, st, n * Ts)["J"]), int(s.status)

def pairs(fns, reps):
    ts = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter(); f(); ts[k].append(time.perf_counter() - t0)
    stat = lambda v: {"median": statistics.median(v), "min": min(v), "max": max(v), "n": len(v)}
    return {k: stat(v) for k, v in ts.items()}

# Every parameter an argument (traced, as in `simulate_jit` and a sweep), not a constant XLA
# could fold into the program: the Numba loop reads them at run time too.
lm = eqx.filter_jit(lambda p, rd, c, rf: run(p, rd, c, rf, sim, st).metrics["J"])
for name, c in (("pid", pid), ("fbl", fbl)):
    t0 = time.perf_counter(); numba_one(name); comp = time.perf_counter() - t0
    jax.block_until_ready(av.simulate_jit(plant, road, c, ref, sim))
    jax.block_until_ready(lm(plant, road, c, ref))
    t = pairs({
        "jax_simulate": lambda: jax.block_until_ready(av.simulate_jit(plant, road, c, ref, sim)),
        "jax_loop_J": lambda: jax.block_until_ready(lm(plant, road, c, ref)),
        "numba": lambda: numba_one(name),
    }, reps1)
    Jj, sj = jax_J(c)
    Jn, sn, _ = numba_one(name)
    d = {"time_s": t, "numba_compile_s": comp, "J_jax": Jj, "J_numba": Jn, "status": [sj, sn],
         "dJ": abs(Jj - Jn)}
    if name == "fbl":
        d["fbl_chaos_dJ"] = abs(jax_J(c, x0=jnp.array([0.0, 1e-15, 0, 0, 0, 0]))[0] - Jj)
        for a in (0.0, 0.05):
            rd = av.Bump(a=a)
            Jja, _ = jax_J(c, rd)
            d[f"dJ_road_a_{a}"] = abs(Jja - numba_one(name, rd)[0])
            d[f"J_road_a_{a}"] = Jja
    out[f"one/{name}"] = d
    print(name, "one", {k: v["median"] for k, v in t.items()}, file=sys.stderr, flush=True)

mesh = Mesh(np.array(jax.devices()), ("b",))
ms = jax.device_put(jnp.linspace(250.0, 330.0, B), NamedSharding(mesh, P("b")))
ms_np = np.asarray(ms)
for name, c in (("pid", pid), ("fbl", fbl)):
    def new(ms, plant, road, c, ref):
        m = mass_batch(ms, plant, road, c, ref, sim, st)
        return m["J"], m["status"]
    def old(ms, plant, road, c, ref):
        return jax.vmap(lambda m: mass_J(m, plant, road, c, ref, sim))(ms)
    args = (plant, road, c, ref)
    t0 = time.perf_counter()
    fn = eqx.filter_jit(new).lower(ms, *args).compile()
    comp_new = time.perf_counter() - t0
    fo = eqx.filter_jit(old).lower(ms, *args).compile() if full_paths else None
    nb = lambda: peer.batch(name, ms_np)
    t0 = time.perf_counter(); Jn, sn = nb(); comp_nb = time.perf_counter() - t0
    Jnew, snew = (np.asarray(a) for a in fn(ms, *args))
    Jold, sold = (np.asarray(a) for a in fo(ms, *args)) if full_paths else (Jnew, snew)
    fns = {"jax_evaluate_batch": lambda: jax.block_until_ready(fn(ms, *args)), "numba_prange": nb}
    if full_paths:
        fns["jax_vmap_simulate"] = lambda: jax.block_until_ready(fo(ms, *args))
    t = pairs(fns, repsB)
    dJ = np.abs(Jnew - Jn)
    out[f"batch/{name}"] = {
        "time_s": t, "traj_per_s": {k: B / v["median"] for k, v in t.items()},
        "compile_s": {"jax_evaluate_batch": comp_new, "numba_first_call": comp_nb},
        "shards": len(fn(ms, *args)[0].sharding.device_set),
        "dJ_max": float(dJ.max()), "n_dJ_over_1e-8": int((dJ > 1e-8).sum()),
        "dJ_jax_paths_max": float(np.abs(Jnew - Jold).max()) if full_paths else None,
        "n_ok": [int((snew == 0).sum()), int((sn == 0).sum()), int((sold == 0).sum())],
    }
    print(name, "batch", out[f"batch/{name}"]["traj_per_s"], file=sys.stderr, flush=True)
print("JSON" + json.dumps(out))
"""


ISAS = ("sse4_2", "native")  # the child's XLA CPU instruction set: capped, or the default


def child(quick: bool, isa: str = "sse4_2", full_paths: bool = True) -> dict:
    """One child process. `isa`: `"sse4_2"` (`AVSS_XLA_ISA=SSE4_2`: XLA's CPU code capped at
    SSE4.2, no FMA, the same bits on every x86-64 machine), or `"native"` (the default: XLA
    compiles for this CPU, as Numba always does). The setting acts when the child sets up XLA
    before its JAX backend starts (importing `benchmarks` calls `_runtime.configure_xla`), so each
    needs its own process (`benchmarks.isa_env`). `full_paths`: also time `vmap(simulate)`."""
    return run_child(_CHILD, json.dumps(quick), json.dumps(full_paths), env=isa_env(isa))


LABEL = {"sse4_2": "capped SSE4.2 (AVSS_XLA_ISA=SSE4_2)", "native": "native ISA (default)"}


def run(quick: bool = True) -> dict:
    """Both instruction-set settings of JAX (`child`), each against Numba in its own process.
    Rows and targets name the setting: the plain target names are the capped JAX, `*.native_isa`
    the default, native one; Numba compiles for the native ISA in both."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        msg = 'numba is not installed: pip install -e ".[bench]"'
        return {"rows": [("numba", "skipped", "-", msg)], "raw": {"skipped": msg}}
    raw = {
        "isa_note": "sse4_2: AVSS_XLA_ISA=SSE4_2, XLA_FLAGS --xla_cpu_max_isa=SSE4_2 "
        "(avss_jax._runtime); native: the default, XLA compiles for this CPU; "
        "Numba always compiles for this CPU",
    }
    rows, targets = [], []
    for isa in ISAS:
        res = child(quick, isa, full_paths=isa == "sse4_2")
        raw[isa] = res
        suffix = "" if isa == "sse4_2" else ".native_isa"
        tag = f"jax {LABEL[isa]} [{res.get('xla_isa')}]"
        for name in ("pid", "fbl"):
            one = res[f"one/{name}"]
            t = one["time_s"]
            nb, js, jl = (t[k]["median"] for k in ("numba", "jax_simulate", "jax_loop_J"))
            rows.append(
                (
                    f"numba/{name}",
                    f"one trajectory (ms), {tag}: jax simulate | loop (J) | numba",
                    f"{js * 1e3:.2f} | {jl * 1e3:.2f} | {nb * 1e3:.2f}",
                    f"jax/numba x{js / nb:.1f} (simulate), x{jl / nb:.1f} (loop, J); "
                    f"|dJ| {one['dJ']:.1e}"
                    + (
                        f"; chaos (x0 + 1e-15) {one['fbl_chaos_dJ']:.1e}; |dJ| a=0 "
                        f"{one['dJ_road_a_0.0']:.1e}, a=0.05 {one['dJ_road_a_0.05']:.1e}"
                        if name == "fbl"
                        else ""
                    ),
                )
            )
            b = res[f"batch/{name}"]
            tp = b["traj_per_s"]
            ratio = tp["jax_evaluate_batch"] / tp["numba_prange"]
            vs = tp.get("jax_vmap_simulate")
            vs_s = f"{vs:.0f}" if vs else "-"
            rows.append(
                (
                    f"numba/{name}",
                    f"batch {res['B']} traj/s on {res['devices']} dev, {tag}: "
                    "jax evaluate_batch | vmap simulate | numba",
                    f"{tp['jax_evaluate_batch']:.0f} | {vs_s} | {tp['numba_prange']:.0f}",
                    f"jax/numba x{ratio:.2f}"
                    + (f" (x{vs / tp['numba_prange']:.2f} vmap simulate)" if vs else "")
                    + f"; |dJ| max {b['dJ_max']:.1e} ({b['n_dJ_over_1e-8']} over 1e-8)",
                )
            )
            targets.append(target(f"numba.{name}.batch4096_speedup_vs_numba_prange{suffix}", ratio, 2.0))
            targets.append(target(f"numba.{name}.one_trajectory_x_numba{suffix}", js / nb, 3.0, False))
            equal = [one["dJ"]] if name == "pid" else [one["dJ_road_a_0.0"], one["dJ_road_a_0.05"]]
            if name == "pid":
                equal.append(b["dJ_max"])
            targets.append(target(f"numba.{name}.equal_J_max_abs_diff{suffix}", max(equal), 1e-8, False))
    return {"rows": rows, "targets": targets, "raw": raw}


if __name__ == "__main__":
    main_quick(run)
