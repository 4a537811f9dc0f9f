"""Experiment configs: a plain dict (parsed from TOML at the CLI edge) is validated strictly and
turned into the PyTrees that the simulator runs. No file I/O here.

Every config error is a `ConfigError` whose message starts with the dotted key it concerns
(`plant.ms: must be finite and > 0, got -1.0`), raised before any work starts.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from functools import partial
from typing import Any

import jax
import numpy as np

from .controllers import AbstractController, OpenLoop, Passive
from .controllers.fbl import FBL, PAPER_POLES, poles_to_arrays
from .controllers.fbl_sky import SkyFBL
from .controllers.pid import PID
from .metrics import MetricSettings
from .params import ParameterError, PlantParams
from .reference import DEFAULT_STEP_LEVELS, DEFAULT_STEP_TIMES, Prefilter, StepSequence
from .roads import GD0_MAX, ISO8608, ISO8608_CLASSES, AbstractRoad, Bump, Flat, Sine, Step
from .simulate import ADAPTIVE_ONLY, SOLVERS, Simulator


class ConfigError(ValueError):
    """An invalid config. The message names the key."""


_PLANT_FIELDS = [f.name for f in dataclasses.fields(PlantParams)]
_PLANT_DEFAULTS = {f.name: float(f.default) for f in dataclasses.fields(PlantParams)}

# Key schemas: name -> (type, default). Types: float, int, str, bool, "floats", "poles".
SCHEMA: dict[str, dict[str, tuple]] = {
    "plant": {k: (float, v) for k, v in _PLANT_DEFAULTS.items()},
    "model": {k: (float, None) for k in _PLANT_FIELDS},
    "reference": {
        "kind": (str, "steps"),
        "times": ("floats", list(DEFAULT_STEP_TIMES)),
        "levels": ("floats", list(DEFAULT_STEP_LEVELS)),
    },
    "sim": {
        "t_final": (float, 5.0),
        "Ts": (float, 1e-3),
        "solver": (str, "rk4"),
        "n_sub": (int, 1),
        "adaptive": (bool, False),
        "rtol": (float, 1e-8),
        "atol": (float, 1e-10),
        "travel_limit": (float, 0.1),
    },
    "metrics": {
        "y_max": (float, 0.1),
        "u_max": (float, None),  # default: plant.u_max
        "rise_max": (float, 0.1),
        "overshoot_max": (float, 5.0),
        "step_window": (float, 0.7),
    },
    # `avss run --ensemble N` (issue 11): every controller also runs under `n` copies of the plant
    # and initial state perturbed by `rel` (relative), and the metrics report their spread.
    "ensemble": {"n": (int, 0), "rel": (float, 1e-9), "seed": (int, 0)},
}

ROAD_SCHEMAS = {
    "flat": {},
    "bump": {"a": (float, 0.11), "V": (float, 30.0), "lam": (float, 7.5), "t_start": (float, 1.25)},
    "step": {"height": (float, 0.02), "t_start": (float, 1.0)},
    "sine": {"amplitude": (float, 0.01), "freq": (float, 1.5), "t_start": (float, 0.0)},
    "iso8608": {
        "road_class": (str, "C"),
        # issue 17: the roughness Gd(n0) in m^3, traced (a sweep axis); given, it replaces the
        # class's geometric mean (the class then names only the default)
        "Gd0": (float, None),
        "V": (float, 30.0),
        "seed": (int, 0),
        "n_terms": (int, 200),
        "t_fade": (float, 0.5),
    },
}

CONTROLLER_SCHEMAS = {
    "none": {},
    "passive": {},  # issue 17: the actuator bypassed, Table 1 spring and damper only
    "pid": {
        "Kp": (float, 3.0),
        "Ti": (float, 0.0133),
        "Td": (float, 3.8404e-3),
        "alpha": (float, 0.047),
        "direction": (float, -1.0),
        "saturate": (bool, True),
        "u_max": (float, None),
    },
    "fbl": {
        "poles": ("poles", [list(p) for p in PAPER_POLES]),
        "prefilter_pole": (float, 60.0),
        "g_floor": (float, 0.3),
        "saturate": (bool, True),
        "u_max": (float, None),
        "feedforward_w": (bool, False),
    },
}
# issue 17: FBL of travel minus `sky` x the centre-of-mass velocity (avss_jax/controllers/fbl_sky.py)
CONTROLLER_SCHEMAS["fbl_sky"] = {**CONTROLLER_SCHEMAS["fbl"], "sky": (float, 0.0285)}


def _register_plugin_controllers():
    """Controller kinds defined outside this module: a module `avss_jax.controllers.<kind>` that
    defines `CONFIG_SCHEMA` (key -> (type, default)), `check(key, c)` (raise ConfigError) and
    `from_config(c, model, u_max, Ts) -> AbstractController`."""
    import importlib

    found = {}
    for kind in ("nnfbl", "npc", "nnfbl_continuous"):
        try:
            found[kind] = importlib.import_module(f"avss_jax.controllers.{kind}")
        except ModuleNotFoundError as e:
            if e.name != f"avss_jax.controllers.{kind}":
                raise
            continue
        CONTROLLER_SCHEMAS[kind] = found[kind].CONFIG_SCHEMA
    return found


PLUGIN_CONTROLLERS = _register_plugin_controllers()

MAX_ENSEMBLE = 1024  # members of `[ensemble]`: one vmapped batch per controller

# Sections that other commands own; `avss run` validates them only as tables.
FOREIGN_SECTIONS = ("sweep", "tune", "identify")
SECTIONS = (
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


# Bounds on what a config may ask for (issue 14), each stated once. A trajectory holds about
# 11 float64 values per sample (x, y, u, w, y_ref, t): 1e6 samples are ~88 MB per controller.
MAX_SAMPLES = 1_000_000  # sim.t_final / sim.Ts (and identify.n_samples x identify.hold)
MAX_N_SUB = 1000  # solver steps per sample
MAX_SOLVER_STEPS = 100_000_000  # samples x n_sub, ~100 s of RK4 for one trajectory
MAX_ISO_TERMS = 10_000  # road.n_terms: every solver stage sums them
_INT_RANGE = 2**63 - 1  # integers are int64 inside JAX


def _check_value(key: str, kind, value):
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {type(value).__name__} {value!r}")
        if abs(value) > _INT_RANGE:
            raise ConfigError(f"{key}: integer out of range (|value| < 2^63), got {value}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if kind is str or kind == "path":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {type(value).__name__} {value!r}")
        if kind == "path" and not value.strip():
            raise ConfigError(f"{key}: expected a file path, got an empty string")
        return value
    if kind == "floats":
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list of numbers, got {value!r}")
        return [_check_value(f"{key}[{i}]", float, v) for i, v in enumerate(value)]
    if kind == "poles":
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list of poles (numbers or [re, im] pairs)")
        out = []
        for i, p in enumerate(value):
            if isinstance(p, list):
                if len(p) != 2:
                    raise ConfigError(f"{key}[{i}]: a complex pole is [re, im], got {p!r}")
                out.append([_check_value(f"{key}[{i}]", float, v) for v in p])
            else:
                out.append(_check_value(f"{key}[{i}]", float, p))
        return out
    raise AssertionError(kind)


def _path_schemas(raw: dict):
    """`(table, schema)` for every table of a raw config whose schema may hold a "path" key."""
    for sec, schema in SCHEMA.items():
        if isinstance(raw.get(sec), dict):
            yield raw[sec], schema
    road = raw.get("road")
    if isinstance(road, dict) and road.get("kind", "bump") in ROAD_SCHEMAS:
        yield road, ROAD_SCHEMAS[road.get("kind", "bump")]
    ctrls = raw.get("controllers")
    for c in ctrls if isinstance(ctrls, list) else []:
        if isinstance(c, dict) and c.get("kind") in CONTROLLER_SCHEMAS:
            yield c, CONTROLLER_SCHEMAS[c["kind"]]


def absolutize_paths(raw: dict, base: str) -> dict:
    """A copy of `raw` with every relative "path" value (e.g. `controllers.NAME.model_file`)
    joined to the folder `base` (string operations only, no I/O). The CLI calls it with the
    config file's folder for the file's values, then with the working directory for `--set`
    values, so a config runs from any folder and its resolved copy holds absolute paths."""
    import os.path

    raw = copy.deepcopy(raw)
    if not isinstance(raw, dict):
        return raw
    for table, schema in _path_schemas(raw):
        for k, (kind, _) in schema.items():
            v = table.get(k)
            if kind == "path" and isinstance(v, str) and v.strip() and not os.path.isabs(v):
                table[k] = os.path.normpath(os.path.join(base, os.path.expanduser(v)))
    return raw


def _fill(section: str, schema: dict, given: dict) -> dict:
    if not isinstance(given, dict):
        raise ConfigError(f"{section}: expected a table, got {given!r}")
    out = {}
    for k, v in given.items():
        if k not in schema:
            raise ConfigError(f"{section}.{k}: unknown key (known: {', '.join(sorted(schema))})")
        out[k] = _check_value(f"{section}.{k}", schema[k][0], v)
    for k, (_, default) in schema.items():
        if k not in out and default is not None:
            out[k] = copy.deepcopy(default)
    return out


def resolve(raw: dict[str, Any]) -> dict[str, Any]:
    """Validate a config dict and fill in every default. Raises `ConfigError`.

    The result is complete: writing it back out reproduces the run.
    """
    if not isinstance(raw, dict):
        raise ConfigError("config: expected a table")
    for k in raw:
        if k not in SECTIONS:
            raise ConfigError(f"{k}: unknown section (known: {', '.join(SECTIONS)})")
    cfg: dict[str, Any] = {}
    for sec in ("plant", "model", "reference", "sim", "metrics", "ensemble"):
        cfg[sec] = _fill(sec, SCHEMA[sec], raw.get(sec, {}))
    road = dict(raw.get("road", {"kind": "bump"}))
    kind = road.pop("kind", "bump")
    if kind not in ROAD_SCHEMAS:
        raise ConfigError(f"road.kind: must be one of {', '.join(ROAD_SCHEMAS)}, got {kind!r}")
    cfg["road"] = {"kind": kind, **_fill("road", ROAD_SCHEMAS[kind], road)}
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
            raise ConfigError(f"controllers[{i}].name: expected an identifier, got {name!r}")
        if name in names:
            raise ConfigError(f"controllers.{name}: duplicate controller name")
        names.add(name)
        if kind not in CONTROLLER_SCHEMAS:
            raise ConfigError(
                f"controllers.{name}.kind: must be one of {', '.join(CONTROLLER_SCHEMAS)}, got {kind!r}"
            )
        body = _fill(f"controllers.{name}", CONTROLLER_SCHEMAS[kind], c)
        cfg["controllers"].append({"name": name, "kind": kind, **body})
    for sec in FOREIGN_SECTIONS:
        if sec in raw:
            if not isinstance(raw[sec], dict):
                raise ConfigError(f"{sec}: expected a table")
            cfg[sec] = copy.deepcopy(raw[sec])
    _check_semantics(cfg)
    return cfg


def _check_semantics(cfg):
    sim = cfg["sim"]
    if sim["Ts"] <= 0:
        raise ConfigError(f"sim.Ts: must be > 0, got {sim['Ts']}")
    if sim["t_final"] < sim["Ts"]:
        raise ConfigError(f"sim.t_final: must be >= sim.Ts, got {sim['t_final']}")
    if sim["solver"] not in SOLVERS:
        raise ConfigError(f"sim.solver: must be one of {', '.join(SOLVERS)}, got {sim['solver']!r}")
    if sim["solver"] in ADAPTIVE_ONLY and not sim["adaptive"]:
        raise ConfigError(f"sim.solver: {sim['solver']} needs sim.adaptive = true")
    if sim["n_sub"] < 1:
        raise ConfigError(f"sim.n_sub: must be >= 1, got {sim['n_sub']}")
    if sim["n_sub"] > MAX_N_SUB:
        raise ConfigError(f"sim.n_sub: at most {MAX_N_SUB} solver steps per sample, got {sim['n_sub']}")
    n_samples = sim["t_final"] / sim["Ts"]
    if not n_samples <= MAX_SAMPLES:
        raise ConfigError(
            f"sim.t_final / sim.Ts: {sim['t_final']:g} s / {sim['Ts']:g} s = {n_samples:.3g} samples, "
            f"more than the maximum {MAX_SAMPLES} (~{MAX_SAMPLES * 88 // 10**6} MB per trajectory)"
        )
    if round(n_samples) * sim["n_sub"] > MAX_SOLVER_STEPS:
        raise ConfigError(
            f"sim.n_sub: {round(n_samples)} samples x {sim['n_sub']} = "
            f"{round(n_samples) * sim['n_sub']:.3g} solver steps, more than the maximum "
            f"{MAX_SOLVER_STEPS:.0e}"
        )
    for k in ("rtol", "atol", "travel_limit"):
        if sim[k] <= 0:
            raise ConfigError(f"sim.{k}: must be > 0, got {sim[k]}")
    ref = cfg["reference"]
    if ref["kind"] != "steps":
        raise ConfigError(f"reference.kind: must be 'steps', got {ref['kind']!r}")
    if len(ref["times"]) != len(ref["levels"]) or not ref["times"]:
        raise ConfigError("reference.levels: need one level per entry of reference.times")
    if any(b <= a for a, b in zip(ref["times"], ref["times"][1:])) or ref["times"][0] < 0:
        raise ConfigError(f"reference.times: must be increasing and >= 0, got {ref['times']}")
    for k in ("y_max", "rise_max", "overshoot_max", "step_window"):
        if cfg["metrics"][k] <= 0:
            raise ConfigError(f"metrics.{k}: must be > 0, got {cfg['metrics'][k]}")
    if cfg["metrics"].get("u_max", 1.0) <= 0:
        raise ConfigError(f"metrics.u_max: must be > 0, got {cfg['metrics']['u_max']}")
    ens = cfg["ensemble"]
    if not 0 <= ens["n"] <= MAX_ENSEMBLE:
        raise ConfigError(f"ensemble.n: must be in 0..{MAX_ENSEMBLE}, got {ens['n']}")
    if not 0 <= ens["rel"] <= 0.1:
        raise ConfigError(f"ensemble.rel: must be in [0, 0.1], got {ens['rel']}")
    if ens["seed"] < 0:
        raise ConfigError(f"ensemble.seed: must be >= 0, got {ens['seed']}")
    road = cfg["road"]
    if road["kind"] == "iso8608" and road["road_class"] not in ISO8608_CLASSES:
        raise ConfigError(f"road.road_class: must be one of A-H, got {road['road_class']!r}")
    if road["kind"] == "iso8608":
        if not 2 <= road["n_terms"] <= MAX_ISO_TERMS:
            raise ConfigError(f"road.n_terms: must be in 2..{MAX_ISO_TERMS}, got {road['n_terms']}")
        if road["seed"] < 0:
            raise ConfigError(f"road.seed: must be >= 0, got {road['seed']}")
        if road["t_fade"] < 0:
            raise ConfigError(f"road.t_fade: must be >= 0, got {road['t_fade']}")
        if "Gd0" in road and not 0 < road["Gd0"] <= GD0_MAX:
            raise ConfigError(
                f"road.Gd0: must be in (0, {GD0_MAX:g}] m^3 (ISO 8608 class means: A 1.6e-05, "
                f"B 6.4e-05, C 0.000256, D 0.001024, ... H 0.262), got {road['Gd0']!r}"
            )
    for c in cfg["controllers"]:
        key = f"controllers.{c['name']}"
        if c.get("u_max") is not None and c["u_max"] <= 0:
            raise ConfigError(f"{key}.u_max: must be > 0, got {c['u_max']}")
        if c["kind"] == "pid":
            for k in ("Ti", "alpha"):
                if c[k] <= 0:
                    raise ConfigError(f"{key}.{k}: must be > 0, got {c[k]}")
            for k in ("Kp", "Td"):
                if c[k] < 0:
                    raise ConfigError(f"{key}.{k}: must be >= 0, got {c[k]}")
            if c["direction"] not in (-1.0, 1.0):
                raise ConfigError(f"{key}.direction: must be -1 or 1, got {c['direction']}")
        if c["kind"] in PLUGIN_CONTROLLERS:
            PLUGIN_CONTROLLERS[c["kind"]].check(key, c)
        if c["kind"] == "fbl_sky" and c["sky"] < 0:
            raise ConfigError(f"{key}.sky: must be >= 0, got {c['sky']}")
        if c["kind"] in ("fbl", "fbl_sky"):
            _check_poles(f"{key}.poles", c["poles"])
            if c["prefilter_pole"] <= 0:
                raise ConfigError(f"{key}.prefilter_pole: must be > 0, got {c['prefilter_pole']}")
            if c["g_floor"] < 0:
                raise ConfigError(f"{key}.g_floor: must be >= 0, got {c['g_floor']}")
    # Build once so that non-physical parameter values are reported before any work starts.
    build(cfg)


def _check_poles(key, poles):
    if len(poles) != 4:
        raise ConfigError(f"{key}: relative degree 4 needs exactly 4 poles, got {len(poles)}")
    re, im = poles_to_arrays(poles)
    re, im = np.asarray(re), np.asarray(im)
    if np.any(re >= 0):
        raise ConfigError(f"{key}: every pole must lie in the open left half plane, got {poles}")
    z = np.sort_complex(re + 1j * im)
    if not np.allclose(np.sort_complex(np.conj(z)), z, rtol=0, atol=1e-12 * (1 + np.abs(z).max())):
        raise ConfigError(f"{key}: complex poles must come in conjugate pairs, got {poles}")


def _params(section: str, values: dict) -> PlantParams:
    try:
        return PlantParams(**values)
    except ParameterError as e:
        raise ConfigError(f"{section}.{e.field}: {str(e).split(' ', 1)[1]}") from None


@dataclasses.dataclass
class Scenario:
    """Everything one `avss run` simulates: the PyTrees built from a resolved config."""

    plant: PlantParams
    model: PlantParams
    road: AbstractRoad
    reference: StepSequence
    sim: Simulator
    metrics: MetricSettings
    controllers: dict[str, AbstractController]


def build_road(road: dict) -> AbstractRoad:
    kind = road["kind"]
    args = {k: v for k, v in road.items() if k != "kind"}
    try:
        if kind == "flat":
            return Flat()
        if kind == "bump":
            return Bump(**args)
        if kind == "step":
            return Step(**args)
        if kind == "sine":
            return Sine(**args)
        return ISO8608.make(
            args["road_class"],
            args["V"],
            key=jax.random.key(args["seed"]),
            n_terms=args["n_terms"],
            t_fade=args["t_fade"],
            Gd0=args.get("Gd0"),
        )
    except ParameterError as e:
        raise ConfigError(f"road.{e.field}: {str(e).split(' ', 1)[1]}") from None


def build_controller(c: dict, model: PlantParams, u_max: float, Ts: float) -> AbstractController:
    kind = c["kind"]
    umax = c.get("u_max") or u_max
    if kind in PLUGIN_CONTROLLERS:
        return PLUGIN_CONTROLLERS[kind].from_config(c, model, umax, Ts)
    if kind == "none":
        return OpenLoop()
    if kind == "passive":
        return Passive()
    if kind == "pid":
        args = {k: c[k] for k in ("Kp", "Ti", "Td", "alpha", "direction", "saturate")}
        return PID(**args, u_max=umax)
    if kind in ("fbl", "fbl_sky"):
        re, im = poles_to_arrays(c["poles"])
        return (FBL if kind == "fbl" else partial(SkyFBL, sky=c.get("sky", 0.0)))(
            model=model,
            poles_re=re,
            poles_im=im,
            prefilter=Prefilter(c["prefilter_pole"]),
            g_floor=c["g_floor"],
            u_max=umax,
            saturate=c["saturate"],
            feedforward_w=c["feedforward_w"],
        )
    raise ConfigError(f"controllers.{c['name']}.kind: unknown kind {kind!r}")


def build(cfg: dict) -> Scenario:
    """Turn a resolved config into a `Scenario`.

    The controllers' design model is `[plant]` with the smoothing of `PlantParams.smoothed()`,
    overridden key by key by `[model]` (so a sweep or `--set` of `plant.ms` moves the model too,
    unless `[model]` pins it: set `model.ms` to study a mismatched model).
    """
    plant = _params("plant", cfg["plant"])
    base = plant.smoothed()
    model_vals = {f: float(getattr(base, f)) for f in _PLANT_FIELDS}
    model_vals.update({k: v for k, v in cfg["model"].items() if v is not None})
    model = _params("model", model_vals)
    sim = Simulator(
        t_final=cfg["sim"]["t_final"],
        Ts=cfg["sim"]["Ts"],
        solver=cfg["sim"]["solver"],
        n_sub=cfg["sim"]["n_sub"],
        adaptive=cfg["sim"]["adaptive"],
        rtol=cfg["sim"]["rtol"],
        atol=cfg["sim"]["atol"],
        travel_limit=cfg["sim"]["travel_limit"],
    )
    ms = dict(cfg["metrics"])
    ms["u_max"] = ms.get("u_max") or cfg["plant"]["u_max"]
    metrics = MetricSettings(**ms)
    ref = StepSequence(cfg["reference"]["times"], cfg["reference"]["levels"])
    ctrls = {
        c["name"]: build_controller(c, model, cfg["plant"]["u_max"], cfg["sim"]["Ts"])
        for c in cfg["controllers"]
    }
    return Scenario(plant, model, build_road(cfg["road"]), ref, sim, metrics, ctrls)


def apply_set(raw: dict, assignment: str, parse_value) -> dict:
    """Apply one `--set section.key=value` (or `controllers.NAME.key=value`) to a raw config.

    `parse_value` turns the text after `=` into a value (the CLI parses it as TOML).
    """
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment}: expected section.key=value")
    path, text = assignment.split("=", 1)
    parts = path.strip().split(".")
    value = parse_value(text.strip())
    raw = copy.deepcopy(raw)
    if parts[0] == "controllers":
        if len(parts) != 3:
            raise ConfigError(f"--set {path}: expected controllers.NAME.key")
        for c in raw.get("controllers", []):
            if c.get("name") == parts[1]:
                c[parts[2]] = value
                return raw
        raise ConfigError(f"--set {path}: no controller named {parts[1]!r}")
    if len(parts) != 2:
        raise ConfigError(f"--set {path}: expected section.key")
    if parts[0] not in SECTIONS:
        raise ConfigError(f"{parts[0]}: unknown section (known: {', '.join(SECTIONS)})")
    raw.setdefault(parts[0], {})[parts[1]] = value
    return raw
