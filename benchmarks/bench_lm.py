"""LM training on plant data: marq (avss_jax.lm, jitted) vs scipy least_squares(method="lm").

Workload: Table 3 networks (n_af = n_bf = 2, n_ag = n_bg = 1, 5/3 tanh units), 5000 samples at
Ts = 1 ms from `configs/identify.toml`'s closed-loop data, 500 LM iterations, one seeded
initialisation shared by both. SciPy gets the same residual function (jitted) and its Jacobian
(jitted `jacfwd`) through host callbacks. Reports wall time (after compilation) and final cost
`0.5 mean(r^2)`, and whether marq's cost is within 5 % of SciPy's (issue 4).

    python -m benchmarks.bench_lm [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import scipy.optimize

from avss_jax._cli_identify import IDENTIFY_SCHEMA
from avss_jax.identification import decimate, excitation_signal, generate_data, split
from avss_jax.lm import levenberg_marquardt
from avss_jax.nniol import (
    NNIOLModel,
    NNIOLStructure,
    Scaling,
    make_regressors,
    nniol_filter_spec,
    nniol_residuals,
)
from avss_jax.params import PlantParams
from avss_jax.reference import StepSequence


def _data(n: int):
    s = {k: v for k, (_, v) in IDENTIFY_SCHEMA.items()}
    plant = PlantParams(Kv=1.0, u_max=1e-3, x6_max=1e-3)
    k_exc, k_ref = jr.split(jr.PRNGKey(0))
    exc = excitation_signal(k_exc, s, n)
    times = np.arange(0.4, n * 1e-3, 0.4)
    levels = np.asarray(jr.uniform(k_ref, (len(times),), minval=-0.02, maxval=0.02))
    d = generate_data(plant, exc, reference=StepSequence(list(times), list(levels)))
    return decimate(d["y"], 1), decimate(d["u"], 1)


def run(quick: bool = False) -> dict:
    n, iters = (1000, 100) if quick else (5000, 500)
    y, u = _data(n)
    (yt, ut), _ = split(y, u, 0.999)
    structure = NNIOLStructure()
    model0 = NNIOLModel.init(structure, Scaling.from_data(yt, ut), key=jr.PRNGKey(0))
    data = make_regressors(yt, ut, structure)
    spec = nniol_filter_spec(model0)
    kw = dict(max_iter=iters, cost_tol=0.0, grad_tol=0.0, step_tol=0.0, lambda_max=jnp.inf, filter_spec=spec)
    res = levenberg_marquardt(nniol_residuals, model0, data, **kw)
    jax.block_until_ready(res.cost)  # compile
    t0 = time.perf_counter()
    res = levenberg_marquardt(nniol_residuals, model0, data, **kw)
    jax.block_until_ready(res.cost)
    t_marq = time.perf_counter() - t0

    dyn, static = eqx.partition(model0, spec)
    theta0, unravel = jax.flatten_util.ravel_pytree(dyn)

    @jax.jit
    def resid(theta):
        return nniol_residuals(eqx.combine(unravel(theta), static), data)

    jac = jax.jit(jax.jacfwd(resid))
    resid(theta0).block_until_ready()
    jac(theta0).block_until_ready()
    t0 = time.perf_counter()
    sp = scipy.optimize.least_squares(
        lambda th: np.asarray(resid(jnp.asarray(th))),
        np.asarray(theta0),
        jac=lambda th: np.asarray(jac(jnp.asarray(th))),
        method="lm",
        max_nfev=8 * iters,
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    t_scipy = time.perf_counter() - t0
    m = data[0].shape[0]
    cost_scipy = float(np.sum(sp.fun**2) / (2 * m))
    cost_marq = float(res.cost)
    out = {
        "workload": f"NNIOL Table 3, {m} regressors, {theta0.shape[0]} weights, {iters} LM iterations",
        "marq": {"wall_s": t_marq, "cost": cost_marq, "n_iter": int(res.n_iter)},
        "scipy_lm": {"wall_s": t_scipy, "cost": cost_scipy, "nfev": int(sp.nfev), "njev": int(sp.njev or 0)},
        "cost_ratio_marq_over_scipy": cost_marq / cost_scipy,
        "within_5pct": bool(cost_marq <= 1.05 * cost_scipy),
        "speedup": t_scipy / t_marq,
    }
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    print(json.dumps(run(p.parse_args().quick), indent=2))
