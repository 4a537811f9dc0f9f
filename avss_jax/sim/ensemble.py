"""Perturbation ensembles: how far a result moves under last-bit noise. Core: no I/O.

The closed loops through the eq (5) bump saturate the valve and are chaotic (docs/model.md#chaos): a
last-bit change of one parameter moves the FBL travel by far more than rounding. The metric of a
single run is then one draw from a distribution whose width is set by the loop, not by the parameter, and a
"meets the requirements" decided by a few milliseconds of rise time may flip on another CPU or
after a harmless change of the compiled code. The ensemble stands in for those machines: `n`
copies of the plant with every `PlantParams` field scaled by `1 + rel z` and the initial state
moved by `rel z` times a scale per state (0.1 m, 0.1 m, 1 m/s, 1 m/s, `Ps`, `x6_max`), with
`z ~ U(-1, 1)` seeded, run as one vmapped batch.

`spread` reduces the members' metrics to min / median / max per metric and counts the members
that meet the requirements; `verdict` is `"met"` when the nominal run and every member meet
them, `"not met"` when none does, and `"fragile"` otherwise (a "meets" that flips under 1e-9
relative noise is not a result).
"""

from __future__ import annotations

import dataclasses
import zlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._x64 import require_x64
from ..model.params import ParameterError, PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from .experiment import batch_axes, evaluate_batch
from .loop import no_axes
from .metrics import MetricSettings
from .simulator import Simulator

MAX_ENSEMBLE = 1024  # members of `[ensemble]`: one vmapped batch per controller


class EnsembleSettings(eqx.Module):
    """The `[ensemble]` config section (`avss run --ensemble N`): every controller also runs
    under `n` copies of the plant and initial state perturbed by `rel` (relative, `perturb`)
    with `seed`, and the metrics report their spread. `n = 0`: no ensemble."""

    n: int = 0
    rel: float = 1e-9
    seed: int = 0

    def __check_init__(self):
        if not 0 <= self.n <= MAX_ENSEMBLE:
            raise ParameterError("n", f"must be in 0..{MAX_ENSEMBLE}, got {self.n}")
        if not 0 <= self.rel <= 0.1:
            raise ParameterError("rel", f"must be in [0, 0.1], got {self.rel}")
        if self.seed < 0:
            raise ParameterError("seed", f"must be >= 0, got {self.seed}")


def perturb(
    plant: PlantParams, n: int, rel: float = 1e-9, seed: int = 0
) -> tuple[PlantParams, Float[Array, "n 6"]]:
    """`n` perturbed copies of `plant` and `n` initial states (module docstring).

    **Arguments:**

    - `plant`: the nominal plant.
    - `n`: the number of members.
    - `rel`: the relative perturbation (every traced field scaled by `1 + rel z`, `z ~ U(-1, 1)`);
      `rel = 0` gives `n` exact copies at rest.
    - `seed`: the seed of the draws (each field has its own stream, keyed by its name).

    **Returns:** `(plants, x0)`: a `PlantParams` whose leaves have a leading axis of `n`, and
    the `(n, 6)` initial states.
    """
    # the traced fields (a static one, `tyre`, selects the program and is not perturbed)
    fields = [f.name for f in dataclasses.fields(plant) if f.init and not f.metadata.get("static", False)]
    kp, kx = jax.random.split(jax.random.key(seed))

    def z(name):  # one stream per field, keyed by its name: a new field leaves the others' draws
        return jax.random.uniform(
            jax.random.fold_in(kp, zlib.crc32(name.encode())), (n,), minval=-1.0, maxval=1.0
        )

    values = {f: jnp.asarray(getattr(plant, f)) * (1.0 + rel * z(f)) for f in fields}
    plants = dataclasses.replace(plant, **values)
    scale = jnp.stack([0.1, 0.1, 1.0, 1.0, plant.Ps, plant.x6_max])
    x0 = rel * scale * jax.random.uniform(kx, (n, 6), minval=-1.0, maxval=1.0)
    return plants, x0


def members_metrics(plants, x0, road, controller, reference, sim, settings) -> dict[str, Array]:
    """`evaluate_members`, not jitted (`avss run` compiles it through `cli.programs`): one
    component-major batch (`evaluate_batch`) over the members' plants and initial states."""
    n = int(jnp.shape(x0)[0])
    axes = (batch_axes(plants, lambda p: p), no_axes(road), no_axes(controller), no_axes(reference))
    return evaluate_batch(plants, road, controller, reference, sim, settings, x0, batch=n, axes=axes)


_evaluate_members = eqx.filter_jit(members_metrics)


def evaluate_members(
    plants: PlantParams,
    x0: Float[Array, "n 6"],
    road: AbstractRoad,
    controller,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
) -> dict[str, Array]:
    """The metrics of `compute_metrics` for each member (one vmapped, jitted batch).

    **Arguments:** `plants`, `x0` as `perturb` returns them; `road`, `controller`, `reference`,
    `sim` as `simulate`; `settings`, the `MetricSettings`.

    **Returns:** the dict of `compute_metrics`, each value of shape `(n,)`.
    """
    require_x64("evaluate_members")
    return _evaluate_members(plants, x0, road, controller, reference, sim, settings)


SPREAD_KEYS = (
    "J",
    "rise_time_s",
    "overshoot_pct",
    "steady_state_error_pct",
    "control_peak_pct",
    "travel_max",
    "settle_dev",
)


def _finite(v) -> float | None:
    return float(v) if np.isfinite(v) else None


def spread(members: dict[str, Array], nominal_meets: bool) -> dict:
    """min / median / max of each metric over the members (NaN, i.e. a step that never rose, counts
    as +inf: the worst; reported as None), the number meeting the requirements, and the verdict."""
    out = {"n": int(np.shape(members["J"])[0])}
    for k in SPREAD_KEYS:
        a = np.asarray(members[k], dtype=float)
        a = np.where(np.isnan(a), np.inf, a)
        out[k] = {q: _finite(f(a)) for q, f in (("min", np.min), ("median", np.median), ("max", np.max))}
    meets = np.asarray(members["meets_requirements"], dtype=bool)
    ok = np.asarray(members["status"]) == 0
    out["n_meet"] = int(meets.sum())
    out["n_ok"] = int(ok.sum())
    if nominal_meets and meets.all():
        out["verdict"] = "met"
    elif not nominal_meets and not meets.any():
        out["verdict"] = "not met"
    else:
        out["verdict"] = "fragile"
    return out
