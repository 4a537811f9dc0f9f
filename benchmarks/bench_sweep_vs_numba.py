"""The headline: `avss sweep`, the product, against the same scenarios hand-written with Numba.

    python -m benchmarks.bench_sweep_vs_numba [--quick]

The scenarios are those of `configs/sweep_mass.toml` with the design model following the plant
(no `[model]` pin, as in the Numba peer): a grid of sprung masses, 250-450 kg, the eq (5) bump,
5 s at Ts = 1 ms, one RK4 step per sample (the default settings), one controller per sweep (PID
of Table 2, then the exact FBL with its fast poles), chunks of 4096.

- **avss sweep**: `python -m avss_jax.cli sweep CONFIG --out DIR` in a fresh process, as a user
  runs it (every core a host device, the chunks sharded over them, every metric of a row
  computed online, `sweep.csv`, `sweep.parquet`, `summary.json` and the figures written).
  *Steady*: scenarios per second of its chunks after the first (`sweep_info.json`
  `chunk_seconds`; the first includes compilation). *End to end*: scenarios per second of the
  whole command's wall time, import and writing included.
- **Numba**: `benchmarks/numba_peer.py` `pid_batch` / `fbl_batch` (`prange` over the chunk, one
  thread per core) in a fresh process that imports only NumPy, Numba and the peer, on the same
  masses, chunk by chunk. *Steady*: its chunks after the first (which compiles); *end to end*: the
  process's wall time, import, compilation and writing its J to a file included. It computes J
  and the status only: the sweep's rows carry every metric of `metrics.json`.

The two alternate (Numba, sweep, Numba, sweep, ...) so that both see the same load; each figure
is a median over those repeats and each ratio a ratio of medians. **Equal J**: where a loop is
itself sensitive (J moves by more than 1e-10 when ms moves by 1e-14, relative; measured with the
peer, untimed), no second implementation can match it but bit for bit: the PID loop is so at a
few masses (a saturation or travel switching near a threshold), the FBL under the bump almost
everywhere (see `bench_numba`). Equal J is judged on the other rows, to 1e-8.

**Profile**: in one process, interleaved, the sweep's chunk (`ChunkRunner`), the same loop
keeping only J (XLA drops the accumulators nothing reads) and Numba: what the loop costs, and
what the online metrics add.

`run(quick) -> dict` (for `benchmarks.run`): `rows`, `targets`, `raw`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib

import numpy as np

from . import ROOT, isa_env, json_line, main_quick, run_child, target

CONFIG = os.path.join(ROOT, "configs", "sweep_mass.toml")
CHUNK = 4096
PEER = os.path.join(ROOT, "benchmarks", "numba_peer.py")

_NUMBA = r"""
import importlib.util, json, sys, time
import numpy as np
spec = importlib.util.spec_from_file_location("numba_peer", sys.argv[6])  # not via `benchmarks`,
N = importlib.util.module_from_spec(spec)  # whose __init__ sets up JAX
spec.loader.exec_module(N)
d = np.load(sys.argv[1])
name, chunk = sys.argv[3], int(sys.argv[4])
ms = d["ms"]
def run(m):
    if name == "pid":
        return N.pid_batch(d["P"], m, d["R"], d["C"], d["r"], float(d["Ts"]), 0.1, 0.1)
    return N.fbl_batch(d["P"], d["M"], m, d["R"], d["K"], d["Ar"], d["Ad"], d["Bd"], d["r"],
                       float(d["Ts"]), 0.1, 0.1)
ts, J, st = [], [], []
for i in range(0, ms.shape[0], chunk):
    t0 = time.perf_counter()
    j, s = run(ms[i:i + chunk])
    ts.append(time.perf_counter() - t0)
    J.append(j); st.append(s)
extra = {}
if sys.argv[5] == "1":  # the loop's own sensitivity: J at ms (1 + 1e-14), untimed
    extra["J_perturbed"] = run(ms * (1 + 1e-14))[0]
np.savez(sys.argv[2], J=np.concatenate(J), status=np.concatenate(st), **extra)
import numba
print("JSON" + json.dumps({"chunk_s": ts, "threads": numba.config.NUMBA_NUM_THREADS}))
"""


_PROFILE = r"""
import json, statistics, sys, time
import benchmarks  # the avss command's process set-up (float64, XLA flags)
import numpy as np, jax, jax.numpy as jnp, equinox as eqx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import avss_jax as av
from avss_jax import cli, sweep as S
from avss_jax.config import build
from benchmarks import numba_peer as N
from benchmarks.bench_trajectory import mass_batch, scenario
path, name, reps = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = cli.read_config(path, [])
plan = S.plan_sweep(cfg)
runner = S.ChunkRunner(plan)
vals = plan.chunk(0)
scen = build(cfg)
args = (scen.plant, scen.road, scen.controllers[name], scen.reference)
mesh = Mesh(np.array(jax.devices()), ("b",))
ms = jax.device_put(jnp.asarray(vals[:, 0]), NamedSharding(mesh, P("b")))
def j_only(ms, p, rd, c, rf):  # the same loop; XLA drops the accumulators nothing reads
    return mass_batch(ms, p, rd, c, rf, scen.sim, scen.metrics)["J"]
fj = eqx.filter_jit(j_only)
_, _, _, _, ctrls = scenario()
peer = N.Peer(scen.plant, scen.road, scen.reference, scen.sim,
              args[2] if name == "pid" else ctrls["pid"], args[2] if name == "fbl" else ctrls["fbl"])
msn = np.asarray(vals[:, 0])
fs = {"sweep_chunk": lambda: runner.host(runner(vals), vals.shape[0]),
      "loop_J_only": lambda: jax.block_until_ready(fj(ms, *args)),
      "numba": lambda: peer.batch(name, msn)}
for f in fs.values(): f()
ts = {k: [] for k in fs}
for _ in range(reps):
    for k, f in fs.items():
        t0 = time.perf_counter(); f(); ts[k].append(time.perf_counter() - t0)
print("JSON" + json.dumps({k: vals.shape[0] / statistics.median(v) for k, v in ts.items()}))
"""


def profile(path: str, name: str, reps: int) -> dict:
    """Scenarios/s, in one process, interleaved: the sweep's chunk (`ChunkRunner`, every
    metric), the same loop keeping J alone (the metrics' cost is the difference), Numba."""
    return run_child(_PROFILE, path, name, str(reps), env=isa_env("native"))


def _config(name: str, n: int, path: str) -> dict:
    """`configs/sweep_mass.toml` with only controller `name`, the model following the plant,
    `n` masses over 250-450 kg in chunks of `CHUNK`; written to `path`, returned resolved."""
    from avss_jax.cli import read_config
    from avss_jax.cli.common import write_toml

    with open(CONFIG, "rb") as f:
        cfg = tomllib.load(f)
    cfg.pop("model", None)
    cfg["controllers"] = [c for c in cfg["controllers"] if c["name"] == name]
    cfg["sweep"] = {
        "mode": "grid",
        "chunk_size": CHUNK,
        "grid": {"plant.ms": {"start": 250.0, "stop": 450.0, "num": n}},
    }
    write_toml(path, cfg)
    return read_config(path, [])


def _peer_inputs(cfg: dict, name: str, path: str) -> np.ndarray:
    """The Numba peer's arguments for the config's scenario (`numba_peer.Peer`), the masses of its
    grid, saved to `path` (npz); returns the masses."""
    from avss_jax.config import build
    from benchmarks.bench_trajectory import scenario
    from benchmarks.numba_peer import Peer

    scen = build(cfg)
    c = scen.controllers[name]
    _, _, _, _, ctrls = scenario()
    pid = c if name == "pid" else ctrls["pid"]
    fbl = c if name == "fbl" else ctrls["fbl"]
    peer = Peer(scen.plant, scen.road, scen.reference, scen.sim, pid, fbl)
    g = cfg["sweep"]["grid"]["plant.ms"]
    ms = np.linspace(g["start"], g["stop"], g["num"])
    fields = {k: getattr(peer, k) for k in ("P", "M", "C", "K", "Ar", "Ad", "Bd", "r", "Ts")}
    np.savez(path, ms=ms, R=peer.road_vector(scen.road), **fields)
    return ms


def _numba(inputs: str, out: str, name: str, perturbed: bool = False) -> dict:
    env = dict(os.environ)
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-c", _NUMBA, inputs, out, name, str(CHUNK), "1" if perturbed else "0", PEER],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=3600,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    res = json_line(p.stdout, p.stderr)
    res["wall_s"] = wall
    with np.load(out) as d:
        res.update({k: d[k] for k in d.files})
    return res


def _sweep(path: str, out: str) -> dict:
    """`avss sweep` in a fresh process, as a user runs it (the environment's `XLA_FLAGS` without
    a device count, so that the command sets one host device per core)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f
    )
    cmd = [sys.executable, "-m", "avss_jax.cli", "sweep", path, "--out", out]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=3600)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-3000:])
    with open(os.path.join(out, "sweep_info.json")) as f:
        info = json.load(f)
    import pyarrow.parquet as pq

    t = pq.read_table(os.path.join(out, "sweep.parquet")).to_pydict()
    order = np.argsort(np.asarray(t["scenario"]))
    return {
        "wall_s": wall,
        "chunk_s": info["chunk_seconds"],
        "n_devices": info["n_devices"],
        "J": np.asarray(t["J"], dtype=float)[order],
        "status": np.asarray(t["status"])[order],
        "ms": np.asarray(t["plant.ms"], dtype=float)[order],
    }


def _median(v):
    return float(np.median(np.asarray(v, dtype=float)))


def compare(name: str, n: int, repeats: int, work: str) -> dict:
    """Alternating runs of the Numba peer and `avss sweep` on `n` masses for controller `name`."""
    path = os.path.join(work, f"{name}.toml")
    cfg = _config(name, n, path)
    inputs = os.path.join(work, f"{name}_peer.npz")
    ms = _peer_inputs(cfg, name, inputs)
    nb, sw = [], []
    for r in range(repeats):
        nb.append(_numba(inputs, os.path.join(work, f"{name}_numba_{r}.npz"), name))
        sw.append(_sweep(path, os.path.join(work, f"{name}_sweep_{r}")))
        print(
            f"{name} repeat {r + 1}/{repeats}: numba {CHUNK / _median(nb[-1]['chunk_s'][1:]):.0f}, "
            f"sweep {CHUNK / _median(sw[-1]['chunk_s'][1:]):.0f} scenarios/s (steady)",
            file=sys.stderr,
            flush=True,
        )
    steady_nb = [CHUNK / c for x in nb for c in x["chunk_s"][1:]]
    steady_sw = [CHUNK / c for x in sw for c in x["chunk_s"][1:]]
    e2e_nb = [n / x["wall_s"] for x in nb]
    e2e_sw = [n / x["wall_s"] for x in sw]
    J_nb, J_sw = nb[-1]["J"], sw[-1]["J"]
    dJ = np.abs(J_sw - J_nb)
    ok_nb = int((nb[-1]["status"] == 0).sum())
    ok_sw = int((sw[-1]["status"] == "ok").sum())
    # Where the loop itself is sensitive (J moves by more than 1e-10 when ms moves by 1e-14,
    # relative: a switching of the saturation or the travel near a threshold), no second
    # implementation can match it but bit for bit; equal J is judged on the other rows.
    pert = _numba(inputs, os.path.join(work, f"{name}_numba_perturbed.npz"), name, perturbed=True)
    sens = np.abs(pert["J_perturbed"] - pert["J"])
    quiet = sens <= 1e-10
    return {
        "n": n,
        "chunk": CHUNK,
        "profile_per_s": profile(path, name, repeats + 3),
        "repeats": repeats,
        "n_devices": sw[0]["n_devices"],
        "numba_threads": nb[0]["threads"],
        "steady_per_s": {"sweep": _median(steady_sw), "numba": _median(steady_nb)},
        "steady_per_s_all": {"sweep": steady_sw, "numba": steady_nb},
        "end_to_end_per_s": {"sweep": _median(e2e_sw), "numba": _median(e2e_nb)},
        "wall_s": {"sweep": [x["wall_s"] for x in sw], "numba": [x["wall_s"] for x in nb]},
        "first_chunk_s": {"sweep": [x["chunk_s"][0] for x in sw], "numba": [x["chunk_s"][0] for x in nb]},
        "same_masses": bool(np.allclose(sw[-1]["ms"], ms, rtol=0, atol=1e-9)),
        "dJ_max": float(np.max(dJ[quiet])) if quiet.any() else float("nan"),
        "n_dJ_over_1e-8": int((~(dJ[quiet] <= 1e-8)).sum()),
        "dJ_max_all_rows": float(np.max(dJ)),
        "n_sensitive": int((~quiet).sum()),
        "sensitivity_max": float(np.max(sens)),
        "n_ok": {"sweep": ok_sw, "numba": ok_nb},
        "load_avg_end": os.getloadavg(),
    }


def run(quick: bool = True) -> dict:
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        msg = 'numba is not installed: pip install -e ".[bench]"'
        return {"rows": [("sweep_vs_numba", "skipped", "-", msg)], "raw": {"skipped": msg}}
    n, repeats = (3 * CHUNK, 2) if quick else (5 * CHUNK, 3)
    raw, rows, targets = {"load_avg_start": os.getloadavg()}, [], []
    with tempfile.TemporaryDirectory(prefix="bench_sweep_vs_numba_") as work:
        for name in ("pid", "fbl"):
            res = raw[name] = compare(name, n, repeats, work)
            s, e = res["steady_per_s"], res["end_to_end_per_s"]
            ratio, ratio_e = s["sweep"] / s["numba"], e["sweep"] / e["numba"]
            eq = (
                ""
                if name != "pid"
                else (
                    f"; |dJ| max {res['dJ_max']:.1e} ({res['n_dJ_over_1e-8']} over 1e-8) on the "
                    f"{n - res['n_sensitive']} rows where J moves < 1e-10 under ms (1 + 1e-14) "
                    f"({res['dJ_max_all_rows']:.1e} on all)"
                )
            )
            rows.append(
                (
                    f"sweep_vs_numba/{name}",
                    f"avss sweep {n} masses, chunks {CHUNK}, {res['n_devices']} dev: steady scenarios/s "
                    "sweep | numba",
                    f"{s['sweep']:.0f} | {s['numba']:.0f}",
                    f"sweep/numba x{ratio:.2f} steady, x{ratio_e:.2f} end to end "
                    f"({e['sweep']:.0f} | {e['numba']:.0f}/s incl. import, compile, writing){eq}; "
                    f"ok {res['n_ok']['sweep']} | {res['n_ok']['numba']}"
                    + ("" if name == "pid" else f"; {res['n_sensitive']} rows chaotic (J moves > 1e-10)"),
                )
            )
            pr = res["profile_per_s"]
            rows.append(
                (
                    f"sweep_vs_numba/{name}",
                    "profile, one process, interleaved: sweep chunk | loop keeping J only | numba",
                    f"{pr['sweep_chunk']:.0f} | {pr['loop_J_only']:.0f} | {pr['numba']:.0f}",
                    f"the loop alone x{pr['loop_J_only'] / pr['numba']:.2f} numba; the online metrics "
                    f"cost {100 * (pr['loop_J_only'] / pr['sweep_chunk'] - 1):.0f} % of the sweep's time",
                )
            )
            targets.append(target(f"sweep_vs_numba.{name}.steady_speedup", ratio, 2.0))
            targets.append(target(f"sweep_vs_numba.{name}.end_to_end_speedup", ratio_e, 1.0))
            if name == "pid":
                targets.append(target("sweep_vs_numba.pid.equal_J_max_abs_diff", res["dJ_max"], 1e-8, False))
    return {"rows": rows, "targets": targets, "raw": raw}


if __name__ == "__main__":
    main_quick(run)
