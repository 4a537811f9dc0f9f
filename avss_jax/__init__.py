"""avss_jax: the servo-hydraulic quarter-car active suspension of Pedro & Dahunsi (2011) in JAX.

**64-bit floats first.** The plant's states span ~16 orders of magnitude (metres of travel,
megapascals of pressure, a spool micrometre): float32 loses millimetres of travel. Importing
avss_jax changes nothing in the process (no `XLA_FLAGS`, no JAX option, no backend, no signal
handler), so a Python user switches float64 on before running anything:

```python
import jax

jax.config.update("jax_enable_x64", True)

import avss_jax as av

cfg, scen = av.load_config("configs/paper.toml", ["sim.t_final=2.0"])
sol, metrics = av.evaluate_jit(scen.plant, scen.road, scen.controllers["fbl_fast"],
                               scen.reference, scen.sim, scen.metrics)
print(float(metrics["J"]), float(metrics["rise_time_s"]))
```

The entry points (`simulate`, `evaluate`, `evaluate_batch`, `evaluate_members`,
`tune.tune`, `sweep.ChunkRunner`, the identification) raise a one-line `RuntimeError` saying
so when float64 is off. The `avss` command (`avss_jax._entry.main`) sets float64, XLA's flags
and the compilation cache itself, before JAX starts (`avss_jax._runtime`).

The names below are loaded on first use (`__getattr__`): `import avss_jax` costs a few
milliseconds and imports neither JAX nor NumPy, so that the `avss` command installs its signal
handlers before the heavy imports (`avss_jax/_entry.py`). `from avss_jax import X` and
`avss_jax.X` behave as ordinary imports.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# Public name -> the module that defines it (relative to this package).
_EXPORTS = {
    # configs
    "load_config": None,  # defined below
    "build": ".config",
    "resolve": ".config",
    "resolve_build": ".config",
    "Scenario": ".config",
    # plant and signals
    "PlantParams": ".model.params",
    "StepSequence": ".model.reference",
    "Prefilter": ".model.reference",
    "AbstractRoad": ".model.roads",
    "Flat": ".model.roads",
    "Bump": ".model.roads",
    "Step": ".model.roads",
    "Sine": ".model.roads",
    "ISO8608": ".model.roads",
    "ISO8608Road": ".model.roads",
    # simulation and metrics
    "Simulator": ".sim.simulator",
    "Solution": ".sim.simulate",
    "Status": ".sim.simulator",
    "simulate": ".sim.simulate",
    "simulate_jit": ".sim.simulate",
    "evaluate": ".sim.experiment",
    "evaluate_jit": ".sim.experiment",
    "MetricSettings": ".sim.metrics",
    "compute_metrics": ".sim.metrics",
    "evaluate_batch": ".sim.experiment",
    "batch_axes": ".sim.experiment",
    # controllers
    "AbstractController": ".controllers",
    "Measurement": ".controllers",
    "OpenLoop": ".controllers",
    "Passive": ".controllers",
    "PID": ".controllers.pid",
    "Relay": ".controllers.relay",
    "FBL": ".controllers.fbl",
    "lie_derivatives": ".controllers.fbl",
    "SkyFBL": ".controllers.fbl_sky",
    "NNFBL": ".controllers.nnfbl",
    "NNFBLContinuous": ".controllers.nnfbl_continuous",
    "NNTwoDOF": ".controllers.nnfbl_2dof",
    "NPC": ".controllers.npc",
    "Preview": ".controllers.preview",
    # ensembles, sweeps, tuning, identification
    "EnsembleSettings": ".sim.ensemble",
    "perturb": ".sim.ensemble",
    "evaluate_members": ".sim.ensemble",
    "plan_sweep": ".studies.sweep",
    "ChunkRunner": ".studies.sweep",
    "TuneSettings": ".studies.tune_settings",
    "run_identification": ".studies.identification",
}
# Modules by their public name: `avss_jax.tune` is `avss_jax.studies.tune`, the module whose
# `tune` function runs the tuner, and `avss_jax.sweep` the package of `plan_sweep` and `ChunkRunner`.
_MODULES = {
    "plant": ".model.plant",
    "ensemble": ".sim.ensemble",
    "sweep": ".studies.sweep",
    "tune": ".studies.tune",
    "identification": ".studies.identification",
    "config": ".config",
    "controllers": ".controllers",
}

__all__ = sorted([*_EXPORTS, *_MODULES])


def load_config(path: str, sets: list[str] | None = None):
    """Read a TOML experiment config (`configs/*.toml`), apply `--set`-style overrides and
    validate it, as `avss run CONFIG --set KEY=VALUE` does (`avss_jax.cli.common.read_config`).

    **Arguments:**

    - `path`: the TOML file. Relative model-file paths in it are taken relative to its folder.
    - `sets`: overrides, each `"dotted.key=VALUE"` (e.g. `"plant.ms=320"`), applied in order.

    **Returns:** `(cfg, scenario)`: the resolved config (a dict with every default filled in:
    written back out, it reproduces the run) and the `Scenario` built from it (`build`): plant,
    design model, road, reference, `Simulator`, `MetricSettings` and controllers by name.

    Raises `ConfigError` (a bad value, naming its key) or `UserError` (a missing or unreadable
    file), each with a one-line message.
    """
    # `import avss_jax` imports the standard library only (module docstring): the configs, JAX
    # and NumPy load on first use
    from .cli.common import read_config

    return read_config(path, sets, scenario=True)


def __getattr__(name: str):
    if name in _MODULES:
        return importlib.import_module(_MODULES[name], __name__)
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(where, __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from . import config as config
    from . import controllers as controllers
    from .config import Scenario as Scenario
    from .config import build as build
    from .config import resolve as resolve
    from .config import resolve_build as resolve_build
    from .controllers import AbstractController as AbstractController
    from .controllers import Measurement as Measurement
    from .controllers import OpenLoop as OpenLoop
    from .controllers import Passive as Passive
    from .controllers.fbl import FBL as FBL
    from .controllers.fbl import lie_derivatives as lie_derivatives
    from .controllers.fbl_sky import SkyFBL as SkyFBL
    from .controllers.nnfbl import NNFBL as NNFBL
    from .controllers.nnfbl_2dof import NNTwoDOF as NNTwoDOF
    from .controllers.nnfbl_continuous import NNFBLContinuous as NNFBLContinuous
    from .controllers.npc import NPC as NPC
    from .controllers.pid import PID as PID
    from .controllers.preview import Preview as Preview
    from .controllers.relay import Relay as Relay
    from .model import plant as plant
    from .model.params import PlantParams as PlantParams
    from .model.reference import Prefilter as Prefilter
    from .model.reference import StepSequence as StepSequence
    from .model.roads import ISO8608 as ISO8608
    from .model.roads import AbstractRoad as AbstractRoad
    from .model.roads import Bump as Bump
    from .model.roads import Flat as Flat
    from .model.roads import ISO8608Road as ISO8608Road
    from .model.roads import Sine as Sine
    from .model.roads import Step as Step
    from .sim import ensemble as ensemble
    from .sim.ensemble import EnsembleSettings as EnsembleSettings
    from .sim.ensemble import evaluate_members as evaluate_members
    from .sim.ensemble import perturb as perturb
    from .sim.experiment import batch_axes as batch_axes
    from .sim.experiment import evaluate as evaluate
    from .sim.experiment import evaluate_batch as evaluate_batch
    from .sim.experiment import evaluate_jit as evaluate_jit
    from .sim.metrics import MetricSettings as MetricSettings
    from .sim.metrics import compute_metrics as compute_metrics
    from .sim.simulate import Solution as Solution
    from .sim.simulate import simulate as simulate
    from .sim.simulate import simulate_jit as simulate_jit
    from .sim.simulator import Simulator as Simulator
    from .sim.simulator import Status as Status
    from .studies import identification as identification
    from .studies import sweep as sweep
    from .studies import tune as tune
    from .studies.identification import run_identification as run_identification
    from .studies.sweep import ChunkRunner as ChunkRunner
    from .studies.sweep import plan_sweep as plan_sweep
    from .studies.tune_settings import TuneSettings as TuneSettings
