"""`--out` checked before any work, signals, bounds, sidecars, failed-run metrics,
config-relative paths, one-line argument errors. Every refusal is exit 2 and one line on stderr,
with no traceback and no temporary or output folder left behind."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

import avss_jax as av
from avss_jax import cli
from avss_jax.sim.metrics import MetricSettings, compute_metrics, step_metrics

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPEN = os.path.join(REPO, "configs", "open_loop.toml")
SHORT = ["--set", "sim.t_final=0.05"]
# PID and open loop: two controllers that compile fast
TWO = """
[sim]
t_final = 0.05
[[controllers]]
name = "pid"
kind = "pid"
[[controllers]]
name = "fbl"
kind = "none"
"""


def _err_one_line(capsys, code, needle=""):
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert code == 2, (code, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err
    return err


def _leftovers(folder):
    return sorted(p for p in os.listdir(folder) if p.startswith(".avss-"))


def _write(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    return str(path)


# -- --out --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "command, config",
    [
        ("run", "configs/open_loop.toml"),
        ("identify", "configs/identify.toml"),
        ("tune", "configs/tune_fbl.toml"),
    ],
)
def test_out_file_or_under_file_or_empty_or_foreign_folder(capsys, tmp_path, command, config):
    cfg = os.path.join(REPO, config)
    f = tmp_path / "afile"
    f.write_text("keep me")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.toml").write_text("# mine, with comments\n")
    for out, needle in (
        (str(f), "exists and is not a folder"),
        (str(f / "sub"), "is a file, not a folder"),
        ("", "--out: empty path"),
        (str(foreign), "did not write"),
    ):
        _err_one_line(capsys, cli.main([command, cfg, "--out", out]), needle)
    # checked before the config is even read
    _err_one_line(capsys, cli.main([command, str(tmp_path / "missing.toml"), "--out", str(f)]), "afile")
    assert f.read_text() == "keep me"
    assert os.listdir(foreign) == ["config.toml"]
    assert (foreign / "config.toml").read_text() == "# mine, with comments\n"
    assert sorted(os.listdir(tmp_path)) == ["afile", "foreign"]


def test_out_unwritable_is_refused_by_access_and_by_probe(capsys, tmp_path, monkeypatch):
    parent = tmp_path / "p"
    parent.mkdir()
    out = str(parent / "out")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, m, **k: False if str(p) == str(parent) else real_access(p, m))
    _err_one_line(capsys, cli.main(["run", OPEN, "--out", out]), "cannot write in")
    monkeypatch.setattr(os, "access", real_access)
    # os.access says yes (as it does for root), but the filesystem refuses (read-only mount)
    real_mkdtemp = cli.tempfile.mkdtemp

    def read_only(*a, dir=None, **k):
        if dir == str(parent):
            raise OSError(30, "Read-only file system")
        return real_mkdtemp(*a, dir=dir, **k)

    monkeypatch.setattr(cli.tempfile, "mkdtemp", read_only)
    _err_one_line(capsys, cli.main(["run", OPEN, "--out", out]), "Read-only file system")
    assert os.listdir(parent) == []


def test_out_unwritable_for_real_without_root_privileges(tmp_path):
    """A 0555 folder, and a process that cannot override permission bits (root with
    CAP_DAC_OVERRIDE dropped by setpriv; an ordinary user as is)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    cmd = [sys.executable, "-m", "avss_jax.cli", "run", OPEN, "--out", str(ro / "out")]
    if os.geteuid() == 0:
        drop = "-dac_override,-dac_read_search"
        cmd = ["setpriv", f"--inh-caps={drop}", f"--bounding-set={drop}", *cmd]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120)
    finally:
        ro.chmod(0o755)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "cannot write in" in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(ro) == []


def test_avss_folder_is_replaced_as_a_whole(capsys, tmp_path, monkeypatch):
    out = tmp_path / "out"
    two = _write(tmp_path / "two.toml", TWO)
    assert cli.main(["run", two, "--out", str(out)]) == 0
    assert (out / ".avss").is_file()
    assert {"travel_pid.png", "travel_fbl.png"} <= set(os.listdir(out / "figures"))
    (out / "extra.txt").write_text("stale")
    # a failure while writing the new folder leaves the old one exactly as it was
    import avss_jax.cli.plotting as P

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    before = {p: (out / p).read_bytes() for p in ("metrics.json", "config.toml", "extra.txt")}
    monkeypatch.setattr(P, "write_run_figures", boom)
    with pytest.raises(RuntimeError):
        cli.main(["run", OPEN, "--out", str(out), *SHORT])
    assert {p: (out / p).read_bytes() for p in before} == before
    assert _leftovers(tmp_path) == []
    monkeypatch.undo()
    # another config: nothing of the first run is left
    assert cli.main(["run", OPEN, "--out", str(out), *SHORT]) == 0
    assert sorted(os.listdir(out / "figures")) == [
        "control.png",
        "road.png",
        "travel.png",
        "travel_passive.png",
    ]
    assert not (out / "extra.txt").exists()
    assert list(json.loads((out / "metrics.json").read_text())) == ["passive"]
    assert sorted(os.listdir(tmp_path)) == ["out", "two.toml"]
    # an empty existing folder is fine too
    (tmp_path / "empty").mkdir()
    assert cli.main(["run", OPEN, "--out", str(tmp_path / "empty"), *SHORT]) == 0
    assert (tmp_path / "empty" / "metrics.json").is_file()


def test_out_with_missing_parents_is_created_and_removed_on_failure(capsys, tmp_path, monkeypatch):
    import avss_jax.cli.plotting as P

    monkeypatch.setattr(P, "write_run_figures", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        cli.main(["run", OPEN, "--out", str(tmp_path / "a" / "b" / "out"), *SHORT])
    assert os.listdir(tmp_path) == []


# -- signals ------------------------------------------------------------------------------------


def test_sigterm_in_process_is_like_sigint(capsys, tmp_path, monkeypatch):
    import avss_jax.cli.plotting as P

    def term(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises here
        raise AssertionError("SIGTERM was not handled")

    monkeypatch.setattr(P, "write_run_figures", term)
    out = tmp_path / "out"
    before = signal.getsignal(signal.SIGTERM)
    code = cli.main(["run", OPEN, "--out", str(out), *SHORT])
    err = capsys.readouterr().err.strip()
    assert code == 128 + signal.SIGTERM and err == "avss: terminated (SIGTERM)", err
    assert os.listdir(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def _start_stuck_run(out):
    """A real `avss run` that hangs in the write phase (figures), after its files are written."""
    code = (
        "import sys, time; import avss_jax.cli.plotting as P; "
        "P.write_run_figures = lambda *a, **k: time.sleep(600); "
        "from avss_jax.cli import main; "
        f"sys.exit(main(['run', {OPEN!r}, '--out', {str(out)!r}, '--set', 'sim.t_final=0.05']))"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    parent = os.path.dirname(out)
    deadline = time.time() + 120
    while time.time() < deadline:
        tmps = [d for d in _leftovers(parent) if os.path.isfile(os.path.join(parent, d, "metrics.json"))]
        if tmps:
            return p, tmps[0]
        if p.poll() is not None:
            raise AssertionError(p.communicate()[1])
        time.sleep(0.1)
    p.kill()
    p.communicate()
    raise AssertionError("the run never reached its write phase")


def test_sigterm_and_sigkill_subprocess(capsys, tmp_path):
    out = tmp_path / "out"
    # SIGTERM: exit 143, one line, temporary folder removed
    p, tmp = _start_stuck_run(out)
    assert tmp.startswith(f".avss-tmp-{p.pid}-")
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + signal.SIGTERM
    assert err.strip() == "avss: terminated (SIGTERM)", err
    assert os.listdir(tmp_path) == []
    # SIGKILL leaves it behind; the next run into the same parent removes it (its process is dead)
    p, tmp = _start_stuck_run(out)
    p.kill()
    p.communicate(timeout=60)
    assert _leftovers(tmp_path) == [tmp]
    live = tmp_path / f".avss-tmp-{os.getpid()}-live"  # a live process's folder is kept
    live.mkdir()
    assert cli.main(["run", OPEN, "--out", str(out), *SHORT]) == 0
    assert _leftovers(tmp_path) == [live.name]
    assert (out / "figures" / "road.png").is_file()


# -- bounds, empty config, seeds, argument errors -----------------------------------------------


@pytest.mark.parametrize(
    "sets, needle",
    [
        (["sim.t_final=1e308"], "sim.t_final / sim.Ts"),
        (["sim.Ts=1e-300"], "sim.t_final / sim.Ts"),
        (["sim.n_sub=99999999999999999999"], "sim.n_sub: integer out of range"),
        (["sim.n_sub=1e18"], "sim.n_sub: expected an integer"),
        (["sim.n_sub=1000000000000000000"], "sim.n_sub: at most 1000"),
        (["sim.t_final=1000.0", "sim.n_sub=1000"], "sim.n_sub: 1000000 samples x 1000"),
        (["road.seed=-1"], "road.seed: must be >= 0"),
        (["road.n_terms=100000000"], "road.n_terms"),
        (["road.t_fade=-1.0"], "road.t_fade"),
    ],
)
def test_bounds_run(capsys, tmp_path, sets, needle):
    cfg = OPEN
    if sets[0].startswith("road."):
        cfg = _write(tmp_path / "cfg" / "iso.toml", '[road]\nkind = "iso8608"\n')
    argv = ["run", cfg, "--out", str(tmp_path / "o")]
    for s in sets:
        argv += ["--set", s]
    t0 = time.perf_counter()
    _err_one_line(capsys, cli.main(argv), needle)
    assert time.perf_counter() - t0 < 5.0  # refused, not run
    assert not (tmp_path / "o").exists() and _leftovers(tmp_path) == []


@pytest.mark.parametrize(
    "sets, needle",
    [
        (["identify.n_samples=1e12"], "identify.n_samples: expected an integer"),
        (["identify.n_samples=1000000000000"], "identify.n_samples: 1000000000000 x identify.hold"),
        (["identify.n_samples=900000", "identify.n_restarts=64"], "GiB for Levenberg-Marquardt"),
        (["identify.seed=-1"], "identify.seed: must be >= 0"),
        (["identify.max_iter=1000000000"], "identify.max_iter"),
    ],
)
def test_bounds_identify(capsys, tmp_path, sets, needle):
    argv = ["identify", os.path.join(REPO, "configs/identify.toml"), "--out", str(tmp_path / "o")]
    for s in sets:
        argv += ["--set", s]
    _err_one_line(capsys, cli.main(argv), needle)
    assert os.listdir(tmp_path) == []


def test_empty_config_is_refused(capsys, tmp_path):
    for text in ("", "# only a comment\n"):
        path = _write(tmp_path / "cfg" / "empty.toml", text)
        _err_one_line(capsys, cli.main(["run", path, "--out", str(tmp_path / "o")]), "empty config")
        _err_one_line(capsys, cli.main(["run", path, "--out", str(tmp_path / "o"), *SHORT]), "empty config")
    assert sorted(os.listdir(tmp_path)) == ["cfg"]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (
            ["sweep", OPEN, "--chunk-size", "abc"],
            "avss sweep: argument --chunk-size: invalid int value: 'abc'",
        ),
        (["run"], "avss run: the following arguments are required: config"),
        (["fly", OPEN], "argument command: invalid choice: 'fly'"),
        (["run", OPEN, "--bogus"], "unrecognized arguments: --bogus"),
        ([], "the following arguments are required: command"),
    ],
)
def test_argument_errors_take_one_line(capsys, argv, needle):
    _err_one_line(capsys, cli.main(argv), needle)


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"avss {cli._version()}"
    r = subprocess.run([sys.executable, "-m", "avss_jax.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("avss 0.")


# -- non-finite runs, failed-run metrics --------------------------------------------------------


def test_nonfinite_run_gets_figures_and_partial_metrics(capsys, tmp_path):
    out = tmp_path / "o"
    code = cli.main(["run", OPEN, "--out", str(out), "--set", "sim.t_final=1.4", "--set", "road.a=1e308"])
    assert code == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())["passive"]
    assert m["status"] == "nonfinite" and m["J_partial"] is True
    k = m["k_fail"]
    assert 1250 <= k < 1300  # at the bump
    d = np.load(out / "trajectories.npz")
    e = (d["passive.y"][:k] - d["y_ref"][:k]) / 0.1
    assert m["J"] == pytest.approx(float(np.mean(e**2)), rel=1e-12)  # only the samples before k_fail
    assert m["travel_max"] == pytest.approx(float(np.max(np.abs(d["passive.y"][:k]))))
    assert m["per_step"]["rise_time_s"][1:] == [None, None]  # the steps after the failure
    for f in ("road", "travel", "control", "travel_passive"):
        assert (out / "figures" / f"{f}.png").stat().st_size > 1000
    assert "(partial)" in (out / "table4.md").read_text()


def _solution(y, u, y_ref, status, k_fail, Ts=0.1):
    from avss_jax.sim.simulate import Solution

    n = y.shape[0]
    x = jnp.zeros((n, 6)).at[:, 1].set(y)
    return Solution(
        t=jnp.arange(n) * Ts,
        x=x,
        y=y,
        u=u,
        w=jnp.zeros(n),
        y_ref=y_ref,
        x_final=x[-1],
        status=jnp.array(status),
        k_fail=jnp.array(k_fail),
        counters={},
    )


def test_failed_run_metrics_cover_only_samples_before_k_fail():
    n, Ts = 20, 0.1
    t = np.arange(n) * Ts
    ref = av.StepSequence(times=(0.2, 1.2), levels=(0.01, 0.0))
    y_ref = jnp.asarray(np.where((t >= 0.2) & (t < 1.2), 0.01, 0.0))
    # tracks the first step perfectly, then "fails" at sample 8; the frozen stretch after it is
    # garbage that must not count
    y = jnp.asarray(np.where(t < 0.8, np.asarray(y_ref), 0.05))
    u = jnp.asarray(np.where(t < 0.8, 2e-4, 1e-3))
    p = av.PlantParams()
    m = compute_metrics(_solution(y, u, y_ref, 3, 8), p, ref, MetricSettings(), n * Ts)
    assert float(m["J"]) == pytest.approx(0.2**2)  # (u/u_max)^2 over the 8 valid samples
    assert bool(m["J_partial"])
    assert float(m["control_peak_pct"]) == pytest.approx(20.0)
    assert float(m["travel_max"]) == pytest.approx(0.01)
    assert float(m["rise_time_s"]) == pytest.approx(0.0) and float(m["overshoot_pct"]) == 0.0
    rise, over, sse = step_metrics(jnp.asarray(t), y, ref, n * Ts, 0.7, valid=jnp.arange(n) < 8)
    assert math.isnan(float(rise[1])) and math.isnan(float(over[1])) and math.isnan(float(sse[1]))
    assert float(over[0]) == 0.0
    # the same trajectory as an ok run counts everything
    ok = compute_metrics(_solution(y, u, y_ref, 0, n), p, ref, MetricSettings(), n * Ts)
    assert not bool(ok["J_partial"]) and float(ok["travel_max"]) == pytest.approx(0.05)
    assert float(ok["overshoot_pct"]) > 100
    # failure at the first sample: nothing to measure
    none = compute_metrics(_solution(y, u, y_ref, 1, 0), p, ref, MetricSettings(), n * Ts)
    assert math.isnan(float(none["J"])) and math.isnan(float(none["travel_max"]))


# -- sidecars -----------------------------------------------------------------------------------


def _nn_config(tmp_path, model_dir):
    return _write(
        tmp_path / "nn.toml",
        f'[sim]\nt_final = 0.05\n[[controllers]]\nname = "nn"\nkind = "nnfbl"\nmodel_file = "{model_dir}"\n',
    )


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda s: s["config"].update(Ts_model=float("nan")), "config.Ts_model: must be a finite number"),
        (lambda s: s["config"].update(Ts_model=1e308), "more than the maximum"),
        (lambda s: s["config"].update(Ts_model=1e300), "more than the maximum"),
        (lambda s: s["config"].update(Ts_model=-0.001), "config.Ts_model: must be a finite number"),
        (lambda s: s["config"].update(Ts_model="1 ms"), "config.Ts_model"),
        (lambda s: s.update(config="abc"), "config: must be an object"),
        (lambda s: s["scaling"].update(y_std=0.0), "scaling.y_std: must be > 0"),
        (lambda s: s["scaling"].update(u_mean=float("inf")), "scaling.u_mean: must be a finite number"),
        (lambda s: s["structure"].update(hidden_f=10**9), "structure.hidden_f: must be an integer"),
    ],
)
def test_bad_sidecar_fields(capsys, tmp_path, edit, needle):
    model = tmp_path / "m"
    shutil.copytree(os.path.join(REPO, "models", "table3"), model)
    side = json.loads((model / "model.json").read_text())
    edit(side)
    (model / "model.json").write_text(json.dumps(side))  # NaN/Infinity as Python's json writes them
    err = _err_one_line(
        capsys, cli.main(["run", _nn_config(tmp_path, model), "--out", str(tmp_path / "o")]), needle
    )
    assert err.startswith("avss: error: controllers.nn.model_file: ") and "model.json" in err
    assert not (tmp_path / "o").exists()


# -- paths relative to the config file ----------------------------------------------------------


def test_paths_resolve_relative_to_the_config_file(capsys, tmp_path, monkeypatch):
    shutil.copytree(os.path.join(REPO, "models", "table3"), tmp_path / "models" / "t3")
    cfg = _nn_config(tmp_path / "configs", "../models/t3")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert cli.main(["run", cfg, "--out", "o1"]) == 0
    resolved = (elsewhere / "o1" / "config.toml").read_text()
    assert f'model_file = "{tmp_path / "models" / "t3"}"' in resolved
    # the resolved config runs from anywhere
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", str(elsewhere / "o1" / "config.toml"), "--out", "o2"]) == 0
    # --set values are relative to the working directory
    monkeypatch.chdir(tmp_path / "models")
    assert (
        cli.main(["run", cfg, "--out", str(tmp_path / "o3"), "--set", "controllers.nn.model_file='t3'"]) == 0
    )
    _err_one_line(
        capsys,
        cli.main(["run", cfg, "--out", str(tmp_path / "o4"), "--set", "controllers.nn.model_file='../t3'"]),
        "controllers.nn.model_file",
    )
    _err_one_line(
        capsys,
        cli.main(["run", cfg, "--out", str(tmp_path / "o4"), "--set", "controllers.nn.model_file=''"]),
        "controllers.nn.model_file: expected a file path",
    )
    assert not (tmp_path / "o4").exists()
