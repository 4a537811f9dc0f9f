"""Shared test helpers: the independent SciPy oracle of eqs (1)-(16), and tolerances."""

from __future__ import annotations

import os

import jax
import numpy as np
from scipy.integrate import solve_ivp

# Tolerances, recorded in one place.
ORACLE_TRAVEL_ATOL = 1e-6  # m, max travel error against SciPy
FD_RTOL = 1e-4  # gradients vs central finite differences
VMAP_RTOL = 1e-12  # vmap vs loop, jit vs eager (same float64 arithmetic)
FD_GRAD_RTOL = 1e-3  # the tuning objective's gradients vs central differences

# A short bump scenario for the tuner's tests (0.6 s, one 2 cm step at 0.1 s, the bump at 0.3 s):
# append [[controllers]] tables.
SHORT_BUMP = """
[road]
kind = "bump"
t_start = 0.3
[reference]
times = [0.1]
levels = [0.02]
[sim]
t_final = 0.6
"""


def tree_allclose(a, b, rtol=VMAP_RTOL, atol=0.0):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol, equal_nan=True)
        for x, y in zip(la, lb)
    )


def tree_close_scaled(a, b, rtol=1e-9):
    """Every leaf (and every column of 2-D leaves) agrees to `rtol` of its largest magnitude:
    the right check for states that span 16 orders of magnitude (pressure ~1e6 Pa next to
    spool travel ~1e-6 m), where elementwise relative checks fail at zero crossings."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    if len(la) != len(lb):
        return False
    for x, y in zip(la, lb):
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        x2 = x.reshape(x.shape[0], -1) if x.ndim > 1 else x[:, None] if x.ndim else x.reshape(1, 1)
        y2 = y.reshape(x2.shape)
        scale = np.maximum(np.abs(y2).max(axis=0), 1e-300)
        if not np.all(np.abs(x2 - y2).max(axis=0) <= rtol * scale):
            return False
    return True


TABLE1 = dict(
    ms=290.0,
    mu=40.0,
    ks_lin=2.35e4,
    ks_nl=2.35e6,
    kt=1.9e5,
    bs_lin=700.0,
    bs_nl=400.0,
    bs_sym=400.0,
    alpha=4.515e13,
    beta=1.0,
    gamma=1.545e9,
    A=3.35e-4,
    Ps=10342500.0,
    tau=3.33e-2,
)


def scipy_open_loop(t_eval, p=None, a=0.11, V=30.0, lam=7.5, t_start=1.25, u=0.0, unilateral=False):
    """Eqs (1)-(16) written out independently in NumPy (exact terms, consistent sign:
    +A x5 on the body, -A x5 on the wheel; Phi as the orifice-law product), with the
    generalised eq (5) bump, integrated by `solve_ivp` (DOP853, tight tolerances) piecewise
    across the bump's kinks. `unilateral`: the tyre pushes but never pulls (its total force
    `(ms + mu) g + kt (w - x2)` not below 0). Returns the states at `t_eval`."""
    p = dict(TABLE1, **(p or {}))
    t1 = t_start + lam / V

    def road(t):
        if t_start <= t <= t1:
            return a / 2 * (1 - np.cos(2 * np.pi * V * (t - t_start) / lam))
        return 0.0

    def rhs(t, x):
        x1, x2, x3, x4, x5, x6 = x
        d, v = x2 - x1, x4 - x3
        fs = (
            p["ks_lin"] * d
            + p["ks_nl"] * d**3
            + p["bs_lin"] * v
            - p["bs_sym"] * abs(v)
            + p["bs_nl"] * np.sqrt(abs(v)) * np.sign(v)
        )
        z = p["Ps"] - np.sign(x6) * x5
        phi = np.sign(z) * np.sqrt(abs(z))
        tyre = p["kt"] * (road(t) - x2)
        if unilateral:
            tyre = max(tyre, -(p["ms"] + p["mu"]) * 9.81)
        return [
            x3,
            x4,
            (fs + p["A"] * x5) / p["ms"],
            (-fs - p["A"] * x5 + tyre) / p["mu"],
            p["gamma"] * phi * x6 - p["beta"] * x5 - p["alpha"] * p["A"] * (x3 - x4),
            (u - x6) / p["tau"],
        ]

    t_eval = np.asarray(t_eval)
    edges = sorted({0.0, t_start, t1, float(t_eval[-1])})
    out = np.zeros((len(t_eval), 6))
    x = np.zeros(6)
    for lo, hi in zip(edges[:-1], edges[1:]):
        if hi <= lo:
            continue
        sel = (t_eval >= lo) & (t_eval <= hi)
        sol = solve_ivp(
            rhs, (lo, hi), x, method="DOP853", rtol=1e-11, atol=1e-13, t_eval=t_eval[sel], max_step=1e-3
        )
        out[sel] = sol.y.T
        x = solve_ivp(rhs, (lo, hi), x, method="DOP853", rtol=1e-11, atol=1e-13, max_step=1e-3).y[:, -1]
    return out


def assert_tables_equal(a, b):
    """Two Arrow tables with the same schema and the same values, column by column, NaN equal to
    NaN (`settle_dev` is NaN where a scenario has no settling window, and `pyarrow.Table.equals`
    counts NaN != NaN)."""
    assert a.schema == b.schema
    for name in a.column_names:
        np.testing.assert_array_equal(
            a.column(name).to_numpy(zero_copy_only=False), b.column(name).to_numpy(zero_copy_only=False), name
        )


def file_tree(folder):
    """Every file (path -> bytes) and folder (path -> None) under `folder`, hidden ones too: what
    a test compares before and after a run to show that nothing of the user's changed."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for d in dirs:
            out[os.path.relpath(os.path.join(root, d), folder)] = None
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = fh.read()
    return out
