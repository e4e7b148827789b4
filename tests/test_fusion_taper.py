"""The tapered window fusion against a direct NumPy weighted average, and its seams."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.diffusion import sampler as sampler_lib
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.inference.sequence import sample_with_apply
from bodiff_jax.inference.window_plan import window_starts

W, J, C = 9, 2, 6


def window_constant(params, x_t, t, sparse):
    """An x0 'network' whose prediction is one constant a window: the mean of the window's
    first sparse channel (so overlapping windows disagree about a frame)."""
    del params, t
    c = jnp.mean(sparse[..., 0], axis=-1)  # (B,)
    return jnp.broadcast_to(c[:, None, None, None], x_t.shape)


def _run(sparse, fusion, stride):
    config = DiffusionConfig(predict="x0", learn_sigma=False)
    return np.asarray(sample_with_apply(
        window_constant, {}, sparse, jax.random.key(0), window=W, joints=J, feats=C,
        cond_dim=sparse.shape[1], steps=3, stride=stride, sampler="ddim", fusion=fusion,
        diffusion_config=config))


def test_window_taper_is_hann_without_zeros():
    taper = np.asarray(sampler_lib.window_taper(W))
    k = np.arange(W)
    np.testing.assert_allclose(taper, np.sin(np.pi * (k + 1) / (W + 1)) ** 2, rtol=1e-6)
    assert taper.min() > 0 and taper[W // 2] == pytest.approx(1.0)
    np.testing.assert_allclose(taper, taper[::-1], rtol=1e-6)  # symmetric


@pytest.mark.parametrize("stride", [3, 4])
def test_taper_fusion_is_the_hann_weighted_mean_of_the_windows(stride):
    rng = np.random.default_rng(0)
    t = 30
    sparse = rng.uniform(-0.9, 0.9, size=(t, 54)).astype(np.float32)
    out = _run(sparse, "taper", stride)[:, 0, 0]
    starts = window_starts(t, W, stride)
    taper = np.sin(np.pi * (np.arange(W) + 1) / (W + 1)) ** 2
    num, den = np.zeros(t), np.zeros(t)
    for s in starts:
        c = sparse[s:s + W, 0].mean()
        num[s:s + W] += taper * c
        den[s:s + W] += taper
    # float32 sums of a few terms: 1e-5
    np.testing.assert_allclose(out, num / den, atol=1e-5)
    # the official fusion is the plain mean of the same windows
    plain = _run(sparse, "step", stride)[:, 0, 0]
    num, den = np.zeros(t), np.zeros(t)
    for s in starts:
        num[s:s + W] += sparse[s:s + W, 0].mean()
        den[s:s + W] += 1
    np.testing.assert_allclose(plain, num / den, atol=1e-5)


def test_taper_fusion_has_no_seams_where_windows_begin_and_end():
    # windows that disagree by a step: the plain mean jumps where a window enters, the
    # tapered mean changes gradually (largest frame-to-frame change several times smaller)
    t = 60
    sparse = np.zeros((t, 54), np.float32)
    sparse[:, 0] = np.where(np.arange(t) % 8 < 4, 0.8, -0.8)  # window means differ
    jumps = {f: np.abs(np.diff(_run(sparse, f, 4)[:, 0, 0])).max() for f in ("step", "taper")}
    assert jumps["taper"] < 0.5 * jumps["step"]
