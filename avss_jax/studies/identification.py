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
from jaxtyping import PRNGKeyArray

from .._x64 import require_x64
from ..controllers.pid import PID
from ..model.params import MAX_SAMPLES, ParameterError, PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from ..nn.lm import Marq, result_code
from ..nn.nniol import NNIOLStructure
from ..nn.nniol_fit import fit_nniol
from .identification_data import decimate, excitation_signal, generate_data, split
from .identification_validate import validate

__all__ = [
    "IdentifySettings",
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
    - `solver`: the `avss_jax.nn.lm.Marq` that trains the model (default `identify_solver(settings)`);
      the `avss identify` CLI passes one with a progress callback.

    **Returns:**

    A dict: `model`, `result` (`RestartsResult`), `train`/`val` records, `validation` (see
    `validate`), `data` (the full-rate record), `data_status` and a JSON-ready `summary`.
    """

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
