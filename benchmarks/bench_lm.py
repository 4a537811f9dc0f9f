"""LM training on plant data: marq (avss_jax.nn.lm, jitted) vs scipy least_squares(method="lm").

Workload: Table 3 networks (n_af = n_bf = 2, n_ag = n_bg = 1, 5/3 tanh units), 5000 samples at
Ts = 1 ms from `configs/identify.toml`'s closed-loop data, 500 LM iterations, one seeded
initialisation shared by both. marq (`avss_jax.nn.lm.Marq`) runs with the row-by-row Jacobian
(`Marq(jacobian="rows")`, what `avss identify` uses) and, for comparison, with `jax.jacfwd`; SciPy
gets the same residual function and the same row Jacobian (jitted) through host callbacks and up
to 8 function evaluations per marq iteration. Reports wall time (median after compilation) and
final cost `0.5 mean(r^2)`, against the targets (<= 1 s, >= 1.4x SciPy, cost <= 1.05x
SciPy's).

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

from avss_jax.model.params import PlantParams
from avss_jax.model.reference import StepSequence
from avss_jax.model.schema import keys_of
from avss_jax.nn.lm import Marq
from avss_jax.nn.lm_run import levenberg_marquardt
from avss_jax.nn.nniol import NNIOLModel, NNIOLStructure, Scaling, make_regressors
from avss_jax.nn.nniol_fit import nniol_filter_spec, nniol_residuals
from avss_jax.studies.identification import IdentifySettings
from avss_jax.studies.identification_data import decimate, excitation_signal, generate_data, split

from . import target, timed


def _data(n: int):
    s = {k: key.default for k, key in keys_of(IdentifySettings).items()}
    plant = PlantParams(Kv=1.0, u_max=1e-3, x6_max=1e-3)
    k_exc, k_ref = jr.split(jr.PRNGKey(0))
    exc = excitation_signal(k_exc, s, n)
    times = np.arange(0.4, n * 1e-3, 0.4)
    levels = np.asarray(jr.uniform(k_ref, (len(times),), minval=-0.02, maxval=0.02))
    d = generate_data(plant, exc, reference=StepSequence(list(times), list(levels)))
    return decimate(d["y"], 1), decimate(d["u"], 1)


def run(quick: bool = False) -> dict:
    """The Table 3 workload in both modes (quick: fewer repeats of marq)."""
    n, iters = 5000, 500
    y, u = _data(n)
    (yt, ut), _ = split(y, u, 0.999)
    structure = NNIOLStructure()
    model0 = NNIOLModel.init(structure, Scaling.from_data(yt, ut), key=jr.PRNGKey(0))
    data = make_regressors(yt, ut, structure)
    spec = nniol_filter_spec(model0)
    marq, res = {}, {}
    for jacobian in ("rows", "fwd"):  # "rows" is what `avss identify` uses
        # Tolerances off: every run does exactly `iters` passes.
        solver = Marq(
            max_iter=iters, cost_tol=0.0, grad_tol=0.0, step_tol=0.0, lambda_max=jnp.inf, jacobian=jacobian
        )

        def fit(solver=solver):
            out = levenberg_marquardt(nniol_residuals, model0, data, solver=solver, filter_spec=spec)
            jax.block_until_ready(out.cost)
            return out

        compile_s = timed(fit, 1)["median"]
        marq[jacobian] = {"compile_s": compile_s, **timed(fit, 3 if quick else 5)}
        res[jacobian] = fit()

    dyn, static = eqx.partition(model0, spec)
    theta0, unravel = jax.flatten_util.ravel_pytree(dyn)

    def row(theta, d):
        return nniol_residuals(eqx.combine(unravel(theta), static), jax.tree.map(lambda x: x[None], d))[0]

    resid = jax.jit(lambda th: jax.vmap(row, (None, 0))(th, data))
    jac = jax.jit(lambda th: jax.vmap(jax.grad(row), (None, 0))(th, data))  # the same row Jacobian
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
    cost = {k: float(r.cost) for k, r in res.items()}
    t_marq = marq["rows"]["median"]
    ratio = cost["rows"] / cost_scipy
    workload = f"NNIOL Table 3, {m} regressors, {theta0.shape[0]} weights, {iters} LM iterations"
    rows = [
        ("c/lm", "marq, row Jacobian (s)", f"{t_marq:.3f}",
         f"[{marq['rows']['min']:.3f}, {marq['rows']['max']:.3f}]; "
         f"compile {marq['rows']['compile_s']:.1f} s; "
         f"cost {cost['rows']:.4e}; {workload}"),
        ("c/lm", "marq, jacfwd (s)", f"{marq['fwd']['median']:.3f}", f"cost {cost['fwd']:.4e}"),
        ("c/lm", "scipy lm (s)", f"{t_scipy:.2f}",
         f"x{t_scipy / t_marq:.1f} vs marq; cost {cost_scipy:.4e} ({sp.nfev} nfev, {sp.njev} njev); "
         f"marq/scipy cost {ratio:.4f}"),
    ]  # fmt: skip
    targets = [
        target("c.lm.wall_s", t_marq, 1.0, higher_is_better=False),
        target("c.lm.speedup_vs_scipy_lm", t_scipy / t_marq, 1.4),
        target("c.lm.cost_ratio_vs_scipy_lm", ratio, 1.05, higher_is_better=False),
    ]
    raw = {
        "workload": workload,
        "marq": {k: {**marq[k], "cost": cost[k], "n_iter": int(res[k].n_iter)} for k in marq},
        "scipy_lm": {"wall_s": t_scipy, "cost": cost_scipy, "nfev": int(sp.nfev), "njev": int(sp.njev or 0)},
        "cost_ratio_marq_over_scipy": ratio,
        "speedup": t_scipy / t_marq,
    }
    return {"rows": rows, "targets": targets, "raw": raw}


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    print(json.dumps(run(p.parse_args().quick), indent=2, default=str))
