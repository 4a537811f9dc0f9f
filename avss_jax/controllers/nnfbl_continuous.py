"""NN feedback linearisation of the continuous plant (Yesildirek & Lewis 1995).

The exact FBL law of eqs (38), (41) (`avss_jax.controllers.fbl.FBL`) with the two model terms
replaced by the networks of `avss_jax.nn.nn_lie`:

    u = (nu - F~(x)) / G~(x),   nu = r'''' - a3 e''' - a2 e'' - a1 e' - a0 e,   e^(i) = y^(i) - r^(i),

with `F~ ~ Lf^4 h`, `G~ ~ Lg Lf^3 h`. The output derivatives `y, y', y'', y'''` are taken as
measured, as Yesildirek & Lewis assume (their state is the output and its derivatives); here
they are `Lf^i h(x)`, i = 0..3, of the smoothed design model, i.e. what an exact differentiator
of the travel would give. The guards are the exact FBL's (`docs/model.md#fbl-guards`): the
4th-order reference prefilter, a floor on `|G~|` at `g_floor` times `|G~(0)|` and the saturation
at `u_max`, both counted (`n_g_floor`, `n_saturated`).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx

from ..model.reference import Prefilter
from ..model.schema import ConfigPath, Poles
from ..nn.nn_lie import LieNetworks
from ._base import AbstractControllerConfig, BuildContext
from .fbl import AbstractFBL, check_law_keys, law_fields, lie_derivatives
from .nnfbl import required_file

PREFILTER_POLE = 80.0  # rad/s, the default reference prefilter of `NNFBLContinuous`


class NNFBLContinuous(AbstractFBL):
    """FBL with network Lie derivatives (module docstring): the law of `fbl.AbstractFBL` with
    `Lf^4 h` and `Lg Lf^3 h` from `nets`. Fields as `FBL`, less `feedforward_w` and `soft`, plus
    `nets` (keyword only)."""

    prefilter: Prefilter = eqx.field(default_factory=lambda: Prefilter(PREFILTER_POLE))  # no array at import
    nets: LieNetworks = eqx.field(kw_only=True)

    def lie(self, x, w):
        L, _ = lie_derivatives(x, self.model)  # the measured y, y', y'', y''' (L[4] unused)
        return L[:4], self.nets.lf4h(x), self.nets.lglf3h(x)


class NNFBLContinuousConfig(AbstractControllerConfig):
    """Config kind `nnfbl_continuous`: Lie networks (`avss identify` with identify.kind =
    "lie"), and the keys of the exact FBL (`fbl.AbstractFBLConfig`, without feed-forward)."""

    # where a swept key lands in the built controller (`avss_jax.config.sweep_targets`)
    SWEEP_PATHS: ClassVar[dict[str, str]] = {"prefilter_pole": "prefilter.pole"}

    model_file: ConfigPath | None = None
    poles: Poles = (-75.0, -75.0, -75.0, -75.0)
    prefilter_pole: float = PREFILTER_POLE
    g_floor: float = NNFBLContinuous.g_floor
    saturate: bool = NNFBLContinuous.saturate
    u_max: float | None = None

    def __check_init__(self):
        required_file(self.model_file, "Lie networks written by `avss identify`, kind = 'lie'")
        check_law_keys(self)

    def build(self, ctx: BuildContext) -> NNFBLContinuous:
        """The controller; `ctx.model` (the smoothed design model) gives the measured `y^(i)`."""
        nets, _ = ctx.load("lie", "model_file", self.model_file)
        return NNFBLContinuous(nets=nets, **law_fields(self, ctx))
