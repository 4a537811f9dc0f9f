"""Starting a multi-process sweep: the process count and rank from the launcher's environment
(`distributed_args`) and `jax.distributed`'s start with its time-outs (`start_distributed`).
"""

from __future__ import annotations

import os

import jax

from .. import _runtime
from .common import UserError

# Passed to `jax.distributed.initialize` (its defaults in jax 0.10.2: 300, 100, 300 s).
INIT_TIMEOUT_S = 300  # every process must have connected by then (staggered job starts)
HEARTBEAT_TIMEOUT_S = 30  # a process silent this long is dead; the others are then stopped
SHUTDOWN_TIMEOUT_S = 60  # the final barrier, reached by all once the last chunk is gathered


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
