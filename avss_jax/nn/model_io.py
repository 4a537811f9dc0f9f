"""Saving and loading trained NNIOL models (eqs (43)-(48), Table 3).

A model is stored as two files side by side:

- `model.eqx`: the leaves of the `NNIOLModel` (`eqx.tree_serialise_leaves`), i.e. the weights of
  the f- and g-networks and the `Scaling`;
- `model.json`: a sidecar holding what is needed to rebuild the model skeleton and to audit the
  file: format version, the `NNIOLStructure`, the scaling values, the floating dtype, the
  sha256 of `model.eqx`, the sha256 of the training arrays, the caller's config dict and the
  library versions, and `model_sha256` (`model_sha256`): a sha256 over the weights' hash and
  the fields that describe them (kind, structure, scaling, dtype), so that an edited structure
  (e.g. `delay`, on which no weight shape depends) does not pass.

`load_model` checks the sidecar (each field's type and range, like a config key), the hash of
the `.eqx` file, deserialises against a skeleton built from the sidecar's structure,
cross-checks the scaling, and last checks `model_sha256` (a sidecar without one, written before
it existed, is checked against its own training settings, `config.identify`, instead); any
failure raises `ModelFileError` with a one-line message naming the offending file (and the
field). It never returns a partially or wrongly loaded model.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import sys
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import ArrayLike

from .nniol import NNIOLModel, NNIOLStructure, Scaling

__all__ = ["ModelFileError", "save_model", "load_model", "hash_arrays", "model_paths", "model_sha256"]

FORMAT_VERSION = 1
_SCALING_FIELDS = ("y_mean", "y_std", "u_mean", "u_std")


class ModelFileError(ValueError):
    """A model file is missing, truncated, corrupt, inconsistent or of the wrong structure."""


def model_paths(path: str | Path) -> tuple[Path, Path]:
    """The `(eqx, json)` file pair for `path`.

    **Arguments:**

    - `path`: either a directory (files `model.eqx` and `model.json` inside it) or a file name
      ending in `.eqx` (sidecar: same stem with `.json`).

    **Returns:**

    `(eqx_path, json_path)`.
    """
    path = Path(path)
    if path.suffix == ".eqx":
        return path, path.with_suffix(".json")
    return path / "model.eqx", path / "model.json"


def hash_arrays(*arrays: ArrayLike) -> str:
    """sha256 over the dtypes, shapes and bytes of `arrays` (the training-data fingerprint).

    **Arguments:**

    - `arrays`: the training arrays, e.g. the records `y, u`.

    **Returns:**

    The hex digest.
    """
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# The sidecar fields `model_sha256` covers: the weights (through `eqx_sha256`) and what
# describes them.
HASHED_FIELDS = ("kind", "structure", "scaling", "dtype", "eqx_sha256")


def model_sha256(sidecar: dict[str, Any]) -> str:
    """sha256 (hex) of the canonical JSON of the sidecar's `HASHED_FIELDS` ("" if they cannot be
    written as JSON)."""
    fields = {k: sidecar.get(k) for k in HASHED_FIELDS}
    try:
        text = json.dumps(fields, sort_keys=True, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError):
        return ""
    return hashlib.sha256(text.encode()).hexdigest()


def check_model_sha256(sidecar: dict[str, Any], json_path: Path) -> None:
    """Refuse a sidecar whose `model_sha256` does not match its fields. Without one (sidecars
    written before it), a structure field that disagrees with the training settings recorded in
    `config.identify` is refused instead."""
    if "model_sha256" in sidecar:
        if sidecar["model_sha256"] != model_sha256(sidecar):
            raise ModelFileError(
                f"{json_path}: model_sha256: does not match the sidecar's "
                f"{', '.join(HASHED_FIELDS)} (edited after it was written?)"
            )
        return
    config = sidecar.get("config")
    identify = config.get("identify") if isinstance(config, dict) else None
    if isinstance(identify, dict):
        for k, v in sidecar["structure"].items():
            if k in identify and identify[k] != v:
                raise ModelFileError(
                    f"{json_path}: structure.{k}: {v!r}, but the model was trained with "
                    f"config.identify.{k} = {_short(identify[k])}"
                )


def _short(v, n: int = 60) -> str:
    """`repr(v)`, cut to `n` characters (a 400-digit integer in a message is no help)."""
    try:
        r = repr(v)
    except ValueError:  # an integer over Python's 4300 digits
        r = f"an integer of over {sys.get_int_max_str_digits()} digits"
    return r if len(r) <= n else r[: n - 3] + "..."


def finite_number(v) -> bool:
    """`v` is a JSON number (not a bool) that a float holds finitely."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an integer beyond the float range
        return False


def check_dtype(sidecar: dict[str, Any], json_path: Path):
    """The sidecar's `dtype` as a NumPy dtype: a floating type (what `save_model` writes), else
    `ModelFileError` naming the field."""
    name = sidecar["dtype"]
    try:
        dtype = jnp.dtype(name)
    except (TypeError, ValueError):
        dtype = None
    if dtype is None or not jnp.issubdtype(dtype, jnp.floating):
        raise ModelFileError(
            f"{json_path}: dtype: must be a floating type (float32, float64), got {_short(name)}"
        )
    return dtype


def read_json(json_path: Path) -> Any:
    """The sidecar's JSON; `ModelFileError` naming the file if it cannot be read or parsed."""
    if not json_path.is_file():
        raise ModelFileError(f"{json_path}: sidecar file missing")
    try:
        return json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:  # ValueError: JSON, or a huge integer
        raise ModelFileError(f"{json_path}: invalid sidecar JSON ({' '.join(str(e).split())})") from None
    except RecursionError:
        raise ModelFileError(f"{json_path}: invalid sidecar JSON (nested too deep)") from None


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "equinox", "numpy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "unknown"
    return out


def _dtype_of(model: NNIOLModel) -> str:
    leaves = jax.tree_util.tree_leaves(eqx.filter(model, eqx.is_inexact_array))
    dtypes = {str(x.dtype) for x in leaves}
    if len(dtypes) != 1:
        raise ValueError(f"model leaves must share one floating dtype, got {sorted(dtypes)}")
    return dtypes.pop()


def save_model(
    path: str | Path,
    model: NNIOLModel,
    *,
    training_data: tuple[ArrayLike, ...] | None = None,
    config: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write `model` to `model.eqx` plus the JSON sidecar `model.json`.

    **Arguments:**

    - `path`: a directory (created if needed) or a `*.eqx` file name; see `model_paths`.
    - `model`: the trained `NNIOLModel`.
    - `training_data`: the arrays the model was trained on (e.g. `(y, u)`); their sha256 is
      recorded (`null` if not given).
    - `config`: a JSON-serialisable dict recorded verbatim (e.g. the training config).

    **Returns:**

    `(eqx_path, json_path)`.
    """
    eqx_path, json_path = model_paths(path)
    eqx_path.parent.mkdir(parents=True, exist_ok=True)
    dtype = _dtype_of(model)
    eqx.tree_serialise_leaves(eqx_path, model)
    sidecar = {
        "format_version": FORMAT_VERSION,
        "kind": "NNIOLModel",
        "structure": model.structure.to_dict(),
        "scaling": {k: float(getattr(model.scaling, k)) for k in _SCALING_FIELDS},
        "dtype": dtype,
        "eqx_file": eqx_path.name,
        "eqx_sha256": _file_sha256(eqx_path),
        "data_sha256": None if training_data is None else hash_arrays(*training_data),
        "config": {} if config is None else config,
        "versions": _versions(),
    }
    sidecar["model_sha256"] = model_sha256(sidecar)
    text = json.dumps(sidecar, indent=2, sort_keys=True, allow_nan=False)
    json_path.write_text(text + "\n")
    return eqx_path, json_path


def _read_sidecar(json_path: Path) -> dict[str, Any]:
    sidecar = read_json(json_path)
    if not isinstance(sidecar, dict):
        raise ModelFileError(f"{json_path}: invalid sidecar JSON (top level is not an object)")
    for key in ("format_version", "structure", "scaling", "dtype", "eqx_sha256"):
        if key not in sidecar:
            raise ModelFileError(f"{json_path}: invalid sidecar, missing key {key!r}")
    if sidecar["format_version"] != FORMAT_VERSION:
        raise ModelFileError(f"{json_path}: unsupported format_version {_short(sidecar['format_version'])}")
    _check_sidecar(sidecar, json_path)
    return sidecar


MAX_STRUCTURE = 10_000  # largest lag or width a sidecar may declare (the skeleton is built first)


def _check_sidecar(sidecar: dict[str, Any], json_path: Path) -> None:
    """Validate the sidecar's fields like config keys: one `ModelFileError` naming the field."""

    def bad(field, what, v):
        raise ModelFileError(f"{json_path}: {field}: {what}, got {_short(v)}")

    fields = sidecar["structure"]
    if isinstance(fields, dict):
        for k, v in fields.items():
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_STRUCTURE:
                bad(f"structure.{k}", f"must be an integer in 1..{MAX_STRUCTURE}", v)
    scaling = sidecar["scaling"]
    if not isinstance(scaling, dict) or set(scaling) != set(_SCALING_FIELDS):
        bad("scaling", f"must be an object with exactly the keys {list(_SCALING_FIELDS)}", scaling)
    for k in _SCALING_FIELDS:
        v = scaling[k]
        if not finite_number(v):
            bad(f"scaling.{k}", "must be a finite number", v)
        if k.endswith("_std") and v <= 0:
            bad(f"scaling.{k}", "must be > 0", v)
    for k in ("dtype", "eqx_sha256"):
        if not isinstance(sidecar[k], str):
            bad(k, "must be a string", sidecar[k])
    if sidecar.get("data_sha256") is not None and not isinstance(sidecar["data_sha256"], str):
        bad("data_sha256", "must be a string or null", sidecar["data_sha256"])
    if sidecar.get("config") is not None and not isinstance(sidecar["config"], dict):
        bad("config", "must be an object", sidecar["config"])
    if "model_sha256" in sidecar and not isinstance(sidecar["model_sha256"], str):
        bad("model_sha256", "must be a string", sidecar["model_sha256"])
    check_dtype(sidecar, json_path)


def _structure_from(sidecar: dict[str, Any], json_path: Path) -> NNIOLStructure:
    fields = sidecar["structure"]
    expected = set(NNIOLStructure().to_dict())
    if not isinstance(fields, dict) or set(fields) != expected:
        raise ModelFileError(f"{json_path}: structure must have exactly the keys {sorted(expected)}")
    try:
        return NNIOLStructure(**fields)
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{json_path}: invalid structure ({e})") from e


def _leaf_from_file(f, like):
    """`eqx.tree_deserialise_leaves`' reader for a skeleton of shapes (`read_model`): a stored
    array as `jax.device_put(np.load(f))`, a plain copy of its bytes. The default (`jnp.load`)
    converts each array by an eager op, a small compilation (or cache load) per leaf shape."""
    if isinstance(like, jax.ShapeDtypeStruct):
        return jax.device_put(np.load(f))
    return eqx.default_deserialise_filter_spec(f, like)


def load_model(path: str | Path, *, structure: NNIOLStructure | None = None) -> NNIOLModel:
    """Load a model written by `save_model`, verifying it on the way (`read_model` without the
    sidecar)."""
    return read_model(path, structure=structure)[0]


def read_model(
    path: str | Path, *, structure: NNIOLStructure | None = None
) -> tuple[NNIOLModel, dict[str, Any]]:
    """Load a model written by `save_model`, verifying it on the way, and its parsed sidecar.

    **Arguments:**

    - `path`: a directory or a `*.eqx` file name; see `model_paths`.
    - `structure`: if given, the file's `NNIOLStructure` must equal it.

    **Returns:**

    `(model, sidecar)`: the `NNIOLModel` and the sidecar's JSON object (its `config` holds the
    training settings, e.g. `Ts_model`).

    **Raises:**

    `ModelFileError` (a `ValueError`) naming the file, if the `.eqx` file or sidecar is
    missing, the sidecar is not valid JSON or lacks fields, the `.eqx` hash does not match
    (truncated or corrupt file), deserialisation fails, the dtype cannot be represented
    (float64 file with x64 disabled), the stored scaling disagrees with the sidecar, or the
    structure differs from `structure`.
    """
    eqx_path, json_path = model_paths(path)
    if not eqx_path.is_file():
        raise ModelFileError(f"{eqx_path}: model file missing")
    sidecar = _read_sidecar(json_path)
    file_structure = _structure_from(sidecar, json_path)
    if structure is not None and file_structure != structure:
        raise ModelFileError(
            f"{json_path}: structure mismatch, file has {file_structure.to_dict()}, "
            f"expected {structure.to_dict()}"
        )
    digest = _file_sha256(eqx_path)
    if digest != sidecar["eqx_sha256"]:
        raise ModelFileError(f"{eqx_path}: sha256 mismatch with {json_path.name} (truncated or corrupt file)")
    dtype = sidecar["dtype"]
    np_dtype = check_dtype(sidecar, json_path)
    if jnp.zeros((), np_dtype).dtype != np_dtype:
        raise ModelFileError(
            f"{eqx_path}: stored as {dtype}, which JAX cannot hold now (enable jax_enable_x64)"
        )

    # The skeleton's shapes and dtypes only (`eqx.filter_eval_shape`): every leaf is read from
    # the file, so initialising it (random weights, one small compilation per layer shape) would
    # add compilations to every `avss run` with an NN controller, for nothing.
    def init():
        scaling_like = Scaling(*(jnp.zeros((), np_dtype) for _ in _SCALING_FIELDS))
        return NNIOLModel.init(file_structure, scaling_like, key=jr.PRNGKey(0), dtype=np_dtype)

    skeleton = eqx.filter_eval_shape(init)
    try:
        model = eqx.tree_deserialise_leaves(eqx_path, skeleton, filter_spec=_leaf_from_file)
    except Exception as e:  # any failure here means a bad file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ModelFileError(f"{eqx_path}: cannot deserialise ({msg})") from e
    try:
        stored = {k: float(v) for k, v in sidecar["scaling"].items()}
    except (AttributeError, TypeError, ValueError) as e:
        raise ModelFileError(f"{json_path}: invalid scaling ({e})") from e
    for k in _SCALING_FIELDS:
        value = float(getattr(model.scaling, k))
        if k not in stored or not np.isclose(stored[k], value, rtol=1e-6, atol=0.0):
            raise ModelFileError(f"{json_path}: scaling {k} disagrees with {eqx_path.name}")
    check_model_sha256(sidecar, json_path)  # last: the checks above name what is wrong, if they can
    return model, sidecar
