"""The float64 check of the library's entry points.

The plant's states span ~16 orders of magnitude (travel in millimetres, pressure in megapascals,
spool in micrometres): in float32 the travel loses millimetres and the closed loops through the
bump move by more than their ensemble spread. JAX computes in float32 unless
`jax_enable_x64` is set, and `import avss_jax` does not set it (it changes nothing in the
process), so the public entry points (`simulate`, `evaluate`, `evaluate_batch`,
`evaluate_members`, `tune.tune`, `sweep.ChunkRunner`, the identification) call `require_x64`
first, in Python, outside any compiled loop. The `avss` command and the tests switch float64 on
themselves (`avss_jax._runtime.enable_x64`).
"""

from __future__ import annotations

import jax

HOW = 'call jax.config.update("jax_enable_x64", True) before using avss_jax'


class X64Error(RuntimeError):
    """float64 is off (`jax_enable_x64` unset)."""


def require_x64(what: str) -> None:
    """Raise `X64Error` (one line) unless JAX computes in float64.

    **Arguments:**

    - `what`: the entry point, named in the message (e.g. `"simulate"`).

    **Returns:** nothing.
    """

    if not jax.config.jax_enable_x64:
        raise X64Error(f"avss_jax.{what} needs 64-bit floats (jax_enable_x64 is off): {HOW}")
