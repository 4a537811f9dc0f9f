"""Neural-network approximations of the Lie derivatives `Lf^4 h(x)` and `Lg Lf^3 h(x)`.

NN feedback linearisation of the continuous plant in the manner of Yesildirek & Lewis (1995,
"Feedback linearization using neural networks", Automatica 31(11)), which the paper cites: for the
relative-degree-4 output `y = h(x)` of eqs (6)-(16),

    y'''' = Lf^4 h(x) + Lg Lf^3 h(x) u,                                      eqs (20)-(23), (38)

and two one-hidden-layer tanh MLPs `F~(x) ~ Lf^4 h(x)`, `G~(x) ~ Lg Lf^3 h(x)` replace the two
model terms in the exact law `u = (nu - Lf^4 h) / Lg Lf^3 h` (eq (38), `avss_jax.controllers.fbl`).
They are trained offline by the project's `marq` Levenberg-Marquardt (`avss_jax.nn.lm`, as the NNIOL
networks of eq (43)) on states visited by simulated closed loops, against the exact (closed-form)
Lie derivatives of the (smoothed) design model (`avss_jax.controllers.fbl.lie_derivatives`); those
training data are made by `avss_jax.studies.lie_data`.

**Scaling.** Each state component is standardised by the training states' mean and std; each
target by its mean and std. `LieNetworks.lf4h` and `LieNetworks.lglf3h` take and return physical
units.

**What the networks can and cannot fit** (docs/identification.md#lie-networks): on the smoothed design
model, the variance of `Lf^4 h` over closed-loop states is dominated by the damper's
`sgn(v) sqrt|v|` term, whose second and third derivatives grow like `|v|^(-3/2)`, `|v|^(-5/2)`
inside the smoothing scale `eps_v = 1 mm/s` of relative velocity, against a velocity spread of
0.6 m/s; the g-term changes with `sgn(x6)` over `eps_x6 = 1 um` of spool. A tanh MLP of a few
dozen units fits neither spike.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ..model import poles
from ..model.params import ParameterError
from ..model.schema import Poles
from .lm import Marq
from .lm_run import RestartsResult, train_restarts

__all__ = ["LieStructure", "LieScaling", "LieNetworks", "fit_lie_networks", "fit_report"]


MAX_ROWS = 200_000  # identify.n_train / n_test


class LieIdentifySettings(eqx.Module):
    """The `[identify]` section with `kind = "lie"` (`avss identify`): closed-loop data
    from the exact FBL with `data_poles` and `data_prefilter` on the bumps `data_V x data_a`
    (every second one held out), `n_train` / `n_test` states drawn, networks of `LieStructure`
    (`hidden_f`, `hidden_g`, `depth_f`, `depth_g`) trained by `max_iter` LM passes, `n_restarts`."""

    kind: str = "lie"
    seed: int = 0
    data_V: tuple[float, ...] = (6.0, 12.0, 18.0, 24.0, 30.0, 36.0)
    data_a: tuple[float, ...] = (0.03, 0.07, 0.11, 0.15)
    data_poles: Poles = (-75.0, -75.0, -75.0, -75.0)
    data_prefilter: float = 80.0
    n_train: int = 8000
    n_test: int = 8000
    hidden_f: int = 24
    hidden_g: int = 12
    depth_f: int = 1
    depth_g: int = 1
    max_iter: int = 200
    n_restarts: int = 1

    def __check_init__(self):
        for k in (
            "n_train",
            "n_test",
            "hidden_f",
            "hidden_g",
            "depth_f",
            "depth_g",
            "max_iter",
            "n_restarts",
        ):
            if getattr(self, k) < 1:
                raise ParameterError(k, f"must be >= 1, got {getattr(self, k)}")
        for k in ("n_train", "n_test"):
            if getattr(self, k) > MAX_ROWS:
                raise ParameterError(k, f"at most {MAX_ROWS}, got {getattr(self, k)}")
        if self.max_iter > 100_000:
            raise ParameterError("max_iter", f"at most 100000, got {self.max_iter}")
        if self.seed < 0:
            raise ParameterError("seed", f"must be >= 0, got {self.seed}")
        if self.data_prefilter <= 0:
            raise ParameterError("data_prefilter", f"must be > 0, got {self.data_prefilter}")
        if any(v <= 0 for v in self.data_V) or any(v < 0 for v in self.data_a):
            raise ParameterError("data_V", "speeds must be > 0 and heights (data_a) >= 0")
        if len(self.data_V) * len(self.data_a) < 2:
            raise ParameterError("data_V", "need at least 2 scenarios (data_V x data_a) to hold some out")
        try:
            poles.check(list(self.data_poles), 4)
        except ParameterError as e:
            raise ParameterError("data_poles", e.detail) from None


class LieStructure(eqx.Module):
    """Hidden widths and depths of the two networks (static ints)."""

    hidden_f: int = eqx.field(static=True, default=24)
    hidden_g: int = eqx.field(static=True, default=12)
    depth_f: int = eqx.field(static=True, default=1)
    depth_g: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        for name in ("hidden_f", "hidden_g", "depth_f", "depth_g"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"LieStructure.{name} must be an int >= 1, got {v!r}")

    def to_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in ("hidden_f", "hidden_g", "depth_f", "depth_g")}


class LieScaling(eqx.Module):
    """Standardisation of the states (`x_mean`, `x_std`, (6,)) and of the two targets."""

    x_mean: Float[Array, " 6"]
    x_std: Float[Array, " 6"]
    f_mean: Float[Array, ""]
    f_std: Float[Array, ""]
    g_mean: Float[Array, ""]
    g_std: Float[Array, ""]

    def __init__(self, x_mean=None, x_std=None, f_mean=0.0, f_std=1.0, g_mean=0.0, g_std=1.0):
        self.x_mean = jnp.zeros(6) if x_mean is None else jnp.asarray(x_mean, dtype=float)
        self.x_std = jnp.ones(6) if x_std is None else jnp.asarray(x_std, dtype=float)
        self.f_mean = jnp.asarray(f_mean, dtype=float)
        self.f_std = jnp.asarray(f_std, dtype=float)
        self.g_mean = jnp.asarray(g_mean, dtype=float)
        self.g_std = jnp.asarray(g_std, dtype=float)

    @classmethod
    def from_data(cls, X: ArrayLike, F: ArrayLike, G: ArrayLike) -> LieScaling:
        """Means and stds of the training states and targets (a zero std is replaced by 1)."""
        X, F, G = (np.asarray(a, dtype=float) for a in (X, F, G))

        def std(a, axis=None):
            s = np.std(a, axis=axis)
            return np.where(s > 0, s, 1.0)

        return cls(X.mean(0), std(X, 0), F.mean(), std(F), G.mean(), std(G))

    def to_dict(self) -> dict[str, list[float] | float]:
        return {
            "x_mean": [float(v) for v in self.x_mean],
            "x_std": [float(v) for v in self.x_std],
            **{k: float(getattr(self, k)) for k in ("f_mean", "f_std", "g_mean", "g_std")},
        }


class LieNetworks(eqx.Module):
    """`F~(x) ~ Lf^4 h(x)` and `G~(x) ~ Lg Lf^3 h(x)` (module docstring), physical units."""

    structure: LieStructure = eqx.field(static=True)
    scaling: LieScaling
    f: eqx.nn.MLP
    g: eqx.nn.MLP

    @classmethod
    def init(
        cls,
        structure: LieStructure | None = None,
        scaling: LieScaling | None = None,
        *,
        key: PRNGKeyArray,
        dtype=None,
    ) -> LieNetworks:
        """Fresh networks (equinox's default initialisation) with the given scaling."""
        structure = LieStructure() if structure is None else structure
        scaling = LieScaling() if scaling is None else scaling
        kf, kg = jr.split(key)

        def mlp(width, depth, k):
            return eqx.nn.MLP(6, "scalar", width, depth, activation=jnp.tanh, dtype=dtype, key=k)

        return cls(
            structure=structure,
            scaling=scaling,
            f=mlp(structure.hidden_f, structure.depth_f, kf),
            g=mlp(structure.hidden_g, structure.depth_g, kg),
        )

    def _xs(self, x):
        return (x - self.scaling.x_mean) / self.scaling.x_std

    def lf4h(self, x: Float[ArrayLike, " 6"]) -> Float[Array, ""]:
        """`F~(x)`, the network's `Lf^4 h(x)` (eq (23))."""
        return self.scaling.f_mean + self.scaling.f_std * self.f(self._xs(jnp.asarray(x)))

    def lglf3h(self, x: Float[ArrayLike, " 6"]) -> Float[Array, ""]:
        """`G~(x)`, the network's `Lg Lf^3 h(x)` (eq (23))."""
        return self.scaling.g_mean + self.scaling.g_std * self.g(self._xs(jnp.asarray(x)))


def _f_residuals(nets: LieNetworks, data):
    X, F, _ = data
    return (F - nets.scaling.f_mean) / nets.scaling.f_std - jax.vmap(lambda x: nets.f(nets._xs(x)))(X)


def _g_residuals(nets: LieNetworks, data):
    X, _, G = data
    return (G - nets.scaling.g_mean) / nets.scaling.g_std - jax.vmap(lambda x: nets.g(nets._xs(x)))(X)


def _spec(nets: LieNetworks, which: str):
    spec = jax.tree_util.tree_map(lambda _: False, nets)
    sub = nets.f if which == "f" else nets.g
    return eqx.tree_at(
        lambda m: m.f if which == "f" else m.g, spec, jax.tree_util.tree_map(eqx.is_inexact_array, sub)
    )


def fit_lie_networks(
    X: Float[ArrayLike, "M 6"],
    F: Float[ArrayLike, " M"],
    G: Float[ArrayLike, " M"],
    structure: LieStructure | None = None,
    *,
    key: PRNGKeyArray,
    n_restarts: int = 1,
    solver: Marq | None = None,
) -> tuple[LieNetworks, RestartsResult, RestartsResult]:
    """Train `F~` and `G~` by `marq` LM (`avss_jax.nn.lm_run.train_restarts`), each on its own target.

    **Arguments:**

    - `X`: training states `(M, 6)`; `F`, `G`: the targets `Lf^4 h`, `Lg Lf^3 h` at `X`.
    - `structure`: widths and depths; `key`: initial weights; `n_restarts`: as NNIOL.
    - `solver`: the `avss_jax.nn.lm.Marq` for both networks (default
      `Marq(max_iter=300, jacobian="rows")`; the residuals are row-separable). Used as given.

    **Returns:** `(networks, f_result, g_result)`.
    """
    structure = LieStructure() if structure is None else structure
    solver = Marq(max_iter=300, jacobian="rows") if solver is None else solver
    scaling = LieScaling.from_data(X, F, G)
    data = tuple(jnp.asarray(a, dtype=float) for a in (X, F, G))
    skeleton = LieNetworks.init(structure, scaling, key=jr.PRNGKey(0))
    kf, kg = jr.split(key)

    def init_fn(k):
        return LieNetworks.init(structure, scaling, key=k)

    spec_f = _spec(skeleton, "f")
    rf = train_restarts(kf, n_restarts, init_fn, _f_residuals, data, solver=solver, filter_spec=spec_f)
    spec_g = _spec(skeleton, "g")
    rg = train_restarts(kg, n_restarts, init_fn, _g_residuals, data, solver=solver, filter_spec=spec_g)
    nets = eqx.tree_at(lambda m: m.g, rf.best.params, rg.best.params.g)
    return nets, rf, rg


def fit_report(nets: LieNetworks, X: ArrayLike, F: ArrayLike, G: ArrayLike) -> dict[str, float]:
    """Fits of the networks against the autodiff targets at states `X` (held out).

    **Returns:** per network (`f`, `g`): `fit` = 1 - NRMSE (1 - |e| / |t - mean t|, as NNSYSID),
    `rel_rms` = |e| / |t|, and `median_rel` = median of |e_i| / |t_i|.
    """
    X = jnp.asarray(X, dtype=float)
    pf = np.asarray(jax.jit(jax.vmap(nets.lf4h))(X))
    pg = np.asarray(jax.jit(jax.vmap(nets.lglf3h))(X))
    out = {}
    for name, p, t in (("f", pf, np.asarray(F)), ("g", pg, np.asarray(G))):
        e = p - t
        nz = np.abs(t) > 0
        out[f"{name}_fit"] = float(1 - np.linalg.norm(e) / np.linalg.norm(t - t.mean()))
        out[f"{name}_rel_rms"] = float(np.linalg.norm(e) / np.linalg.norm(t))
        out[f"{name}_median_rel"] = float(np.median(np.abs(e[nz]) / np.abs(t[nz])))
    return out
