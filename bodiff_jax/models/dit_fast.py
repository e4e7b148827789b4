"""An inference-optimized forward of the DiT denoiser: the same function as `models.denoise`,
re-associated so that a sampler does the least work per step.

    prepared = prepare_inference(params, config)              # once per set of weights
    cond = condition_term(prepared, config, sparse)           # once per sequence: (T, D)
    mods = time_modulations(prepared, config, t)              # once per step (or a table)
    out = denoise_prepared(prepared, config, x_w, mods, cond_w)  # per step, all windows

Samplers use `prepare_sampler` (the modulations of every respaced timestep tabulated once)
and `sampler_model` (cond once per sequence, a model_fn that looks t up); `FastDiTApply`
packs both as the sampler's apply_fn (what `models.sampler_apply` gives for a DiT). `models.denoise` stays the reference path; tests/test_dit_fast.py
checks that this one equals it.

What is folded (each an exact identity of real arithmetic; float32 rounding differs by ~1e-6):
- Condition. The bias-free Linear(3 -> J) over the sparse signal's group axis and the 18
  condition rows of every joint in the 528 -> D input projection are both linear in the
  54-vector, so together they are one (54, D) matrix `sparse_kernel` (plus the input bias).
  The condition does not depend on x_t or t: `condition_term` computes it once per frame of
  a sequence, and a step only runs the x_t part, (J * F = 132) -> D.
- Time. The timestep embedding and all blocks' adaLN modulations depend only on t, which
  every window of a sampler step shares: `time_modulations` computes them once per step
  ((N, depth, 6, D)), and a sampler can tabulate them for its <= 50 respaced steps once.
- Output. Linear(D -> 528), reshape (J, 24), Linear(24 -> 12) is linear-linear: one
  (D, J * 12) matrix `out_kernel` and a (J * 12,) bias.
- Attention scale. 1 / sqrt(Dh) is folded into the q columns of every qkv kernel and bias.
- All windows of a call go through 2-D GEMMs ((B * W, D) x (D, k)); attention is two
  `lax.dot_general`s over a flattened (B * H) batch axis (3x faster on CPU than
  `jax.nn.dot_product_attention` for 41-token windows).

- GEMM operand dtype. `prepare_inference(..., dtype=jnp.bfloat16)` stores the kernels in
  bfloat16 and casts activations to it before each matmul (float32 accumulation; LayerNorm,
  softmax and the residual stream stay float32): about 1.6x faster on CPUs with AVX512-BF16
  (measured in benchmarks/README.md) at ~0.2% RMS error of the output.

The blocks run as a Python loop (default) or as a `lax.scan` over stacked weights (smaller
programs, but the per-block weight slices are copies: slower on CPU).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from bodiff_jax.models.dit import (
    BLOCK_CHUNKS,
    DiTConfig,
    fold_input_kernel,
    fold_output_kernel,
)
from bodiff_jax.models.layers import layer_norm, sincos_pos_embed, timestep_embedding


class PreparedBlock(NamedTuple):
    """One DiT block's weights: kernels (in, out), biases (out,)."""

    qkv_kernel: jax.Array  # (D, 3D), q columns scaled by 1 / sqrt(Dh)
    qkv_bias: jax.Array  # (3D,)
    proj_kernel: jax.Array  # (D, D)
    proj_bias: jax.Array  # (D,)
    fc1_kernel: jax.Array  # (D, Hm)
    fc1_bias: jax.Array  # (Hm,)
    fc2_kernel: jax.Array  # (Hm, D)
    fc2_bias: jax.Array  # (D,)


class PreparedDiT(NamedTuple):
    """DiT weights re-associated for inference (a pytree; GEMM kernels in the prepared
    dtype, everything else float32)."""

    x_kernel: jax.Array  # (J * F, D) the x_t rows of the input projection, joint-major
    sparse_kernel: jax.Array  # (S, D) cond_proj folded into the condition rows
    in_bias: jax.Array  # (D,)
    time_fc1_kernel: jax.Array  # (freq, D)
    time_fc1_bias: jax.Array  # (D,)
    time_fc2_kernel: jax.Array  # (D, D)
    time_fc2_bias: jax.Array  # (D,)
    adaln_kernel: jax.Array  # (D, L * 6 * D)
    adaln_bias: jax.Array  # (L * 6 * D,)
    final_kernel: jax.Array | None  # (D, 2 * D) final adaLN, or None (official)
    final_bias: jax.Array | None  # (2 * D,)
    blocks: tuple[PreparedBlock, ...]  # depth blocks
    out_kernel: jax.Array  # (D, J * out_channels) output_proj folded with feats_out
    out_bias: jax.Array  # (J * out_channels,)


class Modulations(NamedTuple):
    """Per-timestep adaLN terms: blocks (N, L, 6, D); final (N, 2, D) or None."""

    blocks: jax.Array
    final: jax.Array | None


def prepare_inference(params, config: DiTConfig, *, dtype=jnp.float32) -> PreparedDiT:
    """Fold `params` (the `models.init_params` layout) for `denoise_prepared`.

    dtype: the GEMM operand type of the per-step network (kernels are stored in it and
    activations are cast to it before each matmul; accumulation, LayerNorm, softmax, the
    residual stream and the output stay float32). jnp.bfloat16 about halves the GEMM time on
    CPUs with AVX512-BF16 at ~3e-3 relative error per layer; float32 (default) is exact up
    to rounding. The time and condition paths stay float32 (they run once per step or
    sequence). Pure and jit-able; costs about one window's forward: do it once per weights.
    """
    d = config.width
    x_kernel, sparse_kernel = fold_input_kernel(  # (J*F, D), (S, D)
        jnp.asarray(params["cond_proj"]["kernel"]), jnp.asarray(params["input_proj"]["kernel"]),
        config.feats)

    heads = config.heads
    scale = 1.0 / math.sqrt(d // heads)
    qkv_scale = jnp.concatenate([jnp.full((d,), scale), jnp.ones((2 * d,))]).astype(jnp.float32)

    def kernel(a):
        return jnp.asarray(a, jnp.float32).astype(dtype)

    prepared_blocks = tuple(
        PreparedBlock(
            qkv_kernel=kernel(jnp.asarray(b["attn"]["qkv"]["kernel"]) * qkv_scale),
            qkv_bias=jnp.asarray(b["attn"]["qkv"]["bias"]) * qkv_scale,
            proj_kernel=kernel(b["attn"]["proj"]["kernel"]),
            proj_bias=jnp.asarray(b["attn"]["proj"]["bias"]),
            fc1_kernel=kernel(b["mlp"]["fc1"]["kernel"]),
            fc1_bias=jnp.asarray(b["mlp"]["fc1"]["bias"]),
            fc2_kernel=kernel(b["mlp"]["fc2"]["kernel"]),
            fc2_bias=jnp.asarray(b["mlp"]["fc2"]["bias"]),
        )
        for b in (params["blocks"][str(i)] for i in range(config.depth))
    )
    out_kernel, out_bias = fold_output_kernel(  # (D, J * out_c), (J * out_c,)
        *(jnp.asarray(params[layer][name]) for layer in ("output_proj", "feats_out")
          for name in ("kernel", "bias")))

    adaln = params["adaln"]
    final = params.get("final_adaln")
    return PreparedDiT(
        x_kernel=kernel(x_kernel),
        sparse_kernel=sparse_kernel,
        in_bias=jnp.asarray(params["input_proj"]["bias"]),
        time_fc1_kernel=jnp.asarray(params["time_embed"]["fc1"]["kernel"]),
        time_fc1_bias=jnp.asarray(params["time_embed"]["fc1"]["bias"]),
        time_fc2_kernel=jnp.asarray(params["time_embed"]["fc2"]["kernel"]),
        time_fc2_bias=jnp.asarray(params["time_embed"]["fc2"]["bias"]),
        adaln_kernel=jnp.asarray(adaln["kernel"]).reshape(d, -1),
        adaln_bias=jnp.asarray(adaln["bias"]).reshape(-1),
        final_kernel=None if final is None else jnp.asarray(final["kernel"]).reshape(d, -1),
        final_bias=None if final is None else jnp.asarray(final["bias"]).reshape(-1),
        blocks=prepared_blocks,
        out_kernel=kernel(out_kernel),
        out_bias=out_bias,
    )


def condition_term(prepared: PreparedDiT, config: DiTConfig, sparse: jax.Array) -> jax.Array:
    """The input projection's condition part plus its bias, per frame: (..., S) -> (..., D).

    Depends on neither x_t nor t: a sampler computes it once per sequence (T, D) and gathers
    the frames of its windows.
    """
    del config
    return sparse @ prepared.sparse_kernel + prepared.in_bias


def time_modulations(prepared: PreparedDiT, config: DiTConfig, t: jax.Array) -> Modulations:
    """Raw integer timesteps (N,) -> every block's adaLN modulations for them.

    blocks (N, depth, 6, D) in DiT's chunk order (shift_msa, scale_msa, gate_msa, shift_mlp,
    scale_mlp, gate_mlp); final (N, 2, D) (shift, scale) for final_layer="adaln", else None.
    """
    t = jnp.reshape(t, (-1,))
    freq = timestep_embedding(t, config.time_freq_dim)  # (N, 256)
    c = jax.nn.silu(freq @ prepared.time_fc1_kernel + prepared.time_fc1_bias)
    c = jax.nn.silu(c @ prepared.time_fc2_kernel + prepared.time_fc2_bias)  # silu(embedding)
    n, d = t.shape[0], config.width
    blocks = (c @ prepared.adaln_kernel + prepared.adaln_bias).reshape(
        n, config.depth, BLOCK_CHUNKS, d
    )
    final = None
    if prepared.final_kernel is not None:
        final = (c @ prepared.final_kernel + prepared.final_bias).reshape(n, 2, d)
    return Modulations(blocks=blocks, final=final)


def _mm(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """x @ kernel with x cast to the kernel's dtype, accumulated and returned in float32."""
    return jnp.dot(x.astype(kernel.dtype), kernel, preferred_element_type=jnp.float32)


def _attention(qkv: jax.Array, b: int, w: int, heads: int, dtype) -> jax.Array:
    """qkv (B * W, 3D) with q pre-scaled -> softmax(q k^T) v merged over heads (B * W, D)."""
    d = qkv.shape[-1] // 3
    dh = d // heads
    qkv = qkv.astype(dtype).reshape(b, w, 3, heads, dh).transpose(2, 0, 3, 1, 4)
    qkv = qkv.reshape(3, b * heads, w, dh)  # (3, Z = B*H, W, Dh)
    f32 = jnp.float32
    dims_qk = (((2,), (2,)), ((0,), (0,)))  # contract Dh, batch Z
    logits = jax.lax.dot_general(qkv[0], qkv[1], dims_qk, preferred_element_type=f32)
    weights = jax.nn.softmax(logits, axis=-1).astype(dtype)  # (Z, W, W)
    dims_wv = (((2,), (1,)), ((0,), (0,)))  # contract Wk, batch Z
    out = jax.lax.dot_general(weights, qkv[2], dims_wv, preferred_element_type=f32)
    return out.reshape(b, heads, w, dh).transpose(0, 2, 1, 3).reshape(b * w, d)


def _block(h, mod, blk: PreparedBlock, b: int, w: int, heads: int):
    """One DiT block on flattened tokens h (B * W, D); mod (Nm, 6, D) with Nm in (1, B)."""
    n, d = h.shape
    m = mod[:, :, None, :]  # (Nm, 6, 1, D) broadcast over a window's tokens
    h3 = h.reshape(b, w, d)

    def mod_ln(x, shift, scale):  # modulate(LN(x)) on (B, W, D) -> (B * W, D)
        return (layer_norm(x) * (1.0 + m[:, scale]) + m[:, shift]).reshape(n, d)

    dt = blk.qkv_kernel.dtype
    a = _mm(mod_ln(h3, 0, 1), blk.qkv_kernel) + blk.qkv_bias  # (B*W, 3D)
    a = _mm(_attention(a, b, w, heads, dt), blk.proj_kernel) + blk.proj_bias  # (B*W, D)
    h3 = h3 + m[:, 2] * a.reshape(b, w, d)
    u = _mm(mod_ln(h3, 3, 4), blk.fc1_kernel) + blk.fc1_bias  # (B*W, Hm)
    u = _mm(jax.nn.gelu(u, approximate=True), blk.fc2_kernel) + blk.fc2_bias  # (B*W, D)
    return (h3 + m[:, 5] * u.reshape(b, w, d)).reshape(n, d)


def denoise_prepared(
    prepared: PreparedDiT,
    config: DiTConfig,
    x_t: jax.Array,
    mods: Modulations,
    cond: jax.Array,
    *,
    scan_blocks: bool = False,
) -> jax.Array:
    """The denoiser on prepared weights: x_t (B, W, J, F), mods from `time_modulations` for
    one shared t (leading axis 1) or one t per window (B), cond (B, W, D) from
    `condition_term` -> (B, W, J, out_channels). Equals `models.denoise` up to float32
    rounding. scan_blocks: run the blocks as a lax.scan (smaller program, slower on CPU)."""
    b, w = x_t.shape[:2]
    d, n = config.width, b * w
    h = _mm(x_t.reshape(n, -1), prepared.x_kernel) + cond.reshape(n, d)  # (B*W, D)
    if config.pos_embed == "sincos":
        h = (h.reshape(b, w, d) + jnp.asarray(sincos_pos_embed(w, d))).reshape(n, d)
    mod_blocks = jnp.swapaxes(mods.blocks, 0, 1)  # (L, Nm, 6, D)
    if scan_blocks:  # stacked (L, ...) weights: inside a sampler's step loop XLA hoists this
        stacked = jax.tree.map(lambda *a: jnp.stack(a), *prepared.blocks)
        h, _ = jax.lax.scan(
            lambda hh, xs: (_block(hh, xs[0], xs[1], b, w, config.heads), None),
            h,
            (mod_blocks, stacked),
        )
    else:
        for i, blk in enumerate(prepared.blocks):
            h = _block(h, mod_blocks[i], blk, b, w, config.heads)
    if mods.final is not None:
        fm = mods.final[:, :, None, :]  # (Nm, 2, 1, D)
        h = (layer_norm(h.reshape(b, w, d)) * (1.0 + fm[:, 1]) + fm[:, 0]).reshape(n, d)
    out = _mm(h, prepared.out_kernel) + prepared.out_bias  # (B*W, J*out_c)
    return out.reshape(b, w, config.num_joints, config.out_channels)


class SamplerWeights(NamedTuple):
    """Prepared weights plus the adaLN modulations of every timestep a sampler will use."""

    prepared: PreparedDiT
    timesteps: jax.Array  # (N,) int32 original timesteps
    table: Modulations  # blocks (N, L, 6, D), final (N, 2, D) | None


def prepare_sampler(prepared: PreparedDiT, config: DiTConfig, timesteps) -> SamplerWeights:
    """Tabulate the modulations of `timesteps` (N,) (e.g. `Schedule.timestep_map`) once."""
    timesteps = jnp.asarray(timesteps, jnp.int32).reshape(-1)
    return SamplerWeights(prepared, timesteps, time_modulations(prepared, config, timesteps))


def sampler_model(
    weights: SamplerWeights, config: DiTConfig, sparse: jax.Array, *, precompute_cond: bool = True
):
    """The per-sequence pieces of a sampling run: sparse (T, S) the tracking signal ->
    (model_fn, features); the sampler gathers the features' frames per window exactly as it
    would the sparse signal and calls model_fn(x_w (B, W, J, F), t () or (B,), features_w)
    -> (B, W, J, out_channels), which looks t up in the modulation table (t must be one of
    `weights.timesteps`).

    precompute_cond: features = the condition term (T, D), computed here once per frame;
    False: features = sparse (T, S) and model_fn computes the term of its windows per call
    (0.2% more FLOPs a step, 7x less memory for very long sequences).
    """
    prepared, timesteps, table = weights

    def model_fn(x_w, t, features_w):
        t = jnp.asarray(t, jnp.int32)
        row = jnp.argmax(timesteps == t[..., None], axis=-1).reshape(-1)  # (1,) or (B,)
        final = None if table.final is None else table.final[row]
        mods = Modulations(blocks=table.blocks[row], final=final)
        cond_w = features_w if precompute_cond else condition_term(prepared, config, features_w)
        return denoise_prepared(prepared, config, x_w, mods, cond_w)

    if not precompute_cond:
        return model_fn, sparse
    return model_fn, condition_term(prepared, config, sparse)  # (T, D)


COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# Above this, FastDiTApply computes the condition term per window chunk instead of once per
# sequence (64 MiB: T ~ 43,000 frames at width 384; a one-hour sequence would need 330 MiB).
COND_TABLE_MAX_BYTES = 64 * 2**20


@dataclasses.dataclass(frozen=True)
class FastDiTApply:
    """The DiT on inference-prepared weights, the samplers' default for a DiTConfig.

    Besides being an `apply_fn(params, x_t, t, sparse)`, it can `bind` a whole sampling run:
    the weights are folded once (`prepare`), the condition term is computed once per sequence
    frame, and the adaLN modulations once per respaced timestep; each step then runs only the
    x_t-dependent part of the network on all windows. compute_dtype "bfloat16" runs the GEMMs
    with bfloat16 operands (float32 accumulation; see prepare_inference).
    """

    config: DiTConfig
    compute_dtype: str = "float32"
    shared_t = True  # takes one () timestep for the whole batch

    def __post_init__(self):
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"compute_dtype must be one of {sorted(COMPUTE_DTYPES)}, got {self.compute_dtype!r}"
            )

    def prepare(self, params, timesteps):
        """params (init_params layout) -> SamplerWeights (folded weights and the modulations
        of `timesteps` (N,)); already prepared weights pass through."""
        if isinstance(params, SamplerWeights):
            return params
        prepared = prepare_inference(params, self.config, dtype=COMPUTE_DTYPES[self.compute_dtype])
        return prepare_sampler(prepared, self.config, timesteps)

    def bind(self, params, sparse, timesteps):
        """(model_fn(x_w, t, features_w), per-frame features) for one sequence: the
        condition term (T, D) computed once, or for sequences whose term would exceed
        COND_TABLE_MAX_BYTES, the sparse signal itself (the term then per window chunk)."""
        weights = self.prepare(params, timesteps)
        small = sparse.shape[0] * self.config.width * 4 <= COND_TABLE_MAX_BYTES
        return sampler_model(weights, self.config, sparse, precompute_cond=small)

    def __call__(self, params, x_t, t, sparse):
        prepared = prepare_inference(params, self.config, dtype=COMPUTE_DTYPES[self.compute_dtype])
        mods = time_modulations(prepared, self.config, t)
        cond = condition_term(prepared, self.config, sparse)
        return denoise_prepared(prepared, self.config, x_t, mods, cond)
