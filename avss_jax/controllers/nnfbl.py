"""NNFBL: feedback linearisation of an identified NNIOL model with pole placement, eqs (44)-(48).

The model (eq (43), `avss_jax.nniol`) is `y(i) = f~(phi_f(i)) + g~(phi_g(i)) u(i-d)` at the model
sample time `T_m = hold * Ts`. As in NNCTRL's feedback-linearisation controller, at model instant
`j` the input `u(j)` is chosen so that the model's `y(j+d)` equals a virtual input `nu(j)`:

    u(j) = (nu(j) - f~(phi_f(j+d))) / g~(phi_g(j+d)),                          eqs (44)-(47)

and `nu` is a discrete pole placement for the linearised loop `y(j+d) = nu(j)`:

    nu(j) = Am(1) r(j) - a_1 y(j+d-1) - ... - a_n y(j+d-n),

so that the closed loop obeys `Am(q^-1) y(j+d) = Am(1) r(j)`, `Am(z) = prod (1 - z_i z^-1)`, which
has unity DC gain. Poles are given as discrete `z_i` (`|z_i| < 1`) or continuous `s_i` (rad/s,
mapped by `z_i = exp(s_i T_m)`). For `d > 1` the outputs `y(j+1..j+d-1)` that the regressors and
`nu` need are predicted by the model itself from the already applied inputs.

Guards (better than NNCTRL, which only clips `u`): `|g~|` is floored at `g_floor` times
`|g~|` at the rest regressor, and a `g~` of the wrong sign (the model's sign at rest) is floored
too; `u` is clipped to `±u_max`. Each is counted (`n_g_floor`, `n_saturated`, model instants).
The controller is an output-feedback law: it reads only `measurement.y` and keeps the regressor
history (past `y` and applied `u` at the model rate) in its state. Between model instants `u` is
held (zero-order hold at `T_m`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..nniol import NNIOLModel
from ..params import _f, check_nonnegative
from ._base import AbstractController

# Key -> (type, default), the `[[controllers]]` schema of kind "nnfbl" (avss_jax.config).
CONFIG_SCHEMA = {
    "model_file": ("path", None),  # relative: to the config file's folder (avss_jax.cli)
    "poles": ("poles", [-60.0, -69.0]),
    "poles_domain": (str, "continuous"),
    "g_floor": (float, 0.3),
    "saturate": (bool, True),
    "u_max": (float, None),
}


class NNFBL(AbstractController):
    """Feedback linearisation of an NNIOL model with discrete pole placement (module docstring).

    **Arguments:**

    - `model`: the identified `NNIOLModel` (weights are traced).
    - `am`: `[a_1, ..., a_n]` of `Am(q^-1) = 1 + a_1 q^-1 + ... + a_n q^-n` (use
      `am_coefficients`).
    - `hold`: model sample time in units of the loop's `Ts` (static).
    - `g_floor`: floor on `|g~|` as a fraction of `|g~|` at rest (0: sign check only).
    - `u_max`: valve range; `saturate` clips `u` to it.
    """

    model: NNIOLModel
    am: Float[Array, " n"]
    g_floor: Float[Array, ""] = eqx.field(converter=_f, default=0.3)
    u_max: Float[Array, ""] = eqx.field(converter=_f, default=1e-3)
    hold: int = eqx.field(static=True, default=1)
    saturate: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        check_nonnegative(self, ("g_floor",))
        if not isinstance(self.hold, int) or self.hold < 1:
            raise ValueError(f"NNFBL.hold must be an int >= 1, got {self.hold!r}")

    @property
    def _lengths(self) -> tuple[int, int]:
        s = self.model.structure
        n_y = max(s.n_af, s.n_ag, self.am.shape[0], 1)
        n_u = s.delay + max(s.n_bf, s.n_bg) - 1
        return n_y, max(n_u, 1)

    def _g0(self):
        s = self.model.structure
        return self.model.g_value(jnp.zeros(s.n_phi_g))

    def init(self, plant, Ts):
        n_y, n_u = self._lengths
        z = jnp.zeros(())
        return {
            "k": jnp.zeros((), int),
            "u": z,
            "y_hist": jnp.zeros(n_y),  # y(j), y(j-1), ... (newest first), at the model rate
            "u_hist": jnp.zeros(n_u),  # u(j-1), u(j-2), ...
            "g_min": z,  # smallest |g~| used
            "n_floor": z,
            "n_sat": z,
        }

    def _law(self, y_hist, u_hist, r):
        s = self.model.structure
        d = s.delay
        ys = {-i: y_hist[i] for i in range(y_hist.shape[0])}  # offset from j -> y

        def u_at(o):  # o <= -1
            return u_hist[-o - 1]

        def regressors(i):  # phi_f(j+i), phi_g(j+i)
            def phi(n_a, n_b):
                yp = [ys[i - 1 - m] for m in range(n_a)]
                up = [u_at(i - d - 1 - m) for m in range(n_b - 1)]
                return jnp.stack(yp + up)

            return phi(s.n_af, s.n_bf), phi(s.n_ag, s.n_bg)

        for i in range(1, d):
            pf, pg = regressors(i)
            ys[i] = self.model.f_value(pf) + self.model.g_value(pg) * u_at(i - d)
        pf, pg = regressors(d)
        f = self.model.f_value(pf)
        g = self.model.g_value(pg)
        n = self.am.shape[0]
        nu = (1.0 + jnp.sum(self.am)) * r - sum(self.am[m] * ys[d - 1 - m] for m in range(n))
        return nu, f, g

    def step(self, state, t, measurement, reference):
        due = state["k"] % self.hold == 0

        def fresh(_):
            y_hist = jnp.concatenate([measurement.y[None], state["y_hist"][:-1]])
            nu, f, g = self._law(y_hist, state["u_hist"], reference)
            g0 = self._g0()
            sign0 = jnp.where(g0 >= 0, 1.0, -1.0)
            floor = self.g_floor * jnp.abs(g0)
            floored = (jnp.abs(g) < floor) | (sign0 * g <= 0)
            g_used = jnp.where(floored, sign0 * jnp.maximum(floor, 1e-300), g)
            u_raw = (nu - f) / g_used
            if self.saturate:
                sat = jnp.abs(u_raw) > self.u_max
                u = jnp.clip(u_raw, -self.u_max, self.u_max)
            else:
                sat, u = jnp.array(False), u_raw
            u_hist = jnp.concatenate([u[None], state["u_hist"][:-1]])
            return {
                "k": state["k"] + 1,
                "u": u,
                "y_hist": y_hist,
                "u_hist": u_hist,
                "g_min": jnp.where(
                    state["k"] == 0, jnp.abs(g_used), jnp.minimum(state["g_min"], jnp.abs(g_used))
                ),
                "n_floor": state["n_floor"] + floored,
                "n_sat": state["n_sat"] + sat,
            }

        def held(_):
            return dict(state, k=state["k"] + 1)

        new = jax.lax.cond(due, fresh, held, None)
        return new["u"], new

    def counters(self, state):
        return {"n_g_floor": state["n_floor"], "n_saturated": state["n_sat"]}


def am_coefficients(poles, domain: str, T_model: float) -> np.ndarray:
    """`[a_1..a_n]` of `Am(q^-1) = prod (1 - z_i q^-1)` from config poles.

    **Arguments:**

    - `poles`: numbers or `[re, im]` pairs (conjugate pairs for complex poles).
    - `domain`: `"continuous"` (`s_i` in rad/s, `z_i = exp(s_i T_model)`) or `"discrete"`.
    - `T_model`: the model sample time (s).

    **Returns:**

    The real coefficients, `(n,)`.
    """
    p = np.array([complex(*q) if isinstance(q, (list, tuple)) else complex(q) for q in poles])
    z = np.exp(p * T_model) if domain == "continuous" else p
    return np.real(np.poly(z))[1:]


# -- config plugin (avss_jax.config._register_plugin_controllers) --------------------------------

_CACHE: dict = {}


def _load(key: str, path: str):
    """The model and its sidecar config, cached by path and modification time."""
    from ..config import ConfigError
    from ..model_io import ModelFileError, load_model, model_paths

    eqx_path, json_path = model_paths(path)
    try:
        stamp = (str(Path(path).resolve()), eqx_path.stat().st_mtime_ns, json_path.stat().st_mtime_ns)
    except OSError:
        stamp = None
    if stamp is not None and stamp in _CACHE:
        return _CACHE[stamp]
    try:
        model = load_model(path)
    except ModelFileError as e:
        raise ConfigError(f"{key}: {e}") from None
    try:
        meta = json.loads(json_path.read_text()).get("config", {})
    except (OSError, ValueError, AttributeError) as e:
        raise ConfigError(f"{key}: {json_path}: cannot read the sidecar ({e})") from None
    Ts_model = _sidecar_Ts_model(meta)
    if isinstance(Ts_model, str):
        raise ConfigError(f"{key}: {json_path}: {Ts_model}")
    out = (model, Ts_model)
    if stamp is not None:
        _CACHE[stamp] = out
    return out


def _sidecar_Ts_model(meta) -> float | None | str:
    """The sidecar's `config.Ts_model`, validated like a config key: `None` if absent (the model
    then runs at the loop's `sim.Ts`), else a finite number > 0; an error message otherwise."""
    if meta is None:
        return None
    if not isinstance(meta, dict):
        return f"config: expected an object, got {type(meta).__name__} {meta!r}"
    v = meta.get("Ts_model")
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        return f"config.Ts_model: must be a finite number of seconds > 0, got {v!r}"
    return float(v)


def _hold(key: str, Ts_model: float | None, Ts: float, where: str = "the model") -> int:
    from ..config import MAX_SAMPLES, ConfigError

    if Ts_model is None:
        return 1
    ratio = Ts_model / Ts
    if not ratio <= MAX_SAMPLES:
        raise ConfigError(
            f"{key}: {where}: config.Ts_model = {Ts_model:g} s is {ratio:.3g} loop samples "
            f"(sim.Ts = {Ts:g} s), more than the maximum {MAX_SAMPLES}"
        )
    hold = int(round(ratio))
    if hold < 1 or abs(hold * Ts - Ts_model) > 1e-9 * Ts_model:
        raise ConfigError(
            f"{key}: the model's Ts_model = {Ts_model:g} s is not a multiple of sim.Ts = {Ts:g} s"
        )
    return hold


def check(key: str, c: dict) -> None:
    """Validate an `nnfbl` controller entry (`key` is `controllers.NAME`); raises `ConfigError`."""
    from ..config import ConfigError

    if c.get("model_file") is None:
        raise ConfigError(f"{key}.model_file: required (a model written by `avss identify`)")
    if c["poles_domain"] not in ("continuous", "discrete"):
        raise ConfigError(
            f"{key}.poles_domain: must be 'continuous' or 'discrete', got {c['poles_domain']!r}"
        )
    poles = c["poles"]
    if not poles:
        raise ConfigError(f"{key}.poles: need at least one pole")
    p = np.array([complex(*q) if isinstance(q, list) else complex(q) for q in poles])
    if c["poles_domain"] == "continuous" and np.any(p.real >= 0):
        raise ConfigError(f"{key}.poles: continuous poles must lie in the open left half plane, got {poles}")
    if c["poles_domain"] == "discrete" and np.any(np.abs(p) >= 1):
        raise ConfigError(f"{key}.poles: discrete poles must lie inside the unit circle, got {poles}")
    zs = np.sort_complex(p)
    if not np.allclose(np.sort_complex(np.conj(zs)), zs, rtol=0, atol=1e-12 * (1 + np.abs(zs).max())):
        raise ConfigError(f"{key}.poles: complex poles must come in conjugate pairs, got {poles}")
    if c["g_floor"] < 0:
        raise ConfigError(f"{key}.g_floor: must be >= 0, got {c['g_floor']}")
    _load(f"{key}.model_file", c["model_file"])


def from_config(c: dict, model, u_max: float, Ts: float) -> NNFBL:
    """Build the controller from a checked entry. `model` (the physical design model) is unused:
    NNFBL knows the plant only through its identified network."""
    del model
    key = f"controllers.{c['name']}.model_file"
    nn, Ts_model = _load(key, c["model_file"])
    from ..model_io import model_paths

    hold = _hold(key, Ts_model, Ts, str(model_paths(c["model_file"])[1]))
    am = am_coefficients(c["poles"], c["poles_domain"], hold * Ts)
    return NNFBL(
        model=nn, am=jnp.asarray(am), g_floor=c["g_floor"], u_max=u_max, hold=hold, saturate=c["saturate"]
    )
