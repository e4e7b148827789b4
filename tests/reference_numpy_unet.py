"""An independent float64 NumPy forward of the BoDiffusion UNet (test-only).

Written from the guided-diffusion UNet as docs/REFERENCE.md section 13 and the
bodiff_jax.models.unet docstring describe it (channels-last images, conv kernels
(kh, kw, in, out), Linear kernels (in, out)), sharing no code with bodiff_jax.models: the
architecture is rebuilt from the config here, and the parameter dict is only indexed.
"""

from __future__ import annotations

import math

import numpy as np


def _a(x):
    return np.asarray(x, np.float64)


def silu(x):
    return x / (1.0 + np.exp(-x))


def conv(p, x, stride=1):
    """Cross-correlation with symmetric zero padding k // 2 (PyTorch's Conv2d), NHWC."""
    k, b = _a(p["kernel"]), _a(p["bias"])
    kh, kw = k.shape[:2]
    ph, pw = kh // 2, kw // 2
    xp = np.pad(x, ((0, 0), (ph, ph), (pw, pw), (0, 0)))
    ho = (x.shape[1] + 2 * ph - kh) // stride + 1
    wo = (x.shape[2] + 2 * pw - kw) // stride + 1
    out = np.zeros((x.shape[0], ho, wo, k.shape[3]))
    for dy in range(kh):
        for dx in range(kw):
            patch = xp[:, dy:dy + stride * (ho - 1) + 1:stride, dx:dx + stride * (wo - 1) + 1:stride]
            out += patch @ k[dy, dx]
    return out + b


def group_norm(p, x, groups, eps):
    b, h, w, c = x.shape
    g = x.reshape(b, h, w, groups, c // groups)
    mean = g.mean(axis=(1, 2, 4), keepdims=True)
    var = ((g - mean) ** 2).mean(axis=(1, 2, 4), keepdims=True)
    g = (g - mean) / np.sqrt(var + eps)
    return g.reshape(b, h, w, c) * _a(p["scale"]) + _a(p["bias"])


def linear(p, x):
    return x @ _a(p["kernel"]) + _a(p["bias"])


def timestep_features(t, dim):
    """cat[cos(t f), sin(t f)], f = 10000^(-k / half), built in float32 as the model does."""
    half = dim // 2
    freqs = np.exp(-math.log(10000.0) * np.arange(half, dtype=np.float32) / half)
    args = np.asarray(t, np.float32)[:, None] * freqs.astype(np.float32)[None]
    return np.concatenate([np.cos(args), np.sin(args)], axis=-1).astype(np.float64)


def res_block(p, x, emb, cfg):
    h = conv(p["conv1"], silu(group_norm(p["norm1"], x, cfg.norm_groups, cfg.norm_eps)))
    e = linear(p["emb"], silu(emb))[:, None, None, :]
    if cfg.scale_shift:
        scale, shift = np.split(e, 2, axis=-1)
        h = silu(group_norm(p["norm2"], h, cfg.norm_groups, cfg.norm_eps) * (1 + scale) + shift)
    else:
        h = silu(group_norm(p["norm2"], h + e, cfg.norm_groups, cfg.norm_eps))
    h = conv(p["conv2"], h)
    return (conv(p["skip"], x) if "skip" in p else x) + h


def attention(p, x, cfg):
    b, hh, ww, c = x.shape
    heads, dh = c // cfg.num_head_channels, cfg.num_head_channels
    qkv = linear(p["qkv"], group_norm(p["norm"], x, cfg.norm_groups, cfg.norm_eps))
    qkv = qkv.reshape(b, hh * ww, 3, heads, dh)
    q, k, v = (qkv[:, :, i].transpose(0, 2, 1, 3) for i in range(3))  # (B, heads, N, dh)
    logits = q @ k.transpose(0, 1, 3, 2) / math.sqrt(dh)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    out = (w @ v).transpose(0, 2, 1, 3).reshape(b, hh, ww, c)
    return x + linear(p["proj"], out)


def unet_forward(params, cfg, x_t, t, sparse):
    """x_t (B, W, J, F), t (B,), sparse (B, W, 54) -> (B, W, J, out) in float64."""
    x_t, sparse = _a(x_t), _a(sparse)
    b, w, j, _ = x_t.shape
    groups = sparse.reshape(b, w, 3, cfg.cond_dim // 3)
    cond = np.einsum("bwgf,gj->bwjf", groups, _a(params["cond_proj"]["kernel"]))
    img = np.concatenate([x_t, cond], axis=-1)
    m = 2 ** (len(cfg.channel_mult) - 1)
    img = np.pad(img, ((0, 0), (0, -(-w // m) * m - w), (0, -(-j // m) * m - j), (0, 0)))
    emb = linear(params["time_fc2"], silu(linear(params["time_fc1"],
                                                 timestep_features(t, cfg.base_channels))))

    h = conv(params["conv_in"], img)
    skips, k, ds = [h], 0, 1
    for level, _ in enumerate(cfg.channel_mult):
        for _ in range(cfg.num_res_blocks):
            stage = params["down"][str(k)]
            h = res_block(stage["res"], h, emb, cfg)
            if ds in cfg.attention_resolutions:
                h = attention(stage["attn"], h, cfg)
            skips.append(h)
            k += 1
        if level != len(cfg.channel_mult) - 1:
            h = conv(params["down"][str(k)]["conv"], h, stride=2)
            skips.append(h)
            k += 1
            ds *= 2
    h = res_block(params["mid1"], h, emb, cfg)
    h = attention(params["mid_attn"], h, cfg)
    h = res_block(params["mid2"], h, emb, cfg)
    k = 0
    for level in reversed(range(len(cfg.channel_mult))):
        for i in range(cfg.num_res_blocks + 1):
            stage = params["up"][str(k)]
            h = res_block(stage["res"], np.concatenate([h, skips.pop()], axis=-1), emb, cfg)
            if ds in cfg.attention_resolutions:
                h = attention(stage["attn"], h, cfg)
            if level and i == cfg.num_res_blocks:
                h = np.repeat(np.repeat(h, 2, axis=1), 2, axis=2)  # nearest x2
                h = conv(stage["up"]["conv"], h)
                ds //= 2
            k += 1
    out = conv(params["conv_out"], silu(group_norm(params["norm_out"], h, cfg.norm_groups,
                                                   cfg.norm_eps)))
    return out[:, :w, :j]


def num_params(cfg) -> int:
    """The parameter count of the architecture above, counted from the config alone."""
    c0, e = cfg.base_channels, 4 * cfg.base_channels

    def conv_n(cin, cout, k):
        return k * k * cin * cout + cout

    def res_n(cin, cout):
        emb_out = 2 * cout if cfg.scale_shift else cout
        return (2 * cin + conv_n(cin, cout, 3) + e * emb_out + emb_out + 2 * cout
                + conv_n(cout, cout, 3) + (conv_n(cin, cout, 1) if cin != cout else 0))

    def attn_n(ch):
        return 2 * ch + ch * 3 * ch + 3 * ch + ch * ch + ch

    n = 3 * cfg.num_joints + c0 * e + e + e * e + e + conv_n(cfg.feats + cfg.cond_dim // 3, c0, 3)
    skips, ch, ds = [c0], c0, 1
    for level, mult in enumerate(cfg.channel_mult):
        for _ in range(cfg.num_res_blocks):
            n += res_n(ch, c0 * mult) + (attn_n(c0 * mult) if ds in cfg.attention_resolutions else 0)
            ch = c0 * mult
            skips.append(ch)
        if level != len(cfg.channel_mult) - 1:
            n += conv_n(ch, ch, 3)
            skips.append(ch)
            ds *= 2
    n += 2 * res_n(ch, ch) + attn_n(ch)
    for level, mult in reversed(list(enumerate(cfg.channel_mult))):
        for i in range(cfg.num_res_blocks + 1):
            cin = ch + skips.pop()
            ch = c0 * mult
            n += res_n(cin, ch) + (attn_n(ch) if ds in cfg.attention_resolutions else 0)
            if level and i == cfg.num_res_blocks:
                n += conv_n(ch, ch, 3)
                ds //= 2
    out = 2 * cfg.feats if cfg.learn_sigma else cfg.feats
    return n + 2 * ch + conv_n(ch, out, 3)
