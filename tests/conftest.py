"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
import types

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from seeding import SEED

from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_sequence

# Hypothesis: the "ci" profile (the default) draws the same examples on every run and keeps
# no example database, so a test fails or passes the same way twice; "dev" explores.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_report_header(config):
    return f"test seed {SEED} (BODIFF_TEST_SEED), hypothesis profile " \
           f"{os.environ.get('HYPOTHESIS_PROFILE', 'ci')}"


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    report = yield
    if report.failed:
        report.sections.append(("seed", f"BODIFF_TEST_SEED={SEED} reproduces this run"))
    return report


@pytest.fixture(scope="module")
def three_sequence_split():
    """Three prepared synthetic sequences (3 s) as a PreparedSplit stand-in."""
    model = load_body_model("default")
    config = synthetic.SyntheticConfig(min_seconds=3.0, max_seconds=3.0)
    seqs = [prepare_sequence(synthetic.generate_sequence(s, config), model) for s in range(3)]
    lengths = [len(s["x0"]) for s in seqs]
    fields = {k: np.concatenate([s[k] for s in seqs]) for k in seqs[0]}
    return types.SimpleNamespace(offsets=np.cumsum([0] + lengths), **fields)
