"""The tuner's smooth surrogates of the hard step metrics: soft first-crossing rise time, soft
maximum overshoot and the smooth hinge (`avss_jax.studies.tune_objective` describes them).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..model.reference import StepSequence
from ..sim.metrics import step_windows
from .tune_settings import TuneSettings

# -- smooth surrogates of the metrics ----------------------------------------------------------


def _hinge(x, beta):
    return jax.nn.softplus(beta * x) / beta


def soft_step_metrics(
    t, y, reference: StepSequence, t_final: float, Ts: float, s: TuneSettings, step_window=jnp.inf
):
    """Smooth per-step rise time (s) and overshoot (%) on the windows of `step_metrics`
    (`metrics.step_windows`, the same `step_window`).

    **Returns:** `(rise, overshoot, valid)`, one entry per step of `reference`.
    """
    times, ends, prev, levels = step_windows(reference.times, reference.levels, t_final, step_window)

    def one(t0, t1, y0, y1):
        size = y1 - y0
        mag = jnp.abs(size)
        valid = (mag > 0) & (t0 < t_final)
        sgn = jnp.where(size >= 0, 1.0, -1.0)
        win = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        prog = sgn * (y - y0) / jnp.where(mag > 0, mag, 1.0)

        def not_yet(level):
            logs = jnp.where(win, jax.nn.log_sigmoid((level - prog) / s.kappa_rise), 0.0)
            return jnp.where(win, jnp.exp(jnp.cumsum(logs)), 0.0)

        rise = Ts * jnp.sum(not_yet(0.9) - not_yet(0.1))
        z = jnp.where(win, prog / s.kappa_overshoot, -jnp.inf)
        peak = s.kappa_overshoot * jax.nn.logsumexp(z)
        over = 100 * (peak - 1.0)
        return jnp.where(valid, rise, 0.0), jnp.where(valid, over, 0.0), valid

    return jax.vmap(one)(times, ends, prev, levels)
