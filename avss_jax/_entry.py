"""The `avss` command's entry point (`[project.scripts]`, and `python -m avss_jax.cli`). Standard
library only at import (`import avss_jax` and `import avss_jax.cli` import neither JAX nor NumPy),
so `main` installs the signal handlers (`avss_jax._signals`) before any heavy import, then sets up
the process (`avss_jax._runtime`: `XLA_FLAGS`, before JAX's backend starts), then runs
`avss_jax.cli.main`.
"""

from __future__ import annotations

from . import _runtime
from ._signals import install


def main() -> int:
    """The `avss` console script (and `python -m avss_jax.cli`): the signal handlers, then this
    process's set-up as the command (`_runtime.configure_xla(devices=True)`: the instruction
    set, small loops and one host device per core in `XLA_FLAGS`, before JAX's backend starts),
    then `avss_jax.cli.main`, which switches float64 and the compilation cache on.

    **Returns:** the exit code of `avss_jax.cli.main`."""
    install()
    _runtime.mark_command()
    _runtime.configure_xla(devices=True)
    # imported once the handlers are installed: a signal during the import is handled as the
    # command's (the package imports the standard library only)
    from .cli import main as cli_main

    return cli_main()
