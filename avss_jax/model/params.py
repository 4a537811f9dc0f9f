"""Plant parameters of the servo-hydraulic quarter car (Table 1 of Pedro & Dahunsi 2011).

Every numeric field is a JAX array, so a sweep over any of them is traced, not recompiled
(a Python float on an `eqx.Module` would be a compile-time constant).

Beyond Table 1 there are explicit fields for what the paper leaves implicit (docs/model.md#valve-range,
docs/model.md#smoothing):

- `Kv` — valve gain in eq (4): `dx6/dt = (sat(Kv u) - x6) / tau`. The paper has none, so the
  default is `Kv = 1` and `u` is the spool-position command in metres.
- `u_max` — the input limit, `|u| <= u_max`, and the normaliser of `u` in J (eq (17)). Default
  `1e-3` (1 mm of spool), the paper's "10 V" full scale: `u = 1e-3` already drives the pressure
  to the supply limit, so a larger opening buys no force, only flow; above it the exact FBL is
  driven past the supply pressure by the bump and loses the travel limit more often, and the PID
  limit-cycles at the rail (docs/model.md#valve-range).
- `x6_max` — the valve (spool travel) limit: the spool command `Kv u` is clipped to `±x6_max`
  before the first-order valve lag, so `|x6| <= x6_max` for all time. Default `1e-3` m.
- `eps_v`, `eps_x6`, `eps_p` — smoothing scales for the non-smooth terms (docs/model.md#smoothing). Zero
  means the exact terms as printed; see `avss_jax.model.plant` for the smooth forms. Defaults are zero
  (exact); `PlantParams.smoothed()` gives the documented smooth defaults used for Lie derivatives
  and gradients.
- `bypass` — the passive baseline: 0 (default) puts the actuator in the load path, as
  in eqs (1)-(4); 1 opens a bypass between the two chambers, so no pressure difference builds
  (`dx5/dt` of eq (3) is multiplied by `1 - bypass`, and `x5` stays at its initial value, 0) and
  the strut carries only the Table 1 spring and damper of eqs (1)-(2). That is the suspension the
  car would have without the active hydraulics. Traced, in [0, 1]; `avss_jax.controllers.Passive`
  runs the plant with it open.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

TYRES = ("linear", "unilateral")  # `PlantParams.tyre` (`plant.tyre_force`)
# The most samples of one simulated trajectory (`avss_jax.sim.simulate.Simulator`).
MAX_SAMPLES = 1_000_000  # sim.t_final / sim.Ts (and identify.n_samples x identify.hold)

# Smoothing scales used by `PlantParams.smoothed()` (docs/model.md#smoothing). Chosen small against the
# signals they smooth: 1 mm/s of strut velocity (the bump drives ~0.5 m/s), 1 micrometre of spool
# (the valve range is 5 mm), 1 kPa of valve pressure drop (Ps is 10.3 MPa).
SMOOTH_EPS_V = 1e-3
SMOOTH_EPS_X6 = 1e-6
SMOOTH_EPS_P = 1e3


def _f(x) -> Array:
    return jnp.asarray(x, dtype=float)


class PlantParams(eqx.Module):
    """Parameters of eqs (1)-(16), Table 1 defaults.

    Field names follow Table 1: `ms, mu, ks_lin, ks_nl, kt, bs_lin, bs_nl, bs_sym, alpha, beta,
    gamma, A, Ps, tau`, plus `Kv, u_max, x6_max, eps_v, eps_x6, eps_p` (module docstring), `bypass`
    (`controllers.passive`) and `tyre` (static): `"linear"`, the paper's tyre spring, or
    `"unilateral"`, a tyre that leaves the road instead of pulling the wheel down
    (`plant.tyre_force`, docs/model.md#tyre).

    The sign convention is the consistent one (docs/model.md#actuator-sign; Fialho & Balas 2002): the body
    gets `+A x5`, the wheel `-A x5`. Under it a positive `u` makes the travel `y = x2 - x1`
    negative (the strut extends).
    """

    ms: Float[Array, ""] = eqx.field(converter=_f, default=290.0)
    mu: Float[Array, ""] = eqx.field(converter=_f, default=40.0)
    ks_lin: Float[Array, ""] = eqx.field(converter=_f, default=2.35e4)
    ks_nl: Float[Array, ""] = eqx.field(converter=_f, default=2.35e6)
    kt: Float[Array, ""] = eqx.field(converter=_f, default=1.9e5)
    bs_lin: Float[Array, ""] = eqx.field(converter=_f, default=700.0)
    bs_nl: Float[Array, ""] = eqx.field(converter=_f, default=400.0)
    bs_sym: Float[Array, ""] = eqx.field(converter=_f, default=400.0)
    alpha: Float[Array, ""] = eqx.field(converter=_f, default=4.515e13)
    beta: Float[Array, ""] = eqx.field(converter=_f, default=1.0)
    gamma: Float[Array, ""] = eqx.field(converter=_f, default=1.545e9)
    A: Float[Array, ""] = eqx.field(converter=_f, default=3.35e-4)
    Ps: Float[Array, ""] = eqx.field(converter=_f, default=10_342_500.0)
    tau: Float[Array, ""] = eqx.field(converter=_f, default=3.33e-2)
    Kv: Float[Array, ""] = eqx.field(converter=_f, default=1.0)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    x6_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    eps_v: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    eps_x6: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    eps_p: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    bypass: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    tyre: str = eqx.field(static=True, default="linear")

    def __check_init__(self):
        check_positive(self, POSITIVE_FIELDS)
        check_nonnegative(self, NONNEGATIVE_FIELDS)
        _check(self, ("bypass",), lambda v: v <= 1, "must be in [0, 1]")
        if self.tyre not in TYRES:
            raise ParameterError("tyre", f"must be one of {', '.join(TYRES)}, got {self.tyre!r}")

    def smoothed(
        self,
        eps_v: float = SMOOTH_EPS_V,
        eps_x6: float = SMOOTH_EPS_X6,
        eps_p: float = SMOOTH_EPS_P,
    ) -> PlantParams:
        """The same plant with the smooth terms of docs/model.md#smoothing (defaults in this module)."""
        return dataclasses.replace(self, eps_v=eps_v, eps_x6=eps_x6, eps_p=eps_p)


POSITIVE_FIELDS = ("ms", "mu", "kt", "alpha", "gamma", "A", "Ps", "tau", "Kv", "u_max", "x6_max")
NONNEGATIVE_FIELDS = (
    "ks_lin",
    "ks_nl",
    "bs_lin",
    "bs_nl",
    "bs_sym",
    "beta",
    "eps_v",
    "eps_x6",
    "eps_p",
    "bypass",
)


class ParameterError(ValueError):
    """A non-physical parameter value; `field` names the offending field."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field

    @property
    def detail(self) -> str:
        """The message without its leading `Class.field` (the config layer puts the key there)."""
        head, _, rest = str(self).partition(" ")
        return rest if head.endswith(f".{self.field}") else str(self)


def check_positive(module: eqx.Module, names) -> None:
    """Raise `ValueError` naming the field if a concrete field is not finite and > 0.

    Traced values (inside jit/vmap) are skipped: validation happens where values are concrete.
    """
    _check(module, names, lambda v: v > 0, "must be finite and > 0")


def check_nonnegative(module: eqx.Module, names) -> None:
    """Raise `ValueError` naming the field if a concrete field is not finite and >= 0."""
    _check(module, names, lambda v: v >= 0, "must be finite and >= 0")


def _check(module, names, ok, what):
    for name in names:
        value = getattr(module, name)
        try:
            arr = np.asarray(value)
        except Exception:  # a tracer: checked when concrete
            continue
        if arr.dtype == object:
            continue
        if not (np.all(np.isfinite(arr)) and np.all(ok(arr))):
            raise ParameterError(name, f"{type(module).__name__}.{name} {what}, got {arr.tolist()}")
