"""Process set-up of the `avss` command: XLA's CPU instruction set and small-loop compilation,
every core as a host device, float64, and JAX's persistent compilation cache. Edge code, called
by the command's entry point (`avss_jax/_entry.py: main`, which is also `python -m avss_jax.cli`)
before JAX's backend starts, by `cli.main`, by the tests' `conftest.py` and by the `experiments`
and `benchmarks` packages (their `__init__.py`). `import avss_jax` calls none of it: a Python
user's process is theirs (the package docstring says what to set).
Standard library only at import.

- **Instruction set.** XLA compiles for the host's CPU (native: AVX2+FMA, AVX-512, ...), the
  default; the published result blocks are computed so. The closed loops through the eq (5)
  bump are chaotic (docs/model.md#chaos): a last-bit difference in the compiled arithmetic moves
  a nominal metric by up to its ensemble spread, so machines with different instruction sets
  (with and without fused multiply-add, AVX2 against AVX-512) give different draws of the same
  metric. `AVSS_XLA_ISA=SSE4_2` caps XLA's CPU code generation (`--xla_cpu_max_isa=SSE4_2`) at
  an instruction set that every x86-64 CPU of the last 15 years has and that has no fused
  multiply-add, so the same code gives the same bits on any of them; `AVSS_XLA_ISA=AVX` (or
  another of `ISAS`) caps at that set (docs/getting-started.md#cpu-instruction-set). Native is
  faster for batches: capped at SSE4.2, LLVM leaves each f64 `sqrt` of the batched loops a
  scalar call per lane, while natively it vectorises them at the host's width
  (docs/performance.md#design). The cap is applied by `configure_xla` when
  one of the callers above sets up its process, never by `import avss_jax`. An
  `--xla_cpu_max_isa` already in `XLA_FLAGS` wins; a cap is not applied on other architectures
  (ARM results are their own); a value that is neither `native` nor one of `ISAS` is a user
  error of the command (one line, exit 2).

- **Small loops in one function.** XLA's CPU runtime launches each kernel of a `while` body once
  per iteration (~25 kernels per sample of a closed loop), so for a single trajectory the
  launches cost far more than the arithmetic of a 6-state step. XLA compiles a `while` whose
  body accesses fewer bytes per iteration than `xla_cpu_small_while_loop_byte_threshold`
  (default 1024) into one function instead, with no launch per kernel; `configure_loops` raises
  that threshold to `LOOP_BYTES` (1 MiB: one trajectory, an ensemble, a small sweep chunk; not a
  large batch, whose kernels are long enough to pay their launch and which keeps the runtime's
  scheduling). One trajectory then runs without the per-kernel launches
  (`benchmarks/bench_numba.py` times it), every output bit the same (the arithmetic is
  unchanged). A threshold already in `XLA_FLAGS` wins
  (`--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024` restores XLA's).

- **Host devices (the command only).** The XLA CPU backend is one device unless
  `--xla_force_host_platform_device_count` says otherwise, and the flag is read once, when the
  backend starts. `configure_devices` gives `XLA_FLAGS` one device per core this process may
  run on (`os.sched_getaffinity`, so a SLURM or `taskset` CPU set is respected; `os.cpu_count()`
  elsewhere). `AVSS_HOST_DEVICES=N` picks N instead (a bad value is a user error); a device
  count already in `XLA_FLAGS` is left alone. `cli.main([...])` called from Python uses
  whatever devices JAX has.

- **float64.** `enable_x64` sets `jax_enable_x64`: the states span ~16 orders of magnitude and
  float32 loses millimetres of travel (`avss_jax._x64`).

- **Compilation cache (the command only).** `configure_cache` (called by `cli.main` in the
  command) switches JAX's persistent cache on in `$XDG_CACHE_HOME/avss_jax` (default
  `~/.cache/avss_jax`), for every compile (`jax_persistent_cache_min_compile_time_secs = 0`), so
  a second `avss run` of the same config loads its executables instead of compiling them.
  `AVSS_JAX_CACHE=0` (or `off`) switches it off, `AVSS_JAX_CACHE=/a/folder` moves it; a
  `JAX_COMPILATION_CACHE_DIR` the user set wins.

The `XLA_FLAGS` settings act only before the backend starts: each is skipped (and `describe`
says so) when JAX already runs in the process.
"""

from __future__ import annotations

import os
import sys

ISA_ENV = "AVSS_XLA_ISA"
ISA_FLAG = "--xla_cpu_max_isa"
DEFAULT_ISA = "native"  # no `--xla_cpu_max_isa`: XLA compiles for this CPU
REPRODUCIBLE_ISA = "SSE4_2"  # the cap that gives the same bits on any x86-64
ISAS = ("SSE4_2", "AVX", "AVX2", "AVX512", "AVX512_VNNI", "AVX512_BF16", "AMX", "AMX_FP16")
LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_BYTES = 1 << 20
EXTRA_FLAG = "--xla_backend_extra_options"
DEVICES_ENV = "AVSS_HOST_DEVICES"
CACHE_ENV = "AVSS_JAX_CACHE"
FLAG = "--xla_force_host_platform_device_count"

# What was decided, for the line the command prints (`describe`), and whether this process is
# the `avss` command (`mark_command`).
STATE: dict = {}


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def mark_command() -> None:
    """Record that this process is the `avss` command (called by its entry point,
    `avss_jax._entry.main`): it then owns the process (devices, cache, quick exit)."""
    STATE["command"] = True


def is_cli() -> bool:
    """True when this process is the `avss` command (`mark_command`), not a Python caller of
    `cli.main([...])`."""
    return bool(STATE.get("command"))


def jax_running() -> bool:
    """JAX's backend has started in this process (the `XLA_FLAGS` settings no longer act)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return xb is not None and xb.backends_are_initialized()


def configure_xla(devices: bool = False) -> None:
    """`configure_isa` and `configure_loops`, and with `devices` `configure_devices`: the
    `XLA_FLAGS` of this process, before its JAX backend starts. Once per process (later calls do
    nothing). Called by the command's entry point (`devices=True`), by `cli.main`, by the
    tests' `conftest.py` and by `experiments/__init__.py` and `benchmarks/__init__.py`."""
    if STATE.get("xla"):
        return
    STATE["xla"] = True
    configure_isa()
    configure_loops()
    if devices:
        configure_devices()


def configure_isa() -> None:
    """Cap XLA's CPU instruction set when `AVSS_XLA_ISA` names one of `ISAS` (module
    docstring); native otherwise. Records what it did in `STATE["isa"]`; a bad `AVSS_XLA_ISA`
    is recorded in `STATE["error"]` and reported by `cli.main` as a user error."""
    import platform

    flags = os.environ.get("XLA_FLAGS", "")
    if ISA_FLAG in flags:
        STATE["isa"] = flags.split(ISA_FLAG + "=", 1)[-1].split()[0] + " (from XLA_FLAGS)"
        return
    want = os.environ.get(ISA_ENV, "").strip()
    if not want or want.lower() == "native":
        STATE["isa"] = "native" if not want else f"native ({ISA_ENV})"
        return
    if want.upper() not in ISAS:
        STATE["error"] = f"{ISA_ENV}: expected native or one of {', '.join(ISAS)}, got {want!r}"
        return
    if platform.machine().lower() not in ("x86_64", "amd64"):
        STATE["isa"] = f"native ({platform.machine()}: {ISA_ENV} applies to x86-64 only)"
        return
    if jax_running():
        STATE["isa"] = f"native (JAX was already running: {ISA_ENV} not applied)"
        return
    os.environ["XLA_FLAGS"] = f"{flags} {ISA_FLAG}={want.upper()}".strip()
    STATE["isa"] = f"{want.upper()} ({ISA_ENV})"


def configure_loops() -> None:
    """Let XLA compile small `while` loops into one function (module docstring): adds
    `LOOP_OPTION=LOOP_BYTES` to `--xla_backend_extra_options` in `XLA_FLAGS`, after any options
    already there, unless `LOOP_OPTION` is already set or JAX already runs."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    if any(LOOP_OPTION in f for f in flags) or jax_running():
        return
    opt = f"{LOOP_OPTION}={LOOP_BYTES}"
    at = [i for i, f in enumerate(flags) if f.startswith(EXTRA_FLAG + "=")]
    if at:
        flags[at[-1]] += ("," if flags[at[-1]] != EXTRA_FLAG + "=" else "") + opt
    else:
        flags.append(f"{EXTRA_FLAG}={opt}")
    os.environ["XLA_FLAGS"] = " ".join(flags)


def configure_devices() -> None:
    """Ask for one XLA host device per core (module docstring). Must run before the JAX backend
    starts; a bad `AVSS_HOST_DEVICES` is recorded and reported by `cli.main` as a user error."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        STATE["devices_from"] = "XLA_FLAGS"
        return
    if jax_running():
        return
    want = os.environ.get(DEVICES_ENV, "").strip()
    if want:
        try:
            n = int(want)
            if n < 1:
                raise ValueError
        except ValueError:
            STATE["error"] = f"{DEVICES_ENV}: expected a whole number >= 1, got {want!r}"
            return
        STATE["devices_from"] = DEVICES_ENV
    else:
        n = cores()
        STATE["devices_from"] = "all cores"
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()


def enable_x64() -> None:
    """Switch JAX's float64 on (`jax_enable_x64`; module docstring). Imports JAX; starts no
    backend."""
    import jax  # this module is stdlib-only at import: the command imports it before JAX

    jax.config.update("jax_enable_x64", True)


def cache_dir() -> str | None:
    """The cache folder `configure_cache` uses, or None when switched off."""
    v = os.environ.get(CACHE_ENV, "").strip()
    if v.lower() in ("0", "off", "false", "no", "none"):
        return None
    if v:
        return os.path.abspath(os.path.expanduser(v))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "avss_jax")


def configure_cache() -> None:
    """Switch JAX's persistent compilation cache on (module docstring)."""
    import jax  # this module is stdlib-only at import: the command imports it before JAX

    if jax.config.jax_compilation_cache_dir:  # the user's own JAX_COMPILATION_CACHE_DIR
        STATE["cache"] = jax.config.jax_compilation_cache_dir
        return
    path = cache_dir()
    if path is None:
        STATE["cache"] = None
        return
    try:
        os.makedirs(path, exist_ok=True)
        if not os.access(path, os.W_OK):
            raise PermissionError(f"cannot write in {path}")
    except OSError as e:
        STATE["cache"] = None
        STATE["cache_error"] = str(e)
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    STATE["cache"] = path


def describe() -> str:
    """One line: the devices JAX runs on and where they came from, the instruction set and the
    compilation cache. Starts JAX's backend."""
    import jax  # this module is stdlib-only at import: the command imports it before JAX

    devs = jax.local_devices()
    kind = devs[0].platform
    n = len(devs)
    src = STATE.get("devices_from")
    if kind != "cpu":
        how = ""
    elif src == "all cores":
        how = f" (all {cores()} cores; {DEVICES_ENV}=N to change)"
    elif src is not None:
        how = f" (from {src})"
    else:  # `cli.main([...])` called from Python: the devices are the caller's
        how = " (as JAX was set up in this process)"
    cache = STATE.get("cache")
    c = f"compilation cache {cache} ({CACHE_ENV}=0 to switch off)" if cache else "compilation cache off"
    if STATE.get("cache_error"):
        c += f" ({STATE['cache_error']})"
    isa = ""
    if kind == "cpu" and STATE.get("isa"):
        isa = f", instruction set {STATE['isa']}"
        if STATE["isa"] == DEFAULT_ISA:
            isa += f" ({ISA_ENV}={REPRODUCIBLE_ISA}: the same bits on any x86-64)"
        elif STATE["isa"].startswith(REPRODUCIBLE_ISA):
            isa = isa[:-1] + ": the same bits on any x86-64)"
    return f"jax {jax.__version__} on {n} {kind} device(s){how}{isa}; {c}"
