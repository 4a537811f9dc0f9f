"""The simulation layer: the simulator's settings and one sample's integration (`simulator`), the
one closed loop (`loop`: one trajectory stored, or a component-major batch) with its metrics
accumulated online (`online`), the stored trajectory (`simulate`) and its metrics (`metrics`),
one experiment and its batches (`experiment`), ensembles (`ensemble`) and the linearised
transmissibility (`transmissibility`).

Above the controllers, below `avss_jax.config` (tests/test_layers.py).
"""
