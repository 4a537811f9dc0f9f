"""The studies layer: gradient-based retuning (`tune` and its `tune_*` parts), the NNIOL
identification (`identification` and its `identification_*` parts), the Lie networks' training
data (`lie_data`), the relay / Ziegler-Nichols experiment (`ziegler_nichols`) and parameter
sweeps (`sweep`).

Above `avss_jax.config`, below the command line (tests/test_layers.py).
"""
