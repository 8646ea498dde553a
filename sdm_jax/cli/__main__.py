"""``python -m sdm_jax.cli``: the same as the ``sdm`` console script."""

import sys

from sdm_jax.cli import main

sys.exit(main())
