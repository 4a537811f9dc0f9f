"""`python -m avss_jax.cli`: the `avss` command."""

import sys

from .._entry import main

sys.exit(main())
