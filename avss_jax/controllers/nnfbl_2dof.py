"""The two-degree-of-freedom FBL with network Lie derivatives: NN feedback linearisation of a
loop that settles.

The law of `fbl_sky.SkyFBL` with `two_dof` (config kind `fbl_2dof`): the output `h = y - sky
(v_cm - v*)` tracks `y* = r_f + sky_ref v*`, so the road-induced whole-car bounce, the zero
dynamics of the travel, is damped (docs/controllers.md#fbl_2dof). Here the model terms of the
input channel come from the Lie networks of `avss_jax.nn.nn_lie` (Yesildirek & Lewis 1995, as
`nnfbl_continuous`):

- `"g"` in `networks`: `Lg Lf^3 h = G~(x)`. The momentum `ms x3 + mu x4` carries no input up to
  its 4th derivative, so the damped output has the travel's `Lg Lf^3 h` (eq (23)), which the
  network was trained on: the valve and pressure dependence that makes the law singular at the
  supply pressure.
- `"f"` in `networks`: `Lf^4 h = F~(x) - sky/(ms + mu) Lf^4 p`, the travel's `Lf^4 y` (eq (23))
  from the network and the momentum's `Lf^4 p = -kt d(x4')/dt` as measured (below).

A term not in `networks` is the design model's. The output derivatives `h, h', h'', h'''` are
taken as measured (the assumption of Yesildirek & Lewis, and of `nnfbl_continuous`): `Lf^i h`
of the smoothed design model. The networks' weights can be trained through the closed loop
(`avss tune` with `tune.train`, `avss_jax.studies.tune_objective.Problem`).
"""

from __future__ import annotations

import equinox as eqx

from ..model.params import ParameterError
from ..model.schema import ConfigPath
from ..nn.nn_lie import LieNetworks
from ._base import BuildContext
from .fbl import lie_terms
from .fbl_sky import SkyFBL, TwoDOFFBLConfig, sky_lie_derivatives
from .nnfbl import required_file

NETWORKS = ("f", "g")


class NNTwoDOF(SkyFBL):
    """`SkyFBL` with `two_dof` and the Lie networks `nets` in the terms named by `networks`
    (module docstring). Fields as `SkyFBL`, plus `nets` and `networks` (keyword only)."""

    nets: LieNetworks = eqx.field(kw_only=True)
    networks: tuple[str, ...] = eqx.field(static=True, kw_only=True, default=NETWORKS)
    two_dof: bool = eqx.field(static=True, default=True)

    def lie(self, x, w):
        L, g = sky_lie_derivatives(x, self.model, self.sky, w)
        Lf4h = L[4]
        if "f" in self.networks:  # swap the design model's Lf^4 y for the network's
            Lf4h = Lf4h - lie_terms(x, self.model, w)["L"][4] + self.nets.lf4h(x)
        if "g" in self.networks:
            g = self.nets.lglf3h(x)
        return L[:4], Lf4h, g


class NNTwoDOFConfig(TwoDOFFBLConfig):
    """Config kind `nnfbl_2dof`: the keys of `fbl_2dof` plus `model_file` (Lie networks written
    by `avss identify` with identify.kind = "lie", or by `avss tune` with `tune.train`) and
    `networks` (the terms the networks give: a non-empty subset of `["f", "g"]`)."""

    model_file: ConfigPath | None = None
    networks: tuple[str, ...] = NETWORKS

    def __check_init__(self):
        required_file(self.model_file, "Lie networks written by `avss identify`, kind = 'lie'")
        if not self.networks or any(n not in NETWORKS for n in self.networks):
            raise ParameterError(
                "networks", f"must be a non-empty subset of {list(NETWORKS)}, got {list(self.networks)}"
            )
        if len(set(self.networks)) != len(self.networks):
            raise ParameterError("networks", f"repeats a term: {list(self.networks)}")

    def build(self, ctx: BuildContext) -> NNTwoDOF:
        nets, _ = ctx.load("lie", "model_file", self.model_file)
        f = dict(self._fields(ctx), sky=self.sky, sky_ref=self.sky_ref, aw_rate=self.aw_rate)
        return NNTwoDOF(**f, nets=nets, networks=tuple(sorted(self.networks)))
