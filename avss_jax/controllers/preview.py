"""A ride-comfort law with road preview: state feedback plus a feed-forward of the road ahead.

Every travel tracker of the paper holds the strut still, so the body follows the road. This law
is built for the ride instead. It is the structure of linear-quadratic preview control (Tomizuka
1976; Hac 1992 for active suspensions): for a linear plant with a quadratic cost and a road known
`n` samples ahead, the optimal input is a linear state feedback plus a finite-impulse-response
filter of the previewed road. Here, with the valve's limit made smooth,

    u = u_max tanh(K . phi(x, w) + F . (w(t + s_j) - w(t)) / W),    s_j = j spacing, j = 1..n,

with the features `phi` scaled to order one (`SCALES`): the travel `x2 - x1`, the tyre deflection
`x2 - w`, the body and wheel velocities `x3`, `x4`, the pressure `x5` and the spool `x6`. Both are
differences of positions, so the law does not move with the road's mean height. `K` (6) and `F`
(`n`) come from the comfort tuner (`avss_jax.studies.comfort_tune`: gradient descent through the
closed loop on random roads, the `w_comfort`/`w_tyre` objective).

Why preview: to let the strut move without force the valve must pass the flow `A (x3 - x4)`, and
its spool follows the command through a 33 ms lag with a 1 mm range, while the wheel moves at
its ~12 Hz hop frequency. A law that reads only the present state opens the spool too late; the
road ahead (a look-ahead sensor, `Measurement.ahead`) lets it open the spool before the wheel
moves.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..model.params import ParameterError, _f, check_positive
from ._base import AbstractController

# order-one scales of the features (m, m, m/s, m/s, Pa, m) and of the previewed road (m)
SCALES = (0.01, 0.002, 0.1, 0.1, 1e6, 1e-3)
ROAD_SCALE = 0.01
FEATURES = ("travel", "tyre_deflection", "body_velocity", "wheel_velocity", "pressure", "spool")


def features(x: Float[Array, " 6"], w: Float[Array, ""]) -> Float[Array, " 6"]:
    """`phi(x, w)` of the module docstring, scaled by `SCALES`."""
    phi = jnp.stack([x[1] - x[0], x[1] - w, x[2], x[3], x[4], x[5]])
    return phi / jnp.asarray(SCALES, dtype=phi.dtype)


class Preview(AbstractController):
    """`u = u_max tanh(K . phi + F . ahead / W)` (config kind `preview`; module docstring).

    - `gains`: `K`, one per feature of `FEATURES`;
    - `taps`: `F`, one per previewed sample; their number sets the preview horizon
      `len(taps) * spacing`;
    - `spacing` (s, static): the time between previewed samples;
    - `u_max`: the input limit (default `plant.u_max`).
    """

    gains: Float[Array, " 6"] = eqx.field(converter=_f, default=(0.0, 0.0, 0.3, -0.3, 0.0, 0.0))
    taps: Float[Array, " n"] = eqx.field(converter=_f, default=(0.0,) * 20)
    spacing: float = eqx.field(static=True, default=0.005)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)

    CONTEXT_KEYS: ClassVar[tuple[str, ...]] = ("u_max",)

    def __check_init__(self):
        check_positive(self, ("u_max",))
        if np.shape(self.gains) != (len(FEATURES),):
            raise ParameterError("gains", f"must hold {len(FEATURES)} numbers ({', '.join(FEATURES)})")
        if np.ndim(self.taps) != 1 or np.shape(self.taps)[0] < 1:
            raise ParameterError("taps", "must hold at least one number")
        if not (isinstance(self.spacing, (int, float)) and self.spacing > 0):
            raise ParameterError("spacing", f"must be > 0, got {self.spacing!r}")

    def preview(self) -> tuple[float, ...]:
        return tuple(self.spacing * (j + 1) for j in range(int(np.shape(self.taps)[0])))

    def init(self, plant, Ts):
        return jnp.zeros(())

    def step(self, state, t, measurement, reference):
        m = measurement
        drive = jnp.dot(self.gains, features(m.x, m.w)) + jnp.dot(self.taps, (m.ahead - m.w) / ROAD_SCALE)
        return self.u_max * jnp.tanh(drive), state

    def counters(self, state):
        return {}
