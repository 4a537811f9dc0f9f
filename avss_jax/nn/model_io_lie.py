"""Saving and loading the Lie-derivative networks of `avss_jax.nn.nn_lie`.

The same format, checks and refusals as the NNIOL model files (`avss_jax.nn.model_io`): `model.eqx`
(`eqx.tree_serialise_leaves` of the `LieNetworks`) beside a `model.json` sidecar holding the
format version, `kind = "LieNetworks"`, the structure, the scaling, the dtype, the sha256 of
`model.eqx` and of the training data, the caller's config, the library versions and
`model_sha256` (`avss_jax.nn.model_io.model_sha256`: the weights and the fields beside them).
`load_lie` raises `ModelFileError` with one line naming the file for a missing, truncated,
corrupt or mismatched file, an edited sidecar, or a sidecar field of the wrong type; it never
returns a partially loaded model.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import ArrayLike

from .model_io import (
    FORMAT_VERSION,
    MAX_STRUCTURE,
    ModelFileError,
    _dtype_of,
    _file_sha256,
    _leaf_from_file,
    _short,
    _versions,
    check_dtype,
    check_model_sha256,
    finite_number,
    hash_arrays,
    model_sha256,
    read_json,
)
from .model_io import model_paths as model_paths
from .nn_lie import LieNetworks, LieScaling, LieStructure

__all__ = ["save_lie", "load_lie", "model_paths", "ModelFileError"]

KIND = "LieNetworks"
_SCALARS = ("f_mean", "f_std", "g_mean", "g_std")


def save_lie(
    path: str | Path,
    nets: LieNetworks,
    *,
    training_data: tuple[ArrayLike, ...] | None = None,
    config: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write `nets` to `model.eqx` + `model.json` (a directory or a `*.eqx` name, as NNIOL's)."""
    eqx_path, json_path = model_paths(path)
    eqx_path.parent.mkdir(parents=True, exist_ok=True)
    dtype = _dtype_of(nets)
    eqx.tree_serialise_leaves(eqx_path, nets)
    sidecar = {
        "format_version": FORMAT_VERSION,
        "kind": KIND,
        "structure": nets.structure.to_dict(),
        "scaling": nets.scaling.to_dict(),
        "dtype": dtype,
        "eqx_file": eqx_path.name,
        "eqx_sha256": _file_sha256(eqx_path),
        "data_sha256": None if training_data is None else hash_arrays(*training_data),
        "config": {} if config is None else config,
        "versions": _versions(),
    }
    sidecar["model_sha256"] = model_sha256(sidecar)
    json_path.write_text(json.dumps(sidecar, indent=2, sort_keys=True, allow_nan=False) + "\n")
    return eqx_path, json_path


def _check(sidecar: Any, json_path: Path) -> tuple[LieStructure, dict]:
    def bad(field, what, v):
        raise ModelFileError(f"{json_path}: {field}: {what}, got {_short(v)}")

    if not isinstance(sidecar, dict):
        raise ModelFileError(f"{json_path}: invalid sidecar JSON (top level is not an object)")
    for key in ("format_version", "kind", "structure", "scaling", "dtype", "eqx_sha256"):
        if key not in sidecar:
            raise ModelFileError(f"{json_path}: invalid sidecar, missing key {key!r}")
    if sidecar["format_version"] != FORMAT_VERSION:
        raise ModelFileError(f"{json_path}: unsupported format_version {_short(sidecar['format_version'])}")
    if sidecar["kind"] != KIND:
        bad(
            "kind",
            f"must be {KIND!r} (a Lie-derivative model of `avss identify` with kind = 'lie')",
            sidecar["kind"],
        )
    fields = sidecar["structure"]
    expected = set(LieStructure().to_dict())
    if not isinstance(fields, dict) or set(fields) != expected:
        bad("structure", f"must have exactly the keys {sorted(expected)}", fields)
    for k, v in fields.items():
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_STRUCTURE:
            bad(f"structure.{k}", f"must be an integer in 1..{MAX_STRUCTURE}", v)
    sc = sidecar["scaling"]
    keys = {"x_mean", "x_std", *_SCALARS}
    if not isinstance(sc, dict) or set(sc) != keys:
        bad("scaling", f"must be an object with exactly the keys {sorted(keys)}", sc)
    for k in keys:
        v = sc[k]
        vals = v if k.startswith("x_") else [v]
        if k.startswith("x_") and (not isinstance(v, list) or len(v) != 6):
            bad(f"scaling.{k}", "must be a list of 6 numbers", v)
        for e in vals:
            if not finite_number(e):
                bad(f"scaling.{k}", "must hold finite numbers", v)
            if k.endswith("_std") and e <= 0:
                bad(f"scaling.{k}", "must be > 0", v)
    for k in ("dtype", "eqx_sha256"):
        if not isinstance(sidecar[k], str):
            bad(k, "must be a string", sidecar[k])
    if sidecar.get("config") is not None and not isinstance(sidecar["config"], dict):
        bad("config", "must be an object", sidecar["config"])
    if "model_sha256" in sidecar and not isinstance(sidecar["model_sha256"], str):
        bad("model_sha256", "must be a string", sidecar["model_sha256"])
    check_dtype(sidecar, json_path)
    return LieStructure(**fields), sc


def load_lie(path: str | Path) -> LieNetworks:
    """Load networks written by `save_lie`, verifying them (module docstring).

    **Raises:** `ModelFileError` naming the file.
    """
    eqx_path, json_path = model_paths(path)
    if not eqx_path.is_file():
        raise ModelFileError(f"{eqx_path}: model file missing")
    sidecar = read_json(json_path)
    structure, sc = _check(sidecar, json_path)
    if _file_sha256(eqx_path) != sidecar["eqx_sha256"]:
        raise ModelFileError(f"{eqx_path}: sha256 mismatch with {json_path.name} (truncated or corrupt file)")
    np_dtype = check_dtype(sidecar, json_path)
    if jnp.zeros((), np_dtype).dtype != np_dtype:
        raise ModelFileError(
            f"{eqx_path}: stored as {np_dtype}, which JAX cannot hold now (enable jax_enable_x64)"
        )

    def init():  # shapes and dtypes only: every leaf is read from the file (as in model_io)
        z = jnp.zeros((), np_dtype)
        like = LieScaling(jnp.zeros(6, np_dtype), jnp.ones(6, np_dtype), z, z + 1, z, z + 1)
        return LieNetworks.init(structure, like, key=jr.PRNGKey(0), dtype=np_dtype)

    skeleton = eqx.filter_eval_shape(init)
    try:
        nets = eqx.tree_deserialise_leaves(eqx_path, skeleton, filter_spec=_leaf_from_file)
    except Exception as e:  # any failure here means a bad file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ModelFileError(f"{eqx_path}: cannot deserialise ({msg})") from e
    stored = nets.scaling.to_dict()
    for k, v in sc.items():
        if not np.allclose(np.asarray(stored[k]), np.asarray(v, dtype=float), rtol=1e-6, atol=0.0):
            raise ModelFileError(f"{json_path}: scaling {k} disagrees with {eqx_path.name}")
    check_model_sha256(sidecar, json_path)  # last, as in model_io
    return nets
