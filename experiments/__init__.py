"""The project's scripts (`python -m experiments.NAME`) run in the process the `avss` command sets up:
XLA's flags before the JAX backend starts (`avss_jax/_runtime.py`) and float64."""

from avss_jax import _runtime

_runtime.configure_xla()
_runtime.enable_x64()
