"""`import avss_jax` changes nothing in the process: `XLA_FLAGS` as it was (unset stays unset, a
value stays byte-equal), float64 off, no JAX backend, Python's own signal handlers; JAX options
and `XLA_FLAGS` set afterwards still take effect. The entry points then refuse float32 with one
line. Each case is a fresh interpreter (the backend starts once per process)."""

import ast
import json
import os
import subprocess
import sys

import avss_jax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Every module of the package (but `python -m avss_jax.cli`'s `__main__`) and every public name.
IMPORT_ALL = """
import importlib, json, os, pkgutil, signal, sys
before = os.environ.get("XLA_FLAGS")
handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
import avss_jax as av
lazy = "jax" not in sys.modules and "numpy" not in sys.modules
for m in pkgutil.walk_packages(av.__path__, "avss_jax."):
    if not m.name.endswith("__main__"):
        importlib.import_module(m.name)
for name in av.__all__:
    getattr(av, name)
import jax
from jax._src import xla_bridge
out = {
    "lazy": lazy,
    "flags_same": os.environ.get("XLA_FLAGS") == before,
    "flags": os.environ.get("XLA_FLAGS"),
    "x64": bool(jax.config.jax_enable_x64),
    "backend": xla_bridge.backends_are_initialized(),
    "handlers_same": all(signal.getsignal(s) == h for s, h in handlers.items()),
    "simulate_is_function": callable(av.simulate) and av.simulate.__module__ == "avss_jax.sim.simulate",
}
"""


def _python(code: str, **env_extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "AVSS_", "JAX_"))}
    env.update(JAX_PLATFORMS="cpu", **env_extra)
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_import_changes_nothing_and_later_settings_act():
    out = _python(
        IMPORT_ALL
        + """
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
out["devices"] = len(jax.devices())
out["dtype"] = str(jnp.zeros(1).dtype)
sol = av.simulate_jit(av.PlantParams(), av.Bump(), av.PID(), av.StepSequence(), av.Simulator(t_final=0.05))
out["status"] = int(sol.status)
print(json.dumps(out))
"""
    )
    assert out["lazy"], "import avss_jax imported JAX or NumPy"
    assert out["flags_same"] and out["flags"] is None, out["flags"]
    assert not out["x64"] and not out["backend"] and out["handlers_same"], out
    assert out["simulate_is_function"]
    assert out["devices"] == 3 and out["dtype"] == "float64" and out["status"] == 0, out


def test_given_xla_flags_stay_byte_equal():
    flags = "  --xla_cpu_enable_fast_math=false   --xla_force_host_platform_device_count=2 "
    out = _python(IMPORT_ALL + "\nprint(json.dumps(out))", XLA_FLAGS=flags)
    assert out["flags_same"] and out["flags"] == flags, repr(out["flags"])
    assert not out["x64"] and not out["backend"], out


def test_entry_points_refuse_float32_in_one_line():
    """Without `jax_enable_x64` the entry points raise one line saying what to call."""
    code = """
import json
import avss_jax as av
from avss_jax import tune
p, road, ref, sim = av.PlantParams(), av.Bump(), av.StepSequence(), av.Simulator(t_final=0.05)
calls = {
    "simulate": lambda: av.simulate(p, road, av.PID(), ref, sim),
    "simulate_jit": lambda: av.simulate_jit(p, road, av.PID(), ref, sim),
    "evaluate": lambda: av.evaluate(p, road, av.PID(), ref, sim, av.MetricSettings()),
    "evaluate_batch": lambda: av.evaluate_batch(p, road, av.PID(), ref, sim, av.MetricSettings(), batch=2),
    "tune.tune": lambda: tune.tune(None, [0.0]),
}
out = {}
for name, call in calls.items():
    try:
        call()
        out[name] = None
    except RuntimeError as e:
        out[name] = str(e)
print(json.dumps(out))
"""
    out = _python(code)
    for name, msg in out.items():
        assert msg is not None, f"{name} ran in float32"
        assert "\n" not in msg and "64-bit floats" in msg, (name, msg)
        assert 'call jax.config.update("jax_enable_x64", True)' in msg, (name, msg)


def test_the_type_checking_imports_are_the_lazy_table():
    """The `if TYPE_CHECKING:` imports (for editors and type checkers) name the same module for
    every public name as the tables that `__getattr__` loads from, and cover `__all__`."""
    with open(avss_jax.__file__) as f:
        tree = ast.parse(f.read())
    ifs = [n for n in tree.body if isinstance(n, ast.If)]
    block = next(n for n in ifs if getattr(n.test, "id", "") == "TYPE_CHECKING")
    assert block.body
    seen = {}
    for node in block.body:
        for alias in node.names:
            name = alias.asname or alias.name
            module = "." + (node.module or "")
            if name in avss_jax._MODULES:  # the module itself: `from .studies import tune as tune`
                module = f".{node.module}.{alias.name}" if node.module else f".{alias.name}"
            seen[name] = module
    lazy = {k: v for k, v in avss_jax._EXPORTS.items() if v is not None}
    lazy.update(avss_jax._MODULES)
    assert seen == lazy
    assert set(seen) | {"load_config"} == set(avss_jax.__all__)
