"""NN feedback linearisation of the continuous plant (Yesildirek & Lewis 1995; issue 12).

The exact FBL law of eqs (38), (41) (`avss_jax.controllers.fbl.FBL`) with the two model terms
replaced by the networks of `avss_jax.nn_lie`:

    u = (nu - F~(x)) / G~(x),   nu = r'''' - a3 e''' - a2 e'' - a1 e' - a0 e,   e^(i) = y^(i) - r^(i),

with `F~ ~ Lf^4 h`, `G~ ~ Lg Lf^3 h`. The output derivatives `y, y', y'', y'''` are taken as
measured, as Yesildirek & Lewis assume (their state is the output and its derivatives); here
they are `Lf^i h(x)`, i = 0..3, of the smoothed design model, i.e. what an exact differentiator
of the travel would give. The guards are the exact FBL's (MODEL-NOTES 5): the 4th-order
reference prefilter, a floor on `|G~|` at `g_floor` times `|G~(0)|` and the saturation at
`u_max`, both counted (`n_g_floor`, `n_saturated`).
"""

from __future__ import annotations

import json
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..nn_lie import LieNetworks
from ..params import PlantParams, _f, check_nonnegative
from ..reference import Prefilter, char_poly
from ._base import AbstractController
from .fbl import lie_derivatives

CONFIG_SCHEMA = {
    "model_file": ("path", None),  # Lie networks (`avss identify` with identify.kind = "lie")
    "poles": ("poles", [-75.0, -75.0, -75.0, -75.0]),
    "prefilter_pole": (float, 80.0),
    "g_floor": (float, 0.3),
    "saturate": (bool, True),
    "u_max": (float, None),
}


class NNFBLContinuous(AbstractController):
    """FBL with network Lie derivatives (module docstring). Fields as `FBL`, plus `nets`."""

    nets: LieNetworks
    model: PlantParams
    poles_re: Float[Array, " 4"]
    poles_im: Float[Array, " 4"]
    prefilter: Prefilter = Prefilter(80.0)
    g_floor: Float[Array, ""] = eqx.field(converter=_f, default=0.3)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    saturate: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        check_nonnegative(self, ("g_floor",))

    def init(self, plant, Ts):
        A, B, Ad, Bd = self.prefilter.matrices(Ts)
        z = jnp.zeros(())
        return {
            "z": jnp.zeros(4),
            "Ad": Ad,
            "Bd": Bd,
            "A": A,
            "B": B,
            "g0": self.nets.lglf3h(jnp.zeros(6)),
            "n_floor": z,
            "n_sat": z,
        }

    def step(self, state, t, measurement, reference):
        rd = self.prefilter.derivatives(state["z"], reference, state["A"], state["B"])
        z_next = state["Ad"] @ state["z"] + state["Bd"] * reference
        x = measurement.x
        L, _ = lie_derivatives(x, self.model)  # the measured y, y', y'', y''' (L[4] unused)
        F = self.nets.lf4h(x)
        g = self.nets.lglf3h(x)
        a = char_poly(self.poles_re + 1j * self.poles_im)
        e = L[:4] - rd[:4]
        nu = rd[4] - a[0] * e[3] - a[1] * e[2] - a[2] * e[1] - a[3] * e[0]
        floor = self.g_floor * jnp.abs(state["g0"])
        floored = jnp.abs(g) < floor
        sign = jnp.where(g >= 0, 1.0, -1.0)
        g_used = jnp.where(floored, sign * floor, g)
        safe = jnp.where(g_used == 0, 1.0, g_used)
        u_raw = jnp.where(g_used == 0, jnp.nan, (nu - F) / safe)
        if self.saturate:
            sat = jnp.abs(u_raw) > self.u_max
            u = jnp.clip(u_raw, -self.u_max, self.u_max)
        else:
            sat, u = jnp.array(False), u_raw
        new = dict(state, z=z_next, n_floor=state["n_floor"] + floored, n_sat=state["n_sat"] + sat)
        return u, new

    def counters(self, state):
        return {"n_g_floor": state["n_floor"], "n_saturated": state["n_sat"]}


# -- config plugin (avss_jax.config._register_plugin_controllers) --------------------------------

_CACHE: dict = {}


def load(key: str, path: str) -> LieNetworks:
    """The networks at `path`, cached by path and modification times; `ConfigError` naming `key`."""
    from ..config import ConfigError
    from ..model_io_lie import ModelFileError, load_lie, model_paths

    eqx_path, json_path = model_paths(path)
    try:
        stamp = (str(Path(path).resolve()), eqx_path.stat().st_mtime_ns, json_path.stat().st_mtime_ns)
    except OSError:
        stamp = None
    if stamp is not None and stamp in _CACHE:
        return _CACHE[stamp]
    try:
        nets = load_lie(path)
    except ModelFileError as e:
        raise ConfigError(f"{key}: {e}") from None
    if stamp is not None:
        _CACHE[stamp] = nets
    return nets


def check(key: str, c: dict) -> None:
    """Validate an `nnfbl_continuous` entry (`key` is `controllers.NAME`); raises `ConfigError`."""
    from ..config import ConfigError, _check_poles

    if c.get("model_file") is None:
        raise ConfigError(
            f"{key}.model_file: required (Lie networks written by `avss identify`, kind = 'lie')"
        )
    _check_poles(f"{key}.poles", c["poles"])
    if c["prefilter_pole"] <= 0:
        raise ConfigError(f"{key}.prefilter_pole: must be > 0, got {c['prefilter_pole']}")
    if c["g_floor"] < 0:
        raise ConfigError(f"{key}.g_floor: must be >= 0, got {c['g_floor']}")
    load(f"{key}.model_file", c["model_file"])


def from_config(c: dict, model, u_max: float, Ts: float) -> NNFBLContinuous:
    """Build the controller; `model` (the smoothed design model) gives the measured `y^(i)`."""
    from .fbl import poles_to_arrays

    nets = load(f"controllers.{c['name']}.model_file", c["model_file"])
    re, im = poles_to_arrays(c["poles"])
    return NNFBLContinuous(
        nets=nets,
        model=model,
        poles_re=re,
        poles_im=im,
        prefilter=Prefilter(c["prefilter_pole"]),
        g_floor=c["g_floor"],
        u_max=u_max,
        saturate=c["saturate"],
    )


def sidecar_config(path: str) -> dict:
    """The sidecar's `config` (training settings and fits), for reports."""
    from ..model_io_lie import model_paths

    return json.loads(model_paths(path)[1].read_text()).get("config", {})
