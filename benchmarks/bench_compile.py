"""Workload e: first-call compile time of the closed loop, and zero retraces on new values.

Compile time is measured in a fresh subprocess (no in-memory cache), for PID and FBL, as the time
of `lower` + `compile` and as the first call's wall time. The retrace check counts Python traces
of the jitted closed loop across new values of plant, road and controller parameters.
"""

from __future__ import annotations

from . import run_child, target

_CHILD = r"""
import json, time
import jax, equinox as eqx, jax.numpy as jnp
import avss_jax as av
from benchmarks.bench_trajectory import scenario
plant, road, ref, sim, ctrls = scenario()
out = {}
for name, c in ctrls.items():
    f = jax.jit(lambda p, r, c: av.simulate(p, r, c, ref, sim).y)
    t0 = time.perf_counter(); low = f.lower(plant, road, c); t1 = time.perf_counter()
    low.compile(); t2 = time.perf_counter()
    g = jax.jit(lambda p, r, c: av.simulate(p, r, c, ref, sim).y)
    t3 = time.perf_counter(); jax.block_until_ready(g(plant, road, c)); t4 = time.perf_counter()
    out[name] = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1, "first_call_s": t4 - t3}
print("JSON" + json.dumps(out))
"""


def _retraces() -> dict:
    import dataclasses

    import equinox as eqx
    import jax

    import avss_jax as av
    from avss_jax.model.poles import to_arrays

    from .bench_trajectory import scenario

    plant, road, ref, _, ctrls = scenario()
    sim = av.Simulator(t_final=0.05)
    out = {}
    for name, c in ctrls.items():
        traces = []

        def f(p, r, c):
            traces.append(1)
            return av.simulate(p, r, c, ref, sim).y

        fj = eqx.filter_jit(f)
        for i in range(4):
            p = dataclasses.replace(plant, ms=250.0 + 20 * i, kt=1.8e5 + 1e3 * i)
            r = dataclasses.replace(road, V=20.0 + i, a=0.05 + 0.01 * i)
            if name == "pid":
                cc = dataclasses.replace(c, Kp=2.0 + i, Td=3e-3 + 1e-4 * i)
            else:
                re, im = to_arrays([-20.0 - i, -25.0, -30.0, -35.0 - i])
                cc = dataclasses.replace(c, poles_re=re, poles_im=im, model=p.smoothed())
            jax.block_until_ready(fj(p, r, cc))
        out[name] = len(traces) - 1
    return out


def run(quick: bool = True) -> dict:
    comp = run_child(_CHILD, timeout=300)
    retr = _retraces()
    rows, targets = [], []
    for name, d in comp.items():
        rows.append(
            (
                f"e/{name}",
                "first compile (s)",
                f"{d['compile_s'] + d['trace_lower_s']:.2f}",
                f"trace+lower {d['trace_lower_s']:.2f} s, compile {d['compile_s']:.2f} s, "
                f"first call {d['first_call_s']:.2f} s",
            )
        )
        rows.append((f"e/{name}", "retraces on 3 new values", str(retr[name]), "target 0"))
        targets.append(target(f"e.{name}.first_compile_s", d["compile_s"] + d["trace_lower_s"], 10.0, False))
        targets.append(target(f"e.{name}.retraces", retr[name], 0, False))
    return {"rows": rows, "targets": targets, "raw": {"compile": comp, "retraces": retr}}
