"""BoDiffusion-UNet (docs/REFERENCE.md section 13): the DDPM / guided-diffusion UNet as a denoiser backbone.

The motion window is an image: height = time (W frames), width = joints (J = 22), channels =
the 6D of each joint followed by the condition projected to the motion's size exactly as in
the DiT (`sparse (B, W, 54) -> (B, W, 3, 18)`, bias-free Linear(3 -> J) on the group axis ->
(B, W, J, 18)). Layout is channels-last (NHWC), so the (B, W, J, 24) tensor of the DiT is the
image as it is.

    x_t (B, W, J, 6) ++ cond (B, W, J, 18)                 -> (B, W, J, 24)
    zero-pad H and W up to multiples of 2^(levels - 1)      -> (B, H', W', 24)  (41 -> 48, 22 -> 32)
    conv_in 3x3                                             -> (B, H', W', C)
    per level l (channels C * mult[l]): num_res_blocks ResBlocks (+ attention at the
      downsampling factors in attention_resolutions), then a stride-2 conv (not after the last)
    middle: ResBlock, self-attention, ResBlock
    per level, in reverse: num_res_blocks + 1 ResBlocks on [h, skip] (+ attention), then
      nearest x2 upsampling + conv 3x3 (not at level 0)
    GroupNorm, SiLU, conv_out 3x3 (zero-init)               -> (B, H', W', 12)
    crop                                                    -> (B, W, J, 12)   eps | v

ResBlock (guided-diffusion): GroupNorm, SiLU, conv3x3, time conditioning, GroupNorm, SiLU,
conv3x3 (zero-init), residual (1x1 conv when the channel count changes). With scale_shift
(default) the timestep embedding gives `norm(h) * (1 + scale) + shift` on the second
GroupNorm; otherwise it is added before it. Timestep embedding: sinusoidal features of the raw
t (cos first, dim C) -> Linear(C -> 4C) -> SiLU -> Linear(4C -> 4C).

Defaults: base channels 64 (the paper's "64 instead of 256"), ImageNet-128 multipliers
(1, 1, 2, 3, 4), 2 residual blocks a level, self-attention only in the middle, 64 channels per
attention head, learned sigma: 21,734,862 parameters (the official DiT: 21,942,270). Zero
padding enters the GroupNorm statistics and the convolutions near the border; training and
sampling pad alike.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import nnx

from bodiff_jax.models import boundary
from bodiff_jax.models.dit import COND_GROUPS, ConditionProjection, check_inputs
from bodiff_jax.models.layers import (
    linear,
    multi_head_attention,
    timestep_embedding,
    weight_init,
)

__all__ = ["UNetConfig", "apply_unet", "init_unet", "num_params", "padded_size", "param_shapes"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class UNetConfig:
    """Hyper-parameters of the UNet denoiser (hashable: a static jit argument).

    window: the training window W (any W works at apply time: the image is padded).
    channel_mult: channels of each resolution level as multiples of base_channels; there are
      len(channel_mult) - 1 downsamplings, so time and joints are padded to multiples of
      2^(len(channel_mult) - 1).
    attention_resolutions: downsampling factors (1, 2, 4, ...) whose ResBlocks are followed by
      self-attention; the middle block always has it.
    scale_shift: FiLM-style `norm(h) (1 + scale) + shift` time conditioning, else additive.
    zero_init: guided-diffusion's zero init of each ResBlock's last conv, the attention output
      projection and the output conv.
    """

    backbone: Literal["unet"] = "unet"
    window: int = 41
    num_joints: int = 22
    feats: int = 6
    cond_dim: int = 54
    base_channels: int = 64
    channel_mult: tuple[int, ...] = (1, 1, 2, 3, 4)
    num_res_blocks: int = 2
    attention_resolutions: tuple[int, ...] = ()
    num_head_channels: int = 64
    norm_groups: int = 32
    norm_eps: float = 1e-5
    scale_shift: bool = True
    zero_init: bool = True
    learn_sigma: bool = True

    def __post_init__(self):
        if self.backbone != "unet":
            raise ValueError(f"UNetConfig.backbone must be 'unet', got {self.backbone!r}")
        for name in ("window", "num_joints", "feats", "cond_dim", "base_channels",
                     "num_res_blocks", "num_head_channels", "norm_groups"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"UNetConfig.{name} must be a positive int, got {value!r}")
        if (not isinstance(self.channel_mult, tuple) or not self.channel_mult
                or any(not isinstance(m, int) or m <= 0 for m in self.channel_mult)):
            raise ValueError(f"UNetConfig.channel_mult must be a non-empty tuple of positive "
                             f"ints, got {self.channel_mult!r}")
        if not isinstance(self.attention_resolutions, tuple) or any(
                not isinstance(r, int) or r <= 0 for r in self.attention_resolutions):
            raise ValueError(f"UNetConfig.attention_resolutions must be a tuple of positive "
                             f"ints, got {self.attention_resolutions!r}")
        if self.base_channels % self.norm_groups:
            raise ValueError(f"UNetConfig.base_channels {self.base_channels} not divisible by "
                             f"norm_groups {self.norm_groups}")
        for mult in self.channel_mult:
            ch = self.base_channels * mult
            if ch % self.num_head_channels:
                raise ValueError(f"UNetConfig: level channels {ch} not divisible by "
                                 f"num_head_channels {self.num_head_channels}")
        if self.cond_dim % COND_GROUPS:
            raise ValueError(f"UNetConfig.cond_dim {self.cond_dim} not divisible by 3 groups")
        if self.norm_eps <= 0:
            raise ValueError(f"UNetConfig.norm_eps must be > 0, got {self.norm_eps!r}")

    # Derived sizes -------------------------------------------------------------------------
    @property
    def cond_feats(self) -> int:
        return self.cond_dim // COND_GROUPS

    @property
    def in_channels(self) -> int:
        """Image channels: 6D then the projected condition (24)."""
        return self.feats + self.cond_feats

    @property
    def out_channels(self) -> int:
        return 2 * self.feats if self.learn_sigma else self.feats

    @property
    def time_embed_dim(self) -> int:
        return 4 * self.base_channels

    @property
    def pad_multiple(self) -> int:
        return 2 ** (len(self.channel_mult) - 1)

    # Presets -------------------------------------------------------------------------------
    @classmethod
    def paper(cls, **kw) -> UNetConfig:
        """The ablation of docs/REFERENCE.md section 13: base 64, ImageNet-128 multipliers, middle attention."""
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> UNetConfig:
        """A small model for tests and the CPU demo: base 16, two levels, one block each."""
        return cls(**{"base_channels": 16, "channel_mult": (1, 2), "num_res_blocks": 1,
                      "num_head_channels": 16, "norm_groups": 8, **kw})


def padded_size(n: int, multiple: int) -> int:
    """Smallest multiple of `multiple` that is >= n (41, 16 -> 48; 22, 16 -> 32)."""
    return -(-n // multiple) * multiple


# ------------------------------------------------------------------------------------------
# Modules
# ------------------------------------------------------------------------------------------
def _conv(cin: int, cout: int, k: int, *, rngs: nnx.Rngs, zero: bool = False,
          stride: int = 1) -> nnx.Conv:
    """k x k conv with PyTorch's default init (or zeros) and PyTorch's symmetric padding."""
    fan_in = k * k * cin
    init = "zeros" if zero else "torch"
    pad = k // 2
    return nnx.Conv(cin, cout, (k, k), strides=stride, padding=((pad, pad), (pad, pad)),
                    kernel_init=weight_init(init, fan_in, cout),
                    bias_init=weight_init(init, fan_in, 1), rngs=rngs)


class ResBlock(nnx.Module):
    """GroupNorm-SiLU-conv twice with the time embedding added (or FiLM scale/shift):
    (B, H, W, cin), the time embedding (B or 1, E) -> (B, H, W, cout)."""

    def __init__(self, cin: int, cout: int, config: UNetConfig, *, rngs: nnx.Rngs):
        g, eps = config.norm_groups, config.norm_eps
        self.scale_shift = config.scale_shift
        self.norm1 = nnx.GroupNorm(cin, num_groups=g, epsilon=eps, rngs=rngs)
        self.conv1 = _conv(cin, cout, 3, rngs=rngs)
        self.emb = linear(config.time_embed_dim, 2 * cout if config.scale_shift else cout,
                          rngs=rngs)
        self.norm2 = nnx.GroupNorm(cout, num_groups=g, epsilon=eps, rngs=rngs)
        self.conv2 = _conv(cout, cout, 3, rngs=rngs, zero=config.zero_init)
        self.skip = _conv(cin, cout, 1, rngs=rngs) if cin != cout else None

    def __call__(self, x: jax.Array, emb: jax.Array) -> jax.Array:
        """x (B, H, W, Cin), emb (B or 1, E) -> (B, H, W, Cout)."""
        h = self.conv1(jax.nn.silu(self.norm1(x)))  # (B, H, W, Cout)
        e = self.emb(jax.nn.silu(emb))[:, None, None, :]  # (B|1, 1, 1, Cout or 2 Cout)
        if self.scale_shift:
            scale, shift = jnp.split(e, 2, axis=-1)
            h = jax.nn.silu(self.norm2(h) * (1.0 + scale) + shift)
        else:
            h = jax.nn.silu(self.norm2(h + e))
        h = self.conv2(h)
        return (x if self.skip is None else self.skip(x)) + h


class AttentionBlock(nnx.Module):
    """GroupNorm -> qkv (1x1) -> multi-head attention over the H * W pixels -> proj, residual."""

    def __init__(self, ch: int, config: UNetConfig, *, rngs: nnx.Rngs):
        self.heads = ch // config.num_head_channels
        self.norm = nnx.GroupNorm(ch, num_groups=config.norm_groups, epsilon=config.norm_eps,
                                  rngs=rngs)
        self.qkv = linear(ch, 3 * ch, rngs=rngs)
        self.proj = linear(ch, ch, rngs=rngs, init="zeros" if config.zero_init else "torch")

    def __call__(self, x: jax.Array) -> jax.Array:
        """(B, H, W, C) -> (B, H, W, C)."""
        b, hh, ww, c = x.shape
        n, heads = hh * ww, self.heads
        qkv = self.qkv(self.norm(x)).reshape(b, n, 3, heads, c // heads)  # (B, N, 3, H, Dh)
        qkv = qkv.transpose(2, 0, 3, 1, 4).reshape(3, b * heads, n, c // heads)
        out = multi_head_attention(qkv[0], qkv[1], qkv[2])  # (B*H, N, Dh)
        out = out.reshape(b, heads, n, c // heads).transpose(0, 2, 1, 3).reshape(b, hh, ww, c)
        return x + self.proj(out)


class Downsample(nnx.Module):
    """A stride-2 3x3 conv: (B, H, W, C) -> (B, H/2, W/2, C)."""

    def __init__(self, ch: int, *, rngs: nnx.Rngs):
        self.conv = _conv(ch, ch, 3, rngs=rngs, stride=2)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.conv(x)  # (B, H/2, W/2, C)


class Upsample(nnx.Module):
    """Nearest-neighbour x2 then a 3x3 conv: (B, H, W, C) -> (B, 2H, 2W, C)."""

    def __init__(self, ch: int, *, rngs: nnx.Rngs):
        self.conv = _conv(ch, ch, 3, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest: (B, 2H, 2W, C)
        return self.conv(x)


class Stage(nnx.Module):
    """One ResBlock, optionally followed by attention and/or a resampler."""

    def __init__(self, cin: int, cout: int, config: UNetConfig, *, attn: bool,
                 resample: str | None, rngs: nnx.Rngs):
        self.res = ResBlock(cin, cout, config, rngs=rngs)
        self.attn = AttentionBlock(cout, config, rngs=rngs) if attn else None
        self.up = Upsample(cout, rngs=rngs) if resample == "up" else None

    def __call__(self, x: jax.Array, emb: jax.Array) -> jax.Array:
        x = self.res(x, emb)
        if self.attn is not None:
            x = self.attn(x)
        if self.up is not None:
            x = self.up(x)
        return x


class UNet(nnx.Module):
    """See the module docstring for the data flow."""

    def __init__(self, config: UNetConfig, *, rngs: nnx.Rngs):
        self.config = config
        c0, e = config.base_channels, config.time_embed_dim
        self.cond_proj = ConditionProjection(COND_GROUPS, config.num_joints, rngs=rngs)
        self.time_fc1 = linear(c0, e, rngs=rngs)
        self.time_fc2 = linear(e, e, rngs=rngs)
        self.conv_in = _conv(config.in_channels, c0, 3, rngs=rngs)

        down: dict[str, nnx.Module] = {}
        skip_channels = [c0]
        ch, ds = c0, 1
        last = len(config.channel_mult) - 1
        for level, mult in enumerate(config.channel_mult):
            for _ in range(config.num_res_blocks):
                down[str(len(down))] = Stage(ch, c0 * mult, config, resample=None, rngs=rngs,
                                             attn=ds in config.attention_resolutions)
                ch = c0 * mult
                skip_channels.append(ch)
            if level != last:
                down[str(len(down))] = Downsample(ch, rngs=rngs)
                skip_channels.append(ch)
                ds *= 2
        self.down = nnx.Dict(down)
        self.mid1 = ResBlock(ch, ch, config, rngs=rngs)
        self.mid_attn = AttentionBlock(ch, config, rngs=rngs)
        self.mid2 = ResBlock(ch, ch, config, rngs=rngs)

        up: dict[str, nnx.Module] = {}
        for level, mult in reversed(list(enumerate(config.channel_mult))):
            for i in range(config.num_res_blocks + 1):
                cin = ch + skip_channels.pop()
                ch = c0 * mult
                resample = "up" if level and i == config.num_res_blocks else None
                up[str(len(up))] = Stage(cin, ch, config, resample=resample, rngs=rngs,
                                         attn=ds in config.attention_resolutions)
                if resample:
                    ds //= 2
        self.up = nnx.Dict(up)
        self.norm_out = nnx.GroupNorm(ch, num_groups=config.norm_groups,
                                      epsilon=config.norm_eps, rngs=rngs)
        self.conv_out = _conv(ch, config.out_channels, 3, rngs=rngs, zero=config.zero_init)

    def __call__(self, x_t: jax.Array, t: jax.Array, sparse: jax.Array) -> jax.Array:
        """x_t (B, W, J, F), t (B,) or () shared, sparse (B, W, 54) -> (B, W, J, out)."""
        cfg = self.config
        b, w, j, _ = x_t.shape
        groups = sparse.reshape(b, w, COND_GROUPS, cfg.cond_feats)  # (B, W, 3, 18)
        cond = self.cond_proj(groups).astype(x_t.dtype)  # (B, W, J, 18)
        img = jnp.concatenate([x_t, cond], axis=-1)  # (B, W, J, 24): time = H, joints = W
        m = cfg.pad_multiple
        img = jnp.pad(img, ((0, 0), (0, padded_size(w, m) - w), (0, padded_size(j, m) - j),
                            (0, 0)))  # (B, H', W', 24)

        t = jnp.reshape(t, (-1,))  # (B,) or (1,): a shared t is embedded once
        emb = self.time_fc2(jax.nn.silu(self.time_fc1(
            timestep_embedding(t, cfg.base_channels))))  # (B|1, 4C)

        h = self.conv_in(img)  # (B, H', W', C)
        skips = [h]
        for i in range(len(self.down)):
            block = self.down[str(i)]
            h = block(h) if isinstance(block, Downsample) else block(h, emb)
            skips.append(h)
        h = self.mid2(self.mid_attn(self.mid1(h, emb)), emb)
        for i in range(len(self.up)):
            h = self.up[str(i)](jnp.concatenate([h, skips.pop()], axis=-1), emb)
        out = self.conv_out(jax.nn.silu(self.norm_out(h)))  # (B, H', W', out)
        return out[:, :w, :j]  # (B, W, J, out)


# ------------------------------------------------------------------------------------------
# The functional boundary
# ------------------------------------------------------------------------------------------
def init_unet(key: jax.Array, config: UNetConfig) -> dict[str, Any]:
    """Fresh parameters as a plain nested dict of float32 arrays."""
    return boundary.init(UNet, config, key)


def param_shapes(config: UNetConfig) -> dict[str, Any]:
    """Nested dict of parameter shapes (no allocation)."""
    return boundary.param_shapes(UNet, config)


def num_params(config: UNetConfig) -> int:
    """Number of parameters of `config` (default: 21,734,862)."""
    return boundary.num_params(UNet, config)


def apply_unet(params, config: UNetConfig, x_t, t, sparse) -> jax.Array:
    """Pure forward: (B, W, J, F), (B,) | (), (B, W, 54) -> (B, W, J, out_channels)."""
    if not isinstance(config, UNetConfig):
        raise TypeError(f"expected a UNetConfig, got {type(config).__name__}")
    check_inputs(config, x_t, t, sparse)
    model = boundary.merge(UNet, config, params)
    return model(jnp.asarray(x_t), jnp.asarray(t), jnp.asarray(sparse))

