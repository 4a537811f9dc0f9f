import numpy as np
import pytest

from avss_jax import _runtime

# The process as the `avss` command sets it up (avss_jax/_runtime.py), before JAX's backend
# starts: the small-loop threshold in XLA_FLAGS (the instruction set native unless AVSS_XLA_ISA
# says otherwise) and float64. `import avss_jax` itself changes nothing.
_runtime.configure_xla()
_runtime.enable_x64()


@pytest.fixture(autouse=True)
def _seed():
    np.random.seed(0)
