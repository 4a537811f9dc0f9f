"""NNIOL identification data and validation (Table 3). Core code: no I/O, no plotting.

**Excitation.** Seeded, piecewise-constant signals inside the valve range `|u| <= u_max`:

- `multilevel_steps`: uniform random levels in `[-amplitude, amplitude]`, each held for a random
  number of samples in `[hold_min, hold_max]`;
- `prbs`: a pseudo-random binary sequence `±amplitude` that may switch every `hold` samples
  (switch probability 1/2), i.e. a random binary signal with minimum dwell `hold`.

**Data generation.** The open-loop plant is nearly an integrator from `u` to `y` (eigenvalue
-0.0046 rad/s: the spool flow integrates into the chamber pressure) with an undamped body/wheel
bounce, so an open-loop record drifts (measured by `generate_data(mode="open")`: the travel
wanders to the stroke limit within seconds for a 1 mm spool signal). The default is therefore
closed loop: a stabilising PID (the Ziegler-Nichols re-tune, `pid_zn` of the paper config)
tracks a slow random step reference and the excitation is *added* to its output before the valve
clip; both the PID output and the excitation are held for `hold` samples so that the record is a
zero-order-hold record at the model sample time `Ts_model = hold * Ts`. The road is optional.

**Validation** (`validate`), on held-out data, each a normalised fit `1 - NRMSE` (as NNSYSID's
and MATLAB's `compare`): one-step-ahead fit of `y`, one-step fit of the increment
`y(k) - y(k-1)` (the honest one at 1 ms: `y` barely moves in a sample), free-run simulation fit,
and the residual auto-correlation and residual-input cross-correlation with their 95 % bands
`±1.96/sqrt(N)`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._x64 import require_x64
from .controllers import AbstractController
from .controllers.excited import Excited
from .controllers.pid import PID
from .lm import Marq, result_code
from .nniol import NNIOLModel, make_regressors
from .params import ParameterError, PlantParams
from .reference import StepSequence
from .roads import AbstractRoad, Flat
from .simulate import Simulator, simulate

__all__ = [
    "IdentifySettings",
    "multilevel_steps",
    "prbs",
    "generate_data",
    "decimate",
    "split",
    "normalised_fit",
    "correlations",
    "validate",
    "identify_solver",
    "run_identification",
]


MAX_ITER = 100_000  # identify.max_iter
MAX_LM_BYTES = 4 * 2**30  # the LM Jacobians of all restarts (estimate in `IdentifySettings`)


class IdentifySettings(eqx.Module):
    """The `[identify]` config section of `avss identify` (NNIOL, Table 3; `run_identification`):

    - data: `seed`, `n_samples` (at the model rate `hold x sim.Ts`), the excitation `signal`
      ("multilevel" or "prbs") of `amplitude` (<= plant.u_max) held `hold_min..hold_max` samples,
      in a `mode` = "closed" loop (a PID with `base_Kp`, `base_Ti`, `base_Td` tracking a square
      reference of `ref_amplitude`, `ref_period`) or "open" loop, optionally `with_road`;
    - model: the regressor orders `n_af, n_bf, n_ag, n_bg`, `delay`, hidden units `hidden_f`,
      `hidden_g` (eq (43));
    - training: `max_iter` LM passes, `n_restarts`, `weight_decay`, on `train_fraction` of the data;
      `corr_lags` of the residual correlation tests.
    """

    seed: int = 0
    n_samples: int = 5000
    hold: int = 1
    signal: str = "multilevel"
    amplitude: float = 5e-4
    hold_min: int = 5
    hold_max: int = 50
    mode: str = "closed"
    with_road: bool = False
    base_Kp: float = 0.767
    base_Ti: float = 0.026
    base_Td: float = 0.0065
    ref_amplitude: float = 0.02
    ref_period: float = 0.4
    train_fraction: float = 0.7
    n_af: int = 2
    n_bf: int = 2
    n_ag: int = 1
    n_bg: int = 1
    delay: int = 1
    hidden_f: int = 5
    hidden_g: int = 3
    max_iter: int = 500
    n_restarts: int = 4
    weight_decay: float = 0.0
    corr_lags: int = 25

    def __check_init__(self):
        from .simulate import MAX_SAMPLES

        def bad(k, msg):
            raise ParameterError(k, msg)

        for k in (
            "n_samples", "hold", "hold_min", "hold_max", "n_af", "n_bf", "n_ag", "n_bg", "delay",
            "hidden_f", "hidden_g", "max_iter", "n_restarts", "corr_lags",
        ):  # fmt: skip
            if getattr(self, k) < 1:
                bad(k, f"must be >= 1, got {getattr(self, k)}")
        if self.seed < 0:
            bad("seed", f"must be >= 0, got {self.seed}")
        if self.max_iter > MAX_ITER:
            bad("max_iter", f"at most {MAX_ITER}, got {self.max_iter}")
        if self.n_samples * self.hold > MAX_SAMPLES:
            bad(
                "n_samples",
                f"{self.n_samples} x identify.hold {self.hold} simulated samples, more than the "
                f"maximum {MAX_SAMPLES} (simulate.MAX_SAMPLES)",
            )
        if self.hold_max < self.hold_min:
            bad("hold_max", f"must be >= identify.hold_min, got {self.hold_max}")
        if self.signal not in ("multilevel", "prbs"):
            bad("signal", f"must be 'multilevel' or 'prbs', got {self.signal!r}")
        if self.mode not in ("closed", "open"):
            bad("mode", f"must be 'closed' or 'open', got {self.mode!r}")
        if not self.amplitude > 0:
            bad("amplitude", f"must be > 0, got {self.amplitude}")
        if not 0 < self.train_fraction < 1:
            bad("train_fraction", f"must be in (0, 1), got {self.train_fraction}")
        for k in ("base_Ti", "ref_period"):
            if getattr(self, k) <= 0:
                bad(k, f"must be > 0, got {getattr(self, k)}")
        for k in ("base_Kp", "base_Td", "ref_amplitude", "weight_decay"):
            if getattr(self, k) < 0:
                bad(k, f"must be >= 0, got {getattr(self, k)}")
        n = self.n_samples
        lag = max(self.n_af, self.n_ag, self.delay + self.n_bf - 1, self.delay + self.n_bg - 1)
        if min(self.train_fraction, 1 - self.train_fraction) * n <= lag + self.corr_lags + 2:
            bad("n_samples", f"{n} is too few for the lags and the split")
        # LM holds one (rows x parameters) float64 Jacobian per restart, plus its working copies.
        n_par = (
            self.hidden_f * (self.n_af + self.n_bf + 1) + 1 + self.hidden_g * (self.n_ag + self.n_bg + 1) + 1
        )
        est = 3 * 8 * self.n_restarts * n * self.train_fraction * n_par
        if est > MAX_LM_BYTES:
            bad(
                "n_samples",
                f"{n} samples x {n_par} parameters x identify.n_restarts {self.n_restarts} need "
                f"~{est / 2**30:.3g} GiB for Levenberg-Marquardt, more than "
                f"{MAX_LM_BYTES / 2**30:.0f} GiB (lower n_samples, n_restarts or hidden_f/hidden_g)",
            )


def multilevel_steps(
    key: PRNGKeyArray, n: int, amplitude: float, hold_min: int, hold_max: int
) -> Float[Array, " n"]:
    """Multi-level pseudo-random steps: levels `U(-amplitude, amplitude)`, random hold lengths.

    **Arguments:**

    - `key`: PRNG key (the whole signal is a function of it).
    - `n`: number of samples.
    - `amplitude`: the largest level (keep it `<= u_max`).
    - `hold_min`, `hold_max`: the range of hold lengths in samples (`1 <= hold_min <= hold_max`).

    **Returns:**

    The signal, `(n,)`.
    """
    if not 1 <= hold_min <= hold_max:
        raise ValueError(f"need 1 <= hold_min <= hold_max, got {hold_min}, {hold_max}")
    n_seg = n // hold_min + 1
    k_len, k_lev = jr.split(key)
    lengths = jr.randint(k_len, (n_seg,), hold_min, hold_max + 1)
    levels = jr.uniform(k_lev, (n_seg,), minval=-amplitude, maxval=amplitude)
    idx = jnp.searchsorted(jnp.cumsum(lengths), jnp.arange(n), side="right")
    return levels[idx]


def prbs(key: PRNGKeyArray, n: int, amplitude: float, hold: int) -> Float[Array, " n"]:
    """Pseudo-random binary sequence `±amplitude`, one fair coin per `hold` samples.

    **Arguments:**

    - `key`: PRNG key.
    - `n`: number of samples.
    - `amplitude`: the level.
    - `hold`: minimum dwell in samples (the bit period).

    **Returns:**

    The signal, `(n,)`.
    """
    if hold < 1:
        raise ValueError(f"need hold >= 1, got {hold}")
    bits = jr.bernoulli(key, 0.5, (n // hold + 1,))
    return amplitude * jnp.where(jnp.repeat(bits, hold)[:n], 1.0, -1.0)


def generate_data(
    plant: PlantParams,
    excitation: Float[ArrayLike, " n"],
    *,
    Ts: float = 1e-3,
    hold: int = 1,
    mode: str = "closed",
    base: AbstractController | None = None,
    reference: StepSequence | None = None,
    road: AbstractRoad | None = None,
) -> dict[str, Array]:
    """Drive the simulated plant with `excitation` and record `(y, u)` at every `Ts`.

    **Arguments:**

    - `plant`: the true plant.
    - `excitation`: the input signal at `Ts` (length sets the horizon).
    - `Ts`: simulation sample time (Table 3: 1 ms).
    - `hold`: ZOH factor: the input changes only every `hold` samples (model sample time
      `hold * Ts`; `decimate(..., hold)` then gives the model-rate record).
    - `mode`: `"closed"` (excitation added to a stabilising controller) or `"open"`.
    - `base`: the stabilising controller in closed loop (default: the ZN-tuned PID).
    - `reference`: what `base` tracks (default: none, `y_ref = 0`).
    - `road`: the road (default flat).

    **Returns:**

    A dict with `t, y, u, w, y_ref` (each `(n,)`), `status` and `k_fail`.
    """
    if mode not in ("closed", "open"):
        raise ValueError(f"mode must be 'closed' or 'open', got {mode!r}")
    excitation = jnp.asarray(excitation, dtype=float)
    n = excitation.shape[0]
    if mode == "closed" and base is None:
        base = PID(Kp=0.767, Ti=0.026, Td=0.0065, alpha=0.047, u_max=plant.u_max, direction=-1.0)
    ctrl = Excited(excitation, base if mode == "closed" else None, plant.u_max, hold)
    sim = Simulator(t_final=n * Ts, Ts=Ts, travel_limit=1.0)
    reference = StepSequence([0.0], [0.0]) if reference is None else reference
    road = Flat() if road is None else road
    sol = _simulate_jit(plant, road, ctrl, reference, sim)
    return {
        "t": sol.t,
        "y": sol.y,
        "u": sol.u,
        "w": sol.w,
        "y_ref": sol.y_ref,
        "status": sol.status,
        "k_fail": sol.k_fail,
    }


_simulate_jit = eqx.filter_jit(simulate)


def decimate(x: Float[ArrayLike, " n"], factor: int) -> Float[Array, " m"]:
    """Every `factor`-th sample (the model-rate record of a ZOH input held `factor` samples)."""
    return jnp.asarray(x)[::factor]


def split(y: ArrayLike, u: ArrayLike, train_fraction: float = 0.7):
    """Split records into a training and a validation part (contiguous, training first).

    **Returns:** `((y_train, u_train), (y_val, u_val))`.
    """
    if not 0 < train_fraction < 1:
        raise ValueError(f"train_fraction must be in (0, 1), got {train_fraction}")
    y, u = jnp.asarray(y), jnp.asarray(u)
    n = int(round(train_fraction * y.shape[0]))
    return (y[:n], u[:n]), (y[n:], u[n:])


def normalised_fit(target: ArrayLike, prediction: ArrayLike) -> float:
    """`1 - ||target - prediction|| / ||target - mean(target)||` (1 is perfect; can be < 0)."""
    t = np.asarray(target, dtype=float)
    p = np.asarray(prediction, dtype=float)
    den = np.linalg.norm(t - t.mean())
    return float(1.0 - np.linalg.norm(t - p) / den) if den > 0 else float("nan")


def correlations(e: ArrayLike, u: ArrayLike, max_lag: int = 25) -> dict[str, np.ndarray | float]:
    """Normalised residual auto-correlation and residual-input cross-correlation (NNSYSID `nnvalid`).

    **Arguments:**

    - `e`: residuals, `(N,)`.
    - `u`: the input aligned with `e`, `(N,)`.
    - `max_lag`: largest lag.

    **Returns:**

    `{"lags_ee": 0..L, "r_ee", "lags_ue": -L..L, "r_ue", "band"}` with `band = 1.96/sqrt(N)`,
    `r_ee[0] = 1`, `r_ue[tau] = corr(u(k - tau), e(k))`.
    """
    e = np.asarray(e, dtype=float) - np.mean(e)
    u = np.asarray(u, dtype=float) - np.mean(u)
    n = e.shape[0]
    se, su = np.sqrt(np.sum(e * e)), np.sqrt(np.sum(u * u))
    r_ee = np.array([np.sum(e[tau:] * e[: n - tau]) for tau in range(max_lag + 1)]) / max(se * se, 1e-300)
    lags = np.arange(-max_lag, max_lag + 1)
    r_ue = np.array(
        [np.sum(e[t:] * u[: n - t]) if t >= 0 else np.sum(e[: n + t] * u[-t:]) for t in lags]
    ) / max(se * su, 1e-300)
    return {
        "lags_ee": np.arange(max_lag + 1),
        "r_ee": r_ee,
        "lags_ue": lags,
        "r_ue": r_ue,
        "band": 1.96 / np.sqrt(n),
    }


def validate(model: NNIOLModel, y: ArrayLike, u: ArrayLike, max_lag: int = 25) -> dict:
    """The three fits and the residual correlations of `model` on the record `(y, u)`.

    **Returns:**

    A dict: `fit_one_step` (of `y`), `fit_increment` (of `y(k) - y(k-1)`), `fit_free_run`,
    `nsse_one_step` (NNSYSID's normalised SSE `sum e^2 / (2N)` in the model's scaled units),
    `rmse_one_step`, `rmse_free_run` (m), the arrays `y`, `yhat_one_step`, `y_free_run`, `e`,
    and the `correlations` entries, plus `frac_outside_ee` / `frac_outside_ue`: the share of
    nonzero lags outside the 95 % band.
    """
    y = jnp.asarray(y, dtype=float)
    u = jnp.asarray(u, dtype=float)
    lag = model.structure.max_lag
    _, _, u_lag, target = make_regressors(y, u, model.structure)
    yhat = model.predict_one_step(y, u)
    y_prev = y[lag - 1 : -1]
    free = model.simulate(y[:lag], u)
    e = np.asarray(target - yhat)
    corr = correlations(e, np.asarray(u_lag), max_lag)
    band = corr["band"]
    finite = bool(np.all(np.isfinite(np.asarray(free))))
    return {
        "fit_one_step": normalised_fit(target, yhat),
        "fit_increment": normalised_fit(target - y_prev, yhat - y_prev),
        "fit_free_run": normalised_fit(y[lag:], free[lag:]) if finite else float("-inf"),
        "nsse_one_step": float(np.sum((e / float(model.scaling.y_std)) ** 2) / (2 * e.shape[0])),
        "rmse_one_step": float(np.sqrt(np.mean(e**2))),
        "rmse_free_run": float(np.sqrt(np.mean((np.asarray(y[lag:]) - np.asarray(free[lag:])) ** 2))),
        "frac_outside_ee": float(np.mean(np.abs(corr["r_ee"][1:]) > band)),
        "frac_outside_ue": float(np.mean(np.abs(corr["r_ue"]) > band)),
        "y": np.asarray(target),
        "yhat_one_step": np.asarray(yhat),
        "y_free_run": np.asarray(free[lag:]),
        "e": e,
        **corr,
    }


def excitation_signal(key: PRNGKeyArray, settings: dict, n: int) -> Float[Array, " n"]:
    """The excitation of an `[identify]` settings dict at the model rate (`n` samples)."""
    if settings["signal"] == "prbs":
        return prbs(key, n, settings["amplitude"], settings["hold_min"])
    return multilevel_steps(key, n, settings["amplitude"], settings["hold_min"], settings["hold_max"])


def identify_solver(settings: dict, **overrides) -> Marq:
    """The `Marq` of an `[identify]` settings dict: `max_iter` and `weight_decay` from it, the
    row-by-row Jacobian (NNIOL's residuals are row-separable) and `marq`'s other defaults.

    **Arguments:**

    - `settings`: the resolved `[identify]` section.
    - `overrides`: further `Marq` fields (e.g. `callback`, `callback_every`).
    """
    return Marq(
        max_iter=settings["max_iter"],
        weight_decay=settings["weight_decay"],
        jacobian="rows",
        **overrides,
    )


def run_identification(
    plant: PlantParams,
    settings: dict,
    *,
    Ts: float = 1e-3,
    road: AbstractRoad | None = None,
    key: PRNGKeyArray,
    solver: Marq | None = None,
) -> dict:
    """Data generation, LM training and validation from an `[identify]` settings dict.

    **Arguments:**

    - `plant`: the true plant.
    - `settings`: the resolved `[identify]` section (the fields of `IdentifySettings`).
    - `Ts`: simulation sample time; the model runs at `settings["hold"] * Ts`.
    - `road`: road during data generation (default flat).
    - `key`: PRNG key; data and weights are functions of it alone.
    - `solver`: the `avss_jax.lm.Marq` that trains the model (default `identify_solver(settings)`);
      the `avss identify` CLI passes one with a progress callback.

    **Returns:**

    A dict: `model`, `result` (`RestartsResult`), `train`/`val` records, `validation` (see
    `validate`), `data` (the full-rate record), `data_status` and a JSON-ready `summary`.
    """
    from .nniol import NNIOLStructure, fit_nniol

    require_x64("run_identification")
    k_exc, k_ref, k_init = jr.split(key, 3)
    hold, n = settings["hold"], settings["n_samples"]
    exc = jnp.repeat(excitation_signal(k_exc, settings, n), hold)
    t_final = n * hold * Ts
    times = np.arange(settings["ref_period"], t_final, settings["ref_period"])
    amp = settings["ref_amplitude"]
    levels = np.asarray(jr.uniform(k_ref, (max(len(times), 1),), minval=-amp, maxval=amp))
    reference = StepSequence(list(times) or [0.0], list(levels[: max(len(times), 1)]))
    base = PID(
        Kp=settings["base_Kp"],
        Ti=settings["base_Ti"],
        Td=settings["base_Td"],
        alpha=0.047,
        u_max=plant.u_max,
        direction=-1.0,
    )
    data = generate_data(
        plant, exc, Ts=Ts, hold=hold, mode=settings["mode"], base=base, reference=reference, road=road
    )
    y, u = decimate(data["y"], hold), decimate(data["u"], hold)
    (yt, ut), (yv, uv) = split(y, u, settings["train_fraction"])
    structure = NNIOLStructure(**{k: settings[k] for k in NNIOLStructure().to_dict()})
    model, result = fit_nniol(
        yt,
        ut,
        structure,
        key=k_init,
        n_restarts=settings["n_restarts"],
        solver=identify_solver(settings) if solver is None else solver,
    )
    val = validate(model, yv, uv, settings["corr_lags"])
    train_fit = validate(model, yt, ut, settings["corr_lags"])
    phi_g0 = jnp.zeros(structure.n_phi_g)
    summary = {
        "Ts_model": hold * Ts,
        "structure": structure.to_dict(),
        "n_train": int(yt.shape[0]),
        "n_val": int(yv.shape[0]),
        "data": {
            "y_min": float(jnp.min(y)),
            "y_max": float(jnp.max(y)),
            "y_std": float(jnp.std(y)),
            "u_std": float(jnp.std(u)),
            "u_saturated_fraction": float(jnp.mean(jnp.abs(u) >= 0.999 * plant.u_max)),
        },
        "lm": {
            "best_cost": float(result.best.cost),
            "costs": np.asarray(result.costs).tolist(),
            "best_index": int(result.best_index),
            "n_iter": int(result.best.n_iter),
            "reason": int(result_code(result.best.result)),
        },
        "g_at_rest": float(model.g_value(phi_g0)),
        "train": {k: train_fit[k] for k in ("fit_one_step", "fit_increment", "fit_free_run")},
        "validation": {
            k: val[k]
            for k in (
                "fit_one_step",
                "fit_increment",
                "fit_free_run",
                "nsse_one_step",
                "rmse_one_step",
                "rmse_free_run",
                "frac_outside_ee",
                "frac_outside_ue",
            )
        },
        "settings": settings,
    }
    return {
        "model": model,
        "result": result,
        "train": (yt, ut),
        "val": (yv, uv),
        "validation": val,
        "data": data,
        "data_status": int(data["status"]),
        "summary": summary,
    }
