"""Validating an identified model: the normalised fit and the residual correlation tests
(`correlations`, `validate`). Core: no file I/O.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from ..nn.nniol import NNIOLModel, make_regressors

__all__ = [
    "normalised_fit",
    "correlations",
    "validate",
]


def normalised_fit(target: ArrayLike, prediction: ArrayLike) -> float:
    """`1 - ||target - prediction|| / ||target - mean(target)||` (1 is perfect; can be < 0)."""
    t = np.asarray(target, dtype=float)
    p = np.asarray(prediction, dtype=float)
    den = np.linalg.norm(t - t.mean())
    return float(1.0 - np.linalg.norm(t - p) / den) if den > 0 else float("nan")


def correlations(e: ArrayLike, u: ArrayLike, max_lag: int = 25) -> dict[str, np.ndarray | float]:
    """Normalised residual auto-correlation and residual-input cross-correlation (NNSYSID `nnvalid`).

    **Arguments:**

    - `e`: residuals, `(N,)`.
    - `u`: the input aligned with `e`, `(N,)`.
    - `max_lag`: largest lag.

    **Returns:**

    `{"lags_ee": 0..L, "r_ee", "lags_ue": -L..L, "r_ue", "band"}` with `band = 1.96/sqrt(N)`,
    `r_ee[0] = 1`, `r_ue[tau] = corr(u(k - tau), e(k))`.
    """
    e = np.asarray(e, dtype=float) - np.mean(e)
    u = np.asarray(u, dtype=float) - np.mean(u)
    n = e.shape[0]
    se, su = np.sqrt(np.sum(e * e)), np.sqrt(np.sum(u * u))
    r_ee = np.array([np.sum(e[tau:] * e[: n - tau]) for tau in range(max_lag + 1)]) / max(se * se, 1e-300)
    lags = np.arange(-max_lag, max_lag + 1)
    r_ue = np.array(
        [np.sum(e[t:] * u[: n - t]) if t >= 0 else np.sum(e[: n + t] * u[-t:]) for t in lags]
    ) / max(se * su, 1e-300)
    return {
        "lags_ee": np.arange(max_lag + 1),
        "r_ee": r_ee,
        "lags_ue": lags,
        "r_ue": r_ue,
        "band": 1.96 / np.sqrt(n),
    }


def validate(model: NNIOLModel, y: ArrayLike, u: ArrayLike, max_lag: int = 25) -> dict:
    """The three fits and the residual correlations of `model` on the record `(y, u)`.

    **Returns:**

    A dict: `fit_one_step` (of `y`), `fit_increment` (of `y(k) - y(k-1)`), `fit_free_run`,
    `nsse_one_step` (NNSYSID's normalised SSE `sum e^2 / (2N)` in the model's scaled units),
    `rmse_one_step`, `rmse_free_run` (m), the arrays `y`, `yhat_one_step`, `y_free_run`, `e`,
    and the `correlations` entries, plus `frac_outside_ee` / `frac_outside_ue`: the share of
    nonzero lags outside the 95 % band.
    """
    y = jnp.asarray(y, dtype=float)
    u = jnp.asarray(u, dtype=float)
    lag = model.structure.max_lag
    _, _, u_lag, target = make_regressors(y, u, model.structure)
    yhat = model.predict_one_step(y, u)
    y_prev = y[lag - 1 : -1]
    free = model.simulate(y[:lag], u)
    e = np.asarray(target - yhat)
    corr = correlations(e, np.asarray(u_lag), max_lag)
    band = corr["band"]
    finite = bool(np.all(np.isfinite(np.asarray(free))))
    return {
        "fit_one_step": normalised_fit(target, yhat),
        "fit_increment": normalised_fit(target - y_prev, yhat - y_prev),
        "fit_free_run": normalised_fit(y[lag:], free[lag:]) if finite else float("-inf"),
        "nsse_one_step": float(np.sum((e / float(model.scaling.y_std)) ** 2) / (2 * e.shape[0])),
        "rmse_one_step": float(np.sqrt(np.mean(e**2))),
        "rmse_free_run": float(np.sqrt(np.mean((np.asarray(y[lag:]) - np.asarray(free[lag:])) ** 2))),
        "frac_outside_ee": float(np.mean(np.abs(corr["r_ee"][1:]) > band)),
        "frac_outside_ue": float(np.mean(np.abs(corr["r_ue"]) > band)),
        "y": np.asarray(target),
        "yhat_one_step": np.asarray(yhat),
        "y_free_run": np.asarray(free[lag:]),
        "e": e,
        **corr,
    }
