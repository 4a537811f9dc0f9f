"""`avss identify CONFIG --out DIR` with `identify.kind = "lie"`: train the Lie-derivative networks
of `avss_jax.nn.nn_lie` and write them as `model.eqx` + `model.json` (the NNIOL format,
`avss_jax.nn.model_io_lie`) plus `identification.json` (the fits on held-out states).

Data: the states of simulated closed loops (exact FBL with `data_poles` / `data_prefilter`, and
the Table 2 PID) under eq (5) bumps over the grid `data_V` x `data_a`, tracking the config's
reference; the targets are the closed-form Lie derivatives of the config's smoothed design model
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

import jax.random as jr
import numpy as np

from ..config import build
from ..model.schema import ConfigError, construct, esc, read
from ..nn.lm import Marq
from ..nn.model_io_lie import save_lie
from ..nn.nn_lie import LieIdentifySettings, LieStructure, fit_lie_networks, fit_report
from ..studies.lie_data import closed_loop_states, lie_targets
from .common import AtomicDir, UserError


def resolve_lie(section: dict) -> dict:
    """Validate `[identify]` with `kind = "lie"` strictly (the fields of
    `nn_lie.LieIdentifySettings`); `UserError` naming `identify.<key>`."""

    try:
        out = read(LieIdentifySettings, section, "identify")
        construct(LieIdentifySettings, "identify", **out)
    except ConfigError as e:
        raise UserError(str(e)) from None
    return out


def run_lie(args, cfg: dict) -> int:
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
    print(f"[avss identify] wrote {esc(args.out)}/ (model.eqx, model.json, identification.json)")
    return 0
