"""`python -m avss_jax.cli`: the `avss` command."""

import sys

from . import main

sys.exit(main())
