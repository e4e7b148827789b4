"""The BoDiffusion denoiser: a DiT over per-frame tokens (docs/REFERENCE.md section 6), as Flax NNX modules.

Data layout (ours is channels-last; the official PyTorch model is channels-first)::

    x_t    (B, W, J, F)   = official x.permute(0, 2, 3, 1), official x is (B, F, W, J)
    sparse (B, W, 54)     the 54-D tracking signal of each frame (docs/REFERENCE.md section 4)
    output (B, W, J, 2F)  channels 0:F predicted noise eps, F:2F variance interpolation v

Forward (official defaults J = 22, F = 6, D = 384, W = 41)::

    sparse (B, W, 54) -> (B, W, 3, 18)          axis of 3 = feature GROUPS (rot | rotvel | pos+vel)
    cond_proj: bias-free Linear(3 -> J) on that axis -> (B, W, J, 18)
    concat [x_t, cond] per joint                 -> (B, W, J, 24)   (x_t channels first)
    flatten joints-major, channels-minor         -> (B, W, 528)     index = j * 24 + c
    input_proj Linear(528 -> D) (+ pos_embed)    -> (B, W, D)
    c = time_embed(t)                            (B, D)
    depth x DiT block (adaLN from c)             -> (B, W, D)
    [optional final adaLN: modulate(LN(x))]
    output_proj Linear(D -> 528) -> (B, W, J, 24) -> feats_out Linear(24 -> 2F) -> (B, W, J, 12)

Flatten order. The official model concatenates x (B, 6, W, J) and the projected condition
(B, 18, W, J) on the channel axis (x first), then its InputProcess does
`x.permute(0, 2, 3, 1).reshape(B, W, J * 24)`: per frame the (J, 24) array is flattened with the
joint index major and the channel index minor, so feature `j * 24 + c` is channel c of joint j,
channels 0-5 being x_t and 6-23 the condition. The OutputProcess reshapes Linear(D -> 528) back
to (J, 24) in the same order before Linear(24 -> 12). Our channels-last layout makes both
reshapes free: (B, W, J, 24) -> (B, W, 528) is the row-major flatten. The condition projection
maps the 54-vector's group axis: cond[b, w, j, f] = sum_g K[g, j] sparse[b, w, g * 18 + f]
(the official code reshapes (T, 3, 18) and permutes to (18, T, 3) before its Linear(3 -> 22)).

Training path. Under differentiation `embed_tokens` (cond_proj + concat + input_proj) and
`project_out` (output_proj + feats_out) run as the equivalent folded linear maps: the
(B * W, 528) token tensor and its cotangent are never formed (K = J * F + 54 = 186 instead of
528 in; N = J * out_channels instead of 528 out) and the written VJPs return the official
layers' parameter gradients. Evaluated (sampling, evaluation, the parity tests) both are
the official layers as written. The CPU recipe's 160 x 2 training step is 1.23x faster with
the folds, the official one 1.02x (benchmarks/written_vjps.py, benchmarks/README.md).

Parameter layout differs from the official state dict in one place, for speed: the adaLN
modulation weights of all blocks live in one array `adaln.kernel` (D, depth, 6, D) so that the
modulations of every block come from a single matmul on the timestep embedding; chunk order
along the 6-axis is DiT's (shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp).
`bodiff_jax.io.convert` maps official names to this layout and back. The positional embedding is
not a parameter: "zero" (official: a frozen zero buffer) adds nothing, "sincos" adds a fixed
table, so the official model has exactly 21,942,270 parameters.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import nnx

from bodiff_jax.models import boundary
from bodiff_jax.models.layers import (
    Attention,
    Init,
    Mlp,
    attention_core,
    bias_init,
    linear,
    norm_modulate,
    sincos_pos_embed,
    timestep_embedding,
    torch_uniform,
    weight_init,
)

COND_GROUPS = 3  # the 54-vector is (3 groups) x (18 features): rot6d | rotvel6d | pos + vel
BLOCK_CHUNKS = 6  # shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp
FINAL_CHUNKS = 2  # shift, scale


@dataclasses.dataclass(frozen=True, kw_only=True)
class DiTConfig:
    """Hyper-parameters of the DiT denoiser (hashable: usable as a static jit argument).

    Defaults are the official released model (docs/REFERENCE.md section 6). `window` is the number of frames
    the positional table was built for; with pos_embed="zero" any W works at apply time.
    `adaln_zero` only changes the initialization (DiT's scheme: xavier weights, zero biases,
    N(0, 0.02) timestep MLP, zero adaLN, and with final_layer="adaln" a zero output_proj).
    """

    backbone: Literal["dit"] = "dit"
    window: int = 41
    num_joints: int = 22
    feats: int = 6
    cond_dim: int = 54
    width: int = 384
    depth: int = 12
    heads: int = 6
    mlp_ratio: float = 1.0
    time_freq_dim: int = 256
    pos_embed: Literal["zero", "sincos"] = "zero"
    final_layer: Literal["linear", "adaln"] = "linear"
    adaln_zero: bool = False
    learn_sigma: bool = True

    def __post_init__(self):
        if self.backbone != "dit":
            raise ValueError(f"DiTConfig.backbone must be 'dit', got {self.backbone!r}")
        for name in ("window", "num_joints", "feats", "cond_dim", "width", "depth", "heads"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"DiTConfig.{name} must be a positive int, got {value!r}")
        if self.width % self.heads:
            raise ValueError(f"DiTConfig.width {self.width} not divisible by heads {self.heads}")
        if self.cond_dim % COND_GROUPS:
            raise ValueError(f"DiTConfig.cond_dim {self.cond_dim} not divisible by 3 groups")
        if self.pos_embed not in ("zero", "sincos"):
            raise ValueError(
                f"DiTConfig.pos_embed must be 'zero' or 'sincos', got {self.pos_embed!r}"
            )
        if self.pos_embed == "sincos" and self.width % 2:
            raise ValueError(f"pos_embed='sincos' needs an even width, got {self.width}")
        if self.final_layer not in ("linear", "adaln"):
            raise ValueError(
                f"DiTConfig.final_layer must be 'linear' or 'adaln', got {self.final_layer!r}"
            )
        if self.mlp_hidden <= 0 or self.time_freq_dim <= 0:
            raise ValueError("DiTConfig.mlp_ratio and time_freq_dim must be positive")

    # Derived sizes -------------------------------------------------------------------------
    @property
    def cond_feats(self) -> int:
        """Condition channels per joint after the group projection (official: 18)."""
        return self.cond_dim // COND_GROUPS

    @property
    def in_channels(self) -> int:
        """Channels per joint entering the token flatten: x_t then condition (official: 24)."""
        return self.feats + self.cond_feats

    @property
    def token_dim(self) -> int:
        """Flattened per-frame input size J * in_channels (official: 528)."""
        return self.num_joints * self.in_channels

    @property
    def out_channels(self) -> int:
        """Output channels per joint: eps (+ v when learn_sigma) (official: 12)."""
        return 2 * self.feats if self.learn_sigma else self.feats

    @property
    def mlp_hidden(self) -> int:
        return int(self.width * self.mlp_ratio)

    # Presets -------------------------------------------------------------------------------
    @classmethod
    def official(cls) -> DiTConfig:
        """The released BoDiffusion model: 12 x 384, 6 heads, MLP 384, zero pos, 21.94 M."""
        return cls()

    @classmethod
    def paper(cls) -> DiTConfig:
        """The paper's Figure 2 variant: DiT defaults (adaLN-Zero, sin-cos, final adaLN, MLP x4)."""
        return cls(pos_embed="sincos", final_layer="adaln", adaln_zero=True, mlp_ratio=4.0)

    @classmethod
    def tiny(cls) -> DiTConfig:
        """A small model for tests and the CPU demo (width 64, depth 2, 4 heads)."""
        return cls(width=64, depth=2, heads=4)


# ------------------------------------------------------------------------------------------
# Modules
# ------------------------------------------------------------------------------------------
class TimestepEmbedder(nnx.Module):
    """Raw integer t -> 256 sinusoidal features -> Linear -> SiLU -> Linear: (N,) -> (N, D)."""

    def __init__(self, freq_dim: int, width: int, *, rngs: nnx.Rngs, init: Init = "torch"):
        self.freq_dim = freq_dim
        mlp_init: Init = "normal002" if init == "xavier" else init
        self.fc1 = nnx.Linear(
            freq_dim, width, kernel_init=weight_init(mlp_init, freq_dim, width),
            bias_init=bias_init(init, freq_dim), rngs=rngs,
        )  # fmt: skip
        self.fc2 = nnx.Linear(
            width, width, kernel_init=weight_init(mlp_init, width, width),
            bias_init=bias_init(init, width), rngs=rngs,
        )  # fmt: skip

    def __call__(self, t: jax.Array) -> jax.Array:
        t_freq = timestep_embedding(t, self.freq_dim)  # (N, 256)
        return self.fc2(jax.nn.silu(self.fc1(t_freq)))  # (N, D)


class Modulation(nnx.Module):
    """SiLU -> Linear(D -> layers * chunks * D) for several adaLN layers at once.

    kernel (D, layers, chunks, D), bias (layers, chunks, D). One GEMM gives every layer's
    modulations: (N, D) -> (N, layers, chunks, D). Each slice [:, l] is one PyTorch
    `adaLN_modulation = Sequential(SiLU(), Linear(D, chunks * D))` with `.chunk(chunks)`.
    """

    def __init__(self, width: int, layers: int, chunks: int, *, rngs: nnx.Rngs, zero: bool):
        key_w, key_b = rngs.params(), rngs.params()
        shape = (width, layers, chunks, width)
        if zero:
            self.kernel = nnx.Param(jnp.zeros(shape, jnp.float32))
            self.bias = nnx.Param(jnp.zeros(shape[1:], jnp.float32))
        else:  # PyTorch default for each Linear(D, chunks * D): fan_in = D
            self.kernel = nnx.Param(torch_uniform(width)(key_w, shape))
            self.bias = nnx.Param(torch_uniform(width)(key_b, shape[1:]))

    def __call__(self, c: jax.Array) -> jax.Array:
        d, layers, chunks, _ = self.kernel.shape
        kernel = self.kernel[...].reshape(d, layers * chunks * d)  # free reshape: one GEMM
        out = jax.nn.silu(c) @ kernel + self.bias[...].reshape(-1)  # (N, L * K * D)
        return out.reshape(c.shape[0], layers, chunks, d)  # (N, L, K, D)


class ConditionProjection(nnx.Module):
    """Bias-free Linear(3 -> J) over the feature-group axis: (B, W, 3, 18) -> (B, W, J, 18)."""

    def __init__(self, groups: int, joints: int, *, rngs: nnx.Rngs, init: Init = "torch"):
        self.kernel = nnx.Param(weight_init(init, groups, joints)(rngs.params(), (groups, joints)))

    def __call__(self, s: jax.Array) -> jax.Array:
        return project_condition(s, self.kernel[...])  # (B, W, J, 18)


def project_condition(groups: jax.Array, kernel: jax.Array) -> jax.Array:
    """cond_proj: (..., 3, 18) sparse feature groups, kernel (3, J) -> (..., J, 18)."""
    return jnp.einsum("...gf,gj->...jf", groups, kernel)


class DiTBlock(nnx.Module):
    """adaLN transformer block; its modulations come from the model-wide `Modulation`."""

    def __init__(self, config: DiTConfig, *, rngs: nnx.Rngs, init: Init = "torch"):
        self.attn = Attention(config.width, config.heads, rngs=rngs, init=init)
        self.mlp = Mlp(config.width, config.mlp_hidden, rngs=rngs, init=init)

    def __call__(self, x: jax.Array, mod: jax.Array) -> jax.Array:
        """x (B, W, D), mod (B or 1, 6, D) -> (B, W, D)."""
        return block_forward(self.weights(), x, mod, self.attn.heads)

    def weights(self) -> dict[str, jax.Array]:
        """This block's parameters as a flat dict of arrays (the `block_forward` layout)."""
        return {
            "qkv_kernel": self.attn.qkv.kernel[...], "qkv_bias": self.attn.qkv.bias[...],
            "proj_kernel": self.attn.proj.kernel[...], "proj_bias": self.attn.proj.bias[...],
            "fc1_kernel": self.mlp.fc1.kernel[...], "fc1_bias": self.mlp.fc1.bias[...],
            "fc2_kernel": self.mlp.fc2.kernel[...], "fc2_bias": self.mlp.fc2.bias[...],
        }  # fmt: skip


def block_forward(p: dict[str, jax.Array], x: jax.Array, mod: jax.Array, heads: int) -> jax.Array:
    """One DiT block as a pure function: p from `DiTBlock.weights`, x (B, W, D),
    mod (B or 1, 6, D) -> (B, W, D). Tokens go through 2-D (B * W, D) GEMMs."""
    b, w, d = x.shape
    shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = (
        mod[:, k, None, :] for k in range(BLOCK_CHUNKS)
    )  # each (B, 1, D)
    a = norm_modulate(x, shift_msa, scale_msa).reshape(b * w, d)
    qkv = _mm(a, p["qkv_kernel"]) + p["qkv_bias"]  # (B*W, 3D)
    a = attention_core(qkv.reshape(b, w, 3 * d), heads).reshape(b * w, d)
    a = _mm(a, p["proj_kernel"]) + p["proj_bias"]
    x = x + gate_msa * a.reshape(b, w, d)
    u = norm_modulate(x, shift_mlp, scale_mlp).reshape(b * w, d)
    u = jax.nn.gelu(_mm(u, p["fc1_kernel"]) + p["fc1_bias"], approximate=True)
    u = _mm(u, p["fc2_kernel"]) + p["fc2_bias"]
    return x + gate_mlp * u.reshape(b, w, d)


def _mm(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """x @ kernel with x cast to the kernel's dtype (bfloat16 kernels: mixed-precision
    training), accumulated and returned in float32; a plain matmul in the kernel's dtype for
    float32 and float64 kernels (a float32 accumulator would round float64 gradients)."""
    acc = jnp.promote_types(kernel.dtype, jnp.float32)
    return jnp.dot(x.astype(kernel.dtype), kernel, preferred_element_type=acc)


# ------------------------------------------------------------------------------------------
# Token embedding and output projection: the official layers, with a folded training path
# ------------------------------------------------------------------------------------------
_HP = jax.lax.Precision.HIGHEST  # the weight folds are small: keep them at full f32 accuracy


def fold_input_kernel(cond_kernel: jax.Array, in_kernel: jax.Array, feats: int
                      ) -> tuple[jax.Array, jax.Array]:
    """The input projection split by source: (x kernel (J * F, D), sparse kernel (54, D)).

    in_kernel (J * C, D) with C = F + 18 per joint (x_t channels first), cond_kernel (3, J):
    tokens @ in_kernel = x_t.flat @ x_kernel + sparse @ sparse_kernel, because the condition
    channel c of joint j is sum_g K[g, j] sparse[g * 18 + c]."""
    joints = cond_kernel.shape[1]
    d = in_kernel.shape[-1]
    w = in_kernel.reshape(joints, -1, d)  # (J, C, D)
    x_kernel = w[:, :feats].reshape(joints * feats, d)
    sparse_kernel = jnp.einsum("gj,jcd->gcd", cond_kernel, w[:, feats:], precision=_HP)
    return x_kernel, sparse_kernel.reshape(-1, d)  # (J*F, D), (3 * 18, D)


def fold_output_kernel(out_kernel: jax.Array, out_bias: jax.Array, feats_kernel: jax.Array,
                       feats_bias: jax.Array) -> tuple[jax.Array, jax.Array]:
    """output_proj (D -> J * C) then feats_out (C -> E) per joint as one linear map:
    (kernel (D, J * E), bias (J * E,))."""
    d = out_kernel.shape[0]
    c = feats_kernel.shape[0]
    w_out = out_kernel.reshape(d, -1, c)  # (D, J, C)
    kernel = jnp.einsum("djc,ce->dje", w_out, feats_kernel, precision=_HP)
    bias = jnp.einsum("jc,ce->je", out_bias.reshape(-1, c), feats_kernel, precision=_HP)
    return kernel.reshape(d, -1), (bias + feats_bias).reshape(-1)


@jax.custom_vjp
def embed_tokens(x_t, groups, cond_kernel, in_kernel, in_bias):
    """The official input: cond_proj over the group axis, concat [x_t, cond] per joint,
    flatten, input_proj. x_t (B, W, J, F), groups (B, W, 3, 18) -> (B, W, D).

    Evaluated, it is exactly those layers. Differentiated (training), it runs the same linear
    map folded (`fold_input_kernel`): one GEMM with K = J * F + 54 (186) instead of the
    (B * W, J * 24) token tensor through K = 528, and a backward that never forms the 528-wide
    token cotangent; the parameters' gradients are those of the official layers."""
    b, w = x_t.shape[:2]
    cond = project_condition(groups, cond_kernel).astype(x_t.dtype)  # (B, W, J, 18)
    tokens = jnp.concatenate([x_t, cond], axis=-1).reshape(b, w, -1)  # (B, W, J * 24)
    return jnp.dot(tokens, in_kernel) + in_bias


def _embed_fwd(x_t, groups, cond_kernel, in_kernel, in_bias):
    b, w, j, f = x_t.shape
    dt = jnp.result_type(x_t, groups, cond_kernel, in_kernel, in_bias)
    x_kernel, sparse_kernel = fold_input_kernel(cond_kernel.astype(dt), in_kernel.astype(dt), f)
    rows = jnp.concatenate([x_t.reshape(b * w, j * f), groups.reshape(b * w, -1)], -1).astype(dt)
    kernel = jnp.concatenate([x_kernel, sparse_kernel], axis=0)  # (J*F + 54, D)
    h = jnp.dot(rows, kernel) + in_bias
    return h.reshape(b, w, -1), (x_t, groups, rows, kernel, cond_kernel, in_kernel, in_bias)


def _embed_bwd(res, g):
    x_t, sparse_groups, rows, kernel, cond_kernel, in_kernel, in_bias = res
    j, f = x_t.shape[2:]
    groups, cond_feats = sparse_groups.shape[2:]
    d = g.shape[-1]
    gf = g.reshape(-1, d).astype(rows.dtype)
    d_kernel = jnp.dot(rows.T, gf)  # (J*F + 54, D)
    d_x_kernel = d_kernel[: j * f].reshape(j, f, d)
    d_sparse = d_kernel[j * f :].reshape(groups, cond_feats, d)  # (3, 18, D)
    w_cond = in_kernel.reshape(j, -1, d)[:, f:].astype(rows.dtype)  # (J, 18, D)
    d_w_cond = jnp.einsum("gj,gcd->jcd", cond_kernel.astype(rows.dtype), d_sparse, precision=_HP)
    d_cond_kernel = jnp.einsum("gcd,jcd->gj", d_sparse, w_cond, precision=_HP)
    d_in_kernel = jnp.concatenate([d_x_kernel, d_w_cond], axis=1).reshape(in_kernel.shape)
    d_rows = jnp.dot(gf, kernel.T)  # unused in training (inputs are data): XLA drops it
    d_x = d_rows[:, : j * f].reshape(x_t.shape).astype(x_t.dtype)
    d_groups = d_rows[:, j * f :].reshape(sparse_groups.shape).astype(sparse_groups.dtype)
    return (d_x, d_groups, d_cond_kernel.astype(cond_kernel.dtype),
            d_in_kernel.astype(in_kernel.dtype), jnp.sum(gf, 0).astype(in_bias.dtype))


embed_tokens.defvjp(_embed_fwd, _embed_bwd)


@jax.custom_vjp
def project_out(h, out_kernel, out_bias, feats_kernel, feats_bias):
    """The official output: output_proj (D -> J * C), reshape (J, C), feats_out (C -> E) per
    joint. h (B, W, D) -> (B, W, J, E).

    Evaluated, exactly those two layers. Differentiated, the composed map
    (`fold_output_kernel`, N = J * E: 264 official, 132 in the CPU recipe, instead of 528),
    with the two layers' own parameter gradients from its cotangent."""
    b, w = h.shape[:2]
    c = feats_kernel.shape[0]
    out = (jnp.dot(h, out_kernel) + out_bias).reshape(b, w, -1, c)  # (B, W, J, C)
    return jnp.dot(out, feats_kernel) + feats_bias


def _project_out_fwd(h, out_kernel, out_bias, feats_kernel, feats_bias):
    b, w, d = h.shape
    dt = jnp.result_type(h, out_kernel, out_bias, feats_kernel, feats_bias)
    kernel, bias = fold_output_kernel(out_kernel.astype(dt), out_bias.astype(dt),
                                      feats_kernel.astype(dt), feats_bias.astype(dt))
    hf = h.reshape(b * w, d).astype(dt)
    y = jnp.dot(hf, kernel) + bias  # (B*W, J*E)
    res = (h, kernel, out_kernel, out_bias, feats_kernel, feats_bias)
    return y.reshape(b, w, -1, feats_kernel.shape[1]), res


def _project_out_bwd(res, g):
    h, kernel, out_kernel, out_bias, feats_kernel, feats_bias = res
    b, w, j, e = g.shape
    d, c = h.shape[-1], feats_kernel.shape[0]
    dt = kernel.dtype
    hf = h.reshape(b * w, d).astype(dt)
    gf = g.reshape(b * w, j * e).astype(dt)
    d_kernel = jnp.dot(hf.T, gf).reshape(d, j, e)  # cotangent of the composed kernel
    col = jnp.sum(gf, 0).reshape(j, e)  # and of the composed bias
    wf = feats_kernel.astype(dt)
    d_out_kernel = jnp.einsum("dje,ce->djc", d_kernel, wf, precision=_HP).reshape(d, j * c)
    d_out_bias = jnp.einsum("je,ce->jc", col, wf, precision=_HP).reshape(j * c)
    d_feats_kernel = (
        jnp.einsum("djc,dje->ce", out_kernel.astype(dt).reshape(d, j, c), d_kernel, precision=_HP)
        + jnp.einsum("jc,je->ce", out_bias.astype(dt).reshape(j, c), col, precision=_HP)
    )
    d_h = jnp.dot(gf, kernel.T).reshape(b, w, d)
    return (d_h.astype(h.dtype), d_out_kernel.astype(out_kernel.dtype),
            d_out_bias.astype(out_bias.dtype), d_feats_kernel.astype(feats_kernel.dtype),
            jnp.sum(col, 0).astype(feats_bias.dtype))


project_out.defvjp(_project_out_fwd, _project_out_bwd)


def _blocks_unrolled(stack: dict, h: jax.Array, mods: jax.Array, heads: int) -> jax.Array:
    """stack: block weights with a leading depth axis; mods (depth, B|1, 6, D)."""
    for i in range(mods.shape[0]):
        h = block_forward(jax.tree.map(lambda a, i=i: a[i], stack), h, mods[i], heads)
    return h


def _blocks_scanned(stack: dict, h: jax.Array, mods: jax.Array, heads: int) -> jax.Array:
    def body(hh, xs):
        return block_forward(xs[0], hh, xs[1], heads), None

    return jax.lax.scan(body, h, (stack, mods))[0]


# The block stack is differentiated as a scan from this depth on (`run_blocks`); below it the
# plain unrolled loop (as fast or faster at every depth measured: docs/design_notes.md).
SCAN_MIN_DEPTH = 16


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def run_blocks(stack: dict, h: jax.Array, mods: jax.Array, heads: int) -> jax.Array:
    """The block stack: an unrolled loop when only evaluated, a `lax.scan` when differentiated.

    Both compute the same function. The split exists for XLA on CPU: in an unrolled gradient
    program the residual stream's cotangent is one long chain of elementwise adds (one per
    block branch) that XLA's fusion duplicates into every consumer instead of materializing
    it, so each weight-gradient GEMM of block i re-adds the cotangents of all later blocks:
    O(depth^2) elementwise work that made the official model's gradient cost 6-11x its
    forward. A scan carries the cotangent across an iteration boundary, which materializes
    it once a block (`lax.optimization_barrier` is removed by the CPU pipeline and does not).
    The forward alone stays unrolled: there, a scan's per-block weight slices are copies.
    """
    return _blocks_unrolled(stack, h, mods, heads)


def _run_blocks_fwd(stack, h, mods, heads):
    out, vjp = jax.vjp(lambda s, x, m: _blocks_scanned(s, x, m, heads), stack, h, mods)
    return out, vjp


def _run_blocks_bwd(heads, vjp, g):
    del heads
    return vjp(g)


run_blocks.defvjp(_run_blocks_fwd, _run_blocks_bwd)


class DiT(nnx.Module):
    """The BoDiffusion denoiser (see the module docstring for the data flow)."""

    def __init__(self, config: DiTConfig, *, rngs: nnx.Rngs):
        self.config = config
        init: Init = "xavier" if config.adaln_zero else "torch"
        zero_out = config.adaln_zero and config.final_layer == "adaln"
        self.cond_proj = ConditionProjection(COND_GROUPS, config.num_joints, rngs=rngs, init=init)
        self.input_proj = linear(config.token_dim, config.width, rngs=rngs, init=init)
        self.time_embed = TimestepEmbedder(config.time_freq_dim, config.width, rngs=rngs, init=init)
        self.adaln = Modulation(
            config.width, config.depth, BLOCK_CHUNKS, rngs=rngs, zero=config.adaln_zero
        )
        self.blocks = nnx.Dict(
            {str(i): DiTBlock(config, rngs=rngs, init=init) for i in range(config.depth)}
        )
        if config.final_layer == "adaln":
            self.final_adaln = Modulation(
                config.width, 1, FINAL_CHUNKS, rngs=rngs, zero=config.adaln_zero
            )
        self.output_proj = linear(
            config.width, config.token_dim, rngs=rngs, init="zeros" if zero_out else init
        )
        self.feats_out = linear(config.in_channels, config.out_channels, rngs=rngs, init=init)

    def time_conditioning(self, t: jax.Array) -> tuple[jax.Array, jax.Array | None]:
        """t (N,) -> (block modulations (N, depth, 6, D), final modulations (N, 2, D) | None)."""
        c = self.time_embed(t)  # (N, D)
        block_mods = self.adaln(c)  # (N, depth, 6, D)
        final_mods = self.final_adaln(c)[:, 0] if self.config.final_layer == "adaln" else None
        return block_mods, final_mods

    def __call__(self, x_t: jax.Array, t: jax.Array, sparse: jax.Array) -> jax.Array:
        """x_t (B, W, J, F), t (B,) or () shared, sparse (B, W, 54) -> (B, W, J, out_channels)."""
        cfg = self.config
        b, w = x_t.shape[:2]
        groups = sparse.reshape(b, w, COND_GROUPS, cfg.cond_feats)  # (B, W, 3, 18)
        h = embed_tokens(x_t, groups, self.cond_proj.kernel[...], self.input_proj.kernel[...],
                         self.input_proj.bias[...])  # (B, W, D)
        if cfg.pos_embed == "sincos":
            h = h + jnp.asarray(sincos_pos_embed(w, cfg.width))  # (W, D) fixed table
        t = jnp.reshape(t, (-1,))  # (B,) or (1,): a shared t computes the adaLN once
        block_mods, final_mods = self.time_conditioning(t)  # (B|1, depth, 6, D)
        weights = [self.blocks[str(i)].weights() for i in range(cfg.depth)]
        mods = jnp.swapaxes(block_mods, 0, 1)  # (depth, B|1, 6, D)
        if cfg.depth >= SCAN_MIN_DEPTH:
            stack = jax.tree.map(lambda *a: jnp.stack(a), *weights)
            # (depth, ...) leaves: a free view when only evaluated (XLA slices it back)
            h = run_blocks(stack, h, mods, cfg.heads)  # (B, W, D)
        else:  # shallow stacks: the plain loop is faster, evaluated or differentiated
            for i, p in enumerate(weights):
                h = block_forward(p, h, mods[i], cfg.heads)
        if final_mods is not None:
            h = norm_modulate(h, final_mods[:, None, 0], final_mods[:, None, 1])
        return project_out(h, self.output_proj.kernel[...], self.output_proj.bias[...],
                           self.feats_out.kernel[...], self.feats_out.bias[...])  # (B, W, J, E)


# ------------------------------------------------------------------------------------------
# The functional boundary
# ------------------------------------------------------------------------------------------
def init_dit(key: jax.Array, config: DiTConfig) -> dict[str, Any]:
    """Fresh parameters as a plain nested dict of float32 arrays (no NNX objects inside)."""
    return boundary.init(DiT, config, key)


def param_shapes(config: DiTConfig) -> dict[str, Any]:
    """The nested dict of parameter shapes for `config` (no allocation)."""
    return boundary.param_shapes(DiT, config)


def check_inputs(config: DiTConfig, x_t, t, sparse) -> None:
    """Shape checks shared by the denoisers; raises ValueError naming the shapes."""
    j, f, c = config.num_joints, config.feats, config.cond_dim
    xs, ts, ss = jnp.shape(x_t), jnp.shape(t), jnp.shape(sparse)
    if len(xs) != 4 or xs[2:] != (j, f):
        raise ValueError(f"x_t must have shape (B, W, {j}, {f}), got {xs}")
    b, w = xs[:2]
    if ss != (b, w, c):
        raise ValueError(f"sparse must have shape (B, W, {c}) = {(b, w, c)} for x_t {xs}, got {ss}")
    if ts not in ((b,), ()):
        raise ValueError(f"t must have shape (B,) = ({b},) or () for x_t {xs}, got {ts}")


def apply_dit(params, config: DiTConfig, x_t, t, sparse) -> jax.Array:
    """Pure forward: (B, W, J, F), (B,) | (), (B, W, 54) -> (B, W, J, out_channels)."""
    check_inputs(config, x_t, t, sparse)
    if config.pos_embed == "sincos" and x_t.shape[1] != config.window:
        raise ValueError(
            f"pos_embed='sincos' was built for W = {config.window} frames, got x_t {x_t.shape}"
        )
    model = boundary.merge(DiT, config, params)
    return model(jnp.asarray(x_t), jnp.asarray(t), jnp.asarray(sparse))
