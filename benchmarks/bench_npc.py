"""NN predictive control: the cost of one 5 s NPC trajectory and of a vmapped batch, next
to exact FBL, and the cost per model instant of the NPC solve. `python -m benchmarks.bench_npc`.

All on the paper scenario (configs/paper.toml: eq (5) bump, default reference), the controllers
`npc` (models/rich, 20 ms, horizon 8, 5 LM passes) and `fbl_tuned` as configured there; the batch
varies the sprung mass (traced). Compile time is measured apart (`lower().compile()`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

from . import timed


def run(quick: bool = False) -> dict:
    import tomllib

    import jax
    import jax.numpy as jnp

    import avss_jax as av
    from avss_jax.config import absolutize_paths, build, resolve

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "paper.toml")
    with open(path, "rb") as f:
        sc = build(resolve(absolutize_paths(tomllib.load(f), os.path.dirname(path))))
    reps = 3 if quick else 5
    B = 16 if quick else 64
    out, rows = {}, []
    for name in ("npc", "fbl_tuned"):
        c = sc.controllers[name]

        def one(ms, c=c):
            p = dataclasses.replace(sc.plant, ms=ms)
            s = av.simulate(p, sc.road, c, sc.reference, sc.sim)
            return jnp.mean(((s.y - s.y_ref) / 0.1) ** 2 + (s.u / p.u_max) ** 2), s.status

        ms1 = jnp.asarray(290.0)
        msB = jnp.linspace(280.0, 300.0, B)
        f1 = jax.jit(one).lower(ms1).compile()
        fB = jax.jit(jax.vmap(one)).lower(msB).compile()
        t1 = timed(lambda: jax.block_until_ready(f1(ms1)), reps, warmup=1)
        tB = timed(lambda: jax.block_until_ready(fB(msB)), reps, warmup=1)
        out[name] = {"one_s": t1, f"batch{B}_s": tB, "traj_per_s_batch": B / tB["median"]}
        rows.append(("npc", f"{name}: one 5 s trajectory", f"{1e3 * t1['median']:.1f} ms", ""))
        rows.append(
            ("npc", f"{name}: batch of {B}", f"{tB['median']:.2f} s", f"{B / tB['median']:.0f} traj/s")
        )
    c = sc.controllers["npc"]
    n_inst = sc.sim.n_steps // c.hold
    per = out["npc"]["one_s"]["median"] / n_inst
    out["npc"]["per_model_instant_s"] = per
    ratio = out["npc"]["one_s"]["median"] / out["fbl_tuned"]["one_s"]["median"]
    rows.append(
        ("npc", "npc / fbl_tuned, one trajectory", f"{ratio:.2f}x", f"{1e6 * per:.0f} us per NPC solve")
    )
    return {"rows": rows, "raw": out}


if __name__ == "__main__":
    res = run(quick="--quick" in sys.argv)
    for r in res["rows"]:
        print("  ".join(str(x) for x in r))
    print(json.dumps(res["raw"], indent=1))
