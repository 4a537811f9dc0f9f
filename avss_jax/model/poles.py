"""Pole parameterisations for gradient-based tuning of pole-placement controllers.

An unconstrained vector `theta` maps to a set of closed-loop poles that is stable for *every*
finite `theta`, so an optimiser can take any step. The set is built from *factors*:

- `"real"`: one real pole, one parameter `a`: speed `s = exp(a)` (or `s_max sigmoid(a)` with a
  speed bound), pole `p = -s`;
- `"pair"`: a complex-conjugate pair, two parameters `(a, b)`: natural frequency
  `wn = exp(a)` (or `s_max sigmoid(a)`) and angle from the negative real axis
  `phi = (pi/2) tanh(b)`, poles `p = -wn cos(phi) ± j wn sin(phi)`. `b = 0` is a double real
  pole; `|phi| < pi/2` keeps the pair in the open left half plane.

Log-speeds make the optimiser scale-free (a step of 0.1 in `a` is a 10 % change of speed
whether the pole is at -0.7 or -70 rad/s), which is what lets one learning rate take the paper's
poles (39) at -0.7 rad/s to poles near -60 rad/s in tens of iterations. The optional speed bound
`s_max` (`|p| < s_max`) keeps the optimiser away from poles so fast that the FBL's guards
(`docs/model.md#fbl-guards`) do all the work.

`domain = "discrete"` (for NNFBL, whose error dynamics are in `z`): each continuous pole `p` maps
to `z = exp(p Ts)`, so `|z| = exp(Re(p) Ts) < 1`: strictly inside the unit circle for every
`theta` (in float64 as long as `exp(a) Ts > 1e-16`, i.e. speeds above 1e-13 rad/s), with the
same speed bound (`|z| > exp(-s_max Ts)`) and the same log-speed scaling. It covers the open unit
disc off the negative real axis, which is every pole a sampled continuous design can have.

## Poles from a config, in one place

- `to_arrays`: config poles (numbers, or `[re, im]` pairs) to `(re, im)` arrays;
- `check`: how many, which half plane or disc, conjugate pairs (raises `ParameterError` on the
  field `poles`, which the config layer reports under the controller's key);
- `char_poly`: the one map to the monic characteristic polynomial `prod (x - p_i)` (eq (37),
  `x = s` or `z`), used by FBL, NNFBL and the tuner alike (its gradient through the complex
  product is what `avss tune` differentiates).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .params import ParameterError

FACTORS = ("real", "pair")
DOMAINS = ("continuous", "discrete")


class PoleParam(eqx.Module):
    """The structure of a pole set: which factors, which domain, which speed bound. Static.

    - `factors`: a tuple of `"real"` / `"pair"` (module docstring); `n_poles` is the total.
    - `domain`: `"continuous"` (poles in the open LHP) or `"discrete"` (inside the unit circle).
    - `s_max`: optional speed bound in rad/s (`|p| < s_max`); `None` for unbounded.
    - `Ts`: sample time for the discrete domain (s).
    """

    factors: tuple[str, ...] = eqx.field(static=True)
    domain: str = eqx.field(static=True, default="continuous")
    s_max: float | None = eqx.field(static=True, default=None)
    Ts: float = eqx.field(static=True, default=1e-3)

    def __check_init__(self):
        if not self.factors or any(f not in FACTORS for f in self.factors):
            raise ValueError(f"factors must be a non-empty tuple of {FACTORS}, got {self.factors}")
        if self.domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}, got {self.domain!r}")
        if self.s_max is not None and not (math.isfinite(self.s_max) and self.s_max > 0):
            raise ValueError(f"s_max must be finite and > 0, got {self.s_max}")
        if not self.Ts > 0:
            raise ValueError(f"Ts must be > 0, got {self.Ts}")

    @property
    def n_params(self) -> int:
        return sum(1 if f == "real" else 2 for f in self.factors)

    @property
    def n_poles(self) -> int:
        return self.n_params

    # -- unconstrained -> speeds -----------------------------------------------------------
    def _speed(self, a):
        if self.s_max is None:
            return jnp.exp(a)
        return self.s_max * jax.nn.sigmoid(a)

    def _speed_inv(self, s: float) -> float:
        if self.s_max is None:
            return math.log(s)
        r = s / self.s_max
        if not 0 < r < 1:
            raise ValueError(f"pole speed {s} is outside the speed bound (0, {self.s_max})")
        return math.log(r) - math.log1p(-r)

    def continuous(self, theta: Float[Array, " n"]) -> tuple[Array, Array]:
        """The continuous-time poles `(re, im)`, each of shape `(n_poles,)`, pairs adjacent
        (`+im` first). In the open left half plane for every finite `theta`."""
        re, im, i = [], [], 0
        for f in self.factors:
            if f == "real":
                re.append(-self._speed(theta[i]))
                im.append(jnp.zeros_like(theta[i]))
                i += 1
            else:
                wn = self._speed(theta[i])
                phi = 0.5 * jnp.pi * jnp.tanh(theta[i + 1])
                sr, si = -wn * jnp.cos(phi), wn * jnp.sin(phi)
                re += [sr, sr]
                im += [si, -si]
                i += 2
        return jnp.stack(re), jnp.stack(im)

    def poles(self, theta: Float[Array, " n"]) -> tuple[Array, Array]:
        """The poles `(re, im)` in this parameterisation's domain (`z = exp(p Ts)` if discrete)."""
        re, im = self.continuous(theta)
        if self.domain == "continuous":
            return re, im
        mag = jnp.exp(re * self.Ts)
        return mag * jnp.cos(im * self.Ts), mag * jnp.sin(im * self.Ts)

    def from_poles(self, poles) -> Float[Array, " n"]:
        """The `theta` that gives continuous `poles` (`[(re, im), ...]` or `[re, ...]`), in the
        order of `factors`: a `"pair"` takes the next two entries, which must be a conjugate
        pair (a double real pole is a pair with `im = 0`). Raises `ValueError` if the poles do
        not fit the structure, leave the open LHP or break the speed bound."""
        ps = [complex(p[0], p[1]) if isinstance(p, (list, tuple)) else complex(p) for p in poles]
        if len(ps) != self.n_poles:
            raise ValueError(f"expected {self.n_poles} poles for {self.factors}, got {len(ps)}")
        theta, i = [], 0
        for f in self.factors:
            p = ps[i]
            if p.real >= 0:
                raise ValueError(f"pole {p} is not in the open left half plane")
            if f == "real":
                if p.imag != 0:
                    raise ValueError(f"a 'real' factor needs a real pole, got {p}")
                theta.append(self._speed_inv(-p.real))
                i += 1
            else:
                q = ps[i + 1]
                tol = 1e-9 * abs(p)
                if abs(q - p.conjugate()) > tol:
                    raise ValueError(f"a 'pair' factor needs a conjugate pair, got {p}, {q}")
                wn = abs(p)
                phi = math.atan2(abs(p.imag), -p.real)
                if p.imag < 0:
                    phi = -phi  # keep the order of the given pair (+im first when b > 0)
                theta += [self._speed_inv(wn), math.atanh(phi / (0.5 * math.pi))]
                i += 2
        return jnp.asarray(theta, dtype=float)

    def as_list(self, theta) -> list:
        """The domain poles as config values: a real pole as a number, a complex one as
        `[re, im]` (the `poles` format of `[[controllers]]`)."""
        re, im = (np.asarray(v) for v in self.poles(jnp.asarray(theta)))
        return [float(r) if i_ == 0 else [float(r), float(i_)] for r, i_ in zip(re, im)]


def to_arrays(poles) -> tuple[Array, Array]:
    """`[(re, im), ...]` or `[re, ...]` (real poles) to `(poles_re, poles_im)` arrays."""
    re, im = [], []
    for p in poles:
        if isinstance(p, (list, tuple)):
            re.append(float(p[0]))
            im.append(float(p[1]))
        else:
            re.append(float(p))
            im.append(0.0)
    return jnp.asarray(re), jnp.asarray(im)


def check(poles, n: int | None = None, domain: str = "continuous") -> None:
    """Raise `ParameterError("poles", ...)` unless `poles` (config form) are `n` poles (any
    number >= 1 if `None`) in the open left half plane (`"continuous"`) or inside the unit circle
    (`"discrete"`), complex ones in conjugate pairs."""
    if domain not in DOMAINS:
        raise ParameterError("poles_domain", f"must be one of {', '.join(DOMAINS)}, got {domain!r}")
    if n is not None and len(poles) != n:
        raise ParameterError("poles", f"relative degree {n} needs exactly {n} poles, got {len(poles)}")
    if not poles:
        raise ParameterError("poles", "need at least one pole")
    re, im = (np.asarray(v) for v in to_arrays(poles))
    z = re + 1j * im
    if domain == "continuous" and np.any(re >= 0):
        raise ParameterError("poles", f"continuous poles must lie in the open left half plane, got {poles}")
    if domain == "discrete" and np.any(np.abs(z) >= 1):
        raise ParameterError("poles", f"discrete poles must lie inside the unit circle, got {poles}")
    z = np.sort_complex(z)
    if not np.allclose(np.sort_complex(np.conj(z)), z, rtol=0, atol=1e-12 * (1 + np.abs(z).max())):
        raise ParameterError("poles", f"complex poles must come in conjugate pairs, got {poles}")


def char_poly(poles: Float[Array, " n"] | jax.Array) -> Float[Array, " n"]:
    """Coefficients `[a_{n-1}, ..., a_0]` of `prod (x - p_i)` (monic; eq (37)), real part.
    Poles may be complex (conjugate pairs give real coefficients).
    """
    c = jnp.ones((1,), dtype=jnp.result_type(poles, jnp.complex64))
    for i in range(poles.shape[0]):
        c = jnp.concatenate([c, jnp.zeros(1, c.dtype)]) - poles[i] * jnp.concatenate(
            [jnp.zeros(1, c.dtype), c]
        )
    return jnp.real(c[1:])
