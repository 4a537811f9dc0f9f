"""Batched robustness sweeps: spec parsing, exactness against single runs and
`avss run --set`, 2-device sharding, resumability, divergence flags, user errors, shipped configs.

Short horizons (0.3 s) keep this file quick; every test shares the compiled chunk programs
(`avss_jax.studies.sweep` caches them per structure).
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import numpy as np
import pyarrow.parquet as pq
import pytest
import tomli_w
from helpers import assert_tables_equal

from avss_jax import cli
from avss_jax.config import build, resolve
from avss_jax.sim.experiment import evaluate_jit
from avss_jax.sim.simulator import STATUS_NAMES
from avss_jax.studies import sweep as S
from avss_jax.studies.sweep.plan import _partition

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROW_RTOL = 1e-9  # the bound: a sweep row equals the single run within 1e-9 relative

# The test sweep: a PID and an exact FBL with its guards off (`saturate = false`, `g_floor = 0`),
# under bumps up to an extreme 3 m, sprung mass 250 / 450 kg (the FBL design model follows
# plant.ms: no [model] pin). 6 scenarios in chunks of 4, so the last chunk is padded.
BASE = {
    "road": {"kind": "bump", "t_start": 0.05},
    "reference": {"kind": "steps", "times": [0.1, 0.2], "levels": [0.02, 0.0]},
    "sim": {"t_final": 0.3},
    "controllers": [
        {"name": "pid", "kind": "pid"},
        {"name": "raw", "kind": "fbl", "saturate": False, "g_floor": 0.0},
    ],
    "sweep": {
        "mode": "grid",
        "chunk_size": 4,
        "grid": {"road.a": [0.02, 0.3, 3.0], "plant.ms": {"start": 250.0, "stop": 450.0, "num": 2}},
    },
}


def write_cfg(path, raw) -> str:
    with open(path, "wb") as f:
        tomli_w.dump(raw, f)
    return str(path)


def read_csv(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _close(sweep_text: str, run_value, key) -> None:
    """A CSV cell against a metrics.json value (null = non-finite)."""
    if run_value is None or isinstance(run_value, str):
        if run_value is None:
            assert not math.isfinite(float(sweep_text)), key
        else:
            assert sweep_text == run_value, key
        return
    if isinstance(run_value, bool):
        assert sweep_text == ("true" if run_value else "false"), key
        return
    a, b = float(sweep_text), float(run_value)
    assert abs(a - b) <= ROW_RTOL * max(abs(a), abs(b), 1e-300), (key, a, b)


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """The uninterrupted 1-device sweep of BASE, through the CLI."""
    d = tmp_path_factory.mktemp("sweep_ref")
    cfg_path = write_cfg(d / "sweep.toml", BASE)
    out = d / "out"
    assert cli.main(["sweep", cfg_path, "--out", str(out), "--no-figures"]) == 0
    return cfg_path, out


@pytest.fixture(scope="module")
def singles(ref):
    """Every (scenario, controller) of BASE as a separately built single run (`evaluate_jit`,
    what `avss run` calls), keyed by CSV row index."""
    cfg = resolve(copy.deepcopy(BASE))
    plan = S.plan_sweep(cfg)
    out = {}
    for i, row in enumerate(plan.values):
        scen = build(S.scenario_config(cfg, plan.keys, row))
        for c, ctrl in enumerate(scen.controllers.values()):
            _, m = evaluate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
            out[i * len(scen.controllers) + c] = cli.metrics_to_json(m)
    return out


def test_every_row_equals_its_single_run(ref, singles):
    rows = read_csv(ref[1] / "sweep.csv")
    assert len(rows) == 6 * 2 and len(singles) == len(rows)
    for i, row in enumerate(rows):
        for k, v in singles[i].items():
            _close(row[k], v, f"row {i} {k}")


def test_rows_equal_avss_run_with_set(ref, tmp_path):
    """`avss run CONFIG --set k=v ...` of a sampled scenario gives
    the same metrics.json as its rows of sweep.csv (a diverging scenario included)."""
    cfg_path, out = ref
    rows = read_csv(out / "sweep.csv")
    cfg = resolve(copy.deepcopy(BASE))
    plan = S.plan_sweep(cfg)
    for i in (1, 3):  # (a = 0.02, ms = 450): both fine; (a = 0.3, ms = 450): the raw FBL fails
        sets = sum((["--set", s] for s in S.set_args(plan.keys, plan.values[i])), [])
        run_dir = tmp_path / f"run{i}"
        assert cli.main(["run", cfg_path, *sets, "--out", str(run_dir)]) == 0
        with open(run_dir / "metrics.json") as f:
            metrics = json.load(f)
        mine = [r for r in rows if int(r["scenario"]) == i]
        assert [r["controller"] for r in mine] == list(metrics)
        for r in mine:
            for k in plan.keys:
                assert float(r[k]) == plan.values[i, plan.keys.index(k)]
            for k, v in metrics[r["controller"]].items():
                if isinstance(v, (dict, list)):  # per-step detail: the table has the worst step
                    continue
                _close(r[k], v, f"scenario {i} {r['controller']} {k}")


def test_diverging_rows_flagged_others_filled(ref, singles):
    """The guards-off FBL under the extreme bump: exactly the rows whose single run fails are
    flagged; every other row has finite metrics."""
    rows = read_csv(ref[1] / "sweep.csv")
    flagged = {i for i, r in enumerate(rows) if r["status"] != "ok"}
    expected = {i for i, m in singles.items() if m["status"] != "ok"}
    assert flagged == expected
    assert 0 < len(flagged) < len(rows)
    # per controller: at a = 0.3 m, ms = 450 kg only the unguarded FBL leaves the travel limit
    at = {(float(r["road.a"]), float(r["plant.ms"]), r["controller"]): r["status"] for r in rows}
    assert at[(0.3, 450.0, "raw")] == "travel_limit" and at[(0.3, 450.0, "pid")] == "ok"
    assert at[(3.0, 250.0, "pid")] == "travel_limit"
    for i, r in enumerate(rows):
        if i in flagged:
            assert int(r["k_fail"]) < 300 and r["meets_requirements"] == "false"
        else:
            assert int(r["k_fail"]) == 300
            for k in ("J", "overshoot_pct", "travel_max", "body_acc_rms", "tyre_deflection_rms"):
                assert math.isfinite(float(r[k])), (i, k)
    summary = json.loads((ref[1] / "summary.json").read_text())
    for name in ("pid", "raw"):
        n_bad = sum(1 for i in flagged if rows[i]["controller"] == name)
        assert summary["controllers"][name]["n_failed"] == n_bad


def test_two_devices_same_table_and_sharded(ref, tmp_path):
    cfg_path, out1 = ref
    out2 = tmp_path / "out2"
    script = textwrap.dedent(
        f"""
        import json, jax
        from avss_jax import cli, sweep as S
        assert len(jax.devices()) == 2, jax.devices()
        rc = cli.main(["sweep", {cfg_path!r}, "--out", {str(out2)!r}, "--no-figures"])
        plan = S.plan_sweep(cli.read_config({cfg_path!r}))
        runner = S.ChunkRunner(plan)
        a = runner(plan.chunk(1))["raw"]["J"]  # the padded last chunk
        # A chunk of 4096 (2048 per device): a batched LAPACK call in the loop set-up (the old
        # prefilter expm) deadlocked XLA's CPU runtime here, both pool threads waiting.
        big_cfg = cli.read_config({os.path.join(ROOT, "configs", "sweep_random.toml")!r},
                                  ["sweep.n=4096", "sim.t_final=0.01"])
        big = S.plan_sweep(big_cfg, 4096)
        n_big = len(S.ChunkRunner.host(S.ChunkRunner(big)(big.chunk(0)), 4096)[big.controllers[0]]["J"])
        print(json.dumps({{
            "n_big": n_big,
            "rc": rc,
            "devices": len(a.sharding.device_set),
            "spec": str(a.sharding.spec),
            "shards": sorted([[s.device.id, *s.data.shape] for s in a.addressable_shards]),
        }}))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.run(
        [sys.executable, "-c", script], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0, p.stderr[-3000:]
    info = json.loads(p.stdout.strip().splitlines()[-1])
    assert info["rc"] == 0 and info["n_big"] == 4096
    assert info["devices"] == 2 and info["shards"] == [[0, 2], [1, 2]]
    assert "batch" in info["spec"]
    assert json.loads((out2 / "sweep_info.json").read_text())["n_devices"] == 2
    r1, r2 = read_csv(out1 / "sweep.csv"), read_csv(out2 / "sweep.csv")
    assert len(r1) == len(r2) and list(r1[0]) == list(r2[0])
    for a, b in zip(r1, r2):
        for k in a:
            if a[k] in ("true", "false") or not _is_number(a[k]):
                assert a[k] == b[k], k
            else:
                x, y = float(a[k]), float(b[k])
                assert (
                    (x == y)
                    or (math.isnan(x) and math.isnan(y))
                    or abs(x - y) <= ROW_RTOL * max(abs(x), abs(y))
                ), (k, x, y)


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


def test_killed_then_resumed_equals_uninterrupted(ref, tmp_path, capsys):
    cfg_path, out1 = ref
    out = tmp_path / "out"
    args = ["sweep", cfg_path, "--out", str(out), "--no-figures"]
    # "killed" after the first chunk
    assert cli.main([*args, "--max-chunks", "1"]) == 0
    assert (out / "chunks" / "chunk_00000.npz").exists()
    assert not (out / "chunks" / "chunk_00001.npz").exists() and not (out / "sweep.csv").exists()
    # a partial write of the second chunk that the kill left behind: never trusted
    good = (out1 / "chunks" / "chunk_00001.npz").read_bytes()
    (out / "chunks" / "chunk_00001.npz").write_bytes(good[: len(good) // 2])
    capsys.readouterr()
    assert cli.main(args) == 0
    err = capsys.readouterr().err
    assert "chunk 2/2: stored file not trusted (unreadable" in err
    for f in ("sweep.csv", "summary.json"):
        assert (out / f).read_bytes() == (out1 / f).read_bytes(), f
    assert_tables_equal(pq.read_table(out / "sweep.parquet"), pq.read_table(out1 / "sweep.parquet"))
    info = json.loads((out / "sweep_info.json").read_text())
    assert (info["chunks_reused"], info["chunks_computed"]) == (1, 1)
    # a third run computes nothing and writes the same table
    assert cli.main(args) == 0
    info = json.loads((out / "sweep_info.json").read_text())
    assert (info["chunks_reused"], info["chunks_computed"]) == (2, 0)
    assert (out / "sweep.csv").read_bytes() == (out1 / "sweep.csv").read_bytes()


def test_chunks_of_another_sweep_are_not_trusted(ref, tmp_path):
    cfg = resolve(copy.deepcopy(BASE))
    from avss_jax.cli.sweep_store import ChunkStore

    plan = S.plan_sweep(cfg)
    store = ChunkStore(str(ref[1] / "chunks"), plan)
    host, why = store.load(0)
    assert why is None and set(host) == {"pid", "raw"}
    other = S.plan_sweep(resolve(dict(copy.deepcopy(BASE), sim={"t_final": 0.3, "travel_limit": 0.2})))
    assert other.spec_hash != plan.spec_hash
    assert ChunkStore(str(ref[1] / "chunks"), other).load(0) == (None, "another sweep")
    # a wrong payload under a right name and hash (e.g. a chunk copied from another index)
    bad = tmp_path / "chunks"
    bad.mkdir()
    (bad / "chunk_00001.npz").write_bytes((ref[1] / "chunks" / "chunk_00000.npz").read_bytes())
    assert ChunkStore(str(bad), plan).load(1) == (None, "another sweep")


def test_plan_discovers_what_each_key_sets():
    raw = copy.deepcopy(BASE)
    raw["sweep"]["grid"] = {"plant.ms": [250.0, 300.0, 450.0], "plant.u_max": [1e-3, 2e-3]}
    plan = S.plan_sweep(resolve(raw))
    paths = {
        n: jax.tree_util.tree_flatten_with_path(_partition(build(resolve(raw)), n)[0])[0]
        for n in plan.controllers
    }

    def named(n, j):
        return sorted(jax.tree_util.keystr(paths[n][i][0]) for i in plan.slots[n][j])

    # args are (plant, road, controller, reference, sim, metrics)
    assert named("raw", 0) == ["[0].ms", "[2].model.ms"]  # the design model follows plant.ms
    assert named("pid", 0) == ["[0].ms"]
    # plant.u_max: the model's, the controllers' (not given) and the metrics' normaliser follow
    assert named("raw", 1) == ["[0].u_max", "[2].model.u_max", "[2].u_max", "[5].u_max"]
    assert named("pid", 1) == ["[0].u_max", "[2].u_max", "[5].u_max"]
    raw["model"] = {"ms": 290.0}  # pinned: the model stays
    plan = S.plan_sweep(resolve(raw))
    assert named("raw", 0) == ["[0].ms"]


def test_latin_hypercube_and_uniform():
    lo, hi = np.array([250.0, 10.0]), np.array([450.0, 40.0])
    v = S.sample("lhs", 50, lo, hi, seed=3)
    for j in range(2):
        strata = np.floor((v[:, j] - lo[j]) / (hi[j] - lo[j]) * 50).astype(int)
        assert sorted(strata) == list(range(50))
    np.testing.assert_array_equal(v, S.sample("lhs", 50, lo, hi, seed=3))
    u = S.sample("uniform", 1000, lo, hi, seed=0)
    assert np.all((u >= lo) & (u <= hi)) and not np.array_equal(u[:50], v)
    raw = copy.deepcopy(BASE)
    raw["sweep"] = {"mode": "random", "method": "lhs", "n": 7, "seed": 1, "ranges": {"road.V": [10.0, 40.0]}}
    plan = S.plan_sweep(resolve(raw))
    assert plan.values.shape == (7, 1) and plan.n_chunks == 1 and plan.chunk_size == 7


BAD_SPECS = [
    ({"mode": "spiral"}, "sweep.mode: must be one of grid, random"),
    ({"mode": "grid", "grid": {"plant.foo": [1.0]}}, "sweep.grid.plant.foo: unknown key"),
    ({"mode": "grid", "grid": {"sim.t_final": [1.0, 2.0]}}, "sweep.grid.sim.t_final: not sweepable"),
    (
        {"mode": "grid", "grid": {"plant.ms": [-1.0, 290.0]}},
        "sweep.grid.plant.ms: value -1.0 is invalid: plant.ms",
    ),
    ({"mode": "grid", "grid": {"road.V": ["fast"]}}, "sweep.grid.road.V[0]: expected a finite number"),
    ({"mode": "grid", "grid": {"road.V": {"start": 1.0, "stop": 2.0}}}, "sweep.grid.road.V: expected {start"),
    ({"mode": "grid", "grid": {"controllers.nope.Kp": [1.0]}}, "no controller named 'nope'"),
    ({"mode": "grid", "grid": {"controllers.pid.direction": [-1.0, 1.0]}}, "not sweepable: it is the loop"),
    ({"mode": "grid", "grid": {"controllers.raw.poles": [1.0]}}, "only numeric (float) keys"),
    ({"mode": "grid", "grid": {"reference.levels": [1.0]}}, "cannot sweep section 'reference'"),
    (
        {"mode": "grid", "grid": {"road.V": [20.0]}, "chunk_size": 0},
        "sweep.chunk_size: expected an integer >= 1",
    ),
    ({"mode": "grid", "grid": {}}, "sweep.grid: expected a table of key = [values]"),
    (
        {"mode": "grid", "grid": {"road.V": [20.0]}, "plot": ["road.a"]},
        "sweep.plot: 'road.a' is not a swept key",
    ),
    ({"mode": "random", "ranges": {"road.V": [10.0, 40.0]}}, "sweep.n: required"),
    ({"mode": "random", "n": 4, "ranges": {"road.V": [40.0, 10.0]}}, "sweep.ranges.road.V: need low < high"),
    ({"mode": "random", "n": 4, "method": "sobol", "ranges": {"road.V": [1.0, 2.0]}}, "sweep.method"),
    (
        {"mode": "random", "n": 4, "ranges": {"road.lam": [0.0, 2.0]}},
        "sweep.ranges.road.lam: value 0.0 is invalid",
    ),
    ({"mode": "grid", "grid": {"road.V": [20.0]}, "n": 3}, "sweep.n: only for mode = 'random'"),
    ({"mode": "grid", "grid": {"road.V": [20.0]}, "bogus": 1}, "sweep.bogus: unknown key"),
    (None, "no [sweep] section"),
]


@pytest.mark.parametrize("spec, message", BAD_SPECS)
def test_bad_sweep_specs_exit_2_with_one_line(spec, message, tmp_path, capsys):
    raw = copy.deepcopy(BASE)
    if spec is None:
        del raw["sweep"]
    else:
        raw["sweep"] = spec
    path = write_cfg(tmp_path / "bad.toml", raw)
    out = tmp_path / "out"
    assert cli.main(["sweep", path, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("avss: error: "), err
    assert message in err, err
    assert not out.exists()


def test_bad_cli_options_exit_2(ref, tmp_path, capsys):
    assert cli.main(["sweep", ref[0], "--out", str(tmp_path / "o"), "--chunk-size", "0"]) == 2
    assert "--chunk-size" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert cli.main(["sweep", ref[0], "--out", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err


@pytest.mark.parametrize(
    "name, n, sets",
    [
        ("sweep_speed_height", 64, []),
        ("sweep_mass", 21, []),
        ("sweep_random", 12, ["--set", "sweep.n=12"]),
    ],
)
def test_shipped_configs_smoke(name, n, sets, tmp_path):
    """Each shipped sweep config, on a 50 ms horizon: it plans, runs, and writes the table,
    summary and figures; without [sweep] it is a valid `avss run` config too."""
    path = os.path.join(ROOT, "configs", f"{name}.toml")
    cfg = cli.read_config(path)
    full = S.plan_sweep(cfg)
    assert full.n_scenarios == {"sweep_random": 1024}.get(name, n)
    for c in full.controllers:  # a non-array leaf (an MLP's activation) is static, not an input
        assert all(eqx.is_array(x) for x in full.leaves[c])
    if name == "sweep_speed_height":
        assert all(any(map(callable, jax.tree.leaves(full.statics[c]))) for c in ("npc", "nnfbl_lie"))
    names = {c["name"] for c in cfg["controllers"]}
    assert {"pid", "fbl"} <= names
    out = tmp_path / "out"
    # one chunk shape and horizon for all three, so they share one compiled program
    args = ["sweep", path, "--out", str(out), "--set", "sim.t_final=0.05", "--chunk-size", "8", *sets]
    assert cli.main(args) == 0
    rows = read_csv(out / "sweep.csv")
    assert len(rows) == len(names) * n and {r["controller"] for r in rows} == names
    assert set(json.loads((out / "summary.json").read_text())["controllers"]) == names
    figs = sorted(os.listdir(out / "figures"))
    assert "distributions.png" in figs and "side_by_side.png" in figs
    assert ("heatmap_J.png" in figs) == (name != "sweep_mass")
    table = pq.read_table(out / "sweep.parquet")
    assert table.column_names == list(rows[0]) and table.num_rows == len(rows)
    np.testing.assert_array_equal(table.column("J").to_numpy(), [float(r["J"]) for r in rows])
    assert {r["status"] for r in rows} <= set(STATUS_NAMES.values())


# --------------------------------------------------------------------------------------------
# --out checks, the folder lock and the multi-process flags


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("avss: error: "), err
    return err


def _sweep_into(ref, out, *extra) -> int:
    return cli.main(["sweep", ref[0], "--out", str(out), "--no-figures", *extra])


@pytest.mark.parametrize(
    "case, message",
    [
        ("empty", "--out: empty path"),
        ("file", "exists and is not a folder"),
        ("under_file", "is a file, not a folder"),
        ("broken_link", "a broken symbolic link"),
        ("sys", "cannot write"),  # /sys: refused to root too (mkdir there is EPERM)
        ("read_only", "cannot write"),  # mode 555 (root may write there: then /sys stands in)
        ("foreign", "a non-empty folder that avss sweep did not write"),
        ("avss_run", "a non-empty folder that avss sweep did not write"),
    ],
)
def test_bad_out_refused_before_any_work(case, message, ref, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    out = {
        "empty": "",
        "file": str(f),
        "under_file": str(f / "sub" / "out"),
        "broken_link": str(tmp_path / "link"),
        "sys": "/sys/avss_sweep_test/out",
        "read_only": str(tmp_path / "ro" / "out"),
        "foreign": str(tmp_path / "foreign"),
        "avss_run": str(tmp_path / "run"),
    }[case]
    if case == "broken_link":
        os.symlink(tmp_path / "nowhere", out)
    if case == "read_only":
        (tmp_path / "ro").mkdir()
        os.chmod(tmp_path / "ro", 0o555)
        if os.access(tmp_path / "ro", os.W_OK):  # root: the folder is writable to it
            out, message = "/sys/avss_sweep_test/out", "cannot write"
    if case == "foreign":
        os.mkdir(out)
        (tmp_path / "foreign" / "notes.txt").write_text("mine")
    if case == "avss_run":  # an `avss run` folder is not a sweep's
        os.mkdir(out)
        for name in ("metrics.json", "config.toml", ".avss"):
            (tmp_path / "run" / name).write_text("{}")
    before = sorted(os.listdir(tmp_path))
    assert _sweep_into(ref, out) == 2
    assert message in _error_line(capsys)
    assert sorted(os.listdir(tmp_path)) == before  # nothing created, nothing removed
    assert not os.path.exists("/sys/avss_sweep_test")
    if case == "foreign":
        assert os.listdir(out) == ["notes.txt"] and (tmp_path / "foreign" / "notes.txt").read_text() == "mine"
    if case == "read_only":
        os.chmod(tmp_path / "ro", 0o755)


def test_busy_folder_refused_naming_the_holder(ref, tmp_path, capsys):
    """One sweep per folder: a second sweep into a folder whose lock is held (here by another
    process) exits 2 naming that process; once it is killed, the lock is free again."""
    import socket

    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from avss_jax.cli.sweep_store import SweepLock; "
            "SweepLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(120)",
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert _sweep_into(ref, out) == 2
        err = _error_line(capsys)
        assert "another sweep is writing into this folder" in err
        assert f"pid {holder.pid} on {socket.gethostname()}" in err
        assert sorted(os.listdir(out)) == [".avss-sweep.lock"]  # the refused sweep wrote nothing
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert _sweep_into(ref, out) == 0  # the kernel dropped the killed holder's lock
    assert (out / "sweep.csv").read_bytes() == (ref[1] / "sweep.csv").read_bytes()


def test_folder_of_another_sweep_refused_unless_fresh(ref, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(ref[1], out)
    (out / "figures").mkdir(exist_ok=True)
    (out / "figures" / "heatmap_J.png").write_bytes(b"old")

    def files():  # the lock file names its last holder: not compared
        return {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != ".avss-sweep.lock"}

    before = files()
    for extra in (["--set", "sim.travel_limit=0.25"], ["--chunk-size", "3"]):
        assert _sweep_into(ref, out, *extra) == 2
        err = _error_line(capsys)
        assert "holds another sweep" in err and "use --fresh" in err, err
        assert files() == before
    # --fresh discards the other sweep's chunks and outputs (figures included), then runs
    assert _sweep_into(ref, out, "--set", "sim.travel_limit=0.25", "--fresh") == 0
    summary = json.loads((out / "summary.json").read_text())
    hashes = {str(np.load(p)["spec_hash"]) for p in (out / "chunks").glob("chunk_*.npz")}
    assert hashes == {summary["spec_hash"]} and len(hashes) == 1
    assert summary["spec_hash"] != json.loads((ref[1] / "summary.json").read_text())["spec_hash"]
    assert not (out / "figures").exists()
    assert json.loads((out / "sweep_info.json").read_text())["chunks_computed"] == 2


def test_rerun_cleans_what_a_kill_left(ref, tmp_path):
    """A SIGKILL during a chunk's write or the final write leaves temporary files in the folder
    (the lock says nobody is writing): the next run removes them, reuses the chunks and writes
    the same table."""
    out = tmp_path / "out"
    shutil.copytree(ref[1], out)
    (out / "chunks" / "chunk_00001.npz.999.tmp").write_bytes(b"partial")
    (out / ".avss-sweep-tmp").mkdir()
    (out / ".avss-sweep-tmp" / "sweep.csv").write_text("partial")
    assert _sweep_into(ref, out) == 0
    assert not (out / ".avss-sweep-tmp").exists()
    assert not list((out / "chunks").glob("*.tmp"))
    assert json.loads((out / "sweep_info.json").read_text())["chunks_reused"] == 2
    assert (out / "sweep.csv").read_bytes() == (ref[1] / "sweep.csv").read_bytes()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--num-processes", "0"], "--num-processes: must be >= 1"),
        (["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"], "--process-id: must be <"),
        (["--process-id", "-1", "--num-processes", "2", "--coordinator", "h:1"], "--process-id: must be >="),
        (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "expected HOST:PORT"),
        (["--coordinator", "h:99999", "--num-processes", "2", "--process-id", "0"], "expected HOST:PORT"),
        (["--num-processes", "2"], "--coordinator, --process-id: required with the others"),
        # valid, but from inside a Python process that already runs JAX: only as a command
        (["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "1"], "as a command"),
    ],
)
def test_bad_process_flags_exit_2(flags, message, ref, tmp_path, capsys):
    assert _sweep_into(ref, tmp_path / "out", *flags) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_one_process_flag_and_help(ref, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(ref[1], out)
    assert _sweep_into(ref, out, "--num-processes", "1") == 0  # one process: no jax.distributed
    assert json.loads((out / "sweep_info.json").read_text())["process_count"] == 1
    capsys.readouterr()
    try:
        rc = cli.main(["sweep", "--help"])
    except SystemExit as e:
        rc = e.code
    assert rc == 0
    text = " ".join(capsys.readouterr().out.split())
    for s in ("--coordinator HOST:PORT", "--num-processes N", "--process-id I", "srun", "gloo"):
        assert s in text, s
    from avss_jax.cli.sweep_processes import HEARTBEAT_TIMEOUT_S, INIT_TIMEOUT_S, SHUTDOWN_TIMEOUT_S

    assert f"heartbeat {HEARTBEAT_TIMEOUT_S} s" in text and f"connect {INIT_TIMEOUT_S} s" in text
    assert f"shutdown {SHUTDOWN_TIMEOUT_S} s" in text


def test_binned_heatmap_cell_is_the_worst_of_its_points():
    """Above `SCATTER_MAX` points a random sweep's heatmap is binned: each cell holds the largest
    finite value of the points in it (the smallest for the pass/fail code), NaN where none."""
    from avss_jax.cli import plotting_sweep as ps

    rng = np.random.default_rng(0)
    x, y = rng.uniform(250, 450, 5000), rng.uniform(0.02, 0.14, 5000)
    v = rng.normal(size=5000)
    v[::7] = np.nan
    Z, ext = ps._binned(x, y, v)
    assert ext == (x.min(), x.max(), y.min(), y.max())
    ix = np.minimum(((x - x.min()) / (x.max() - x.min()) * ps.BINS).astype(int), ps.BINS - 1)
    iy = np.minimum(((y - y.min()) / (y.max() - y.min()) * ps.BINS).astype(int), ps.BINS - 1)
    for a, b in [(0, 0), (ps.BINS - 1, ps.BINS - 1), (10, 37), (40, 5)]:
        m = (ix == a) & (iy == b) & np.isfinite(v)
        want = v[m].max() if m.any() else np.nan
        np.testing.assert_equal(Z[b, a], want)
    Zmin, _ = ps._binned(x, y, np.where(np.isnan(v), 0.0, v), worst=False)
    assert np.nanmin(Zmin) == np.min(np.where(np.isnan(v), 0.0, v))
