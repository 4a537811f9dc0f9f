"""The simulation layer: the sampled closed loop (`simulate`), its metrics (`metrics`), one
experiment (`experiment`), batches and ensembles of them (`batch_loop`, `ensemble`) and the
linearised transmissibility (`transmissibility`).

Above the controllers, below `avss_jax.config` (tests/test_layers.py).
"""
