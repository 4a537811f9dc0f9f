"""Saving and loading trained NNIOL models (eqs (43)-(48), Table 3).

A model is stored as two files side by side:

- `model.eqx`: the leaves of the `NNIOLModel` (`eqx.tree_serialise_leaves`), i.e. the weights of
  the f- and g-networks and the `Scaling`;
- `model.json`: a sidecar holding what is needed to rebuild the model skeleton and to audit the
  file: format version, the `NNIOLStructure`, the scaling values, the floating dtype, the
  sha256 of `model.eqx`, the sha256 of the training arrays, the caller's config dict and the
  library versions.

`load_model` checks the sidecar, the hash of the `.eqx` file, deserialises against a skeleton
built from the sidecar's structure, and cross-checks the scaling; any failure raises
`ModelFileError` with a one-line message naming the offending file. It never returns a
partially or wrongly loaded model.
"""

from __future__ import annotations

import hashlib
import json
import platform
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import ArrayLike

from .nniol import NNIOLModel, NNIOLStructure, Scaling

__all__ = ["ModelFileError", "save_model", "load_model", "hash_arrays", "model_paths"]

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
    text = json.dumps(sidecar, indent=2, sort_keys=True, allow_nan=False)
    json_path.write_text(text + "\n")
    return eqx_path, json_path


def _read_sidecar(json_path: Path) -> dict[str, Any]:
    if not json_path.is_file():
        raise ModelFileError(f"{json_path}: sidecar file missing")
    try:
        sidecar = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFileError(f"{json_path}: invalid sidecar JSON ({e})") from e
    if not isinstance(sidecar, dict):
        raise ModelFileError(f"{json_path}: invalid sidecar JSON (top level is not an object)")
    for key in ("format_version", "structure", "scaling", "dtype", "eqx_sha256"):
        if key not in sidecar:
            raise ModelFileError(f"{json_path}: invalid sidecar, missing key {key!r}")
    if sidecar["format_version"] != FORMAT_VERSION:
        raise ModelFileError(f"{json_path}: unsupported format_version {sidecar['format_version']!r}")
    _check_sidecar(sidecar, json_path)
    return sidecar


MAX_STRUCTURE = 10_000  # largest lag or width a sidecar may declare (the skeleton is built first)


def _check_sidecar(sidecar: dict[str, Any], json_path: Path) -> None:
    """Validate the sidecar's fields like config keys: one `ModelFileError` naming the field."""

    def bad(field, what, v):
        raise ModelFileError(f"{json_path}: {field}: {what}, got {v!r}")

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
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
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
    try:
        np_dtype = jnp.dtype(dtype)
    except TypeError as e:
        raise ModelFileError(f"{json_path}: invalid dtype {dtype!r}") from e
    if jnp.zeros((), np_dtype).dtype != np_dtype:
        raise ModelFileError(
            f"{eqx_path}: stored as {dtype}, which JAX cannot hold now (enable jax_enable_x64)"
        )

    # The skeleton's shapes and dtypes only (`eqx.filter_eval_shape`): every leaf is read from
    # the file, so initialising it (random weights, one small compilation per layer shape) was
    # ~1 s of `avss run configs/paper.toml` per NN controller, for nothing (issue 15).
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
    return model, sidecar
