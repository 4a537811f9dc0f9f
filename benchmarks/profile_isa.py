"""Why the batch loop's speed depends on XLA's CPU instruction set: the profile behind
the `isa/*` rows of docs/performance.md#benchmarks (explained in docs/performance.md#design).

    python -m benchmarks.profile_isa [pid|fbl|both] [B]

For each setting, the SSE4.2 cap (`AVSS_XLA_ISA=SSE4_2`, `_runtime`) and avss_jax's native
default (XLA compiles for this CPU), one child process (every core a host device and a Numba thread, as in
`bench_numba`) compiles `evaluate_batch` (J only) for B sprung masses (default 4096, the
benchmark's 5 s loop, every parameter traced) with XLA's LLVM IR dumped, and reports:

- **traj/s**, interleaved, of that loop, of the same program with each `jnp.sqrt` of
  `avss_jax.model.plant` replaced by a multiply-add (not the physics: what the loop would give if its
  square roots cost nothing, so an upper bound on any faster `sqrt`), and of the Numba `prange`
  peer (`numba_peer.Peer`);
- **how XLA emitted the loop's kernels**: how many by its tiled emitter (the dumped module is
  named `__compute_module_...`; it writes the vector code itself) and how many by its elemental
  emitter (`..._kernel_module`; scalar code that LLVM's loop vectoriser widens), and in them the
  f64 square roots LLVM left scalar (`llvm.sqrt.f64`, one call per lane) or widened
  (`llvm.sqrt.v2f64`, `v4f64`, ...).

Takes ~30-40 s per controller and setting at B = 4096 on 2 cores; `python -m benchmarks.run`
includes it (the `isa/*` rows).
"""

from __future__ import annotations

import glob
import os
import re
import sys
import tempfile

from . import isa_env, run_child

_CHILD = r"""
import json, statistics, sys, time, types
import numpy as np
import equinox as eqx, jax, jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import avss_jax as av
from avss_jax import _runtime, plant as plant_module
from benchmarks import numba_peer as N
from benchmarks.bench_trajectory import mass_batch, scenario
from benchmarks.profile_isa import scan_ir

name, B, dump = sys.argv[1], int(sys.argv[2]), sys.argv[3]
plant, road, ref, sim, ctrls = scenario()
c = ctrls[name]
mesh = Mesh(np.array(jax.devices()), ("b",))
ms = jax.device_put(jnp.linspace(250.0, 330.0, B), NamedSharding(mesh, P("b")))

def loop(ms, plant, road, c, ref):
    return mass_batch(ms, plant, road, c, ref, sim)["J"]

args = (plant, road, c, ref)
fn = eqx.filter_jit(loop).lower(ms, *args).compile()
kernels = scan_ir(dump)  # this program's IR only: the variant below is compiled afterwards
real = plant_module.jnp
plant_module.jnp = types.SimpleNamespace(**{k: getattr(real, k) for k in dir(real) if not k.startswith("__")})
plant_module.jnp.sqrt = lambda x: x * 0.5 + 0.5
fn_free = eqx.filter_jit(lambda *a: loop(*a)).lower(ms, *args).compile()
plant_module.jnp = real
peer = N.Peer(plant, road, ref, sim, ctrls["pid"], ctrls["fbl"])
ms_np = np.asarray(ms)
peer.batch(name, ms_np)
fns = {
    "jax_loop": lambda: jax.block_until_ready(fn(ms, *args)),
    "jax_sqrt_free": lambda: jax.block_until_ready(fn_free(ms, *args)),
    "numba_prange": lambda: peer.batch(name, ms_np),
}
for f in fns.values():
    f()
ts = {k: [] for k in fns}
for _ in range(3):
    for k, f in fns.items():
        t0 = time.perf_counter(); f(); ts[k].append(time.perf_counter() - t0)
out = {"name": name, "B": B, "devices": len(jax.devices()), "isa": _runtime.STATE.get("isa"),
       "traj_per_s": {k: B / statistics.median(v) for k, v in ts.items()}, "kernels": kernels}
print("JSON" + json.dumps(out))
"""

_SCALAR = re.compile(r"call (?:fast )?double @llvm\.sqrt\.f64\(")
_VECTOR = re.compile(r"call (?:fast )?<\d+ x double> @llvm\.sqrt\.v\d+f64\(")


def scan_ir(dump: str, module: str = "jit_loop") -> dict:
    """The kernels of the optimised LLVM IR files XLA dumped in `dump` (`--xla_dump_to`) for the
    jitted function `module`: `{"tiled": n, "elemental": n, "sqrt": {emitter: [scalar,
    vector]}}`, the square-root calls counted in the kernels of each emitter."""
    out = {"tiled": 0, "elemental": 0, "sqrt": {"tiled": [0, 0], "elemental": [0, 0]}}
    for path in glob.glob(os.path.join(dump, f"*.{module}.*ir-with-opt.ll")):
        kind = "tiled" if ".__compute_module_" in os.path.basename(path) else "elemental"
        with open(path) as f:
            text = f.read()
        out[kind] += 1
        out["sqrt"][kind][0] += len(_SCALAR.findall(text))
        out["sqrt"][kind][1] += len(_VECTOR.findall(text))
    return out


def child(name: str, B: int, isa: str) -> dict:
    """One child process: `isa` is `"sse4_2"` (`AVSS_XLA_ISA=SSE4_2`) or `"native"` (the default)."""
    with tempfile.TemporaryDirectory() as dump:
        env = isa_env(isa, f"--xla_dump_to={dump}")
        return run_child(_CHILD, name, str(B), dump, env=env, timeout=1800)


LABEL = {"sse4_2": "capped SSE4.2 (AVSS_XLA_ISA=SSE4_2)", "native": "native ISA (default)"}


def profile(names=("pid", "fbl"), B: int = 4096) -> list[dict]:
    """`child` for each controller in `names` at both settings, with the row it gives."""
    out = []
    for name in names:
        for isa in ("sse4_2", "native"):
            r = child(name, B, isa)
            tp, k = r["traj_per_s"], r["kernels"]
            jax_, free, nb = tp["jax_loop"], tp["jax_sqrt_free"], tp["numba_prange"]
            (ts, tv), (es, ev) = k["sqrt"]["tiled"], k["sqrt"]["elemental"]
            r["row"] = (
                f"isa/{name}",
                f"batch {B} traj/s on {r['devices']} dev, jax {LABEL[isa]} [{r['isa']}]: "
                "jax | jax, plant sqrt free | numba",
                f"{jax_:.0f} | {free:.0f} | {nb:.0f}",
                f"jax/numba x{jax_ / nb:.2f}, sqrt free x{free / nb:.2f}; kernels: {k['tiled']} "
                f"tiled, {k['elemental']} elemental; f64 sqrt calls scalar/vector: {ts}/{tv} in "
                f"tiled, {es}/{ev} in elemental",
            )
            out.append(r)
    return out


def run(quick: bool = True) -> dict:
    """For `benchmarks.run`: the rows of `profile` (a profile, so no targets)."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        msg = 'numba is not installed: pip install -e ".[bench]"'
        return {"rows": [("isa", "skipped", "-", msg)], "raw": {"skipped": msg}}
    res = profile()
    return {"rows": [r.pop("row") for r in res], "raw": {"runs": res}}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    which, B = (list(argv) + ["both", "4096"][len(argv) :])[:2]
    for r in profile(("pid", "fbl") if which == "both" else (which,), int(B)):
        print(*r["row"], sep="  ", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
