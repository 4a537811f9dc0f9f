"""FBL of travel with a skyhook term on the car's vertical momentum (issue 17).

Exact FBL of the travel `y` (eqs (19)-(42)) leaves zero dynamics that are the whole car bouncing on
its tyre, `(ms + mu) x1'' = -kt (x1 + y)`, undamped (README). This controller linearises the
output

    h(x) = y - sky * v_cm,    v_cm = (ms x3 + mu x4) / (ms + mu),

the travel minus `sky` (s) times the velocity of the centre of mass. The momentum `ms x3 + mu x4`
has `d/dt (ms x3 + mu x4) = -kt (x2 - w)`: the actuator force cancels in it, so it reaches the
input only at the 5th derivative and `h` keeps relative degree 4 with the same `Lg Lf^3 h` as the
travel (eq (23)): the same four poles, prefilter and guards as `FBL`. With `h` held at `r`, the
zero dynamics become `(ms + mu) x1'' + kt sky ms/(ms + mu) x1' + kt x1 = kt (w - r)` (linearised):
a damped bounce with `zeta = kt sky ms / (2 (ms + mu) sqrt(kt (ms + mu)))`, 0.3 at `sky` =
0.0285 s (Table 1). The price: the travel follows `r + sky v_cm` instead of `r`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..params import PlantParams, _f, check_nonnegative, check_positive
from ..plant import travel
from ..reference import Prefilter, char_poly
from ._base import AbstractController, BuildContext
from .fbl import AbstractFBLConfig, lie_terms, linearising_input


def sky_output(x: Float[Array, " 6"], model: PlantParams, sky) -> Float[Array, ""]:
    """`h(x) = y - sky (ms x3 + mu x4) / (ms + mu)` (module docstring)."""
    return travel(x) - sky * (model.ms * x[2] + model.mu * x[3]) / (model.ms + model.mu)


def sky_lie_derivatives(x, model: PlantParams, sky, w=0.0):
    """`[h, Lf h, ..., Lf^4 h]` and `Lg Lf^3 h` of `sky_output` in closed form, from those of
    the travel (`fbl.lie_terms`, eqs (20)-(23)): the momentum `p = ms x3 + mu x4` has `Lf p = -kt
    (x2 - w)`, `Lf^2 p = -kt x4`, `Lf^3 p = -kt f4`, `Lf^4 p = -kt df4/dt` with `df4/dt = (-dF/dt -
    kt x4) / mu`, and no input term up to `Lf^3 p` (module docstring), so `Lg Lf^3 h` is the
    travel's."""
    m = model
    t = lie_terms(x, m, w)
    p = [
        m.ms * x[2] + m.mu * x[3],
        -m.kt * (x[1] - w),
        -m.kt * x[3],
        -m.kt * t["f4"],
        -m.kt * ((-t["dF"] - m.kt * x[3]) / m.mu),
    ]
    k = sky / (m.ms + m.mu)
    return t["L"] - k * jnp.stack(p), t["LgLf3h"]


class SkyFBL(AbstractController):
    """Exact FBL of `h = y - sky v_cm` (config kind `fbl_sky`; module docstring). Fields, guards
    and `soft` as `FBL` (eqs (38), (41); MODEL-NOTES 5), plus `sky` (s, >= 0; 0 is `FBL`)."""

    model: PlantParams
    poles_re: Float[Array, " 4"]
    poles_im: Float[Array, " 4"]
    prefilter: Prefilter = Prefilter()
    g_floor: Float[Array, ""] = eqx.field(converter=_f, default=0.3)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    sky: Float[Array, ""] = eqx.field(converter=_f, default=0.0285)
    saturate: bool = eqx.field(static=True, default=True)
    feedforward_w: bool = eqx.field(static=True, default=False)
    soft: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        check_nonnegative(self, ("g_floor", "sky"))
        check_positive(self, ("u_max",))

    def init(self, plant, Ts):
        A, B, Ad, Bd = self.prefilter.matrices(Ts)
        _, g0 = sky_lie_derivatives(jnp.zeros(6), self.model, self.sky)
        z = jnp.zeros(())
        return {"z": jnp.zeros(4), "Ad": Ad, "Bd": Bd, "A": A, "B": B, "g0": g0, "n_floor": z, "n_sat": z}

    def step(self, state, t, measurement, reference):
        rd = self.prefilter.derivatives(state["z"], reference, state["A"], state["B"])
        z_next = state["Ad"] @ state["z"] + state["Bd"] * reference
        w = measurement.w if self.feedforward_w else 0.0
        L, g = sky_lie_derivatives(measurement.x, self.model, self.sky, w)
        a = char_poly(self.poles_re + 1j * self.poles_im)
        u, floored, sat = linearising_input(
            L[:4], L[4], g, rd, a, state["g0"], self.g_floor, self.u_max, self.saturate, self.soft
        )
        new = dict(state, z=z_next, n_floor=state["n_floor"] + floored, n_sat=state["n_sat"] + sat)
        return u, new

    def counters(self, state):
        return {"n_g_floor": state["n_floor"], "n_saturated": state["n_sat"]}


class SkyFBLConfig(AbstractFBLConfig):
    """Config kind `fbl_sky`: the keys of `fbl` plus `sky` (s)."""

    sky: float = SkyFBL.sky

    def build(self, ctx: BuildContext) -> SkyFBL:
        return SkyFBL(**self._fields(ctx), sky=self.sky)
