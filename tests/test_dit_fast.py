"""The inference-optimized DiT (models/dit_fast.py) equals the reference `models.denoise`, and
the samplers on it equal the samplers on the reference path."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.inference import sequence as inference
from bodiff_jax.inference.streamer import Streamer
from bodiff_jax.models import DiTConfig, denoise, dit_fast, init_params

SMALL = dataclasses.replace(DiTConfig.tiny(), width=32, depth=2, heads=2)
ONE_BLOCK = dataclasses.replace(SMALL, depth=1)  # cheaper compiles where one block suffices
VARIANTS = {
    "official-layout": SMALL,
    # The paper's options (sin-cos positions, final adaLN, MLP x4) and no learned sigma.
    "paper-options": dataclasses.replace(
        ONE_BLOCK, pos_embed="sincos", final_layer="adaln", mlp_ratio=4.0, learn_sigma=False
    ),
}

_ref = jax.jit(denoise, static_argnums=1)


def _denoise_fast(params, config, x_t, t, sparse, *, dtype=jnp.float32, scan_blocks=False):
    """`models.denoise` on the optimized path, its pieces composed as the samplers do."""
    prepared = dit_fast.prepare_inference(params, config, dtype=dtype)
    mods = dit_fast.time_modulations(prepared, config, jnp.asarray(t))
    cond = dit_fast.condition_term(prepared, config, jnp.asarray(sparse))
    return dit_fast.denoise_prepared(prepared, config, jnp.asarray(x_t), mods, cond,
                                     scan_blocks=scan_blocks)


_fast = jax.jit(_denoise_fast, static_argnums=1, static_argnames=("dtype", "scan_blocks"))


def _random_params(config, seed=0):
    """Random parameters of the right shapes (eval_shape is instant; the adaLN-zero init
    of the variants would make many folds trivially zero, so draw everything)."""
    shapes = jax.eval_shape(lambda k: init_params(k, config), jax.random.key(0))
    leaves, treedef = jax.tree.flatten(shapes)
    rng = np.random.default_rng(seed)
    scaled = [
        jnp.asarray(
            rng.uniform(-1, 1, s.shape) / np.sqrt(s.shape[0] if s.ndim > 1 else 16), s.dtype
        )
        for s in leaves
    ]
    return jax.tree.unflatten(treedef, scaled)


def _inputs(b, w=41, seed=1):
    rng = np.random.default_rng(seed)
    x_t = jnp.asarray(rng.standard_normal((b, w, 22, 6)), jnp.float32)
    sparse = jnp.asarray(rng.standard_normal((b, w, 54)), jnp.float32)
    t = jnp.asarray(rng.integers(0, 1000, size=(b,)), jnp.int32)
    return x_t, t, sparse


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_fast_forward_equals_reference(name):
    config = VARIANTS[name]
    params = _random_params(config)
    x_t, t, sparse = _inputs(3)
    ref = np.asarray(_ref(params, config, x_t, t, sparse))
    scale = np.abs(ref).max()
    assert scale > 0.1  # a non-trivial output
    # Per-window t, shared t, and blocks as a scan: the same real-arithmetic function,
    # re-associated (folded input / output matrices, 1/sqrt(Dh) in q). float32 rounding:
    # measured <= 7e-7 at outputs of size ~1 (official size: 4e-7); 1e-5 is 15x that,
    # while any wrong fold (a transposed or mis-flattened matrix) moves outputs by > 1e-2.
    for scan in (False, True) if name == "official-layout" else (False,):
        out = _fast(params, config, x_t, t, sparse, scan_blocks=scan)
        np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-5 * max(1, scale))
    shared = _fast(params, config, x_t, t[0], sparse)
    ref_shared = _ref(params, config, x_t, t[0], sparse)
    np.testing.assert_allclose(np.asarray(shared), np.asarray(ref_shared), rtol=0, atol=1e-5)


def test_bfloat16_forward_is_close():
    params = _random_params(SMALL)
    x_t, t, sparse = _inputs(2)
    ref = np.asarray(_ref(params, SMALL, x_t, t, sparse))
    out = np.asarray(_fast(params, SMALL, x_t, t, sparse, dtype=jnp.bfloat16))
    assert out.dtype == np.float32
    # bfloat16 operands (8-bit mantissa, 2^-9 = 2e-3 relative rounding) through 2 blocks,
    # float32 accumulation: measured RMS error 0.3% of the output RMS; 2% bounds it.
    rms = np.sqrt(np.mean(ref**2))
    assert np.sqrt(np.mean((out - ref) ** 2)) < 0.02 * rms
    assert np.abs(out - ref).max() > 1e-6  # it really ran in bfloat16


def test_sampler_model_table_lookup_equals_direct_modulations():
    params = _random_params(ONE_BLOCK)
    timesteps = jnp.asarray([0, 20, 40, 980], jnp.int32)
    x_t, _, sparse = _inputs(2)

    @jax.jit
    def run(params, t):
        prepared = dit_fast.prepare_inference(params, ONE_BLOCK)
        weights = dit_fast.prepare_sampler(prepared, ONE_BLOCK, timesteps)
        outs = []
        for precompute in (True, False):  # condition term per sequence or per call
            model_fn, feats = dit_fast.sampler_model(
                weights, ONE_BLOCK, sparse.reshape(-1, 54), precompute_cond=precompute
            )
            assert feats.shape == (2 * 41, ONE_BLOCK.width if precompute else 54)
            outs.append(model_fn(x_t, t, feats.reshape(2, 41, -1)))
        return outs

    for t in (jnp.int32(40), jnp.asarray([980, 0], jnp.int32)):
        want = np.asarray(_ref(params, ONE_BLOCK, x_t, t, sparse))
        for got in run(params, t):
            # As in test_fast_forward_equals_reference (outputs of size ~1).
            np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-5)


def test_sample_sequence_fast_equals_reference_path():
    params = _random_params(ONE_BLOCK, seed=3)
    sparse = np.random.default_rng(4).standard_normal((70, 54)).astype(np.float32)
    kw = {"steps": 5, "stride": 20}
    fast = inference.sample_sequence(params, ONE_BLOCK, sparse, jax.random.key(0), **kw)
    ref = inference.sample_sequence(params, ONE_BLOCK, sparse, jax.random.key(0), fast=False, **kw)
    assert fast.shape == (70, 22, 6)
    # The same sampler on two float32 evaluations of one network (1e-6 apart, above),
    # through 4 steps of x_{t-1} = c1 clip(x0) + c2 x_t (|c| <= 1 / sqrt(abar) ~ 6 at the
    # first step): 1e-4 leaves room; a wrong step or window fusion is off by > 1e-2.
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="compute_dtype"):
        inference.sample_sequence(params, ONE_BLOCK, sparse, jax.random.key(0), compute_dtype="fp8")
    with pytest.raises(ValueError, match="fast DiT path"):
        inference.sample_sequence(
            params, ONE_BLOCK, sparse, jax.random.key(0), fast=False, compute_dtype="bfloat16"
        )


def test_streamer_fast_equals_reference_path():
    params = _random_params(ONE_BLOCK, seed=5)
    sparse = np.random.default_rng(6).standard_normal((2, 54)).astype(np.float32)

    def run(fast):
        st = Streamer(params, ONE_BLOCK, steps=4, key=jax.random.key(0), fast=fast)
        return np.stack([np.asarray(st.push(f)) for f in sparse])

    # (Warm-start pushes bind the network the same way, through another step count.)
    # Tolerance as for sample_sequence.
    np.testing.assert_allclose(run(True), run(False), rtol=0, atol=1e-4)
