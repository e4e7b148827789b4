"""BoDiffusion-UNet backbone: sizes, shapes, registry dispatch, padding and cropping, gradients,
the diffusion loss and config round trips. Tiny configs only (the default is counted from
shapes, never run)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax import config as config_lib
from bodiff_jax import models
from bodiff_jax.config import DataConfig, ExperimentConfig
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.training.losses import diffusion_loss
from bodiff_jax.models import unet
from bodiff_jax.models.unet import UNetConfig

# The one config that is compiled (a forward at two window lengths and one gradient): two
# levels, so sizes pad to even numbers; 21 joints so the joint axis is padded too (22 joints
# are padded only from three levels on, 41 x 22 -> 48 x 32 at the default five).
CFG = UNetConfig.tiny(window=9, num_joints=21, zero_init=False)


def compiled(fn, *args):
    """fn jitted and compiled for args at XLA backend optimisation level 0: on CPU the compile
    of this conv net's gradient drops from about 11 s to 4 s; results agree to fp32 rounding."""
    return jax.jit(fn).lower(*args).compile(
        compiler_options={"xla_backend_optimization_level": 0})


def inputs(b: int, w: int, j: int = 21, seed: int = 0):
    rng = np.random.default_rng(seed)  # numpy: eager jax.random compiles once per shape
    return (jnp.asarray(rng.normal(size=(b, w, j, 6)), jnp.float32),
            jnp.arange(b, dtype=jnp.int32) * 97,
            jnp.asarray(rng.normal(size=(b, w, 54)), jnp.float32))


@pytest.fixture(scope="module")
def params():
    return models.init_params(jax.random.key(0), CFG)


def test_default_size_and_padding():
    cfg = UNetConfig()
    assert (cfg.base_channels, cfg.channel_mult, cfg.num_res_blocks) == (64, (1, 1, 2, 3, 4), 2)
    assert cfg.in_channels == 24 and cfg.out_channels == 12 and cfg.pad_multiple == 16
    assert unet.num_params(cfg) == 21_734_862  # counted from shapes (no allocation)
    assert unet.padded_size(41, 16) == 48 and unet.padded_size(22, 16) == 32
    assert unet.padded_size(32, 16) == 32


@pytest.mark.parametrize("cfg", [
    UNetConfig.tiny(),
    UNetConfig.tiny(channel_mult=(1, 1, 2), attention_resolutions=(1, 2), scale_shift=False,
                    learn_sigma=False),
], ids=["tiny", "3-levels-attn-additive-fixed-sigma"])
def test_output_shapes_through_the_registry(cfg):
    """models.denoise dispatches a UNetConfig to this backbone; shapes by tracing only."""
    abstract = jax.tree.map(lambda shape: jax.ShapeDtypeStruct(shape, jnp.float32),
                            unet.param_shapes(cfg), is_leaf=lambda v: isinstance(v, tuple))
    x, t, s = inputs(2, 41, 22)
    out = jax.eval_shape(lambda p: models.denoise(p, cfg, x, t, s), abstract)
    assert out.shape == (2, 41, 22, cfg.out_channels) and out.dtype == jnp.float32
    shared = jax.eval_shape(lambda p: models.denoise(p, cfg, x, jnp.int32(5), s), abstract)
    assert shared.shape == out.shape  # a () t shared by the batch


def test_zero_init_layout():
    p = models.init_params(jax.random.key(1), UNetConfig.tiny())
    assert models.count_params(p) == unet.num_params(UNetConfig.tiny())
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(p))
    # guided-diffusion zero-inits the output conv, each ResBlock's last conv, attention proj
    assert not np.any(p["conv_out"]["kernel"]) and not np.any(p["mid1"]["conv2"]["kernel"])
    assert not np.any(p["mid_attn"]["proj"]["kernel"])
    assert np.any(p["conv_in"]["kernel"]) and np.any(p["cond_proj"]["kernel"])


def test_padding_is_cropped_back(params):
    """W = 9, J = 21 run padded to 10 x 22 and cropped: equal to a run on an input already
    zero-padded in time to W = 10 (the condition projection is bias-free, so zero sparse
    frames give zero condition channels: both runs see the same padded image)."""
    x, t, s = inputs(2, 9)

    def both(p, x, s):
        ref_in = (jnp.pad(x, ((0, 0), (0, 1), (0, 0), (0, 0))), t,
                  jnp.pad(s, ((0, 0), (0, 1), (0, 0))))
        return models.denoise(p, CFG, x, t, s), models.denoise(p, CFG, *ref_in)

    out, ref = compiled(both, params, x, s)(params, x, s)
    assert out.shape == (2, 9, 21, 12)
    assert ref.shape == (2, 10, 21, 12)
    np.testing.assert_allclose(out, ref[:, :9], atol=1e-5)  # same image, fp32 conv rounding
    assert float(jnp.std(out)) > 1e-3  # not trivially zero
    assert not np.allclose(ref[:, 9], 0.0)  # the padded frame is computed, then cropped


def test_diffusion_loss_grads_are_finite_and_reach_every_parameter(params):
    """The diffusion trainer's objective runs unchanged on the UNet (through the registry)."""
    x, _, s = inputs(4, 9)
    batch = {"x0": x / 3.0, "sparse": s}
    dc = DiffusionConfig()
    fn = jax.value_and_grad(
        lambda q: diffusion_loss(q, CFG, dc, jax.random.key(0), batch), has_aux=True)
    (loss, aux), grads = compiled(fn, params)(params)
    assert np.isfinite(float(loss)) and {"mse", "vb"} <= set(aux)
    leaves = [(k, np.asarray(g)) for k, g in jax.tree_util.tree_flatten_with_path(grads)[0]]
    assert all(np.all(np.isfinite(g)) for _, g in leaves)
    dead = [jax.tree_util.keystr(k) for k, g in leaves if not np.any(g)]
    assert not dead, dead


def test_bad_inputs_and_configs_raise(params):
    x, t, s = inputs(2, 9)
    with pytest.raises(ValueError, match="sparse"):
        models.denoise(params, CFG, x, t, s[:, :8])
    with pytest.raises(ValueError, match="x_t"):
        models.denoise(params, CFG, x[..., :5], t, s)
    with pytest.raises(ValueError, match="structure|shape"):
        models.denoise(params, UNetConfig.tiny(window=9), x, t, s)  # params of another config
    with pytest.raises(ValueError, match="norm_groups"):
        UNetConfig(base_channels=48)
    with pytest.raises(ValueError, match="channel_mult"):
        UNetConfig(channel_mult=())
    with pytest.raises(ValueError, match="backbone"):
        UNetConfig(backbone="dit")


def test_config_round_trip():
    cfg = ExperimentConfig(name="unet", model=UNetConfig.tiny(), data=DataConfig())
    back = config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg))))
    assert back == cfg and isinstance(back.model.channel_mult, tuple)
