"""`avss sweep CONFIG --out DIR`: run every controller of a config on every scenario of its
`[sweep]` (spec: `avss_jax.sweep`), chunk by chunk, resumably, on one or several processes.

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
  (`avss_jax.sweep.summarize`); `sweep_info.json`: devices, processes, chunk timings and reuse.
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

import csv
import fcntl
import glob
import hashlib
import json
import os
import shutil
import socket
import sys
import time
import traceback

import numpy as np

from ..schema import esc
from .common import UserError, add_config_args, out_path, probe_writable, read_config, write_toml

# Passed to `jax.distributed.initialize` (its defaults in jax 0.10.2: 300, 100, 300 s).
INIT_TIMEOUT_S = 300  # every process must have connected by then (staggered job starts)
HEARTBEAT_TIMEOUT_S = 30  # a process silent this long is dead; the others are then stopped
SHUTDOWN_TIMEOUT_S = 60  # the final barrier, reached by all once the last chunk is gathered

LOCK_NAME = ".avss-sweep.lock"
TMP_NAME = ".avss-sweep-tmp"  # the final outputs are written here, then moved in
OUTPUTS = ("config.toml", "sweep.csv", "sweep.parquet", "summary.json", "sweep_info.json")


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


def _log(msg):
    print(f"[avss sweep] {msg}", file=sys.stderr, flush=True)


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


class SweepLock:
    """One sweep per folder: an exclusive `fcntl.flock` on `DIR/.avss-sweep.lock`, held until
    `release` (or the process's exit: the kernel drops it, so a killed sweep leaves no stale
    lock). The file names the holder (`pid PID on HOST since TIME`)."""

    def __init__(self, folder: str, shown: str | None = None):
        self.folder = folder
        self.shown = shown or folder
        self.path = os.path.join(folder, LOCK_NAME)
        self.fd = None

    def acquire(self) -> SweepLock:
        try:  # the write probe: root passes os.access, not a read-only mount or /sys
            os.makedirs(self.folder, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise UserError(f"{self.shown}: cannot write there ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise UserError(
                f"{self.shown}: another sweep is writing into this folder ({holder}); "
                "wait for it or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock; the file stays as the folder's mark
            self.fd = None


class ChunkStore:
    """The completed chunks of one sweep in `DIR/chunks`. File I/O only; the numbers come from
    `avss_jax.sweep.ChunkRunner`. Used by process 0 alone, under the `SweepLock`."""

    def __init__(self, folder: str, plan):
        self.folder = folder
        self.plan = plan

    def path(self, i: int) -> str:
        return os.path.join(self.folder, f"chunk_{i:05d}.npz")

    def stored_hash(self) -> str | None:
        """The spec hash in `spec.json`: None if there is none, "" if it is unreadable."""
        spec = os.path.join(self.folder, "spec.json")
        if not os.path.exists(spec):
            return None
        try:
            with open(spec) as f:
                return str(json.load(f)["spec_hash"])
        except (OSError, ValueError, KeyError, TypeError):
            return ""

    def prepare(self, fresh: bool, shown: str) -> None:
        """Refuse a folder of another sweep (unless `fresh`), remove what `fresh` discards and
        what a killed run left (temporary files), and record this sweep in `spec.json`."""
        old = self.stored_hash()
        stale = sorted(glob.glob(os.path.join(self.folder, "chunk_*.npz")))
        if old is not None and old != self.plan.spec_hash and not fresh:
            what = "an unreadable chunks/spec.json" if old == "" else f"another sweep ({old[:12]})"
            raise UserError(
                f"{shown}: holds {what}, not this one ({self.plan.spec_hash[:12]}: config, "
                "scenarios, chunk size or JAX version differ); use --fresh to discard it, or "
                "another --out"
            )
        out = os.path.dirname(self.folder)
        if fresh:
            if stale:
                _log(f"discarding {len(stale)} stored chunks (--fresh)")
            for p in stale:
                os.remove(p)
            for name in OUTPUTS:
                if os.path.exists(os.path.join(out, name)):
                    os.remove(os.path.join(out, name))
            shutil.rmtree(os.path.join(out, "figures"), ignore_errors=True)
        for p in glob.glob(os.path.join(self.folder, "*.tmp")):  # a killed `save`
            os.remove(p)
        shutil.rmtree(os.path.join(out, TMP_NAME), ignore_errors=True)  # a killed final write
        os.makedirs(self.folder, exist_ok=True)
        meta = {
            "spec_hash": self.plan.spec_hash,
            "n_scenarios": self.plan.n_scenarios,
            "n_chunks": self.plan.n_chunks,
            "chunk_size": self.plan.chunk_size,
            "keys": list(self.plan.keys),
            "controllers": list(self.plan.controllers),
        }
        _atomic_write(os.path.join(self.folder, "spec.json"), json.dumps(meta, indent=2).encode())

    def load(self, i: int):
        """Chunk `i`'s host results if stored and trustworthy, else None (with the reason)."""
        path = self.path(i)
        if not os.path.exists(path):
            return None, None
        values = self.plan.chunk(i)
        m = values.shape[0]
        try:
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as npz:
                z = {k: npz[k] for k in npz.files}
                if CHECKSUM not in z:
                    return None, "no checksum"
                if str(z[CHECKSUM]) != checksum(z):
                    return None, "checksum mismatch: its contents changed after it was written"
                if str(z["spec_hash"]) != self.plan.spec_hash or int(z["index"]) != i:
                    return None, "another sweep"
                if not np.array_equal(z["values"], values):
                    return None, "different scenarios"
                names = [str(n) for n in z["metric_names"]]
                out = {}
                for c in self.plan.controllers:
                    out[c] = {}
                    for k in names:
                        a = z[f"{c}.{k}"]
                        if a.shape != (m,):
                            return None, f"{c}.{k} has shape {a.shape}, expected ({m},)"
                        out[c][k] = a
                return out, None
        except Exception as e:  # a truncated or corrupt file is recomputed, never trusted
            return None, f"unreadable ({type(e).__name__})"

    def save(self, i: int, values: np.ndarray, host: dict) -> None:
        names = list(next(iter(host.values())))
        arrays = {
            "spec_hash": np.array(self.plan.spec_hash),
            "index": np.array(i),
            "values": np.asarray(values),
            "metric_names": np.array(names),
        }
        for c, ms in host.items():
            for k, a in ms.items():
                arrays[f"{c}.{k}"] = np.asarray(a)
        arrays[CHECKSUM] = np.array(checksum(arrays))
        path = self.path(i)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


CHECKSUM = "checksum"  # the array of a chunk file that holds `checksum` of the others


def checksum(arrays: dict) -> str:
    """SHA-256 (hex) of a chunk's arrays but `CHECKSUM`: each name, dtype, shape and bytes, in
    name order (the order in which `np.savez` stores them does not matter)."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != CHECKSUM):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode() + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


def _atomic_write(path: str, data: bytes) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _cell(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_csv(path: str, cols: dict, block: int = 4096) -> None:
    """The table as CSV, `block` rows at a time: converting every column to a Python list at once
    held ~7 million Python numbers for a 100k-scenario sweep, the peak of its memory."""
    names = list(cols)
    n = len(cols[names[0]]) if names else 0
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for start in range(0, n, block):
            lists = [cols[k][start : start + block].tolist() for k in names]
            w.writerows([_cell(v) for v in row] for row in zip(*lists))


def write_parquet(path: str, cols: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({n: np.asarray(v) for n, v in cols.items()}), path)


def write_outputs(out: str, cfg, plan, cols, summary, info, figures: bool) -> None:
    """The final files, written into `DIR/.avss-sweep-tmp/` and then moved in (`os.replace`
    per file; `figures/` replaced as a whole), so a kill leaves the old files or the new ones.
    Not `cli.AtomicDir`: that replaces the whole folder, and this one keeps its chunks."""
    tmp = os.path.join(out, TMP_NAME)
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    write_toml(os.path.join(tmp, "config.toml"), cfg)
    write_csv(os.path.join(tmp, "sweep.csv"), cols)
    write_parquet(os.path.join(tmp, "sweep.parquet"), cols)
    with open(os.path.join(tmp, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(tmp, "sweep_info.json"), "w") as f:
        json.dump(info, f, indent=2)
    if figures:
        from .plotting_sweep import write_sweep_figures

        write_sweep_figures(os.path.join(tmp, "figures"), plan, cols)
    for name in OUTPUTS:
        os.replace(os.path.join(tmp, name), os.path.join(out, name))
    if figures:
        old = os.path.join(out, "figures")
        if os.path.lexists(old):
            os.rename(old, os.path.join(tmp, "figures-old"))
        os.rename(os.path.join(tmp, "figures"), old)
    shutil.rmtree(tmp, ignore_errors=True)


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f}s" if s < 60 else f"{int(s // 60)}m{int(s % 60):02d}s"


# --------------------------------------------------------------------------------------------
# Several processes


def _launcher_processes() -> int | None:
    """The process count a launcher that JAX detects announces (SLURM's `srun`, Open MPI's
    `mpirun`), or None. The variables are those JAX's own cluster detection reads. A batch
    script run outside `srun` may announce the job's task count: the missing processes then never
    connect and the sweep stops after `INIT_TIMEOUT_S` (use `srun`, or `--num-processes 1`)."""
    env = os.environ
    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
    if all(k in env for k in slurm):
        return _env_int("SLURM_NTASKS")
    if "OMPI_MCA_orte_hnp_uri" in env and "OMPI_COMM_WORLD_SIZE" in env:
        return _env_int("OMPI_COMM_WORLD_SIZE")
    return None


def _env_int(name: str) -> int | None:
    try:
        return int(os.environ[name])
    except ValueError:
        return None


def distributed_args(args) -> dict | None:
    """The `jax.distributed.initialize` arguments that `--coordinator/--num-processes/
    --process-id` (or a detected launcher) ask for; None for one process. Raises `UserError`."""
    coord, n, pid = args.coordinator, args.num_processes, args.process_id
    if coord is None and n is None and pid is None:
        launched = _launcher_processes()
        return {} if launched is not None and launched > 1 else None
    if n is not None and n < 1:
        raise UserError(f"--num-processes: must be >= 1, got {n}")
    if n == 1 and coord is None and pid in (None, 0):
        return None
    if coord is not None:
        host, sep, port = coord.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UserError(f"--coordinator: expected HOST:PORT (a port 1-65535), got {coord!r}")
    if pid is not None and pid < 0:
        raise UserError(f"--process-id: must be >= 0, got {pid}")
    if n is not None and pid is not None and pid >= n:
        raise UserError(f"--process-id: must be < --num-processes ({n}), got {pid}")
    given = {"--coordinator": coord or os.environ.get("JAX_COORDINATOR_ADDRESS"), "--num-processes": n}
    given["--process-id"] = pid
    missing = [flag for flag, v in given.items() if v is None]
    if missing and _launcher_processes() is None:
        raise UserError(f"{', '.join(missing)}: required with the others (no SLURM/MPI launcher detected)")
    return {"coordinator_address": coord, "num_processes": n, "process_id": pid}


def start_distributed(kw: dict) -> None:
    """Join the other processes: `jax.distributed.initialize(**kw)` with the stated timeouts
    (and gloo for CPU gathers). Must run before JAX's backend starts in this process, which
    nothing before it does in the command (`import avss_jax` starts none; `run` calls this
    before it reads the config, whose scenario is made of arrays). Raises `UserError` for a
    backend already started (`cli.main([...])` called from Python after a JAX computation) or
    arguments that `jax.distributed.initialize` refuses."""
    import jax

    from .. import _runtime

    if jax.distributed.is_initialized():
        return
    if _runtime.jax_running():
        raise UserError(
            "several processes: jax.distributed must start before JAX's backend, and JAX already "
            "runs in this Python process (run `avss sweep ...` as a command, or call cli.main before "
            "any JAX computation)"
        )
    # jax 0.10.2 defaults to gloo already; older releases had none (CPU processes could not
    # gather), so it is set explicitly. It affects only the CPU backend.
    if not os.environ.get("JAX_CPU_COLLECTIVES_IMPLEMENTATION"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            **kw,
            initialization_timeout=INIT_TIMEOUT_S,
            heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S,
            shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S,
        )
    except (ValueError, TypeError) as e:
        raise UserError("jax.distributed.initialize: " + str(e).splitlines()[0]) from None


def _first_line(e: BaseException) -> str:
    text = " ".join(str(e).split("\n")[:1]).strip()
    return text[:300] or type(e).__name__


def _abort(code: int, msg: str) -> None:
    """End a process of a multi-process run now: one line, then `os._exit`, which skips JAX's
    exit-time shutdown barrier (it would wait `SHUTDOWN_TIMEOUT_S` for a dead peer, then abort
    with a C++ stack trace). The kernel releases the folder lock."""
    sys.stdout.flush()
    print(msg, file=sys.stderr, flush=True)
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
        raise UserError(f"{args.config}: no [sweep] section (see `avss_jax.sweep` for the format)")
    import jax

    from ..config import ConfigError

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
        from .common import Terminated

        if isinstance(e, Terminated) and e.args:  # SIGTERM/SIGHUP, raised by cli.main's handler
            _abort(128 + int(e.args[0]), f"avss: terminated (signal {e.args[0]})")
        if isinstance(e, OSError):  # e.g. a full disk while writing: one line, as `cli.main`
            _abort(1, f"avss: error: process {me}/{n_proc}: {e}")
        traceback.print_exc()  # a bug: its traceback, then end now
        _abort(1, f"avss: error: process {me}/{n_proc}: {type(e).__name__}: {_first_line(e)}")


def _sweep(args, cfg) -> int:
    import jax

    from .. import sweep as S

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
    import jax

    from .. import sweep as S

    writer = me == 0
    runner = S.ChunkRunner(plan)
    nc = len(plan.controllers)
    devs = runner.devices
    from .. import _runtime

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
