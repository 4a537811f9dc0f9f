"""Multi-process sweeps for real: two `avss sweep` processes on localhost, one CPU device each,
joined by `jax.distributed` (gloo gathers, initialised in the same process before its backend
starts), against the single-process table; then one process killed mid-sweep, the other's exit,
and the resume; and process 0's refusal of its `--out` ending every process.

Kept small for a 2-core CI machine: a PID-only sweep (the FBL's program takes ~3x longer to
trace and compile, in each process), a 0.3 s horizon, 32 scenarios in 16 chunks of 2 (one row per
process per chunk; many chunks so that a kill lands mid-sweep).
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
import tomli_w
from helpers import assert_tables_equal

from avss_jax import cli
from avss_jax.cli.sweep_processes import HEARTBEAT_TIMEOUT_S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROW_RTOL = 1e-9  # the bound on J (and every other float column) across process counts
MAIN = "import sys; from avss_jax.cli import main; sys.exit(main())"
N_CHUNKS = 16

SWEEP = {
    "road": {"kind": "bump", "t_start": 0.05},
    "reference": {"kind": "steps", "times": [0.1, 0.2], "levels": [0.02, 0.0]},
    "sim": {"t_final": 0.3},
    "controllers": [{"name": "pid", "kind": "pid"}],
    "sweep": {
        "mode": "grid",
        "chunk_size": 2,
        # a = 3 m drives the PID off the travel limit: a failing row crosses processes too
        "grid": {
            "road.a": [0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 1.0, 3.0],
            "plant.ms": {"start": 250.0, "stop": 450.0, "num": 4},
        },
    },
}


def _free_port(lo: int = 20000, hi: int = 60000) -> int:
    for _ in range(200):
        port = random.randint(lo, hi)
        with socket.socket() as s:
            try:
                s.bind(("", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_", "XLA_FLAGS"))}
    env.update(JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", **extra)
    return env


def start(cfg: str, folder, how: str) -> list[subprocess.Popen]:
    """The same command line in two working directories `folder/p0`, `folder/p1` (as on two
    hosts), `--out out` relative: process 1 must write nothing there.

    `how="flags"`: `--coordinator localhost:PORT --num-processes 2 --process-id I`.
    `how="slurm"`: no flags; the variables `srun` sets (JAX's SLURM detection derives the
    coordinator port from the job id: `id % 4096 + 61440`)."""
    procs = []
    if how == "slurm":
        port = _free_port(61440, 65535)
        job = str(port - 61440 + 4096 * random.randint(1, 999))
    else:
        port = _free_port()
    for i in range(2):
        cwd = folder / f"p{i}"
        cwd.mkdir(exist_ok=True)
        cmd = [sys.executable, "-c", MAIN, "sweep", cfg, "--out", "out", "--no-figures"]
        if how == "flags":
            cmd += ["--coordinator", f"localhost:{port}", "--num-processes", "2", "--process-id", str(i)]
            env = _env()
        else:
            env = _env(
                SLURM_JOB_ID=job,
                SLURM_STEP_NODELIST="localhost",
                SLURM_NTASKS="2",
                SLURM_PROCID=str(i),
                SLURM_LOCALID=str(i),
            )
        err = open(folder / f"p{i}.err", "w")
        kw = dict(cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        procs.append(subprocess.Popen(cmd, **kw))
        err.close()
    return procs


def finish(procs, timeout=300) -> list[int]:
    try:
        return [p.wait(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def read_csv(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def worst_difference(rows_a, rows_b) -> dict[str, float]:
    """Per float column, the largest relative difference (0.0: bit-identical); every other
    cell must be equal."""
    assert len(rows_a) == len(rows_b) and list(rows_a[0]) == list(rows_b[0])
    worst = {}
    for a, b in zip(rows_a, rows_b):
        for k in a:
            try:
                x, y = float(a[k]), float(b[k])
            except ValueError:
                assert a[k] == b[k], k
                continue
            if k in ("scenario", "k_fail") or a[k] in ("true", "false"):
                assert a[k] == b[k], k
            elif x == y or (math.isnan(x) and math.isnan(y)):
                worst.setdefault(k, 0.0)
            else:
                worst[k] = max(worst.get(k, 0.0), abs(x - y) / max(abs(x), abs(y)))
    return worst


def _chunks(out) -> int:
    return len(list((out / "chunks").glob("chunk_*.npz"))) if (out / "chunks").exists() else 0


def _wait_for(cond, procs, timeout=240.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert all(p.poll() is None for p in procs), "a process ended before the kill"
        assert time.monotonic() - t0 < timeout, "timed out waiting for a chunk"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def cfg(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("procs") / "sweep.toml"
    with open(path, "wb") as f:
        tomli_w.dump(SWEEP, f)
    return str(path)


@pytest.fixture(scope="module")
def one(cfg, tmp_path_factory):
    """The single-process table (this pytest process, 1 device)."""
    out = tmp_path_factory.mktemp("one") / "out"
    assert cli.main(["sweep", cfg, "--out", str(out), "--no-figures"]) == 0
    return out


@pytest.fixture(scope="module")
def two(cfg, tmp_path_factory):
    """The uninterrupted 2-process sweep, launched as under SLURM (no flags)."""
    d = tmp_path_factory.mktemp("two")
    t0 = time.monotonic()
    rcs = finish(start(cfg, d, "slurm"))
    return d, rcs, time.monotonic() - t0


def test_two_processes_equal_one_process(one, two):
    d, rcs, wall = two
    errs = [(d / f"p{i}.err").read_text() for i in range(2)]
    assert rcs == [0, 0], errs
    assert "2 processes (this is process 0)" in errs[0] and "on 2 cpu device(s)" in errs[0]
    # process 1 says which shard it ran, and writes nothing: not even its --out folder
    assert "process 1/2: ran rows 1:2 of each chunk of 2 on " in errs[1], errs[1]
    assert f"for {N_CHUNKS} chunk(s)" in errs[1]
    assert os.listdir(d / "p1") == []
    out = d / "p0" / "out"
    info = json.loads((out / "sweep_info.json").read_text())
    assert info["process_count"] == 2 and info["n_devices"] == 2 and info["chunks_computed"] == N_CHUNKS
    rows1, rows2 = read_csv(one / "sweep.csv"), read_csv(out / "sweep.csv")
    assert len(rows2) == 32 and {r["status"] for r in rows2} == {"ok", "travel_limit"}
    worst = worst_difference(rows1, rows2)
    differ = {k: f"{v:.2g}" for k, v in worst.items() if v}
    print(f"2 processes vs 1 (wall {wall:.1f} s): J {worst['J']:.3g}, columns that differ: {differ}")
    assert max(worst.values()) <= ROW_RTOL


def test_killed_process_ends_the_other_then_resume(cfg, two, tmp_path):
    """SIGKILL process 1 mid-sweep: process 0 exits 1 with one line within the heartbeat
    timeout. Resume, SIGKILL process 0 (the coordinator and writer) mid-sweep: process 1 exits
    the same way. Resume again: the table is byte-identical to the uninterrupted one."""
    out = tmp_path / "p0" / "out"

    def killed(victim: int, n_before: int) -> int:
        procs = start(cfg, tmp_path, "flags")
        try:
            _wait_for(lambda: _chunks(out) > n_before, procs)
            procs[victim].kill()
            t0 = time.monotonic()
            other = procs[1 - victim]
            rc = other.wait(timeout=HEARTBEAT_TIMEOUT_S + 60)
            dt = time.monotonic() - t0
        finally:
            finish(procs, timeout=5)
        err = (tmp_path / f"p{1 - victim}.err").read_text()
        assert rc == 1, err
        assert dt <= HEARTBEAT_TIMEOUT_S, dt
        assert "Traceback" not in err, err
        lines = [ln for ln in err.splitlines() if ln.startswith("avss:")]
        assert len(lines) == 1 and err.rstrip().endswith(lines[0]), err
        me = 1 - victim
        assert lines[0].startswith(f"avss: error: process {me}/2: lost the other processes ("), err
        assert "run the same command again to resume" in lines[0]
        n = _chunks(out)
        assert n_before < n < N_CHUNKS and not (out / "sweep.csv").exists()
        print(f"killed process {victim}: process {me} exited {rc} after {dt:.2f} s, {n} chunks stored")
        return n

    n1 = killed(1, 0)
    n2 = killed(0, n1)
    rcs = finish(start(cfg, tmp_path, "flags"))
    errs = [(tmp_path / f"p{i}.err").read_text() for i in range(2)]
    assert rcs == [0, 0], errs
    assert f"reused {n2} stored chunk(s)" in errs[0]
    assert f"for {N_CHUNKS - n2} chunk(s) ({n2} already stored)" in errs[1]
    assert os.listdir(tmp_path / "p1") == []
    ref = two[0] / "p0" / "out"
    for f in ("sweep.csv", "summary.json"):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f
    assert_tables_equal(pq.read_table(out / "sweep.parquet"), pq.read_table(ref / "sweep.parquet"))
    info = json.loads((out / "sweep_info.json").read_text())
    assert (info["chunks_reused"], info["chunks_computed"]) == (n2, N_CHUNKS - n2)


def test_refusal_of_process_0_ends_every_process(cfg, tmp_path):
    """Process 0 alone checks --out (here a folder that avss sweep did not write); it shares
    the refusal before any chunk, and every process exits 2 with one line."""
    (tmp_path / "p0" / "out").mkdir(parents=True)
    (tmp_path / "p0" / "out" / "notes.txt").write_text("mine")
    rcs = finish(start(cfg, tmp_path, "flags"))
    errs = [(tmp_path / f"p{i}.err").read_text() for i in range(2)]
    assert rcs == [2, 2], errs
    for i, message in enumerate(("a non-empty folder that avss sweep did not write", "process 0 refused")):
        lines = [ln for ln in errs[i].splitlines() if ln.startswith("avss:")]
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in errs[i], errs[i]
    assert os.listdir(tmp_path / "p0" / "out") == ["notes.txt"] and os.listdir(tmp_path / "p1") == []
