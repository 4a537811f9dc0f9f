"""The neural-network layer: the `marq` Levenberg-Marquardt solver (`lm`, `lm_run`), the NNIOL
networks (`nniol`, `nniol_fit`), the Lie-derivative networks (`nn_lie`), and their model files
(`model_io`, `model_io_lie`, `model_files`).

Above `avss_jax.model`, below the controllers (tests/test_layers.py).
"""
