import jax

jax.config.update("jax_enable_x64", True)

import json  # noqa: E402

import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from avss_jax.nn.model_io import ModelFileError, hash_arrays, load_model, save_model  # noqa: E402
from avss_jax.nn.nniol import NNIOLModel, NNIOLStructure, Scaling  # noqa: E402


@pytest.fixture(scope="module")
def records():
    rng = np.random.default_rng(0)
    return 1e-2 * rng.standard_normal(300), 1e-3 * rng.standard_normal(300)


@pytest.fixture(scope="module")
def model(records):
    y, u = records
    return NNIOLModel.init(NNIOLStructure(), Scaling.from_data(y, u), key=jr.PRNGKey(4))


@pytest.fixture
def saved(tmp_path, model, records):
    eqx_path, json_path = save_model(
        tmp_path / "run", model, training_data=records, config={"max_iter": 500, "seed": 4}
    )
    return eqx_path, json_path


def _raises_naming(path, file):
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    msg = str(info.value)
    assert file.name in msg and "\n" not in msg
    return msg


def test_roundtrip_bit_identical(saved, model, records):
    eqx_path, json_path = saved
    assert eqx_path.name == "model.eqx" and json_path.name == "model.json"
    loaded = load_model(eqx_path.parent)
    y, u = records
    np.testing.assert_array_equal(loaded.predict_one_step(y, u), model.predict_one_step(y, u))
    np.testing.assert_array_equal(loaded.simulate(y[:2], u[:50]), model.simulate(y[:2], u[:50]))
    assert loaded.structure == model.structure
    sidecar = json.loads(json_path.read_text())
    assert sidecar["data_sha256"] == hash_arrays(*records)
    assert sidecar["config"] == {"max_iter": 500, "seed": 4}
    assert sidecar["structure"]["hidden_f"] == 5
    assert {"jax", "equinox", "numpy", "python"} <= set(sidecar["versions"])
    # Explicit .eqx file name works too.
    assert load_model(eqx_path, structure=NNIOLStructure()).structure == model.structure


def test_hash_arrays_sensitive():
    a = np.arange(4.0)
    assert hash_arrays(a) == hash_arrays(a.copy())
    assert hash_arrays(a) != hash_arrays(a.astype(np.float32))
    assert hash_arrays(a) != hash_arrays(a.reshape(2, 2))


def test_missing_files(saved):
    eqx_path, json_path = saved
    json_path.unlink()
    _raises_naming(eqx_path.parent, json_path)
    eqx_path.unlink()
    _raises_naming(eqx_path.parent, eqx_path)


def test_truncated_eqx(saved):
    eqx_path, _ = saved
    data = eqx_path.read_bytes()
    eqx_path.write_bytes(data[: len(data) // 2])
    assert "sha256" in _raises_naming(eqx_path.parent, eqx_path)


def test_truncated_eqx_with_matching_hash(saved):
    # Even if the sidecar is rewritten to match, a truncated file must not deserialise.
    import hashlib

    eqx_path, json_path = saved
    data = eqx_path.read_bytes()[:-40]
    eqx_path.write_bytes(data)
    sidecar = json.loads(json_path.read_text())
    sidecar["eqx_sha256"] = hashlib.sha256(data).hexdigest()
    json_path.write_text(json.dumps(sidecar))
    assert "deserialise" in _raises_naming(eqx_path.parent, eqx_path)


def test_corrupt_eqx(saved):
    eqx_path, _ = saved
    data = bytearray(eqx_path.read_bytes())
    data[-3] ^= 0xFF
    eqx_path.write_bytes(bytes(data))
    _raises_naming(eqx_path.parent, eqx_path)


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", '{"format_version": 1}'])
def test_invalid_sidecar(saved, text):
    eqx_path, json_path = saved
    json_path.write_text(text)
    _raises_naming(eqx_path.parent, json_path)


def test_structure_mismatch_in_sidecar(saved):
    # The sidecar claims a different structure from the one serialised in model.eqx.
    eqx_path, json_path = saved
    sidecar = json.loads(json_path.read_text())
    sidecar["structure"]["hidden_f"] = 6
    json_path.write_text(json.dumps(sidecar))
    _raises_naming(eqx_path.parent, eqx_path)


def test_structure_mismatch_with_expected(saved):
    eqx_path, json_path = saved
    with pytest.raises(ModelFileError, match="model.json.*structure mismatch"):
        load_model(eqx_path.parent, structure=NNIOLStructure(hidden_f=6))


def test_scaling_disagreement(saved):
    eqx_path, json_path = saved
    sidecar = json.loads(json_path.read_text())
    sidecar["scaling"]["y_std"] *= 2
    json_path.write_text(json.dumps(sidecar))
    _raises_naming(eqx_path.parent, json_path)


@pytest.mark.parametrize(
    "field, value, needle",
    [
        ("structure.n_af", 2.5, "structure.n_af: must be an integer"),
        ("structure.hidden_g", 10**9, "structure.hidden_g: must be an integer in 1..10000"),
        ("scaling.y_std", -1.0, "scaling.y_std: must be > 0"),
        ("scaling.y_mean", float("nan"), "scaling.y_mean: must be a finite number"),
        ("scaling.u_std", "1", "scaling.u_std: must be a finite number"),
        ("dtype", 64, "dtype: must be a string"),
        ("eqx_sha256", None, "eqx_sha256: must be a string"),
        ("data_sha256", 7, "data_sha256: must be a string or null"),
        ("config", "abc", "config: must be an object"),
        ("config", [1], "config: must be an object"),
    ],
)
def test_sidecar_fields_are_validated_like_config_keys(saved, field, value, needle):
    """Each sidecar field is checked for type and range, one line naming it."""
    eqx_path, json_path = saved
    sidecar = json.loads(json_path.read_text())
    *head, last = field.split(".")
    d = sidecar
    for k in head:
        d = d[k]
    d[last] = value
    json_path.write_text(json.dumps(sidecar))
    msg = _raises_naming(eqx_path.parent, json_path)
    assert needle in msg, msg
