"""Reference signals (desired suspension travel) and the smoothing prefilter.

The paper tracks a "desired suspension travel" with "transition points" but never gives it
(docs/model.md#reference). Our default is a step sequence that brackets the eq (5) bump
(1.25-1.5 s): 0 -> +2 cm at 0.5 s, -> 0 at 3.5 s, -> -2 cm at 4.5 s. Every step is 2 cm because
the valve limit makes more infeasible: with the valve held fully open from rest, 10-90 % of a
4 cm travel change takes about 0.14 s, of 2 cm 0.08 s, so a 4 cm step cannot meet the 0.1 s rise
time. The post-bump steps come late because the bump leaves the car bouncing on its tyre (the
undamped zero dynamics of travel FBL, docs/model.md#reference); steps at 2.0-3.0 s are measured
there too. Rise time, overshoot and steady-state error are measured on these steps. Exact FBL
needs the reference's derivatives up to the 4th, eq (41), so state-feedback controllers pass the
steps through `Prefilter`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .params import ParameterError, _f
from .poles import char_poly

DEFAULT_STEP_TIMES = (0.5, 3.5, 4.5)
DEFAULT_STEP_LEVELS = (0.02, 0.0, -0.02)


class StepSequence(eqx.Module):
    """Piecewise-constant reference: `r(t) = levels[i]` for `times[i] <= t < times[i+1]`, 0 before
    `times[0]`. Times must be increasing."""

    times: Float[Array, " k"] = eqx.field(converter=_f, default=DEFAULT_STEP_TIMES)
    levels: Float[Array, " k"] = eqx.field(converter=_f, default=DEFAULT_STEP_LEVELS)

    def __check_init__(self):
        try:
            times, levels = np.asarray(self.times), np.asarray(self.levels)
        except Exception:  # traced: checked where concrete
            return
        if times.shape != levels.shape or times.size == 0:
            raise ParameterError("levels", "need one level per entry of reference.times")
        if np.any(np.diff(times) <= 0) or times[0] < 0:
            raise ParameterError("times", f"must be increasing and >= 0, got {times.tolist()}")

    def __call__(self, t: ArrayLike) -> Float[Array, ""]:
        idx = jnp.sum(jnp.asarray(t) >= self.times - 1e-12)
        padded = jnp.concatenate([jnp.zeros(1, self.levels.dtype), self.levels])
        return padded[idx]


class Prefilter(eqx.Module):
    """A 4th-order critically damped prefilter `(p / (s + p))^4` giving `r_f, r_f', ..., r_f''''`.

    Discretised exactly for a zero-order-hold input (steps at sample instants are held exactly).
    The state is `[r_f, r_f', r_f'', r_f''']` in controllable canonical form.
    """

    pole: Float[Array, ""] = eqx.field(converter=_f, default=60.0)

    def matrices(self, Ts: float):
        a = char_poly(-self.pole * jnp.ones(4))  # [a3, a2, a1, a0]
        A = jnp.zeros((4, 4)).at[0, 1].set(1).at[1, 2].set(1).at[2, 3].set(1)
        A = A.at[3].set(-a[::-1])
        B = jnp.zeros(4).at[3].set(a[3])
        # Exact ZOH discretisation in closed form, with no matrix exponential (whose batched LU
        # deadlocks XLA's CPU runtime when several host devices run at once). A has the single
        # eigenvalue -p, so N = A + p I is nilpotent (Cayley-Hamilton: N^4 = 0) and
        # e^{A Ts} = e^{-p Ts} (I + Ts N + Ts^2 N^2 / 2 + Ts^3 N^3 / 6). A held input r has the
        # equilibrium z = r e_1 (unit DC gain), so z_{k+1} - r e_1 = Ad (z_k - r e_1): Bd = (I - Ad) e_1.
        N = A + self.pole * jnp.eye(4)
        N2 = N @ N
        Ad = jnp.exp(-self.pole * Ts) * (jnp.eye(4) + Ts * N + (Ts**2 / 2) * N2 + (Ts**3 / 6) * (N2 @ N))
        return A, B, Ad, jnp.eye(4)[:, 0] - Ad[:, 0]

    def derivatives(self, z: Float[Array, " 4"], r: Float[Array, ""], A, B) -> Float[Array, " 5"]:
        """`[r_f, r_f', r_f'', r_f''', r_f'''']` at state `z` with input `r`."""
        return jnp.concatenate([z, (A @ z + B * r)[3:]])
