"""Process set-up (issues 11, 15): XLA's CPU instruction set and small-loop compilation, every core
as a host device, and JAX's persistent compilation cache. Edge code, called by
`avss_jax/__init__.py` and `cli.main`.

- **Instruction set (every process that imports avss_jax).** The closed loops through the
  eq (5) bump are chaotic (README, "Chaos"): a last-bit difference in the compiled arithmetic
  moves a nominal metric by up to its ensemble spread. XLA compiles for the host's instruction
  set, so AVX2+FMA and AVX-512 machines round differently, and a number measured on one machine
  was another draw on the next (measured: `fbl_fast` overshoot 3.32 % on the machine that wrote
  the README of session 3, 8.03 % on an AVX2 machine, 3.47 % capped at AVX and 2.79 % at SSE4.2,
  same code). `configure_isa` therefore caps XLA's CPU code generation at SSE4.2
  (`--xla_cpu_max_isa=SSE4_2`), which every x86-64 CPU of the last 15 years has, and which has
  no fused multiply-add, so that the same code gives the same bits on any of them: the README's
  numbers are then those of any x86-64 machine. It must act before the JAX backend starts, so
  import avss_jax before running any JAX computation. `AVSS_XLA_ISA=native` (or `AVX2`,
  `AVX512`, ...) lifts the cap, for speed (measured: `avss sweep configs/sweep_mass.toml` took
  19.7 s native and 20.5 s capped, compile included); an `--xla_cpu_max_isa` already in
  `XLA_FLAGS` wins. Not applied on other architectures (ARM results are their own).

- **Small loops in one function (every process that imports avss_jax).** XLA's CPU runtime
  launches each kernel of a `while` body once per iteration (~70-80 ns each, ~25 kernels per
  sample of a closed loop), so a single 5000-sample trajectory cost ~10 ms of launches against
  ~1 ms of arithmetic in a hand-written Numba loop. XLA compiles a `while` whose body accesses
  fewer bytes per iteration than `xla_cpu_small_while_loop_byte_threshold` (default 1024) into
  one function instead, with no launch per kernel; `configure_loops` raises that threshold to
  `LOOP_BYTES` (1 MiB: one trajectory, an ensemble, a small sweep chunk; not a large batch,
  whose kernels are long enough to pay their launch and which keeps the runtime's scheduling).
  Measured (`benchmarks/bench_numba.py`): one PID trajectory 11.5 -> 2.5 ms, one FBL trajectory
  22 -> 3.1 ms, every output bit the same (the arithmetic is unchanged; `avss run` of the paper,
  open-loop and comfort configs byte-identical). A threshold already in `XLA_FLAGS` wins
  (`--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024` restores XLA's).
- **Host devices.** The XLA CPU backend is one device unless
  `--xla_force_host_platform_device_count` says otherwise, and the flag is read once, when the
  backend starts, which `import avss_jax` does (Module defaults are arrays). So when this process
  is the `avss` command (`is_cli`: the `avss` script, or `python -m avss_jax.cli`),
  `avss_jax/__init__.py` calls `configure_devices` before anything else: `XLA_FLAGS` gets one
  device per core this process may run on (`os.sched_getaffinity`, so a SLURM or `taskset` CPU
  set is respected; `os.cpu_count()` elsewhere). `AVSS_HOST_DEVICES=N` picks N instead; a
  device count already in `XLA_FLAGS` is left alone. The setting is in the environment, so the
  multi-process re-execution of `avss sweep` inherits it. `cli.main([...])` called from Python
  uses whatever JAX already runs on.
- **Compilation cache.** `configure_cache` (called by `cli.main`) switches JAX's persistent
  cache on in `$XDG_CACHE_HOME/avss_jax` (default `~/.cache/avss_jax`), for every compile
  (`jax_persistent_cache_min_compile_time_secs = 0`), so a second `avss run` of the same config
  loads its executables instead of compiling them. `AVSS_JAX_CACHE=0` (or `off`) switches it
  off, `AVSS_JAX_CACHE=/a/folder` moves it; a `JAX_COMPILATION_CACHE_DIR` the user set wins.
"""

from __future__ import annotations

import os
import sys

ISA_ENV = "AVSS_XLA_ISA"
ISA_FLAG = "--xla_cpu_max_isa"
DEFAULT_ISA = "SSE4_2"
ISAS = ("SSE4_2", "AVX", "AVX2", "AVX512", "AVX512_VNNI", "AVX512_BF16", "AMX", "AMX_FP16")
LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_BYTES = 1 << 20
EXTRA_FLAG = "--xla_backend_extra_options"
DEVICES_ENV = "AVSS_HOST_DEVICES"
CACHE_ENV = "AVSS_JAX_CACHE"
FLAG = "--xla_force_host_platform_device_count"
MARK_ENV = "AVSS_CLI_PROCESS"  # set by `configure_devices`, read by `is_cli` after a re-exec
FROM_ENV = "AVSS_CLI_DEVICES_FROM"  # where the device count came from, for the re-exec's line

# What was decided, for the line the command prints (`describe`).
STATE: dict = {}


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def is_cli() -> bool:
    """True when this process was started as the `avss` command (or is its re-execution for
    several processes, which inherits `MARK_ENV`)."""
    if os.environ.get(MARK_ENV) == "1" or (sys.argv and os.path.basename(sys.argv[0]) == "avss"):
        return True
    argv = list(getattr(sys, "orig_argv", []))
    return any(argv[i : i + 2] == ["-m", "avss_jax.cli"] for i in range(len(argv)))


def configure_isa() -> None:
    """Cap XLA's CPU instruction set (module docstring). Records what it did in `STATE["isa"]`;
    a bad `AVSS_XLA_ISA` is recorded and reported by `cli.main` as a user error."""
    import platform

    flags = os.environ.get("XLA_FLAGS", "")
    if ISA_FLAG in flags:
        STATE["isa"] = flags.split(ISA_FLAG + "=", 1)[-1].split()[0] + " (from XLA_FLAGS)"
        return
    want = os.environ.get(ISA_ENV, "").strip() or DEFAULT_ISA
    if want.lower() == "native":
        STATE["isa"] = f"native ({ISA_ENV})"
        return
    if want.upper() not in ISAS:
        STATE["error"] = f"{ISA_ENV}: expected native or one of {', '.join(ISAS)}, got {want!r}"
        return
    if platform.machine().lower() not in ("x86_64", "amd64"):
        STATE["isa"] = f"native ({platform.machine()})"
        return
    if _jax_running():
        STATE["isa"] = "native (JAX was already running: import avss_jax first)"
        return
    os.environ["XLA_FLAGS"] = f"{flags} {ISA_FLAG}={want.upper()}".strip()
    STATE["isa"] = want.upper()


def _jax_running() -> bool:
    xb = sys.modules.get("jax._src.xla_bridge")
    return xb is not None and xb.backends_are_initialized()


def configure_loops() -> None:
    """Let XLA compile small `while` loops into one function (module docstring): adds
    `LOOP_OPTION=LOOP_BYTES` to `--xla_backend_extra_options` in `XLA_FLAGS`, after any options
    already there, unless `LOOP_OPTION` is already set or JAX already runs."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    if any(LOOP_OPTION in f for f in flags) or _jax_running():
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
    os.environ[MARK_ENV] = "1"
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        STATE["devices_from"] = os.environ.get(FROM_ENV, "XLA_FLAGS")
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
    os.environ[FROM_ENV] = STATE["devices_from"]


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
    import jax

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
    """One line: the devices JAX runs on and where they came from, and the cache."""
    import jax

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
    else:
        how = " (JAX was already running in this process)"
    cache = STATE.get("cache")
    c = f"compilation cache {cache} ({CACHE_ENV}=0 to switch off)" if cache else "compilation cache off"
    if STATE.get("cache_error"):
        c += f" ({STATE['cache_error']})"
    isa = ""
    if kind == "cpu" and STATE.get("isa"):
        isa = f", instruction set {STATE['isa']}"
        if STATE["isa"] == DEFAULT_ISA:
            isa += f" (same bits on any x86-64; {ISA_ENV}=native: faster batches, bits of this CPU)"
    return f"jax {jax.__version__} on {n} {kind} device(s){how}{isa}; {c}"
