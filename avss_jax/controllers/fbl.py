"""Exact input-output feedback linearisation with pole placement, eqs (19)-(42)."""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model import poles as _poles
from ..model.params import ParameterError, PlantParams, _f, check_nonnegative, check_positive
from ..model.plant import (
    _drift_terms,
    drift,
    input_vector,
    signed_sqrt,
    smooth_sign,
    smooth_sign_derivative,
    smooth_terms_derivatives,
    travel,
)
from ..model.reference import Prefilter, char_poly
from ..model.schema import Poles
from ._base import AbstractController, AbstractControllerConfig, BuildContext

# eq (39): the paper's poles, exactly as printed.
PAPER_POLES = ((-0.7, 2.43e-7), (-0.7, -2.43e-7), (-0.75, 2.67e-7), (-0.75, -2.67e-7))


def lie_terms(x: Float[Array, " 6"], model: PlantParams, w: Float[Array, ""] | float = 0.0) -> dict:
    """The Lie derivatives of eqs (20)-(23) in closed form, and the intermediate terms that the
    sky-hook output (`fbl_sky`) reuses.

    With `d = x2 - x1`, `v = x4 - x3`, `F = spring(d) + damper(v) + A x5` (the force on the
    body, `plant._forces`), `f3 = F / ms`, `f4 = (-F - kt x2) / mu + kt w / mu` (eq (10), the road
    fed forward when `w` is measured, else 0) and `f5`, `f6` of eqs (3)-(4), all from `plant._drift_terms`:

    - `h = d`, `Lf h = v`, `Lf^2 h = f4 - f3`;
    - `dF/dt = F_d v + F_v Lf^2 h + A f5` along `f`, and `Lf^3 h = (-dF/dt - kt x4) / mu -
      (dF/dt) / ms`;
    - `d^2F/dt^2 = F_dd v^2 + F_d Lf^2 h + F_vv (Lf^2 h)^2 + F_v Lf^3 h + A df5/dt` with `df5/dt =
      grad f5 . f`, and `Lf^4 h = (-d^2F/dt^2 - kt f4) / mu - (d^2F/dt^2) / ms`;
    - `Lg Lf^3 h = -(1/mu + 1/ms) A (d f5 / d x6) Kv / tau`, `g = [0, 0, 0, 0, 0, Kv / tau]` (eq (9)).

    `F_d, F_dd, F_v, F_vv` and the derivatives of `Phi` come from
    `plant.smooth_terms_derivatives` and `plant.smooth_sign_derivative`: for a smoothed model
    (`PlantParams.smoothed()`, eps > 0) they are exact; for eps = 0 they are those of the exact
    terms away from their kinks and 0 at them, as the `jvp` of the plant's double `where`. The same values as
    nested `jax.jvp` of `plant.drift` to rounding (`tests/test_controllers.py`), at ~1/4 of the
    operations, which makes an FBL trajectory faster to compile and run.

    **Returns:** a dict with `L` (shape (5,): `[h, Lf h, ..., Lf^4 h]`), `LgLf3h`, and `f4`,
    `dF` (`dF/dt`) for `fbl_sky.sky_lie_derivatives`.
    """
    m = model
    x1, x2, x3, x4, x5, x6 = (x[i] for i in range(6))
    d = x2 - x1
    v = x4 - x3
    _, _, f3, f4, f5, f6 = _drift_terms(x, m)  # f of eqs (8), (11)-(16)
    f4 = f4 + m.kt * w / m.mu
    abs_1, abs_2, sqrt_1, sqrt_2 = smooth_terms_derivatives(v, m.eps_v)
    F_d = m.ks_lin + 3.0 * m.ks_nl * (d * d)
    F_dd = 6.0 * m.ks_nl * d
    F_v = m.bs_lin - m.bs_sym * abs_1 + m.bs_nl * sqrt_1
    F_vv = -m.bs_sym * abs_2 + m.bs_nl * sqrt_2
    # Phi = signed_sqrt(z, eps_p), z = Ps - sgn(x6) x5 (plant._drift_terms), and its partials
    sg = smooth_sign(x6, m.eps_x6)
    z = m.Ps - sg * x5
    phi = signed_sqrt(z, m.eps_p)
    phi_z = smooth_terms_derivatives(z, m.eps_p)[2]
    phi_5 = -sg * phi_z
    phi_6 = -smooth_sign_derivative(x6, m.eps_x6) * x5 * phi_z
    open_ = 1.0 - m.bypass
    f5_6 = open_ * m.gamma * (phi + x6 * phi_6)  # d f5 / d x6
    df5 = open_ * (m.gamma * x6 * phi_5 * f5 - m.beta * f5 - m.alpha * m.A * (f3 - f4)) + f5_6 * f6
    L2 = f4 - f3
    dF = F_d * v + F_v * L2 + m.A * f5
    L3 = (-dF - m.kt * x4) / m.mu - dF / m.ms
    ddF = F_dd * (v * v) + F_d * L2 + F_vv * (L2 * L2) + F_v * L3 + m.A * df5
    L4 = (-ddF - m.kt * f4) / m.mu - ddF / m.ms
    dL3_6 = -(m.A * f5_6) / m.mu - (m.A * f5_6) / m.ms
    return {"L": jnp.stack([d, v, L2, L3, L4]), "LgLf3h": dL3_6 * (m.Kv / m.tau), "f4": f4, "dF": dF}


def lie_derivatives(x: Float[Array, " 6"], model: PlantParams, w: Float[Array, ""] | float = 0.0):
    """`[h, Lf h, Lf^2 h, Lf^3 h, Lf^4 h]` and `Lg Lf^3 h` at `x`, eqs (20)-(23), in closed form
    (`lie_terms`).

    `f` is the drift of `model` (use a smoothed model: the exact `sqrt|v|` damper term has an
    infinite derivative at zero velocity), plus the road term `kt w / mu` when a measured `w` is
    fed forward (eq (10)). `g = [0, 0, 0, 0, 0, Kv / tau]`, eq (9).

    **Arguments:**

    - `x`: the state, shape (6,).
    - `model`: the design model (`PlantParams`, usually `.smoothed()`).
    - `w`: the road height fed forward (0: none).

    **Returns:** `(L, LgLf3h)` with `L` of shape (5,).
    """
    t = lie_terms(x, model, w)
    return t["L"], t["LgLf3h"]


def relative_degree(x: Float[Array, " 6"], model: PlantParams, tol: float = 1e-12) -> int:
    """The smallest `r` with `Lg Lf^(r-1) h != 0` at `x` (relative to the size of `Lg Lf^3 h`)."""
    g = input_vector(model)

    def f(z):
        return drift(z, model)

    fn = travel
    vals = []
    for _ in range(6):
        vals.append(float(jax.jvp(fn, (x,), (g,))[1]))
        fn = (lambda prev: lambda z: jax.jvp(prev, (z,), (f(z),))[1])(fn)
    scale = max(abs(v) for v in vals)
    for r, v in enumerate(vals, start=1):
        if abs(v) > tol * scale:
            return r
    return 0


def linearising_input(L, Lf4h, g, rd, coeffs, g0, g_floor, u_max, saturate: bool, soft: bool = False):
    """The FBL law, eq (38) with the tracking law (41), and the guards against the singular
    `Lg Lf^3 h` near the supply pressure, shared by every FBL kind:
    `u = (nu - Lf^4 h) / (Lg Lf^3 h)`, `nu = r^(4) - sum_i a_i e^(i)`.

    **Arguments:** `L` = `[h, Lf h, Lf^2 h, Lf^3 h]` (computed or measured), `Lf4h`, `g` =
    `Lg Lf^3 h`, `rd` = the prefiltered reference and its 4 derivatives, `coeffs` = `[a3, a2,
    a1, a0]` (eq (37)), `g0` = `g` at the origin (the floor's scale), and the guard settings of
    `FBL` (`soft`: the smooth guards for tuning).

    **Returns:** `(u, floored, saturated)`, the last two booleans for the counters.
    """
    a = coeffs
    e = L - rd[:4]
    nu = rd[4] - a[0] * e[3] - a[1] * e[2] - a[2] * e[1] - a[3] * e[0]
    floor = g_floor * jnp.abs(g0)
    floored = jnp.abs(g) < floor
    sign = jnp.where(g >= 0, 1.0, -1.0)
    if soft:
        g_used = sign * jnp.sqrt(g * g + floor * floor)
    else:
        g_used = jnp.where(floored, sign * floor, g)
    safe = jnp.where(g_used == 0, 1.0, g_used)
    u_raw = jnp.where(g_used == 0, jnp.nan, (nu - Lf4h) / safe)
    if saturate and soft:
        sat = jnp.abs(u_raw) > u_max
        u = u_max * jnp.tanh(u_raw / u_max)
    elif saturate:
        sat = jnp.abs(u_raw) > u_max
        u = jnp.clip(u_raw, -u_max, u_max)
    else:
        sat, u = jnp.array(False), u_raw
    return u, floored, sat


class AbstractFBL(AbstractController):
    """The exact FBL law, eq (38) with the tracking law (41), of an output `h` of relative degree
    4: the one law of every FBL kind (`FBL`, `fbl_sky.SkyFBL`,
    `nnfbl_continuous.NNFBLContinuous`), which differ only in the output, i.e. in `lie`.

    `u = (nu - Lf^4 h) / (Lg Lf^3 h)`, `nu = r'''' - a3 e''' - a2 e'' - a1 e' - a0 e`, where
    `e^(i) = Lf^i h - r^(i)` (eq (40)), `s^4 + a3 s^3 + a2 s^2 + a1 s + a0 = prod (s - p_i)` over
    the configured `poles` (eqs (37), (42)), and `r^(i)` come from the reference `prefilter`
    (`output_reference` may change them).

    Guards: `Lg Lf^3 h` goes to 0 as `|x5| -> Ps`, the actuator's force limit, where the exact
    inverse demands more force than the actuator has and diverges at the eq (5) bump.
    - `g_floor` (>= 0): `|Lg Lf^3 h|` is floored at `g_floor` times its value at the origin
      (0 disables the floor);
    - `saturate`: clip `u` to `±u_max`.
    Samples where each acted are counted. With both off, a non-finite or exactly singular `u` is
    returned as NaN, which the simulator reports as `controller_failure`.

    `feedforward_w`: feed the road height forward (it is not measurable on a car; off by default).

    `soft`: smooth guards for gradient-based tuning (a hard clip has zero gradient where it acts):
    `u = u_max tanh(u_raw / u_max)` and `|g| -> sqrt(g^2 + floor^2)`. Counts still use the hard
    thresholds. Every tuned result is re-checked with `soft = False`.

    A subclass implements `lie`, and declares `feedforward_w` and `soft` as fields where they
    apply.
    """

    model: PlantParams
    poles_re: Float[Array, " 4"]
    poles_im: Float[Array, " 4"]
    prefilter: Prefilter = eqx.field(default_factory=Prefilter)  # built per instance: no array at import
    g_floor: Float[Array, ""] = eqx.field(converter=_f, default=0.3)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    saturate: bool = eqx.field(static=True, default=True)
    # off unless a subclass makes them fields (`FBL`, `SkyFBL`)
    feedforward_w: ClassVar[bool] = False
    soft: ClassVar[bool] = False

    # the prefilter's matrices and `g0` pass through `step` unchanged
    CONSTANT_STATE: ClassVar[tuple[str, ...]] = ("Ad", "Bd", "A", "B", "g0")

    def __check_init__(self):
        check_nonnegative(self, ("g_floor",))
        check_positive(self, ("u_max",))

    @abc.abstractmethod
    def lie(self, x: Float[Array, " 6"], w) -> tuple[Float[Array, " 4"], Float[Array, ""], Float[Array, ""]]:
        """The output at the state `x`: `([h, Lf h, Lf^2 h, Lf^3 h], Lf^4 h, Lg Lf^3 h)`, with the
        road height `w` fed forward (0 unless `feedforward_w`)."""

    def extra_state(self, Ts) -> dict:
        """The output's own state, beyond the law's (none)."""
        return {}

    def output_reference(self, state, rd, x) -> tuple[Float[Array, " 5"], dict]:
        """The reference for `h` and its 4 derivatives, from the prefilter's `rd` (`rd` itself),
        and the next values of the `extra_state` keys (none)."""
        return rd, {}

    @property
    def coeffs(self) -> Float[Array, " 4"]:
        """`[a3, a2, a1, a0]` of the characteristic polynomial (eq (37))."""
        return char_poly(self.poles_re + 1j * self.poles_im)

    def init(self, plant, Ts):
        A, B, Ad, Bd = self.prefilter.matrices(Ts)
        g0 = self.lie(jnp.zeros(6), 0.0)[2]
        z = jnp.zeros(())
        return {
            "z": jnp.zeros(4),
            "Ad": Ad,
            "Bd": Bd,
            "A": A,
            "B": B,
            "g0": g0,
            "n_floor": z,
            "n_sat": z,
            **self.extra_state(Ts),
        }

    def step(self, state, t, measurement, reference):
        rd = self.prefilter.derivatives(state["z"], reference, state["A"], state["B"])
        z_next = state["Ad"] @ state["z"] + state["Bd"] * reference
        w = measurement.w if self.feedforward_w else 0.0
        L, Lf4h, g = self.lie(measurement.x, w)
        rd, extra = self.output_reference(state, rd, measurement.x)
        u, floored, sat = linearising_input(
            L, Lf4h, g, rd, self.coeffs, state["g0"], self.g_floor, self.u_max, self.saturate, self.soft
        )
        new = dict(state, z=z_next, n_floor=state["n_floor"] + floored, n_sat=state["n_sat"] + sat, **extra)
        return u, new

    def counters(self, state):
        return {"n_g_floor": state["n_floor"], "n_saturated": state["n_sat"]}


class FBL(AbstractFBL):
    """Exact input-output feedback linearisation of the travel `h = y` (config kind `fbl`): the
    law of `AbstractFBL` with the Lie derivatives of the (smoothed) design `model`, in closed
    form (`lie_terms`)."""

    feedforward_w: bool = eqx.field(static=True, default=False)
    soft: bool = eqx.field(static=True, default=False)

    def lie(self, x, w):
        L, g = lie_derivatives(x, self.model, w)
        return L[:4], L[4], g


def check_law_keys(cfg) -> None:
    """Validate the config keys of the FBL law that every FBL kind has (`AbstractFBLConfig`,
    `nnfbl_continuous.NNFBLContinuousConfig`): four `poles` and a positive `prefilter_pole`."""
    _poles.check(cfg.poles, 4)
    if not cfg.prefilter_pole > 0:
        raise ParameterError("prefilter_pole", f"must be > 0, got {cfg.prefilter_pole}")


def law_fields(cfg, ctx: BuildContext) -> dict:
    """The `AbstractFBL` fields from those keys (`poles`, `prefilter_pole`, `g_floor`, `u_max`,
    `saturate`) and the scenario (`ctx.model`, `ctx.u_max` where `u_max` is not given)."""
    re, im = _poles.to_arrays(cfg.poles)
    return dict(
        model=ctx.model,
        poles_re=re,
        poles_im=im,
        prefilter=Prefilter(cfg.prefilter_pole),
        g_floor=cfg.g_floor,
        u_max=ctx.u_max if cfg.u_max is None else cfg.u_max,
        saturate=cfg.saturate,
    )


class AbstractFBLConfig(AbstractControllerConfig):
    """The `[[controllers]]` keys shared by the exact FBL kinds (`fbl`, `fbl_sky`): the four
    `poles` of eq (42) (numbers or `[re, im]` pairs), the reference `prefilter_pole` (rad/s),
    the guards against the singular `Lg Lf^3 h` and the road feed-forward; defaults those of
    `FBL`."""

    # where a swept key lands in the built controller (`avss_jax.config.sweep_targets`)
    SWEEP_PATHS: ClassVar[dict[str, str]] = {"prefilter_pole": "prefilter.pole"}

    poles: Poles = PAPER_POLES
    prefilter_pole: float = Prefilter.pole
    g_floor: float = FBL.g_floor
    saturate: bool = FBL.saturate
    u_max: float | None = None
    feedforward_w: bool = FBL.feedforward_w

    def __check_init__(self):
        check_law_keys(self)

    def _fields(self, ctx: BuildContext) -> dict:
        return dict(law_fields(self, ctx), feedforward_w=self.feedforward_w)

    @abc.abstractmethod
    def build(self, ctx: BuildContext): ...


class FBLConfig(AbstractFBLConfig):
    """Config kind `fbl`: the exact FBL of the travel (eqs (38), (41))."""

    def build(self, ctx: BuildContext) -> FBL:
        return FBL(**self._fields(ctx))
