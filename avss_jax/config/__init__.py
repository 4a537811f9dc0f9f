"""Experiment configs: a plain dict (parsed from TOML at the CLI edge) is validated strictly and
turned into the PyTrees that the simulator runs. No file I/O here (model files are read through
the `load` function the caller passes, `avss_jax.nn.model_files.load` by default).

The schema is the Modules' own (`avss_jax.model.schema`): each section or kind below names the class
whose fields are its keys, and `resolve` builds those classes, so their `__check_init__` is the
validation. Every config error is a `ConfigError` whose message starts with the dotted key it
concerns (`plant.ms: must be finite and > 0, got -1.0`), raised before any work starts.

| section | class | notes |
|---|---|---|
| `[plant]` | `PlantParams` | |
| `[model]` | `PlantParams` | every key optional: overrides of the design model |
| `[reference]` | `StepSequence` | `kind = "steps"` |
| `[road]` | `ROADS[kind]` | `kind`: flat, bump, step, sine, iso8608 |
| `[sim]` | `Simulator` | |
| `[metrics]` | `MetricSettings` | `u_max` defaults to `plant.u_max` |
| `[ensemble]` | `EnsembleSettings` | |
| `[[controllers]]` | `CONTROLLERS[kind]` | `name`, `kind`, then the class's keys |

`[sweep]`, `[tune]` and `[identify]` belong to the commands of those names (`avss_jax.studies.sweep`,
`avss_jax.studies.tune`, `avss_jax.cli.identify`); `resolve` checks only that they are tables.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import os.path
from typing import Any

from ..controllers import AbstractController, OpenLoop, Passive
from ..controllers._base import AbstractControllerConfig, BuildContext
from ..controllers.fbl import FBLConfig
from ..controllers.fbl_sky import SkyFBLConfig, TwoDOFFBLConfig
from ..controllers.nnfbl import NNFBLConfig
from ..controllers.nnfbl_2dof import NNTwoDOFConfig
from ..controllers.nnfbl_continuous import NNFBLContinuousConfig
from ..controllers.npc import NPCConfig
from ..controllers.pid import PID
from ..controllers.preview import Preview
from ..model.params import ParameterError, PlantParams
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad, Bump, Flat, ISO8608Road, Sine, Step
from ..model.schema import ConfigError, construct, esc, keys_of, read, show
from ..nn.model_files import load as load_model_file
from ..sim.ensemble import EnsembleSettings
from ..sim.metrics import MetricSettings
from ..sim.simulator import Simulator

__all__ = ["ConfigError", "Scenario", "resolve", "resolve_build", "build", "apply_set", "absolutize_paths"]

# The config classes of each section and kind (module docstring). A new kind is one entry here.
SECTIONS = {
    "plant": PlantParams,
    "model": PlantParams,
    "sim": Simulator,
    "metrics": MetricSettings,
    "ensemble": EnsembleSettings,
}
REFERENCES = {"steps": StepSequence}
ROADS = {"flat": Flat, "bump": Bump, "step": Step, "sine": Sine, "iso8608": ISO8608Road}
CONTROLLERS = {
    "none": OpenLoop,
    "passive": Passive,  # the actuator bypassed, Table 1 spring and damper only
    "pid": PID,
    "fbl": FBLConfig,
    "fbl_sky": SkyFBLConfig,  # FBL of travel minus `sky` x the centre-of-mass velocity
    "fbl_2dof": TwoDOFFBLConfig,  # the same, damping the road's bounce and not the reference's
    "nnfbl": NNFBLConfig,
    "npc": NPCConfig,
    "nnfbl_continuous": NNFBLContinuousConfig,
    "nnfbl_2dof": NNTwoDOFConfig,  # fbl_2dof with Lie networks for Lf^4 h and/or Lg Lf^3 h
    "preview": Preview,  # a comfort law: state feedback plus the road ahead
}
# Sections that other commands own; `avss run` validates them only as tables.
FOREIGN_SECTIONS = ("sweep", "tune", "identify")
SECTION_NAMES = (
    "plant",
    "model",
    "road",
    "reference",
    "sim",
    "metrics",
    "ensemble",
    "controllers",
    *FOREIGN_SECTIONS,
)


def key_class(cfg: dict, key: str):
    """The config class that reads `key` (`section.key` or `controllers.NAME.key`) in the
    resolved config `cfg`, and the field name: `(cls, field)`. Raises `ConfigError`."""
    parts = key.split(".")
    if parts[0] == "controllers":
        if len(parts) != 3:
            raise ConfigError(f"{esc(key)}: expected controllers.NAME.key")
        kinds = {c["name"]: c["kind"] for c in cfg["controllers"]}
        if parts[1] not in kinds:
            raise ConfigError(f"{esc(key)}: no controller named {parts[1]!r}")
        return CONTROLLERS[kinds[parts[1]]], parts[2]
    if len(parts) != 2:
        raise ConfigError(f"{esc(key)}: expected section.key")
    sec, name = parts
    if sec == "road":
        return ROADS[cfg["road"]["kind"]], name
    if sec == "reference":
        return REFERENCES[cfg["reference"]["kind"]], name
    if sec not in SECTIONS:
        raise ConfigError(f"{esc(sec)}: unknown section (known: {', '.join(SECTION_NAMES)})")
    return SECTIONS[sec], name


# Where each argument of `avss_jax.sim.experiment.evaluate` sits, for `sweep_targets`.
EVAL_ARGS = ("plant", "road", "controller", "reference", "sim", "metrics")
# `PlantParams.smoothed()` sets these on the design model: `plant.eps_*` do not reach it.
_SMOOTHED = tuple(p for p in inspect.signature(PlantParams.smoothed).parameters if p != "self")


def sweep_targets(cfg: dict, key: str, name: str, controller) -> tuple[str, ...]:
    """The leaves that `build` sets from a float `key`, as dotted paths into the `evaluate`
    arguments of controller `name` (`EVAL_ARGS`: `"plant.ms"`, `"controller.model.ms"`, ...),
    for the resolved `cfg` and the built `controller`. This is `build` read backwards, written
    once: a field's key sets that field; the design model of a controller that has one follows
    `plant.F` unless `[model]` pins `F` (or `smoothed()` sets it); `plant.u_max` is also the
    default `u_max` of the metrics and of every controller that does not set its own; a
    controller key sets its own controller only, at `SWEEP_PATHS.get(key, key)` of its config
    class. `avss_jax.studies.sweep.plan` checks that each target holds the swept value."""
    sec, *rest = key.split(".")
    field = rest[-1]
    has_model = isinstance(getattr(controller, "model", None), PlantParams)
    entry = next(c for c in cfg["controllers"] if c["name"] == name)
    if sec == "controllers":
        if rest[0] != name:
            return ()
        path = getattr(CONTROLLERS[entry["kind"]], "SWEEP_PATHS", {}).get(field, field)
        return (f"controller.{path}",)
    if sec == "model":
        return (f"controller.model.{field}",) if has_model else ()
    if sec != "plant":
        return (f"{sec}.{field}",)
    out = [f"plant.{field}"]
    if has_model and field not in cfg["model"] and field not in _SMOOTHED:
        out.append(f"controller.model.{field}")
    if field == "u_max":
        if entry.get("u_max") is None and hasattr(controller, "u_max"):
            out.append("controller.u_max")
        if cfg["metrics"].get("u_max") is None:
            out.append("metrics.u_max")
    return tuple(out)


def _path_keys(raw: dict):
    """`(table, key)` for every "path" key given in a raw config."""
    ctrls = raw.get("controllers")
    for c in ctrls if isinstance(ctrls, list) else []:
        if isinstance(c, dict) and _is_kind(c.get("kind"), CONTROLLERS):
            for k, key in keys_of(CONTROLLERS[c["kind"]]).items():
                if key.kind == "path":
                    yield c, k


def absolutize_paths(raw: dict, base: str) -> dict:
    """A copy of `raw` with every relative "path" value (e.g. `controllers.NAME.model_file`)
    joined to the folder `base` (string operations only, no I/O). The CLI calls it with the
    config file's folder for the file's values, then with the working directory for `--set`
    values, so a config runs from any folder and its resolved copy holds absolute paths."""
    raw = copy.deepcopy(raw)
    if not isinstance(raw, dict):
        return raw
    for table, k in _path_keys(raw):
        v = table.get(k)
        if isinstance(v, str) and v.strip() and not os.path.isabs(v):
            table[k] = os.path.normpath(os.path.join(base, os.path.expanduser(v)))
    return raw


def _is_kind(kind: Any, registry: dict) -> bool:
    """`kind` names an entry of `registry`: a string first (a list or a table from TOML is not
    hashable, so it is checked before any lookup)."""
    return isinstance(kind, str) and kind in registry


def _kind_table(section: str, given: Any, registry: dict, default: str) -> dict:
    if not isinstance(given, dict):
        raise ConfigError(f"{section}: expected a table, got {show(given)}")
    given = dict(given)
    kind = given.pop("kind", default)
    if not _is_kind(kind, registry):
        raise ConfigError(f"{section}.kind: must be one of {', '.join(registry)}, got {show(kind)}")
    return {"kind": kind, **read(registry[kind], given, section)}


# A controller's name becomes file names (`figures/travel_NAME.png`, the longest): with it, they
# fit the 255-byte limit on a file name of every common filesystem.
NAME_BYTES = 255 - len("travel_.png")


def _short(value: Any, n: int = 40) -> str:
    """`show(value)`, a long one cut to its first `n` characters."""
    text = show(value)
    return text if len(text) <= n + 3 else text[:n] + "..."


def resolve(raw: dict[str, Any], load=None) -> dict[str, Any]:
    """Validate a config dict and fill in every default. Raises `ConfigError`.

    **Arguments:**

    - `raw`: the config as parsed from TOML (sections as in the module docstring).
    - `load`: reads the NN controllers' model files (default `avss_jax.nn.model_files.load`).

    **Returns:** the resolved config dict. It is complete: writing it back out reproduces the
    run.
    """
    return resolve_build(raw, load)[0]


def resolve_build(raw: dict[str, Any], load=None) -> tuple[dict[str, Any], Scenario]:
    """`resolve` and `build` in one: the scenario that validation builds is the one returned.

    **Arguments:** as `resolve`.

    **Returns:** `(cfg, scenario)`: the resolved config and its `Scenario`.
    """
    if not isinstance(raw, dict):
        raise ConfigError("config: expected a table")
    for k in raw:
        if k not in SECTION_NAMES:
            raise ConfigError(f"{esc(k)}: unknown section (known: {', '.join(SECTION_NAMES)})")
    cfg: dict[str, Any] = {}
    for sec in ("plant", "model", "reference", "sim", "metrics", "ensemble"):
        if sec == "reference":
            cfg[sec] = _kind_table(sec, raw.get(sec, {}), REFERENCES, "steps")
        else:
            cfg[sec] = read(SECTIONS[sec], raw.get(sec, {}), sec, optional=sec == "model")
    cfg["road"] = _kind_table("road", raw.get("road", {"kind": "bump"}), ROADS, "bump")
    ctrls = raw.get("controllers", [{"name": "none", "kind": "none"}])
    if not isinstance(ctrls, list) or not ctrls:
        raise ConfigError("controllers: expected a non-empty array of tables [[controllers]]")
    cfg["controllers"] = []
    names = set()
    for i, c in enumerate(ctrls):
        if not isinstance(c, dict):
            raise ConfigError(f"controllers[{i}]: expected a table")
        c = dict(c)
        name = c.pop("name", None)
        kind = c.pop("kind", None)
        if not isinstance(name, str) or not name.isidentifier():
            raise ConfigError(f"controllers[{i}].name: expected an identifier, got {_short(name)}")
        if len(name.encode()) > NAME_BYTES:
            raise ConfigError(
                f"controllers[{i}].name: at most {NAME_BYTES} bytes (it names the file "
                f"figures/travel_NAME.png), got {len(name.encode())}: {_short(name)}"
            )
        if name in names:
            raise ConfigError(f"controllers.{name}: duplicate controller name")
        names.add(name)
        if not _is_kind(kind, CONTROLLERS):
            raise ConfigError(
                f"controllers.{name}.kind: must be one of {', '.join(CONTROLLERS)}, got {show(kind)}"
            )
        cfg["controllers"].append(
            {"name": name, "kind": kind, **read(CONTROLLERS[kind], c, f"controllers.{name}")}
        )
    for sec in FOREIGN_SECTIONS:
        if sec in raw:
            if not isinstance(raw[sec], dict):
                raise ConfigError(f"{sec}: expected a table")
            cfg[sec] = copy.deepcopy(raw[sec])
    return cfg, build(cfg, load)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Everything one `avss run` simulates: the PyTrees built from a resolved config."""

    plant: PlantParams
    model: PlantParams
    road: AbstractRoad
    reference: StepSequence
    sim: Simulator
    metrics: MetricSettings
    controllers: dict[str, AbstractController]


def _make(cls, table: dict, where: str, context: dict | None = None):
    """The instance of `cls` from a resolved table, keys of its `CONTEXT_KEYS` left unset taking
    the context's value."""
    values = {k: v for k, v in table.items() if k not in ("kind", "name")}
    for k in getattr(cls, "CONTEXT_KEYS", ()):
        if values.get(k) is None:
            values[k] = (context or {})[k]
    return construct(cls, where, **values)


def build_road(road: dict) -> AbstractRoad:
    """The road of a resolved `[road]` table."""
    out = _make(ROADS[road["kind"]], road, "road")
    return out.build() if isinstance(out, ISO8608Road) else out


def build_controller(c: dict, ctx: BuildContext) -> AbstractController:
    """The controller of a resolved `[[controllers]]` entry."""
    where = f"controllers.{c['name']}"
    cls = CONTROLLERS[c["kind"]]
    made = _make(cls, c, where, {"u_max": ctx.u_max})
    if not isinstance(made, AbstractControllerConfig):
        return made

    def load(kind, key, path):
        return ctx.load(kind, f"{where}.{key}", path)

    try:
        return made.build(dataclasses.replace(ctx, load=load))
    except ParameterError as e:
        raise ConfigError(f"{where}.{e.field}: {e.detail}") from None


def build(cfg: dict, load=None) -> Scenario:
    """Turn a resolved config into a `Scenario`.

    **Arguments:**

    - `cfg`: a resolved config (`resolve`).
    - `load`: reads the NN controllers' model files (below).

    **Returns:** the `Scenario`: plant, design model, road, reference, `Simulator`,
    `MetricSettings` and the controllers by name.

    The controllers' design model is `[plant]` with the smoothing of `PlantParams.smoothed()`,
    overridden key by key by `[model]` (so a sweep or `--set` of `plant.ms` moves the model too,
    unless `[model]` pins it: set `model.ms` to study a mismatched model). `load` reads the NN
    controllers' model files (`BuildContext.load`; default `avss_jax.nn.model_files.load`).
    """
    if load is None:
        load = load_model_file
    plant = construct(SECTIONS["plant"], "plant", **cfg["plant"])
    base = plant.smoothed()
    model_vals = {f: getattr(base, f) for f in keys_of(SECTIONS["model"])}
    model_vals.update({k: v for k, v in cfg["model"].items() if v is not None})
    model = construct(SECTIONS["model"], "model", **model_vals)
    u_max = cfg["plant"]["u_max"]
    sim = _make(Simulator, cfg["sim"], "sim")
    metrics = _make(MetricSettings, cfg["metrics"], "metrics", {"u_max": u_max})
    ref = _make(REFERENCES[cfg["reference"]["kind"]], cfg["reference"], "reference")
    _make(EnsembleSettings, cfg["ensemble"], "ensemble")
    ctx = BuildContext(model=model, u_max=u_max, Ts=cfg["sim"]["Ts"], load=load)
    ctrls = {c["name"]: build_controller(c, ctx) for c in cfg["controllers"]}
    return Scenario(plant, model, build_road(cfg["road"]), ref, sim, metrics, ctrls)


def apply_set(raw: dict, assignment: str, parse_value) -> dict:
    """Apply one `--set section.key=value` (or `controllers.NAME.key=value`) to a raw config.

    `parse_value` turns the text after `=` into a value (the CLI parses it as TOML).
    """
    if "=" not in assignment:
        raise ConfigError(f"--set {esc(assignment)}: expected section.key=value")
    path, text = assignment.split("=", 1)
    path = path.strip()
    parts = path.split(".")
    where = f"--set {esc(path)}"
    try:
        value = parse_value(text.strip())
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    raw = copy.deepcopy(raw)
    if parts[0] == "controllers":
        if len(parts) != 3:
            raise ConfigError(f"{where}: expected controllers.NAME.key")
        ctrls = raw.get("controllers", [])
        if not isinstance(ctrls, list):
            raise ConfigError(
                f"{where}: controllers is not an array of tables [[controllers]] "
                f"(the config has controllers = {_short(ctrls)})"
            )
        for i, c in enumerate(ctrls):
            if not isinstance(c, dict):
                raise ConfigError(f"{where}: controllers[{i}] is not a table (got {_short(c)})")
            if c.get("name") == parts[1]:
                c[parts[2]] = value
                return raw
        raise ConfigError(f"{where}: no controller named {parts[1]!r}")
    if len(parts) != 2:
        raise ConfigError(f"{where}: expected section.key")
    if parts[0] not in SECTION_NAMES:
        raise ConfigError(f"{esc(parts[0])}: unknown section (known: {', '.join(SECTION_NAMES)})")
    table = raw.setdefault(parts[0], {})
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: {parts[0]} is not a table (the config has {parts[0]} = {_short(table)})")
    table[parts[1]] = value
    return raw
