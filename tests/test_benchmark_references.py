"""The PyTorch side of the speed comparisons computes what our sampler computes.

benchmarks/sampler.py times the official per-step fusion loop of
benchmarks/torch_sampler_reference.py (written from docs/REFERENCE.md section 9) against
`inference.sample_sequence`; a ratio means something only if both produce the same sample
from the same weights and noise. torch is in the test extra: without it these tests fail.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bodiff_jax.inference import sequence as inference
from bodiff_jax.models import DiTConfig, init_params

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("fusion", ["dense", "index_add"])
def test_torch_official_loop_equals_sample_sequence(fusion):
    import torch  # the test extra installs it: a missing torch fails here, never skips
    sys.path.insert(0, str(REPO / "benchmarks"))
    import torch_sampler_reference as ts
    from torch_reference import TorchDiT

    cfg = DiTConfig(width=48, depth=2, heads=4)
    params = init_params(jax.random.key(3), cfg)
    model = ts.load_jax_params(TorchDiT(width=48, depth=2, heads=4).eval(), params)
    rng = np.random.default_rng(0)
    T = 101  # windows start at 0, 20, 40, 60: the last one ends at frame 100
    sparse = (rng.standard_normal((T, 54)) * 0.3).astype(np.float32)
    noise = rng.standard_normal((T, 22, 6)).astype(np.float32)
    ours = inference.sample_sequence(
        params, cfg, sparse, jax.random.key(0), steps=10, stride=20, init_noise=noise
    )
    with torch.no_grad():
        theirs = ts.sample_official(
            model, torch.from_numpy(sparse), torch.from_numpy(noise), steps=10, fusion=fusion
        ).numpy()
    # 9 float32 steps through two independent implementations (different GEMM / reduction
    # orders); x0 is clipped to [-1, 1] so values are O(1): rounding stays ~1e-6..1e-5.
    np.testing.assert_allclose(np.asarray(ours), theirs, rtol=0, atol=5e-5)
    assert np.abs(theirs).max() > 0.1  # a sample, not zeros
