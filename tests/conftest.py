import gc

import jax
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


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After each test module, JAX's compiled programs are released: one pytest process compiles
    some hundreds of large closed-loop programs, and holding all of them to the end of the suite
    grows its memory with every test added."""
    yield
    jax.clear_caches()
    gc.collect()
