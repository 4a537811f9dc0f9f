"""The `avss` command's process set-up (avss_jax/_runtime.py): every core as a host device, the
persistent compilation cache, the instruction set (native unless `AVSS_XLA_ISA` caps it), their
overrides. Each case is a fresh process (the device count is fixed when JAX starts)."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from avss_jax import _runtime

AVSS = shutil.which("avss") or os.path.join(os.path.dirname(sys.executable), "avss")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SWEEP = """
[road]
kind = "bump"
t_start = 0.05
[sim]
t_final = 0.1
[[controllers]]
name = "pid"
kind = "pid"
[sweep]
mode = "grid"
chunk_size = 4
[sweep.grid]
"plant.ms" = [250.0, 300.0, 350.0, 400.0]
"""


def _env(tmp_path, **extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "AVSS_", "JAX_", "SLURM_"))}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), JAX_PLATFORMS="cpu", **extra)
    return env


def _avss(tmp_path, args, **extra):
    return subprocess.run(
        [AVSS, *args], cwd=ROOT, env=_env(tmp_path, **extra), capture_output=True, text=True, timeout=600
    )


@pytest.mark.skipif(not os.path.exists(AVSS), reason="the avss script is not installed")
def test_sweep_uses_every_core_and_the_cache(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP)
    n = _runtime.cores()
    r = _avss(tmp_path, ["sweep", str(cfg), "--out", str(tmp_path / "out"), "--no-figures"])
    assert r.returncode == 0, r.stderr
    assert f"on {n} cpu device(s) (all {n} cores; AVSS_HOST_DEVICES=N to change)" in r.stderr
    assert str(tmp_path / "cache" / "avss_jax") in r.stderr
    info = json.loads((tmp_path / "out" / "sweep_info.json").read_text())
    assert info["n_devices"] == n
    assert os.listdir(tmp_path / "cache" / "avss_jax"), "nothing was cached"


@pytest.mark.skipif(not os.path.exists(AVSS), reason="the avss script is not installed")
def test_overrides_and_bad_value(tmp_path):
    args = ["run", "configs/open_loop.toml", "--out", str(tmp_path / "run"), "--set", "sim.t_final=0.05"]
    r = _avss(tmp_path, args, AVSS_HOST_DEVICES="3", AVSS_JAX_CACHE="0")
    assert r.returncode == 0, r.stderr
    # the instruction set: native by default (no cap in XLA_FLAGS)
    line = "on 3 cpu device(s) (from AVSS_HOST_DEVICES), instruction set native "
    line += "(AVSS_XLA_ISA=SSE4_2: the same bits on any x86-64); compilation cache off"
    assert line in r.stdout, r.stdout
    assert not (tmp_path / "cache" / "avss_jax").exists()
    r = _avss(tmp_path, args, AVSS_HOST_DEVICES="zero")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "AVSS_HOST_DEVICES" in r.stderr, r.stderr
    # a cap (reproducible bits, avss_jax/_runtime.py), and a bad value
    r = _avss(tmp_path, args, AVSS_XLA_ISA="AVX", AVSS_JAX_CACHE="0")
    assert r.returncode == 0 and "instruction set AVX (AVSS_XLA_ISA); " in r.stdout, r.stderr
    r = _avss(tmp_path, args, AVSS_XLA_ISA="avx1024")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "AVSS_XLA_ISA" in r.stderr, r.stderr


def test_diffrax_is_imported_only_when_a_run_needs_it():
    """`import avss_jax` and a default (inlined RK4) run leave diffrax unimported (~0.3 s of every
    command's start); an adaptive run and a diffrax fixed-step solver import it and run."""
    code = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
import avss_jax as av
import avss_jax.cli, avss_jax.config
assert "diffrax" not in sys.modules, "imported by import avss_jax"
p, ref = av.PlantParams(), av.StepSequence()
fixed = av.simulate_jit(p, av.Bump(), av.OpenLoop(), ref, av.Simulator(t_final=0.2))
assert "diffrax" not in sys.modules, "imported by the default rk4 run"
sim = av.Simulator(t_final=0.2, adaptive=True, solver="dopri5")
adapt = av.simulate_jit(p, av.Bump(), av.OpenLoop(), ref, sim)
assert "diffrax" in sys.modules and int(adapt.status) == 0
heun = av.simulate_jit(p, av.Bump(), av.OpenLoop(), ref, av.Simulator(t_final=0.2, solver="heun"))
assert int(heun.status) == 0
print(float(abs(fixed.y - adapt.y).max()), float(abs(fixed.y - heun.y).max()))
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "AVSS_", "JAX_"))}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr
    e_adapt, e_heun = map(float, r.stdout.split())
    assert e_adapt < 1e-6 and e_heun < 1e-4, (e_adapt, e_heun)


def test_small_loops_compile_into_one_function(tmp_path):
    """`configure_loops` (avss_jax/_runtime.py, as the command and the tests' conftest call it):
    one trajectory's `while` is compiled as XLA's small call (no kernel launch per operation per
    sample); a large batch is not; an `--xla_backend_extra_options` the user gave keeps its
    options, and a threshold the user set wins."""
    code = """
import os
from avss_jax import _runtime
_runtime.configure_xla()
_runtime.enable_x64()
import avss_jax as av, jax, jax.numpy as jnp
print(os.environ["XLA_FLAGS"])
ref, sim = av.StepSequence(), av.Simulator(t_final=0.2)
one = lambda ms: av.simulate(av.PlantParams(ms=ms), av.Bump(), av.PID(), ref, sim).y[-1]
for B in (1, 4096):
    print(B, "xla_cpu_small_call" in jax.jit(jax.vmap(one)).lower(jnp.full(B, 290.0)).compile().as_text())
"""

    def run(flags):
        r = subprocess.run(
            [sys.executable, "-c", code],
            cwd=ROOT,
            env=_env(tmp_path, XLA_FLAGS=flags),
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert r.returncode == 0, r.stderr
        return r.stdout.splitlines()

    opt = f"{_runtime.LOOP_OPTION}={_runtime.LOOP_BYTES}"
    flags, one, batch = run("--xla_backend_extra_options=xla_cpu_disable_loop_unrolling")
    assert f"--xla_backend_extra_options=xla_cpu_disable_loop_unrolling,{opt}" in flags.split()
    assert (one, batch) == ("1 True", "4096 False")
    flags, one, batch = run(f"--xla_backend_extra_options={_runtime.LOOP_OPTION}=1024")
    assert opt not in flags and (one, batch) == ("1 False", "4096 False")


def test_instruction_set_settings(tmp_path):
    """`configure_xla` (what the command does before JAX starts): no `--xla_cpu_max_isa` by
    default or for `native`; `AVSS_XLA_ISA=SSE4_2` / `AVX` add the cap; one the user put in
    `XLA_FLAGS` wins; a bad value is recorded as the command's error."""
    code = """
import json, os
from avss_jax import _runtime
_runtime.configure_xla()
print(json.dumps([os.environ.get("XLA_FLAGS", ""), _runtime.STATE.get("isa"), _runtime.STATE.get("error")]))
"""

    def run(**extra):
        env = _env(tmp_path, **extra)
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    flags, isa, err = run()
    assert _runtime.ISA_FLAG not in flags and isa == "native" and err is None
    flags, isa, err = run(AVSS_XLA_ISA="native")
    assert _runtime.ISA_FLAG not in flags and isa == "native (AVSS_XLA_ISA)"
    for want in ("SSE4_2", "avx"):
        flags, isa, err = run(AVSS_XLA_ISA=want)
        assert f"{_runtime.ISA_FLAG}={want.upper()}" in flags.split(), flags
        assert isa == f"{want.upper()} (AVSS_XLA_ISA)" and err is None
    flags, isa, err = run(AVSS_XLA_ISA="AVX", XLA_FLAGS=f"{_runtime.ISA_FLAG}=AVX2")
    assert flags.count(_runtime.ISA_FLAG) == 1 and isa == "AVX2 (from XLA_FLAGS)"
    flags, isa, err = run(AVSS_XLA_ISA="avx1024")
    assert _runtime.ISA_FLAG not in flags and "AVSS_XLA_ISA" in err
