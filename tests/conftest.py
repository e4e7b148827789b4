"""Fixtures shared by several test modules."""

from __future__ import annotations

import types

import numpy as np
import pytest

from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_sequence


@pytest.fixture(scope="module")
def three_sequence_split():
    """Three prepared synthetic sequences (3 s) as a PreparedSplit stand-in."""
    model = load_body_model("default")
    config = synthetic.SyntheticConfig(min_seconds=3.0, max_seconds=3.0)
    seqs = [prepare_sequence(synthetic.generate_sequence(s, config), model) for s in range(3)]
    lengths = [len(s["x0"]) for s in seqs]
    fields = {k: np.concatenate([s[k] for s in seqs]) for k in seqs[0]}
    return types.SimpleNamespace(offsets=np.cumsum([0] + lengths), **fields)
