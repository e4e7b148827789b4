"""Whole-sequence sampling and streaming through the public API, with fake denoisers
(and one smoke test of the tiny DiT)."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.inference import sequence as inference
from bodiff_jax.inference import streamer as streaming
from bodiff_jax import models
from bodiff_jax.diffusion import schedule as S

J, C = 22, 6
ABAR = np.cumprod(1 - S.linear_betas(1000)).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class FakeConfig:
    """Just the fields inference reads from a model config."""

    window: int = 41
    num_joints: int = J
    feats: int = C
    cond_dim: int = 54


def fake_apply(params, x, t, s):
    """Stand-in denoiser; frames interact through the window mean."""
    t = jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],)).astype(x.dtype)[:, None, None, None]
    ctx = x.mean(axis=1, keepdims=True)
    eps = jnp.tanh(params["a"] * x + 0.3 * ctx + 0.1 * s[..., None, :C] + 1e-3 * t)
    v = jnp.tanh(0.4 * x - 0.2 * ctx)
    return jnp.concatenate([eps, v], axis=-1)


def true_noise_apply(params, x, t, s):
    """Knows the clean sequence params["x0"] (T, J, C); sparse[..., 0] is the frame index.
    eps uses abar of the ORIGINAL schedule at the t it receives."""
    t = jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],))
    x0 = params["x0"][s[..., 0].astype(jnp.int32)]
    a = jnp.asarray(ABAR)[t][:, None, None, None]
    eps = (x - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)
    return jnp.concatenate([eps, jnp.zeros_like(eps)], axis=-1)


def index_sparse(num_frames):
    sparse = np.zeros((num_frames, 54), np.float32)
    sparse[:, 0] = np.arange(num_frames)
    return sparse


def clean(num_frames, seed=0):
    return np.random.default_rng(seed).uniform(-0.9, 0.9, (num_frames, J, C)).astype(np.float32)


FAKE = {"a": jnp.float32(0.7)}


@pytest.mark.parametrize("num_frames", [41, 60, 61, 100, 30])
def test_every_frame_is_sampled(num_frames):
    x0 = clean(num_frames)
    out = inference.sample_with_apply(
        true_noise_apply,
        {"x0": jnp.asarray(x0)},
        index_sparse(num_frames),
        jax.random.key(0),
        steps=10,
        sampler="ddim",
    )
    assert out.shape == (num_frames, J, C)
    # The exact-noise denoiser returns each frame's own x0 (float32 rounding amplified by
    # 1 / sqrt(abar) at the first step, see test_sampler): a missed frame would be far off.
    np.testing.assert_allclose(np.asarray(out), x0, rtol=0, atol=2e-5)


def test_deterministic_per_key_and_init_noise_fixes_the_start():
    sparse = np.random.default_rng(1).standard_normal((100, 54)).astype(np.float32)
    run = lambda key, steps=100, **kw: np.asarray(
        inference.sample_with_apply(
            fake_apply, FAKE, sparse, jax.random.key(key), steps=steps, **kw
        )
    )
    a, b, c = run(0), run(0), run(1)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-2  # other key: other start and step noise (99 steps, 50 noisy)
    noise = np.random.default_rng(2).standard_normal((100, J, C)).astype(np.float32)
    d = run(0, steps=50, init_noise=noise)
    e = run(1, steps=50, init_noise=noise)  # 49 official steps add no noise: key unused
    np.testing.assert_array_equal(d, e)


def test_one_chunk_equals_several():
    sparse = np.random.default_rng(3).standard_normal((100, 54)).astype(np.float32)
    kw = {"steps": 100, "sampler": "official"}
    one = inference.sample_with_apply(fake_apply, FAKE, sparse, jax.random.key(0), **kw)
    many = inference.sample_with_apply(
        fake_apply, FAKE, sparse, jax.random.key(0), window_chunk=1, **kw
    )
    # The same per-frame sums in another order: float32 rounding over 99 steps.
    chex.assert_trees_all_close(one, many, rtol=0, atol=1e-5)


def _count_traces(monkeypatch, name: str, body, static, n: int, module=inference) -> None:
    """Replace module.<name> by the same jit of `body`, failing on its (n+1)-th trace."""
    chex.clear_trace_counter()
    monkeypatch.setattr(module, name,
                        jax.jit(chex.assert_max_traces(body, n=n), static_argnames=static))


def test_lengths_in_one_bucket_compile_once(monkeypatch):
    _count_traces(monkeypatch, "_sample_core", inference._sample_body, inference.SAMPLE_STATIC, 1)

    def run(num_frames):
        sparse = (
            np.random.default_rng(num_frames).standard_normal((num_frames, 54)).astype(np.float32)
        )
        return inference.sample_with_apply(fake_apply, FAKE, sparse, jax.random.key(0), steps=7)

    # 360 frames -> 17 windows, 381 -> 18: both pad to the 18-window bucket.
    for num_frames in (360, 381, 370):
        out = run(num_frames)
        assert out.shape == (num_frames, J, C) and np.all(np.isfinite(np.asarray(out)))
    with pytest.raises(AssertionError, match="traced > 1 times"):
        run(500)  # 24 windows: another bucket, a second trace


def test_end_fusion_runs_through_the_api():
    # (The step rules and both fusions are checked against NumPy in test_sampler.py.)
    sparse = np.random.default_rng(4).standard_normal((61, 54)).astype(np.float32)
    out = inference.sample_with_apply(
        fake_apply, FAKE, sparse, jax.random.key(0), steps=5, fusion="end"
    )
    assert out.shape == (61, J, C) and np.all(np.isfinite(np.asarray(out)))


@pytest.mark.parametrize("warm", [False, True])
def test_streamer_returns_each_frames_pose(warm, monkeypatch):
    # one compile for the cold push, one more for the warm pushes
    _count_traces(monkeypatch, "_stream_core", streaming._stream_body, streaming.STREAM_STATIC,
                  2 if warm else 1, module=streaming)
    x0 = clean(45, seed=6)
    streamer = streaming.Streamer(
        {"x0": jnp.asarray(x0)},
        FakeConfig(),
        steps=10,
        sampler="ddim",
        warm_start=warm,
        key=jax.random.key(0),
        apply_fn=true_noise_apply,
    )
    sparse = index_sparse(45)
    poses = np.stack([np.asarray(streamer.push(frame)) for frame in sparse])
    # Each push returns the last frame of its window = the pushed frame's pose (exact-noise
    # denoiser; float32 rounding as in test_every_frame_is_sampled).
    np.testing.assert_allclose(poses, x0, rtol=0, atol=2e-5)
    with pytest.raises(ValueError, match="shape"):
        streamer.push(np.zeros(53))


@pytest.mark.parametrize("mode", sorted(streaming.STREAMER_MODES))
def test_streamer_presets_run_the_documented_number_of_network_calls(mode):
    x0 = clean(45, seed=7)
    streamer = streaming.Streamer.for_mode(
        {"x0": jnp.asarray(x0)}, FakeConfig(), mode, key=jax.random.key(0),
        sampler="ddim", apply_fn=true_noise_apply,
    )  # fmt: skip
    preset = streaming.STREAMER_MODES[mode]
    assert streamer._sched.timestep_map.shape == (preset["steps"],)
    if preset["warm_start"]:  # "fast": one network call a push after the first
        assert streamer._warm_opts.num_reverse == 1
    else:  # "paper": every push runs the whole 50-step chain
        assert streamer._warm_opts is None and streamer._opts.num_reverse == 50
    poses = np.stack([np.asarray(streamer.push(frame)) for frame in index_sparse(45)])
    # The exact-noise denoiser recovers the clean poses. Cold chains: float32 rounding (2e-5).
    # The fast presets restart at t = 0 (1 - abar = 1e-4) from a window whose new last frame
    # is the previous one's (up to 1.8 away): its eps is ~1.8 / sqrt(1e-4) = 180, and
    # sqrt(1 - abar) rounded in float32 (relative error ~6e-4 at abar = 0.9999) multiplies
    # that back into x0 with an error up to ~1e-3; 2e-3 is far below a wrong frame's O(1).
    tol = 2e-3 if preset["warm_start"] else 2e-5
    np.testing.assert_allclose(poses, x0, rtol=0, atol=tol)


def test_streamer_for_an_unknown_mode_names_the_modes():
    with pytest.raises(ValueError, match="fast-bf16"):
        streaming.Streamer.for_mode(FAKE, FakeConfig(), "turbo", key=jax.random.key(0))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"\(T >= 1, 54\)"):
        inference.sample_sequence({}, FakeConfig(), np.zeros((10, 53)), jax.random.key(0))
    bad = np.zeros((50, 54), np.float32)
    bad[7, 3] = np.nan
    with pytest.raises(ValueError, match="frame 7"):
        inference.sample_with_apply(fake_apply, FAKE, bad, jax.random.key(0))
    with pytest.raises(ValueError, match="init_noise"):
        inference.sample_with_apply(
            fake_apply, FAKE, bad[:5] * 0, jax.random.key(0), init_noise=np.zeros((4, J, C))
        )
    with pytest.raises(ValueError, match="fusion"):
        inference.sample_with_apply(
            fake_apply, FAKE, bad[:5] * 0, jax.random.key(0), fusion="later"
        )


def test_tiny_dit_smoke():
    config = dataclasses.replace(models.DiTConfig.tiny(), width=32, depth=1, heads=2)
    # Random parameters of the right shapes: eval_shape is instant, eager init is slow here.
    shapes = jax.eval_shape(lambda k: models.init_params(k, config), jax.random.key(0))
    leaves, treedef = jax.tree.flatten(shapes)
    rng = np.random.default_rng(0)
    params = jax.tree.unflatten(
        treedef, [jnp.asarray(0.05 * rng.standard_normal(x.shape), x.dtype) for x in leaves]
    )
    sparse = np.random.default_rng(1).standard_normal((50, config.cond_dim)).astype(np.float32)
    out = inference.sample_sequence(params, config, sparse, jax.random.key(0), steps=4)
    assert out.shape == (50, config.num_joints, config.feats)
    assert np.all(np.isfinite(np.asarray(out))) and np.all(np.abs(np.asarray(out)) <= 1.0 + 1e-6)
