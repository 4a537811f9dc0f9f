"""Ride comfort: the ISO 2631-1 Wk frequency weighting as a digital filter inside JAX.

ISO 2631-1:1997 Annex A defines the weighting `Wk` (vertical whole-body vibration, seated) as the
product of four analogue factors, with `p = j 2 pi f` and `w_i = 2 pi f_i`:

- band-limiting high pass, `H_h(p) = p^2 / (p^2 + w1 p / Q1 + w1^2)`, `f1 = 0.4 Hz`;
- band-limiting low pass, `H_l(p) = w2^2 / (p^2 + w2 p / Q2 + w2^2)`, `f2 = 100 Hz`,
  `Q1 = Q2 = 1/sqrt(2)`;
- acceleration-velocity transition, `H_t(p) = (1 + p/w3) / (1 + p/(Q4 w4) + p^2/w4^2)`,
  `f3 = f4 = 12.5 Hz`, `Q4 = 0.63`;
- upward step, `H_s(p) = (1 + p/(Q5 w5) + p^2/w5^2) / (1 + p/(Q6 w6) + p^2/w6^2) (w5/w6)^2`,
  `f5 = 2.37 Hz`, `Q5 = 0.91`, `f6 = 3.35 Hz`, `Q6 = 0.91`.

Each factor is mapped to a digital biquad by the bilinear transform, pre-warped at its own
characteristic frequency (`f1`, `f2`, `f4`, `f6`), and the cascade is run over the sampled body
acceleration by one `lax.scan` (transposed direct form II), so the weighted RMS is traced,
vmappable and differentiable like every other metric. At `Ts = 1 ms` the digital response is
within 0.2 dB of the standard's tabulated values (Table 3) over 0.5-80 Hz
(`tests/test_comfort.py`); the weighted RMS `a_w` is eq (1) of the standard,
`a_w = (1/T int a_w(t)^2 dt)^(1/2)`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["WK", "wk_analog", "wk_sos", "wk_response", "wk_filter", "weighted_rms"]

# ISO 2631-1:1997 Annex A, Table A.1 (Wk): frequencies (Hz) and quality factors.
WK = {
    "f1": 0.4,
    "f2": 100.0,
    "Q1": 1 / math.sqrt(2),
    "Q2": 1 / math.sqrt(2),
    "f3": 12.5,
    "f4": 12.5,
    "Q4": 0.63,
    "f5": 2.37,
    "Q5": 0.91,
    "f6": 3.35,
    "Q6": 0.91,
}


def _sections():
    """The four analogue factors as `(b2, b1, b0, a2, a1, a0, f_warp)`: `H(p) = (b2 p^2 + b1 p + b0)
    / (a2 p^2 + a1 p + a0)`, and the frequency each is pre-warped at."""
    k = WK
    w = {i: 2 * math.pi * k[f"f{i}"] for i in range(1, 7)}
    return [
        (1.0, 0.0, 0.0, 1.0, w[1] / k["Q1"], w[1] ** 2, k["f1"]),
        (0.0, 0.0, w[2] ** 2, 1.0, w[2] / k["Q2"], w[2] ** 2, k["f2"]),
        (0.0, 1 / w[3], 1.0, 1 / w[4] ** 2, 1 / (k["Q4"] * w[4]), 1.0, k["f4"]),
        (
            (w[5] / w[6]) ** 2 / w[5] ** 2,
            (w[5] / w[6]) ** 2 / (k["Q5"] * w[5]),
            (w[5] / w[6]) ** 2,
            1 / w[6] ** 2,
            1 / (k["Q6"] * w[6]),
            1.0,
            k["f6"],
        ),
    ]


def wk_analog(f: Float[Array, " n"] | np.ndarray) -> np.ndarray:
    """The standard's analogue `Wk(j 2 pi f)` (complex), the product of the four factors."""
    p = 2j * np.pi * np.asarray(f, dtype=float)
    h = np.ones_like(p)
    for b2, b1, b0, a2, a1, a0, _ in _sections():
        h = h * (b2 * p**2 + b1 * p + b0) / (a2 * p**2 + a1 * p + a0)
    return h


def wk_sos(Ts: float) -> np.ndarray:
    """Second-order sections `[b0, b1, b2, a0 = 1, a1, a2]` (shape (4, 6), `scipy.signal.sosfilt`
    layout) of the digital Wk at sample time `Ts` (s): bilinear, pre-warped per section."""
    rows = []
    for b2, b1, b0, a2, a1, a0, fw in _sections():
        wc = 2 * math.pi * fw
        c = wc / math.tan(wc * Ts / 2)  # p -> c (z - 1) / (z + 1)
        num = [b2 * c * c + b1 * c + b0, 2 * (b0 - b2 * c * c), b2 * c * c - b1 * c + b0]
        den = [a2 * c * c + a1 * c + a0, 2 * (a0 - a2 * c * c), a2 * c * c - a1 * c + a0]
        rows.append([v / den[0] for v in num] + [1.0] + [v / den[0] for v in den[1:]])
    return np.asarray(rows)


def wk_response(f: Float[Array, " n"] | np.ndarray, Ts: float) -> np.ndarray:
    """The digital filter's frequency response at `f` (Hz), complex (`z = exp(j 2 pi f Ts)`)."""
    z = np.exp(2j * np.pi * np.asarray(f, dtype=float) * Ts)
    h = np.ones_like(z)
    for b0, b1, b2, _, a1, a2 in wk_sos(Ts):
        h = h * (b0 + b1 / z + b2 / z**2) / (1 + a1 / z + a2 / z**2)
    return h


def wk_filter(a: Float[Array, " n"], Ts: float) -> Float[Array, " n"]:
    """The body acceleration `a` (m/s^2, sampled at `Ts`) weighted by Wk (module docstring), from
    rest (zero initial filter state). Pure `jnp`: runs under `jit`, `vmap` and `grad`."""
    sos = jnp.asarray(wk_sos(Ts))

    def step(z, x):
        out = []
        for i in range(sos.shape[0]):
            b0, b1, b2, _, a1, a2 = sos[i]
            y = b0 * x + z[i, 0]
            z = z.at[i].set(jnp.stack([b1 * x - a1 * y + z[i, 1], b2 * x - a2 * y]))
            out.append(y)
            x = y
        return z, x

    _, y = jax.lax.scan(step, jnp.zeros((sos.shape[0], 2), dtype=jnp.result_type(a, float)), a)
    return y


def weighted_rms(a: Float[Array, " n"], Ts: float, valid=None) -> Float[Array, ""]:
    """`a_w`, ISO 2631-1 eq (1): the RMS of the Wk-weighted acceleration over the samples where
    `valid` (default all; a failed run is measured before its failure only, `avss_jax.sim.metrics`)."""
    aw = wk_filter(a, Ts)
    valid = jnp.ones(jnp.shape(a), bool) if valid is None else valid
    n = jnp.sum(valid)
    ms = jnp.sum(jnp.where(valid, aw * aw, 0.0)) / jnp.maximum(n, 1)
    return jnp.where(n > 0, jnp.sqrt(ms), jnp.nan)
