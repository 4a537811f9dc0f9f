import jax
import numpy as np
import pytest

import avss_jax  # noqa: F401  (before any JAX computation: it caps XLA's CPU instruction set)

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True)
def _seed():
    np.random.seed(0)
