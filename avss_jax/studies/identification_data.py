"""The identification's data: the excitation signals (`multilevel_steps`, `prbs`,
`excitation_signal`), the closed-loop experiment that records them (`generate_data`), and
decimation and the train/validation split. Core: no file I/O.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ..controllers import AbstractController
from ..controllers.excited import Excited
from ..controllers.pid import PID
from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad, Flat
from ..sim.simulate import simulate
from ..sim.simulator import Simulator

__all__ = [
    "multilevel_steps",
    "prbs",
    "generate_data",
    "decimate",
    "split",
]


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


def excitation_signal(key: PRNGKeyArray, settings: dict, n: int) -> Float[Array, " n"]:
    """The excitation of an `[identify]` settings dict at the model rate (`n` samples)."""
    if settings["signal"] == "prbs":
        return prbs(key, n, settings["amplitude"], settings["hold_min"])
    return multilevel_steps(key, n, settings["amplitude"], settings["hold_min"], settings["hold_max"])
