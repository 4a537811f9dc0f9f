"""`avss identify CONFIG --out DIR` with `identify.kind = "lie"`: train the Lie-derivative networks
of `avss_jax.nn_lie` (issue 12) and write them as `model.eqx` + `model.json` (the NNIOL format,
`avss_jax.model_io_lie`) plus `identification.json` (the fits on held-out states).

Data: the states of simulated closed loops (exact FBL with `data_poles` / `data_prefilter`, and
the Table 2 PID) under eq (5) bumps over the grid `data_V` x `data_a`, tracking the config's
reference; the targets are the autodiff Lie derivatives of the config's smoothed design model
(`[plant]` + `[model]`, as `avss run` builds it). The scenarios alternate between training and
held-out, so the held-out states come from bumps the networks never saw. The `[identify]` keys
(all optional but `kind`):

    kind = "lie"
    seed = 0
    data_V = [6.0, 12.0, 18.0, 24.0, 30.0, 36.0]   # m/s
    data_a = [0.03, 0.07, 0.11, 0.15]               # m
    data_poles = [-75.0, -75.0, -75.0, -75.0]
    data_prefilter = 80.0
    n_train = 8000          # states drawn from the training scenarios
    n_test = 8000           # states drawn from the held-out scenarios
    hidden_f = 24 ...       # LieStructure (hidden_g, depth_f, depth_g)
    max_iter = 200
    n_restarts = 1
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from .cli import AtomicDir, UserError

LIE_SCHEMA = {
    "kind": (str, "lie"),
    "seed": (int, 0),
    "data_V": ("floats", [6.0, 12.0, 18.0, 24.0, 30.0, 36.0]),
    "data_a": ("floats", [0.03, 0.07, 0.11, 0.15]),
    "data_poles": ("poles", [-75.0, -75.0, -75.0, -75.0]),
    "data_prefilter": (float, 80.0),
    "n_train": (int, 8000),
    "n_test": (int, 8000),
    "hidden_f": (int, 24),
    "hidden_g": (int, 12),
    "depth_f": (int, 1),
    "depth_g": (int, 1),
    "max_iter": (int, 200),
    "n_restarts": (int, 1),
}
MAX_ROWS = 200_000


def resolve_lie(section: dict) -> dict:
    """Validate `[identify]` with `kind = "lie"` strictly; `UserError` naming `identify.<key>`."""
    from .config import ConfigError, _check_poles, _check_value

    out = {}
    for k, v in section.items():
        if k not in LIE_SCHEMA:
            raise UserError(
                f"identify.{k}: unknown key for kind 'lie' (known: {', '.join(sorted(LIE_SCHEMA))})"
            )
        try:
            out[k] = _check_value(f"identify.{k}", LIE_SCHEMA[k][0], v)
        except ConfigError as e:
            raise UserError(str(e)) from None
    for k, (_, default) in LIE_SCHEMA.items():
        out.setdefault(k, default)
    for k in ("n_train", "n_test", "hidden_f", "hidden_g", "depth_f", "depth_g", "max_iter", "n_restarts"):
        if out[k] < 1:
            raise UserError(f"identify.{k}: must be >= 1, got {out[k]}")
    for k in ("n_train", "n_test"):
        if out[k] > MAX_ROWS:
            raise UserError(f"identify.{k}: at most {MAX_ROWS}, got {out[k]}")
    if out["max_iter"] > 100_000:
        raise UserError(f"identify.max_iter: at most 100000, got {out['max_iter']}")
    if out["seed"] < 0:
        raise UserError(f"identify.seed: must be >= 0, got {out['seed']}")
    if out["data_prefilter"] <= 0:
        raise UserError(f"identify.data_prefilter: must be > 0, got {out['data_prefilter']}")
    if any(v <= 0 for v in out["data_V"]) or any(v < 0 for v in out["data_a"]):
        raise UserError("identify.data_V: speeds must be > 0 and heights (data_a) >= 0")
    if len(out["data_V"]) * len(out["data_a"]) < 2:
        raise UserError("identify.data_V: need at least 2 scenarios (data_V x data_a) to hold some out")
    try:
        _check_poles("identify.data_poles", out["data_poles"])
    except ConfigError as e:
        raise UserError(str(e)) from None
    return out


def run_lie(args, cfg: dict) -> int:
    import jax.random as jr

    from .config import build
    from .lm import Marq
    from .model_io_lie import save_lie
    from .nn_lie import LieStructure, closed_loop_states, fit_lie_networks, fit_report, lie_targets

    idc = resolve_lie(cfg["identify"])
    scen = build(cfg)
    t0 = time.time()
    Vs, As = np.meshgrid(idc["data_V"], idc["data_a"])
    Vs, As = Vs.ravel(), As.ravel()
    X = closed_loop_states(scen, Vs, As, idc["data_poles"], idc["data_prefilter"])  # (scen, n, 6)
    held = np.arange(len(Vs)) % 2 == 1
    rng = np.random.default_rng(idc["seed"])

    def draw(mask, n):
        pool = X[mask].reshape(-1, 6)
        return pool[rng.choice(pool.shape[0], size=min(n, pool.shape[0]), replace=False)]

    Xtr, Xte = draw(~held, idc["n_train"]), draw(held, idc["n_test"])
    Ltr, Gtr = (np.asarray(a) for a in lie_targets(Xtr, scen.model))
    Lte, Gte = (np.asarray(a) for a in lie_targets(Xte, scen.model))
    print(
        f"[avss identify] lie: {len(Vs)} closed loops ({int((~held).sum())} training, {int(held.sum())} "
        f"held out), {len(Xtr)} + {len(Xte)} states ({time.time() - t0:.0f} s)",
        flush=True,
    )
    structure = LieStructure(idc["hidden_f"], idc["hidden_g"], idc["depth_f"], idc["depth_g"])
    nets, rf, rg = fit_lie_networks(
        Xtr,
        Ltr[:, 4],
        Gtr,
        structure,
        key=jr.PRNGKey(idc["seed"]),
        n_restarts=idc["n_restarts"],
        solver=Marq(max_iter=idc["max_iter"], jacobian="rows"),
    )
    fits = {"train": fit_report(nets, Xtr, Ltr[:, 4], Gtr), "held_out": fit_report(nets, Xte, Lte[:, 4], Gte)}
    h = fits["held_out"]
    print(
        f"[avss identify] lie: held-out fit (1 - NRMSE) Lf^4 h {100 * h['f_fit']:.1f} %, Lg Lf^3 h "
        f"{100 * h['g_fit']:.1f} %; median relative error {100 * h['f_median_rel']:.1f} % / "
        f"{100 * h['g_median_rel']:.1f} % ({time.time() - t0:.0f} s)",
        flush=True,
    )
    summary = {
        "fits": fits,
        "lm": {
            "f_cost": float(rf.best.cost),
            "g_cost": float(rg.best.cost),
            "f_iter": int(rf.best.n_iter),
            "g_iter": int(rg.best.n_iter),
        },
        "n_train": len(Xtr),
        "n_test": len(Xte),
        "settings": idc,
        "seconds": time.time() - t0,
    }
    with AtomicDir(args.out) as tmp:
        save_lie(
            tmp,
            nets,
            training_data=(Xtr, Ltr[:, 4], Gtr),
            config={"identify": idc, "plant": cfg["plant"], "model": cfg["model"], "held_out_fit": h},
        )
        with open(os.path.join(tmp, "identification.json"), "w") as f:
            json.dump(summary, f, indent=2)
    print(f"[avss identify] wrote {args.out}/ (model.eqx, model.json, identification.json)")
    return 0
