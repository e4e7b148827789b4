"""The seed of the tests' own randomness (fault-injection timings and the like).

Fixed by default so that a failure repeats; set BODIFF_TEST_SEED to explore others. The seed
is printed in pytest's header and in the report of every failing test (tests/conftest.py).
"""

from __future__ import annotations

import os

import numpy as np

SEED = int(os.environ.get("BODIFF_TEST_SEED", "20261218"))


def rng(offset: int = 0) -> np.random.Generator:
    """A generator seeded from SEED (offset: an independent stream for one test)."""
    return np.random.default_rng([SEED, offset])
