"""FBL of travel with a skyhook term on the car's vertical momentum.

Exact FBL of the travel `y` (eqs (19)-(42)) leaves zero dynamics that are the whole car bouncing on
its tyre, `(ms + mu) x1'' = -kt (x1 + y)`, undamped (docs/controllers.md#fbl). This controller linearises the
output

    h(x) = y - sky * v_cm,    v_cm = (ms x3 + mu x4) / (ms + mu),

the travel minus `sky` (s) times the velocity of the centre of mass. The momentum `ms x3 + mu x4`
has `d/dt (ms x3 + mu x4) = -kt (x2 - w)`: the actuator force cancels in it, so it reaches the
input only at the 5th derivative and `h` keeps relative degree 4 with the same `Lg Lf^3 h` as the
travel (eq (23)): the same four poles, prefilter and guards as `FBL`. With `h` held at `r`, the
zero dynamics become `(ms + mu) x1'' + kt sky ms/(ms + mu) x1' + kt x1 = kt (w - r)` (linearised):
a damped bounce with `zeta = kt sky ms / (2 (ms + mu) sqrt(kt (ms + mu)))`, 0.3 at `sky` =
0.0285 s (Table 1). The price: the travel follows `r + sky v_cm` instead of `r`.

**Two degrees of freedom (`two_dof`, config kind `fbl_2dof`).** A travel step moves the car's
centre of mass too (the static tyre deflection changes by `ms/(ms + mu)` of the step), and with a
0.1 s rise against a bounce period of ~0.26 s no step that stays under 5 % overshoot can do that
without setting the car bouncing. The law above damps that step-induced bounce through the
travel, so the travel overshoots. The two-degree-of-freedom law separates the bounce that the
reference causes from the bounce that the road causes, with a model of the former inside the
controller: the design model's centre of mass driven by a travel `y_in`, `(ms + mu) z*'' = -kt
(z* + ms/(ms + mu) y_in)` (the exact zero dynamics of the travel output: the tyre is linear), with
velocity `v*`. The output is `h = y - sky (v_cm - v*)`, and it tracks

    y* = r_f + sky_ref v*,

the prefiltered reference plus a light damping (`sky_ref`, s) of the reference's own bounce,
small enough to stay inside the overshoot requirement. Linearised, the travel follows `y*` while
the road-induced bounce `v_cm - v*` is damped with the gain `sky` (the `zeta` formula above).

The model is driven by `y_in = y* + kappa (y_hat - y*)`, where `y_hat = y - sky (v_cm - v*)` is
the output the plant achieved and `kappa = tanh((r_f' / aw_rate)^2)`. While the reference moves
(a step's rise, where the 1 mm valve saturates), the tracking error that the saturation causes
is taken into the reference's bounce (anti-windup) instead of being damped back through the
travel, where it would become overshoot. While the reference is still, `kappa` is 0, and every
road-induced bounce, saturated or not, is damped by `sky`.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model.params import PlantParams, _f, check_nonnegative, check_positive
from ..model.plant import travel
from ._base import BuildContext
from .fbl import AbstractFBL, AbstractFBLConfig, lie_terms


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


class SkyFBL(AbstractFBL):
    """Exact FBL of `h = y - sky v_cm` (config kind `fbl_sky`), or with `two_dof` of `h = y - sky
    (v_cm - v*)` tracking `r_f + sky_ref v*` (config kind `fbl_2dof`; module docstring): the law
    of `AbstractFBL` (eqs (38), (41); guards, `soft` and feed-forward as `FBL`) with the Lie
    derivatives of `sky_lie_derivatives`, plus `sky` (s, >= 0; 0 is `FBL`) and, for `two_dof`,
    `sky_ref` (s, >= 0) and `aw_rate` (m/s, > 0)."""

    sky: Float[Array, ""] = eqx.field(converter=_f, default=0.0285)
    sky_ref: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    aw_rate: Float[Array, ""] = eqx.field(converter=_f, default=0.05)
    feedforward_w: bool = eqx.field(static=True, default=False)
    soft: bool = eqx.field(static=True, default=False)
    two_dof: bool = eqx.field(static=True, default=False)

    # the bounce model's one-sample rotation `R` is constant too
    CONSTANT_STATE: ClassVar[tuple[str, ...]] = (*AbstractFBL.CONSTANT_STATE, "R")

    def __check_init__(self):
        check_nonnegative(self, ("sky", "sky_ref"))
        check_positive(self, ("aw_rate",))

    def lie(self, x, w):
        L, g = sky_lie_derivatives(x, self.model, self.sky, w)
        return L[:4], L[4], g

    def extra_state(self, Ts):
        if not self.two_dof:
            return {}
        # the bounce model's `[z* + q y_in, v*]` over one sample with `y_in` held: a rotation
        m = self.model
        om = jnp.sqrt(m.kt / (m.ms + m.mu))
        c, s = jnp.cos(om * Ts), jnp.sin(om * Ts)
        return {"R": jnp.stack([jnp.stack([c, s / om]), jnp.stack([-om * s, c])]), "bounce": jnp.zeros(2)}

    def output_reference(self, state, rd, x):
        if not self.two_dof:
            return rd, {}
        r_h, bounce = self.two_dof_reference(state, rd, x)
        return r_h, {"bounce": bounce}

    def two_dof_reference(self, state, rd, x):
        """The two-degree-of-freedom law's reference for `h` and its 4 derivatives, from the
        prefilter's `rd` and the bounce model (module docstring), and the model's next state
        `[z*, v*]`."""
        m = self.model
        M = m.ms + m.mu
        k, q = m.kt / M, m.ms / M
        zs, vs = state["bounce"][0], state["bounce"][1]
        c, cr = self.sky, self.sky_ref
        y_star = rd[0] + cr * vs
        y_hat = travel(x) - c * ((m.ms * x[2] + m.mu * x[3]) / M - vs)
        kappa = jnp.tanh((rd[1] / self.aw_rate) ** 2)
        y_in = y_star + kappa * (y_hat - y_star)
        # v*' .. v*'''', with the derivatives of y_in taken as those of y*
        a1 = -k * (zs + q * y_in)
        a2 = -k * (vs + q * (rd[1] + cr * a1))
        a3 = -k * (a1 + q * (rd[2] + cr * a2))
        a4 = -k * (a2 + q * (rd[3] + cr * a3))
        r_h = rd + (cr - c) * jnp.stack([vs, a1, a2, a3, a4])
        e = state["R"] @ jnp.stack([zs + q * y_in, vs])
        return r_h, jnp.stack([e[0] - q * y_in, e[1]])


class SkyFBLConfig(AbstractFBLConfig):
    """Config kind `fbl_sky`: the keys of `fbl` plus `sky` (s)."""

    sky: float = SkyFBL.sky

    def build(self, ctx: BuildContext) -> SkyFBL:
        return SkyFBL(**self._fields(ctx), sky=self.sky)


class TwoDOFFBLConfig(SkyFBLConfig):
    """Config kind `fbl_2dof`: the keys of `fbl_sky` plus `sky_ref` (s) and `aw_rate` (m/s), the
    two-degree-of-freedom law of the module docstring."""

    sky_ref: float = SkyFBL.sky_ref
    aw_rate: float = SkyFBL.aw_rate

    def build(self, ctx: BuildContext) -> SkyFBL:
        f = dict(self._fields(ctx), sky=self.sky, sky_ref=self.sky_ref, aw_rate=self.aw_rate)
        return SkyFBL(**f, two_dof=True)
