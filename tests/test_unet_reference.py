"""The UNet denoiser against an independent NumPy forward (tests/reference_numpy_unet.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.models import unet
from tests import reference_numpy_unet as ref


@pytest.mark.parametrize("scale_shift", [True, False])
def test_unet_forward_matches_numpy(scale_shift):
    # zero_init off so that every conv, the attention output and conv_out carry signal;
    # attention at both resolutions exercises every block type
    cfg = unet.UNetConfig.tiny(window=7, zero_init=False, attention_resolutions=(1, 2),
                               scale_shift=scale_shift)
    seed = 21
    rng = np.random.default_rng(seed)
    params = unet.init_unet(jax.random.PRNGKey(seed), cfg)
    x = rng.normal(size=(2, 7, 22, 6)).astype(np.float32)
    t = np.array([3, 917], np.int32)
    sparse = rng.normal(size=(2, 7, 54)).astype(np.float32)
    got = np.asarray(jax.jit(unet.apply_unet, static_argnums=1)(
        params, cfg, jnp.asarray(x), jnp.asarray(t), jnp.asarray(sparse)))
    want = ref.unet_forward(params, cfg, x, t, sparse)
    assert got.shape == want.shape == (2, 7, 22, 12)
    scale = np.abs(want).max()
    assert scale > 0.1  # the output is not trivially small
    # float32 through ~20 layers (GroupNorm, convs of <= 576 terms): measured 1.1e-6 of the
    # output's scale; a wrong block (e.g. scale instead of 1 + scale) is off by O(scale)
    np.testing.assert_allclose(got, want, atol=1e-5 * scale, err_msg=f"seed {seed}")


@pytest.mark.parametrize("cfg", [unet.UNetConfig.tiny(), unet.UNetConfig.tiny(scale_shift=False,
                                 attention_resolutions=(2,)), unet.UNetConfig.paper()],
                         ids=["tiny", "tiny-additive-attn", "paper"])
def test_unet_parameter_count_is_counted_from_the_architecture(cfg):
    assert unet.num_params(cfg) == ref.num_params(cfg)
