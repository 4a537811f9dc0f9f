"""`avss sweep CONFIG --out DIR`: run every controller of a config on every scenario of its
`[sweep]` (spec: `avss_jax.studies.sweep`), chunk by chunk, resumably, on one or several processes.

Writes into `DIR`:

- `chunks/chunk_NNNNN.npz`: each completed chunk, written atomically (temporary file, then
  `os.replace`) with the sweep's spec hash, its scenario values and a SHA-256 of its arrays
  (`checksum`: names, dtypes, shapes and bytes). A re-run reuses every chunk whose checksum,
  hash, index and values match and whose contents are complete; anything else (a chunk of
  another sweep, a truncated or corrupt file, one whose numbers changed after it was written, one
  without a checksum) is recomputed, with one line saying why. `chunks/spec.json` names the sweep
  the folder holds.
- `sweep.csv`: one row per scenario and controller: `scenario`, the swept keys (named like
  `--set` keys), `controller`, every metric of `metrics.json` (same names) and `status` (its
  name). Floats are written with `repr` (they round-trip exactly; `--set key=VALUE` with the
  printed value reproduces the scenario), non-finite ones as `inf`/`nan`.
- `sweep.parquet`: the same table in Apache Parquet (pyarrow; columnar and compressed), for large
  sweeps: `pyarrow.parquet.read_table(path)`, `pandas.read_parquet(path)`, polars or DuckDB.
- `summary.json`: per controller, the worst case, percentiles and failure counts
  (`avss_jax.studies.sweep.summarize`); `sweep_info.json`: devices, processes, chunk timings and reuse.
- `config.toml`: the resolved config; `figures/`: heatmaps, distributions, side by side.

The table and summary depend only on the config: an interrupted sweep, re-run, gives files
identical to those of an uninterrupted one, on any number of devices or processes.

**One sweep per folder.** The writing process holds an exclusive `fcntl.flock` on
`DIR/.avss-sweep.lock` (which names its pid and host) for the whole run: a second sweep into a
busy folder is refused (exit 2, naming the holder). A folder holding another sweep (another
`chunks/spec.json` hash: other config, scenarios, chunk size or JAX version) is refused unless
`--fresh`, which discards its chunks and outputs. `--out` is checked before any work: an empty
path, an existing file, a path under a file, an unwritable location and a non-empty folder that
`avss sweep` did not write are refused with one line (exit 2).

**Several processes** (`jax.distributed`). Every process runs the same command. With
`--coordinator HOST:PORT --num-processes N --process-id I`, or with none of them under a
launcher JAX detects (SLURM `srun`, Open MPI `mpirun`), the processes join one JAX runtime:
`jax.devices()` spans all of them and each chunk is split over every device (process `I`
computes its own rows). `jax.distributed.initialize` must run before JAX's backend starts:
`avss sweep` calls it first (`start_distributed`), before it reads the config (`import avss_jax`
starts no backend). Process 0 alone reads and writes `DIR` (the others never touch it) and
decides which chunks are still to do; the others print which shard they ran. On CPU the
cross-process gathers use gloo (`jax_cpu_collectives_implementation = "gloo"`, set unless
`JAX_CPU_COLLECTIVES_IMPLEMENTATION` names another).

Timeouts passed to `jax.distributed.initialize`: `INIT_TIMEOUT_S` for every process to connect,
`HEARTBEAT_TIMEOUT_S` after which a silent process is declared dead, `SHUTDOWN_TIMEOUT_S` for
the barrier after the last chunk. When a process dies (killed, crashed), its sockets close and
the others fail at their next gather: each exits 1 with one line (`avss: error: process I/N:
lost the other processes (...)`), within 0.1 s of the kill in the tests. A process that hangs
without dying (stopped, a frozen host, a cut network) is declared dead by the coordinator after
`HEARTBEAT_TIMEOUT_S`, and JAX then terminates the others itself, with its own multi-line
message and exit code 134 (measured: 25 s after a SIGSTOP); a process that never connects ends
the others the same way after `INIT_TIMEOUT_S`. (jax 0.10.2 exposes no hook to replace that
message: the client's `missed_heartbeat_callback` fails with `std::bad_cast`.) Re-running the
same command resumes from the stored chunks.
"""

from __future__ import annotations

import os
import sys
import time
import traceback

import jax
import numpy as np

from .. import _runtime
from ..config import ConfigError
from ..model.schema import esc
from ..studies import sweep as S
from .common import Terminated, UserError, add_config_args, out_path, probe_writable, read_config
from .sweep_processes import (
    HEARTBEAT_TIMEOUT_S,
    INIT_TIMEOUT_S,
    SHUTDOWN_TIMEOUT_S,
    distributed_args,
    start_distributed,
)
from .sweep_store import LOCK_NAME, ChunkStore, SweepLock, _log
from .sweep_tables import write_outputs


def add_parser(subparsers):
    p = subparsers.add_parser(
        "sweep",
        help="run every controller on every scenario of the config's [sweep] (resumable)",
        description=__doc__.splitlines()[0],
    )
    add_config_args(
        p, "TOML config file with a [sweep] section", "results/sweep", "as for `avss run` (sweep.n=100 too)"
    )
    p.add_argument(
        "--chunk-size", type=int, default=None, help="scenarios per chunk (overrides sweep.chunk_size)"
    )
    p.add_argument(
        "--max-chunks",
        type=int,
        default=None,
        metavar="N",
        help="compute at most N new chunks, then stop (re-run to resume)",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="discard the stored chunks and outputs in --out (also those of another sweep)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    g = p.add_argument_group(
        "several processes (jax.distributed.initialize)",
        "Run the same command in every process. Under SLURM (srun) or Open MPI (mpirun) JAX "
        "detects all three; elsewhere give all three (--num-processes 1 forces one process). "
        "Process 0 alone writes --out; the others print the shard they ran. CPU processes "
        "gather with gloo. Timeouts: connect "
        f"{INIT_TIMEOUT_S} s, heartbeat {HEARTBEAT_TIMEOUT_S} s, shutdown {SHUTDOWN_TIMEOUT_S} s; "
        "if a process dies the others exit 1 with one line; re-run to resume.",
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        default=None,
        help="address of process 0, where it serves the coordinator (a free port there)",
    )
    g.add_argument("--num-processes", type=int, metavar="N", default=None, help="number of processes")
    g.add_argument("--process-id", type=int, metavar="I", default=None, help="this process, 0..N-1")
    return p


# --------------------------------------------------------------------------------------------
# The output folder


def check_out(out: str) -> str:
    """Check `--out` before any work; raises `UserError` naming it. Refused: what
    `cli.common.out_path` refuses, a location that cannot be written (a probe folder is created
    and removed), and a non-empty folder that `avss sweep` did not write (neither
    `chunks/spec.json` nor the lock file): a sweep resumes in its folder, it never replaces one.
    **Returns:** the resolved path.
    """
    path, names, parent = out_path(out)
    if names:
        ours = LOCK_NAME in names or os.path.isfile(os.path.join(path, "chunks", "spec.json"))
        if not ours:
            raise UserError(
                f"{esc(out)}: a non-empty folder that avss sweep did not write (no chunks/spec.json); "
                "choose another --out"
            )
    probe_writable(path if names is not None else parent, out)
    return path


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f}s" if s < 60 else f"{int(s // 60)}m{int(s % 60):02d}s"


def _first_line(e: BaseException) -> str:
    text = " ".join(str(e).split("\n")[:1]).strip()
    return text[:300] or type(e).__name__


def _abort(code: int, msg: str) -> None:
    """End a process of a multi-process run now: one line, then `os._exit`, which skips JAX's
    exit-time shutdown barrier (it would wait `SHUTDOWN_TIMEOUT_S` for a dead peer, then abort
    with a C++ stack trace). The kernel releases the folder lock. XLA's own threads log to the
    same stderr as the peer goes away (the coordination service's "Socket closed"), so stderr is
    pointed at /dev/null first and the line written, in one call, to a copy of it: the line is
    the last the user sees."""
    sys.stdout.flush()
    sys.stderr.flush()
    err = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    os.write(err, (msg + "\n").encode())
    os._exit(code)


def _shard_rows(runner) -> str:
    """The rows of each chunk this process computes, e.g. `rows 2:4 of each chunk of 4`."""
    shape = (runner.shape, len(runner.plan.keys))
    idx = runner.batch_sharding.addressable_devices_indices_map(shape)
    rows = sorted((s[0].start or 0, s[0].stop or runner.shape) for s in idx.values())
    spans = ", ".join(f"{a}:{b}" for a, b in rows)
    return f"rows {spans} of each chunk of {runner.shape}"


# --------------------------------------------------------------------------------------------
# The command


def run(args) -> int:
    if args.chunk_size is not None and args.chunk_size < 1:
        raise UserError(f"--chunk-size: must be >= 1, got {args.chunk_size}")
    if args.max_chunks is not None and args.max_chunks < 0:
        raise UserError(f"--max-chunks: must be >= 0, got {args.max_chunks}")
    if not args.out or not args.out.strip():
        raise UserError("--out: empty path (name an output folder)")
    dist = distributed_args(args)
    if dist is not None:  # before the config: its scenario's arrays start JAX's backend
        start_distributed(dist)
    cfg = read_config(args.config, args.set)
    if "sweep" not in cfg:
        raise UserError(f"{args.config}: no [sweep] section (see `avss_jax.studies.sweep` for the format)")

    n_proc, me = jax.process_count(), jax.process_index()
    if n_proc == 1:
        return _sweep(args, cfg)
    # Several processes: the others wait on this one in a gather, so every way out ends the
    # process at once with one line (see `_abort`), except the user errors that every process
    # raises together (a bad spec; process 0's refusal, shared before any chunk).
    try:
        return _sweep(args, cfg)
    except (UserError, ConfigError):
        raise
    except KeyboardInterrupt:
        _abort(130, "avss: interrupted")
    except BaseException as e:
        # A dead peer surfaces in the next gather as a JaxRuntimeError, or as a ValueError when
        # it breaks the gather's first call ("UNKNOWN: Gloo AllGather failed: ... Connection
        # reset by peer"): one line, no traceback.
        if isinstance(e, jax.errors.JaxRuntimeError) or "Gloo" in str(e):
            _abort(
                1,
                f"avss: error: process {me}/{n_proc}: lost the other processes "
                f"({_first_line(e)}); the chunks done so far are stored: run the same command "
                "again to resume",
            )

        if isinstance(e, Terminated) and e.args:  # SIGTERM/SIGHUP, raised by cli.main's handler
            _abort(128 + int(e.args[0]), f"avss: terminated (signal {e.args[0]})")
        if isinstance(e, OSError):  # e.g. a full disk while writing: one line, as `cli.main`
            _abort(1, f"avss: error: process {me}/{n_proc}: {e}")
        traceback.print_exc()  # a bug: its traceback, then end now
        _abort(1, f"avss: error: process {me}/{n_proc}: {type(e).__name__}: {_first_line(e)}")


def _sweep(args, cfg) -> int:
    n_proc, me = jax.process_count(), jax.process_index()
    writer = me == 0
    refusal = out = None
    if writer:
        try:
            out = check_out(args.out)
        except UserError as e:
            if n_proc == 1:
                raise
            refusal = e
    plan = S.plan_sweep(cfg, args.chunk_size)
    lock = store = None
    stored = [(None, None)] * plan.n_chunks
    try:
        if writer and refusal is None:
            try:
                lock = SweepLock(out, args.out).acquire()
                store = ChunkStore(os.path.join(out, "chunks"), plan)
                store.prepare(args.fresh, args.out)
            except UserError as e:
                if n_proc == 1:
                    raise
                refusal = e
            else:
                stored = [store.load(i) for i in range(plan.n_chunks)]
        done = np.array([h is not None for h, _ in stored])
        if n_proc > 1:
            # Every process must run the same chunks (they are collective): process 0, which
            # owns the folder, decides, and shares its refusal before any work.
            from jax.experimental import multihost_utils

            gate = np.concatenate([[refusal is not None], done]).astype(np.int32)
            gate = np.asarray(multihost_utils.broadcast_one_to_all(gate))
            if refusal is not None:
                raise refusal
            if gate[0]:
                raise UserError(f"process {me}/{n_proc}: process 0 refused the sweep (see its message)")
            done = gate[1:].astype(bool)
        return _chunks(args, cfg, plan, store, stored, done, out, n_proc, me)
    finally:
        if lock is not None:
            lock.release()


def _chunks(args, cfg, plan, store, stored, done, out, n_proc, me) -> int:
    writer = me == 0
    runner = S.ChunkRunner(plan)
    nc = len(plan.controllers)
    devs = runner.devices

    _log(_runtime.describe())
    _log(
        f"{plan.n_scenarios} scenarios x {nc} controllers ({', '.join(plan.controllers)}) over "
        f"{', '.join(plan.keys)}; {plan.n_chunks} chunks of {plan.chunk_size} "
        f"(compiled shape {runner.shape}) on {len(devs)} {devs[0].platform} device(s)"
        + (f", {n_proc} processes (this is process {me})" if n_proc > 1 else "")
    )
    results: dict[int, dict] = {}
    reused = computed = n_computed = 0
    timings = []
    t_start = time.perf_counter()
    stopped = False
    for i in range(plan.n_chunks):
        host, why = stored[i]
        if done[i]:
            if host is not None:
                results[i] = host
            reused += 1
            continue
        if why:
            _log(f"chunk {i + 1}/{plan.n_chunks}: stored file not trusted ({why}); recomputing")
        if args.max_chunks is not None and computed >= args.max_chunks:
            stopped = True
            break
        values = plan.chunk(i)
        m = values.shape[0]
        t0 = time.perf_counter()
        host = runner.host(runner(values), m)
        dt = time.perf_counter() - t0
        if writer:
            store.save(i, values, host)
            results[i] = host
        computed += 1
        n_computed += m
        timings.append(dt)
        fails = S.status_counts(host)
        left = max(0, plan.n_scenarios - (i + 1) * plan.chunk_size)
        rate = m / dt
        steady = timings[1:] or timings  # the first chunk includes compilation
        eta = left * (sum(steady) / len(steady)) / plan.chunk_size
        _log(
            f"chunk {i + 1}/{plan.n_chunks}: {m} scenarios x {nc} in {dt:.2f} s "
            f"({rate:.1f} scenarios/s, {rate * nc:.1f} runs/s)"
            + (" incl. compile" if computed == 1 else "")
            + f"; failed runs {sum(fails.values())}; ETA {_fmt_s(eta)}"
        )
    if n_proc > 1:
        # All meet here, once the last gather is done; process 0 then writes alone. (At exit
        # the others would wait for it at this barrier, and time out on a long write.)
        jax.distributed.shutdown()
    if reused:
        _log(f"reused {reused} stored chunk(s) of this sweep")
    if stopped:
        _log(
            f"stopped after {computed} new chunk(s) (--max-chunks): {reused + computed}/"
            f"{plan.n_chunks} done; re-run the same command to resume"
        )
        return 0
    if not writer:
        _log(
            f"process {me}/{n_proc}: ran {_shard_rows(runner)} on "
            f"{', '.join(str(d) for d in runner.mesh.local_devices)} for {computed} chunk(s) "
            f"({reused} already stored); process 0 writes {args.out}"
        )
        return 0
    cols = S.assemble(plan, [results[i] for i in range(plan.n_chunks)])
    summary = S.summarize(plan, cols)
    wall = time.perf_counter() - t_start
    info = {
        "devices": [str(d) for d in devs],
        "n_devices": len(devs),
        "process_count": n_proc,
        "chunks_computed": computed,
        "chunks_reused": reused,
        "compiled_chunk_shape": runner.shape,
        "chunk_seconds": timings,
        "wall_s": wall,
        "runs_per_s": n_computed * nc / sum(timings) if timings else None,
    }
    write_outputs(out, cfg, plan, cols, summary, info, not args.no_figures)
    for name, d in summary["controllers"].items():
        j = d["metrics"]["J"]
        worst = "n/a" if j.get("worst") is None else f"{j['worst']:.4g}"
        p50 = "n/a" if "p50" not in j else f"{j['p50']:.4g}"
        fails = ", ".join(f"{k} {v}" for k, v in d["failures"].items() if v) or "none"
        _log(
            f"{name:>12s}: J median {p50}, worst {worst}; meets requirements "
            f"{d['n_meets_requirements']}/{d['n']}; failures: {fails}"
        )
    print(f"[avss sweep] wrote {esc(args.out)}/ (sweep.csv, sweep.parquet, summary.json, figures/)")
    return 0
