"""Hostile data: runs whose metrics overflow (never `ok`), sweep chunks altered after they were
written (recomputed, not trusted), and model sidecars that do not match their weights or hold
values of the wrong kind (one line naming the key and the file, exit 2)."""

import csv
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from avss_jax import cli
from avss_jax.sim.metrics import nonfinite_from

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _avss(*args, cwd=None):
    cmd = [sys.executable, "-m", "avss_jax.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd or REPO, timeout=300)


def _write(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    return str(path)


# -- non-finite metrics -------------------------------------------------------------------------

HUGE_PID = """
[sim]
t_final = 0.2
[ensemble]
n = 0
[reference]
times = [0.05]
levels = [0.02]
[[controllers]]
name = "pid"
kind = "pid"
Kp = 1e300
saturate = false
[[controllers]]
name = "open"
kind = "none"
"""


def test_huge_gain_is_a_nonfinite_failure(tmp_path):
    """Kp = 1e300 without saturation: u ~ 1e298 is finite, its square in J is not. The run fails
    (`nonfinite`, at the step) instead of ending `ok` with J = null; the open loop is untouched."""
    cfg = _write(tmp_path / "huge.toml", HUGE_PID)
    r = _avss("run", cfg, "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr[-3000:]
    with open(tmp_path / "out" / "metrics.json") as f:
        m = json.load(f)
    pid = m["pid"]
    assert pid["status"] == "nonfinite" and pid["J_partial"] is True, pid
    assert pid["k_fail"] == 50  # the step at 0.05 s: the first sample whose u**2 overflows
    assert pid["meets_requirements"] is False
    for k in ("J", "travel_max", "control_rms", "body_acc_rms", "tyre_deflection_rms"):
        assert pid[k] is not None, k  # over the samples before the failure
    assert m["open"]["status"] == "ok" and m["open"]["k_fail"] == 200


def test_unguarded_nnfbl_is_not_reported_ok(tmp_path):
    """The paper's NNFBL (Table 3 model) with its guards off (no floor on |g|, no saturation):
    its input grows until J's sum overflows while the state is still finite. The run is a
    failure (`nonfinite`), not `ok` with J = null."""
    model = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "models", "table3")
    cfg = _write(
        tmp_path / "nnfbl.toml",
        "[sim]\nt_final = 2.0\ntravel_limit = 1e9\n[ensemble]\nn = 0\n[[controllers]]\n"
        f'name = "nnfbl"\nkind = "nnfbl"\nmodel_file = "{model}"\npoles = [-60.0, -69.0]\n'
        'poles_domain = "continuous"\ng_floor = 0.0\nsaturate = false\n',
    )
    r = _avss("run", cfg, "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr[-3000:]
    with open(tmp_path / "out" / "metrics.json") as f:
        m = json.load(f)["nnfbl"]
    assert m["status"] != "ok" and m["meets_requirements"] is False, m
    assert m["J"] is not None and m["k_fail"] < 2000, m


def test_nonfinite_from():
    n = 6
    fine = (jnp.ones(n), jnp.full(n, 2.0))
    y = jnp.zeros(n)
    assert int(nonfinite_from(fine, y, n)) == n
    big = jnp.array([0.0, 1e308, 1e308, 0.0, 0.0, 0.0])  # each finite, their sum is not
    assert int(nonfinite_from((jnp.ones(n), big), y, n)) == 2
    nan = jnp.array([0.0, 0.0, 0.0, jnp.nan, 0.0, 0.0])
    assert int(nonfinite_from((nan,), y, n)) == 3
    assert int(nonfinite_from((nan,), y, 3)) == n  # after an earlier failure: not counted
    assert int(nonfinite_from(fine, y.at[4].set(jnp.inf), n)) == 4


# -- sweep chunks --------------------------------------------------------------------------------

TINY_SWEEP = """
[sim]
t_final = 0.2
[reference]
times = [0.05]
levels = [0.02]
[[controllers]]
name = "pid"
kind = "pid"
[[controllers]]
name = "open"
kind = "none"
[sweep]
mode = "grid"
chunk_size = 2
[sweep.grid]
"plant.ms" = [250.0, 300.0, 350.0, 400.0]
"""


def _csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def sweep_ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep_checksum")
    cfg = _write(d / "sweep.toml", TINY_SWEEP)
    out = d / "out"
    assert cli.main(["sweep", cfg, "--out", str(out), "--no-figures"]) == 0
    with open(out / "sweep.csv", "rb") as f:
        return cfg, out, f.read()


def _rewrite(path, change):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def test_tampered_chunk_is_recomputed(sweep_ref, capsys):
    """A chunk rewritten as a valid .npz with J x 10 (same spec hash, index and values) is not
    trusted: its checksum no longer matches; it is recomputed with one line saying so, and the
    table is the untampered one."""
    cfg, out, before = sweep_ref
    chunk = out / "chunks" / "chunk_00001.npz"

    def times_ten(a):
        for c in ("pid", "open"):
            a[f"{c}.J"] = a[f"{c}.J"] * 10

    _rewrite(chunk, times_ten)
    capsys.readouterr()
    assert cli.main(["sweep", cfg, "--out", str(out), "--no-figures"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "not trusted" in line]
    assert lines == [
        "[avss sweep] chunk 2/2: stored file not trusted (checksum mismatch: its contents "
        "changed after it was written); recomputing"
    ], err
    assert "reused 1 stored chunk" in err
    with open(out / "sweep.csv", "rb") as f:
        assert f.read() == before
    # and a chunk without a checksum (or altered together with its name) is not trusted either
    _rewrite(chunk, lambda a: a.pop("checksum"))
    assert cli.main(["sweep", cfg, "--out", str(out), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "chunk 2/2: stored file not trusted (no checksum); recomputing" in err, err
    with open(out / "sweep.csv", "rb") as f:
        assert f.read() == before
    rows = _csv(out / "sweep.csv")
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}


# -- model sidecars ------------------------------------------------------------------------------

MODELS = os.path.join(REPO, "models")
HUGE = 10**400  # JSON reads it as a Python int; no float holds it


def _model_config(tmp_path, model_dir, kind="nnfbl"):
    return _write(
        tmp_path / "nn.toml",
        f'[sim]\nt_final = 0.05\n[[controllers]]\nname = "nn"\nkind = "{kind}"\nmodel_file = "{model_dir}"\n',
    )


def _edited(tmp_path, name, edit):
    import shutil

    model = tmp_path / "m"
    shutil.copytree(os.path.join(MODELS, name), model)
    side = json.loads((model / "model.json").read_text())
    text = edit(side)
    (model / "model.json").write_text(text if isinstance(text, str) else json.dumps(side))
    return model


def _refused(capsys, code, *needles):
    err = capsys.readouterr().err
    assert code == 2, (code, err[-3000:])
    assert err.count("\n") == 1 and "Traceback" not in err, err[-3000:]
    line = err.strip()
    assert line.startswith("avss: error: controllers.nn.model_file: ") and "model.json" in line, line
    for n in needles:
        assert n in line, (n, line)
    assert len(line) < 400, line  # a 400-digit value is cut short
    return line


@pytest.mark.parametrize(
    "edit, needles",
    [
        # no weight shape depends on the delay: only the hash over structure and weights sees it
        (lambda s: s["structure"].update(delay=2), ["model_sha256: does not match"]),
        (
            lambda s: s["structure"].update(delay=2) or s.pop("model_sha256") and None,
            ["structure.delay: 2", "identify"],
        ),
        (lambda s: s["scaling"].update(y_std=HUGE), ["scaling.y_std: must be a finite number"]),
        (lambda s: s["scaling"].update(u_mean=-HUGE), ["scaling.u_mean: must be a finite number"]),
        (lambda s: s["config"].update(Ts_model=HUGE), ["config.Ts_model: must be a finite number"]),
        (lambda s: s.update(dtype="int32"), ["dtype: must be a floating type", "'int32'"]),
        (lambda s: s.update(dtype="U3"), ["dtype: must be a floating type", "'U3'"]),
        (lambda s: s.update(model_sha256=HUGE), ["model_sha256: must be a string"]),
        (lambda s: s.update(format_version=HUGE), ["unsupported format_version"]),
        # over Python's 4300 digits: json cannot even read it
        (lambda s: '{"format_version": ' + "9" * 5000 + "}", ["invalid sidecar JSON"]),
    ],
)
def test_bad_nniol_sidecars(capsys, tmp_path, edit, needles):
    model = _edited(tmp_path, "table3", edit)
    code = cli.main(["run", _model_config(tmp_path, model), "--out", str(tmp_path / "o")])
    _refused(capsys, code, *needles)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "edit, needles",
    [
        (lambda s: s["scaling"]["x_std"].__setitem__(1, HUGE), ["scaling.x_std: must hold finite numbers"]),
        (lambda s: s["scaling"].update(g_std=HUGE), ["scaling.g_std: must hold finite numbers"]),
        (lambda s: s.update(dtype="int32"), ["dtype: must be a floating type"]),
        (lambda s: s.update(dtype="U3"), ["dtype: must be a floating type"]),
        (lambda s: s.update(model_sha256="0" * 64), ["model_sha256: does not match"]),
    ],
)
def test_bad_lie_sidecars(capsys, tmp_path, edit, needles):
    model = _edited(tmp_path, "lie", edit)
    code = cli.main(["run", _model_config(tmp_path, model, "nnfbl_continuous"), "--out", str(tmp_path / "o")])
    _refused(capsys, code, *needles)


def test_shipped_models_carry_a_matching_hash():
    from avss_jax.nn.model_io import model_sha256, read_model
    from avss_jax.nn.model_io_lie import load_lie

    for name in ("table3", "rich", "npc10", "lie"):
        with open(os.path.join(MODELS, name, "model.json")) as f:
            side = json.load(f)
        assert side["model_sha256"] == model_sha256(side), name
        (load_lie if name == "lie" else read_model)(os.path.join(MODELS, name))


def test_saved_model_round_trips_with_its_hash(tmp_path):
    """`save_model` writes `model_sha256`; a file written before it existed (none) still loads."""
    import jax.random as jr

    from avss_jax.nn.model_io import model_sha256, read_model, save_model
    from avss_jax.nn.nniol import NNIOLModel, NNIOLStructure, Scaling

    model = NNIOLModel.init(NNIOLStructure(), Scaling(0.0, 1.0, 0.0, 1.0), key=jr.PRNGKey(0))
    _, json_path = save_model(tmp_path / "m", model, config={"identify": {"delay": 1}})
    side = json.loads(json_path.read_text())
    assert side["model_sha256"] == model_sha256(side)
    read_model(tmp_path / "m")
    del side["model_sha256"]
    json_path.write_text(json.dumps(side))
    read_model(tmp_path / "m")
