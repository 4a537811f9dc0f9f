"""The NNIOL model: neural-network discrete input-output linearisation, eqs (43)-(48), Table 3.

The plant output is modelled as input-affine in the delayed control (eq (43)):

    y(k) = f(phi_f(k)) + g(phi_g(k)) * u(k - d),

with `f` and `g` two one-hidden-layer tanh MLPs with a linear output neuron (eq (49), Table 3)
and `d` the time delay (Table 3: `d = 1`). Because the model is affine in `u(k - d)`, the
feedback-linearising law of eqs (44)-(47) is simply `u = (nu - f) / g`.

**Regressors (NNSYSID `nniol` convention).** NNSYSID specifies a model by `NN = [na nb nk]`:
`na` past outputs, `nb` inputs starting at delay `nk`. In an input-affine model the newest of
those `nb` inputs, `u(k - nk)`, is pulled out as the multiplier of `g`, so each network sees
`nb - 1` past inputs. With `n_a = n_af`, `n_b = n_bf`:

    phi_f(k) = [y(k-1), ..., y(k-n_af), u(k-d-1), ..., u(k-d-n_bf+1)]      (n_af + n_bf - 1)
    phi_g(k) = [y(k-1), ..., y(k-n_ag), u(k-d-1), ..., u(k-d-n_bg+1)]      (n_ag + n_bg - 1)

For `d = 1` this is exactly eq (43): `f[y(k-1..k-n_af), u(k-2..k-n_bf)]`. With Table 3
(`n_af = n_bf = 2`, `n_ag = n_bg = 1`) the f-network sees `[y(k-1), y(k-2), u(k-2)]` and the
g-network sees `[y(k-1)]`. The first `max_lag = max(n_af, n_ag, d + n_bf - 1, d + n_bg - 1)`
samples of a record have an incomplete regressor and are dropped.

**Scaling.** The data are small (`y ~ 1e-2` m, `u ~ 1e-3`), so the networks work in scaled
units: every regressor entry is standardised, `(y - y_mean)/y_std` and `(u - u_mean)/u_std`,
and the target is `(y(k) - y_mean)/y_std`. The multiplier `u(k - d)` is divided by `u_std` but
*not* centred: centring it would move a `g`-dependent term into `f`, and `f` would then depend
on `phi_g` too. With this choice the scaled model `y_s = F(phi_f_s) + G(phi_g_s) * u/u_std`
maps to physical units as

    f = y_mean + y_std * F,        g = (y_std / u_std) * G,

so `NNIOLModel.f_value` and `NNIOLModel.g_value` are directly the `f~` and `g~` of eqs (46)-(47).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

__all__ = [
    "NNIOLStructure",
    "Scaling",
    "NNIOLModel",
    "regressors",
    "make_regressors",
]


class NNIOLStructure(eqx.Module):
    """Lag orders, delay and hidden widths of the NNIOL model (eq (43), Table 3).

    All fields are static ints: they fix array shapes.

    **Arguments:**

    - `n_af`: number of past outputs in `phi_f` (Table 3: 2).
    - `n_bf`: NNSYSID `nb` of the f-network; `phi_f` holds `n_bf - 1` past inputs (Table 3: 2).
    - `n_ag`: number of past outputs in `phi_g` (Table 3: 1).
    - `n_bg`: NNSYSID `nb` of the g-network; `phi_g` holds `n_bg - 1` past inputs (Table 3: 1).
    - `delay`: the time delay `d >= 1` of the multiplied input `u(k - d)` (Table 3: 1).
    - `hidden_f`: hidden tanh units of the f-network (Table 3: 5).
    - `hidden_g`: hidden tanh units of the g-network (Table 3: 3).
    """

    n_af: int = eqx.field(static=True, default=2)
    n_bf: int = eqx.field(static=True, default=2)
    n_ag: int = eqx.field(static=True, default=1)
    n_bg: int = eqx.field(static=True, default=1)
    delay: int = eqx.field(static=True, default=1)
    hidden_f: int = eqx.field(static=True, default=5)
    hidden_g: int = eqx.field(static=True, default=3)

    def __check_init__(self):
        for name in ("n_af", "n_bf", "n_ag", "n_bg", "delay", "hidden_f", "hidden_g"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"NNIOLStructure.{name} must be an int >= 1, got {value!r}")

    @property
    def n_phi_f(self) -> int:
        """Length of `phi_f`: `n_af + n_bf - 1`."""
        return self.n_af + self.n_bf - 1

    @property
    def n_phi_g(self) -> int:
        """Length of `phi_g`: `n_ag + n_bg - 1`."""
        return self.n_ag + self.n_bg - 1

    @property
    def n_y_past(self) -> int:
        """Past outputs either regressor reads: `max(n_af, n_ag)`."""
        return max(self.n_af, self.n_ag)

    @property
    def n_u_past(self) -> int:
        """Past inputs (before `u(k-d)`) either regressor reads: `max(n_bf, n_bg) - 1`."""
        return max(self.n_bf, self.n_bg) - 1

    @property
    def max_lag(self) -> int:
        """Oldest sample any regressor reaches back to; the first `max_lag` samples are dropped."""
        return max(self.n_af, self.n_ag, self.delay + self.n_bf - 1, self.delay + self.n_bg - 1)

    def to_dict(self) -> dict[str, int]:
        """The fields as a plain dict (for the JSON sidecar of `avss_jax.nn.model_io`)."""
        return {
            "n_af": self.n_af,
            "n_bf": self.n_bf,
            "n_ag": self.n_ag,
            "n_bg": self.n_bg,
            "delay": self.delay,
            "hidden_f": self.hidden_f,
            "hidden_g": self.hidden_g,
        }


class Scaling(eqx.Module):
    """Affine scaling between physical and network units (see the module docstring).

    **Arguments:**

    - `y_mean`, `y_std`: mean and standard deviation of the output record (m).
    - `u_mean`, `u_std`: mean and standard deviation of the input record.

    The stds must be positive; `Scaling.from_data` guards against a constant record.
    """

    y_mean: Float[Array, ""]
    y_std: Float[Array, ""]
    u_mean: Float[Array, ""]
    u_std: Float[Array, ""]

    def __init__(
        self,
        y_mean: Float[ArrayLike, ""] = 0.0,
        y_std: Float[ArrayLike, ""] = 1.0,
        u_mean: Float[ArrayLike, ""] = 0.0,
        u_std: Float[ArrayLike, ""] = 1.0,
    ):
        self.y_mean = jnp.asarray(y_mean, dtype=float)
        self.y_std = jnp.asarray(y_std, dtype=float)
        self.u_mean = jnp.asarray(u_mean, dtype=float)
        self.u_std = jnp.asarray(u_std, dtype=float)

    @classmethod
    def from_data(cls, y: Float[ArrayLike, " N"], u: Float[ArrayLike, " N"]) -> Scaling:
        """Mean/std of the training records; a zero std (constant record) is replaced by 1.

        **Arguments:**

        - `y`: output record (physical units).
        - `u`: input record (physical units).

        **Returns:**

        A `Scaling`.
        """
        y = jnp.asarray(y, dtype=float)
        u = jnp.asarray(u, dtype=float)
        y_std = jnp.std(y)
        u_std = jnp.std(u)
        return cls(
            jnp.mean(y),
            jnp.where(y_std > 0, y_std, 1.0),
            jnp.mean(u),
            jnp.where(u_std > 0, u_std, 1.0),
        )

    def _phi_scales(self, n_y: int, n_u: int) -> tuple[Array, Array]:
        mean = jnp.concatenate([jnp.full(n_y, self.y_mean), jnp.full(n_u, self.u_mean)])
        std = jnp.concatenate([jnp.full(n_y, self.y_std), jnp.full(n_u, self.u_std)])
        return mean, std


class NNIOLModel(eqx.Module):
    """NNIOL model `y(k) = f(phi_f) + g(phi_g) u(k-d)`, eq (43), with two tanh MLPs (Table 3).

    The networks `f` and `g` act in scaled units; all public methods take and return physical
    units (see the module docstring for the mapping).

    **Arguments:**

    - `structure`: the `NNIOLStructure` (static).
    - `scaling`: the `Scaling` used for training; stored with the model.
    - `f`: the f-network, `n_phi_f -> scalar`, `hidden_f` tanh units, linear output.
    - `g`: the g-network, `n_phi_g -> scalar`, `hidden_g` tanh units, linear output.

    Use `NNIOLModel.init` to build one with fresh random weights.
    """

    structure: NNIOLStructure = eqx.field(static=True)
    scaling: Scaling
    f: eqx.nn.MLP
    g: eqx.nn.MLP

    @classmethod
    def init(
        cls,
        structure: NNIOLStructure | None = None,
        scaling: Scaling | None = None,
        *,
        key: PRNGKeyArray,
        dtype=None,
    ) -> NNIOLModel:
        """Fresh model with equinox's default (uniform, fan-in scaled) weight initialisation.

        **Arguments:**

        - `structure`: lag orders and widths (default `NNIOLStructure()`, Table 3).
        - `scaling`: data scaling, usually `Scaling.from_data(y, u)` (default: identity).
        - `key`: PRNG key for the weights.
        - `dtype`: floating dtype of the weights (default: JAX's default float).

        **Returns:**

        An untrained `NNIOLModel`.
        """
        structure = NNIOLStructure() if structure is None else structure
        scaling = Scaling() if scaling is None else scaling
        kf, kg = jr.split(key)

        def mlp(n_in, width, k):  # one hidden tanh layer, a linear output neuron (eq (49))
            return eqx.nn.MLP(n_in, "scalar", width, 1, activation=jnp.tanh, dtype=dtype, key=k)

        f = mlp(structure.n_phi_f, structure.hidden_f, kf)
        g = mlp(structure.n_phi_g, structure.hidden_g, kg)
        return cls(structure=structure, scaling=scaling, f=f, g=g)

    def _scale_phi(self, phi: Array, n_y: int) -> Array:
        mean, std = self.scaling._phi_scales(n_y, phi.shape[-1] - n_y)
        return (phi - mean) / std

    def _scaled_value(self, net: eqx.nn.MLP, phi: ArrayLike, n_y: int) -> Array:
        """`net` (`f` or `g`, whose regressor starts with `n_y` outputs) at the physical `phi`,
        in scaled units, over any leading batch dimensions."""

        def one(p):
            return net(self._scale_phi(p, n_y))

        return jnp.vectorize(one, signature="(n)->()")(jnp.asarray(phi))

    def f_value(self, phi_f: Float[ArrayLike, "*batch n_phi_f"]) -> Float[Array, " *batch"]:
        """`f~(phi_f)` of eqs (43) and (46), in physical output units.

        **Arguments:**

        - `phi_f`: `[y(k-1..k-n_af), u(k-d-1..k-d-n_bf+1)]` in physical units; leading batch
          dimensions are allowed.

        **Returns:**

        `f~` such that `y(k) = f~ + g~ u(k-d)`.
        """
        value = self._scaled_value(self.f, phi_f, self.structure.n_af)
        return self.scaling.y_mean + self.scaling.y_std * value

    def g_value(self, phi_g: Float[ArrayLike, "*batch n_phi_g"]) -> Float[Array, " *batch"]:
        """`g~(phi_g)` of eqs (43) and (47), in physical units (output per unit input).

        **Arguments:**

        - `phi_g`: `[y(k-1..k-n_ag), u(k-d-1..k-d-n_bg+1)]` in physical units; leading batch
          dimensions are allowed.

        **Returns:**

        `g~` such that `y(k) = f~ + g~ u(k-d)`; eq (48) then gives `b(x) = 1/g~`.
        """
        value = self._scaled_value(self.g, phi_g, self.structure.n_ag)
        return (self.scaling.y_std / self.scaling.u_std) * value

    def predict_from_regressors(
        self,
        phi_f: Float[ArrayLike, "M n_phi_f"],
        phi_g: Float[ArrayLike, "M n_phi_g"],
        u_lag: Float[ArrayLike, " M"],
    ) -> Float[Array, " M"]:
        """`f~(phi_f) + g~(phi_g) u(k-d)` for regressors built by `make_regressors`.

        **Arguments:**

        - `phi_f`, `phi_g`, `u_lag`: as returned by `make_regressors` (physical units).

        **Returns:**

        One-step-ahead predictions of `y(k)`, eq (43).
        """
        return self.f_value(phi_f) + self.g_value(phi_g) * jnp.asarray(u_lag)

    @eqx.filter_jit
    def predict_one_step(
        self, y: Float[ArrayLike, " N"], u: Float[ArrayLike, " N"]
    ) -> Float[Array, " N-max_lag"]:
        """One-step-ahead prediction over a whole record, eq (43).

        **Arguments:**

        - `y`: measured output record, physical units.
        - `u`: input record of the same length.

        **Returns:**

        `yhat(k)` for `k = max_lag, ..., N-1`, aligned with the `target` of `make_regressors`.
        """
        phi_f, phi_g, u_lag, _ = make_regressors(y, u, self.structure)
        return self.predict_from_regressors(phi_f, phi_g, u_lag)

    @eqx.filter_jit
    def simulate(
        self, y0_history: Float[ArrayLike, " max_lag"], u: Float[ArrayLike, " N"]
    ) -> Float[Array, " N"]:
        """Free-run (simulation, output-error) prediction: the model is fed its own outputs.

        **Arguments:**

        - `y0_history`: the first `max_lag` outputs `y(0), ..., y(max_lag-1)`.
        - `u`: input record `u(0), ..., u(N-1)`, `N > max_lag`.

        **Returns:**

        `y(0..N-1)`: the given history followed by the simulated outputs.
        """
        s = self.structure
        lag = s.max_lag
        y0 = jnp.asarray(y0_history, dtype=float)
        u = jnp.asarray(u, dtype=float)
        if y0.shape != (lag,):
            raise ValueError(f"y0_history must have shape ({lag},), got {y0.shape}")
        if u.ndim != 1 or u.shape[0] <= lag:
            raise ValueError(f"u must be 1-D with more than {lag} samples, got {u.shape}")
        d = s.delay

        def step(y_past, k):
            # y_past[i] = y(k-1-i), i = 0..lag-1
            phi_f, phi_g = regressors(s, y_past, u[k - d - 1 - jnp.arange(s.n_u_past)])
            y_k = self.f_value(phi_f) + self.g_value(phi_g) * u[k - d]
            y_past = jnp.concatenate([y_k[None], y_past[:-1]])
            return y_past, y_k

        _, y_sim = jax.lax.scan(step, y0[::-1], jnp.arange(lag, u.shape[0]))
        return jnp.concatenate([y0, y_sim])


def regressors(structure: NNIOLStructure, y_past, u_past) -> tuple[Array, Array]:
    """`(phi_f(k), phi_g(k))` of eq (43) in the NNSYSID layout (module docstring): the one place
    that layout is written, for training (`make_regressors`), simulation and the controllers.

    **Arguments:**

    - `structure`: the `NNIOLStructure`.
    - `y_past`: `y(k-1), y(k-2), ...`, at least `n_y_past` of them.
    - `u_past`: `u(k-d-1), u(k-d-2), ...`, at least `n_u_past` of them.

    Each is a list of scalars (stacked), or an array with the lags along its last axis (any
    leading batch dimensions; concatenated).

    **Returns:** `phi_f = [y(k-1..k-n_af), u(k-d-1..k-d-n_bf+1)]` and `phi_g` likewise with `n_ag`,
    `n_bg`.
    """

    def phi(n_a, n_b):
        # Two forms, not one: the same values, but inside a controller's traced loop XLA fuses a
        # stack of scalars and a concatenation of slices differently (to the last bit).
        if isinstance(y_past, list):
            return jnp.stack(y_past[:n_a] + u_past[: n_b - 1])
        return jnp.concatenate([y_past[..., :n_a], u_past[..., : n_b - 1]], axis=-1)

    return phi(structure.n_af, structure.n_bf), phi(structure.n_ag, structure.n_bg)


@eqx.filter_jit
def make_regressors(
    y: Float[ArrayLike, " N"], u: Float[ArrayLike, " N"], structure: NNIOLStructure
) -> tuple[Float[Array, "M n_phi_f"], Float[Array, "M n_phi_g"], Float[Array, " M"], Float[Array, " M"]]:
    """Training arrays of eq (43) from 1-D records (NNSYSID convention, module docstring).

    **Arguments:**

    - `y`: output record `y(0..N-1)`, physical units.
    - `u`: input record `u(0..N-1)`, same length.
    - `structure`: the `NNIOLStructure`.

    **Returns:**

    `(phi_f, phi_g, u_lag, target)` for `k = max_lag, ..., N-1` (`M = N - max_lag` rows):
    `phi_f[i] = [y(k-1..k-n_af), u(k-d-1..k-d-n_bf+1)]`, `phi_g[i]` likewise with
    `n_ag, n_bg`, `u_lag[i] = u(k-d)` and `target[i] = y(k)`.
    """
    y = jnp.asarray(y, dtype=float)
    u = jnp.asarray(u, dtype=float)
    if y.ndim != 1 or u.shape != y.shape:
        raise ValueError(f"y and u must be 1-D of equal length, got {y.shape} and {u.shape}")
    lag = structure.max_lag
    n = y.shape[0]
    if n <= lag:
        raise ValueError(f"need more than max_lag={lag} samples, got {n}")
    d = structure.delay
    k = jnp.arange(lag, n)

    def lagged(x, first, count):
        # column j holds x(k - first - j), j = 0..count-1
        return x[k[:, None] - first - jnp.arange(count)[None, :]]

    s = structure
    phi_f, phi_g = regressors(s, lagged(y, 1, s.n_y_past), lagged(u, d + 1, s.n_u_past))
    return phi_f, phi_g, u[k - d], y[k]
