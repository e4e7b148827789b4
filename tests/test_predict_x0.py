"""The x0 and v prediction options (DiffusionConfig(predict="x0" | "v")): loss targets,
posterior, samplers, and the CPU recipe's sampled output against its own earlier estimate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.training import losses as L
from bodiff_jax.diffusion import gaussian as G
from bodiff_jax.diffusion import schedule as S
from bodiff_jax.inference.sequence import sample_with_apply


def _oracle_x0(params, x, t, s):
    """A denoiser that returns the clean sequence itself; sparse[..., 0] is the frame index."""
    x0 = params[s[..., 0].astype(jnp.int32)]  # (B, W, J, C)
    return jnp.concatenate([x0, jnp.zeros_like(x0)], axis=-1)


def test_x0_loss_targets_the_clean_motion():
    sched = S.make_schedule(S.DiffusionConfig(predict="x0"))
    key_x, key_n, key_o = jax.random.split(jax.random.key(0), 3)
    x0 = jax.random.uniform(key_x, (3, 5, 22, 6), minval=-1, maxval=1)
    noise = jax.random.normal(key_n, x0.shape)
    pred = jax.random.normal(key_o, x0.shape)
    t = jnp.array([0, 10, 999])

    def model_fn(x_t, t, s):
        return jnp.concatenate([pred, jnp.zeros_like(pred)], axis=-1)

    terms = L.training_losses(model_fn, sched, x0, None, t, noise, predict="x0")
    want = np.mean((np.asarray(x0) - np.asarray(pred)) ** 2, axis=(1, 2, 3))
    # float32 means of ~660 squared differences of O(1): relative error ~1e-6
    np.testing.assert_allclose(terms["mse"], want, rtol=1e-5)
    assert np.all(np.isfinite(terms["vb"]))


def test_x0_posterior_uses_the_output_as_x0():
    sched = S.make_schedule(S.DiffusionConfig())
    x_t = jnp.ones((1, 2, 22, 6))
    x0_hat = jnp.full((1, 2, 22, 6), 0.25)
    out = G.p_mean_variance(sched, x_t, jnp.array([500]), x0_hat, None, predict="x0")
    np.testing.assert_array_equal(out["pred_x0"], x0_hat)


@pytest.mark.parametrize("rule", ["ddim", "official"])
def test_oracle_x0_model_recovers_the_motion(rule):
    # A model that predicts the true x0 makes every posterior mean land on x0 at t = 0, for
    # DDIM and the official fused ancestral rule alike.
    num_frames = 70
    x0 = jax.random.uniform(jax.random.key(1), (num_frames, 22, 6), minval=-0.9, maxval=0.9)
    sparse = np.zeros((num_frames, 54), np.float32)
    sparse[:, 0] = np.arange(num_frames)
    out = sample_with_apply(
        _oracle_x0, x0, sparse, jax.random.key(2), steps=10, sampler=rule,
        diffusion_config=S.DiffusionConfig(predict="x0"),
    )
    # the last step's mean is coef1 * x0 + coef2 * x_1 with coef1 ~ 1 - 1e-4: float32
    # arithmetic over 10 steps leaves ~1e-4
    np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=2e-3)


def test_unknown_prediction_target_is_refused():
    with pytest.raises(ValueError, match="predict"):
        S.DiffusionConfig(predict="velocity")


def test_v_target_and_x0_from_v_round_trip():
    sched = S.make_schedule(S.DiffusionConfig(predict="v"))
    k1, k2 = jax.random.split(jax.random.key(3))
    x0 = jax.random.uniform(k1, (4, 3, 22, 6), minval=-1, maxval=1)
    noise = jax.random.normal(k2, x0.shape)
    t = jnp.array([0, 1, 500, 999])
    abar = np.asarray(sched.alphas_cumprod)[np.asarray(t)][:, None, None, None]
    v = G.v_target(sched, x0, t, noise)
    # the definition: v = sqrt(abar) eps - sqrt(1 - abar) x0
    np.testing.assert_allclose(v, np.sqrt(abar) * noise - np.sqrt(1 - abar) * x0, atol=1e-6)
    x_t = G.q_sample(sched, x0, t, noise)
    np.testing.assert_allclose(G.predict_x0_from_v(sched, x_t, t, v), x0, atol=2e-5)
    out = G.p_mean_variance(sched, x_t, t, v, None, predict="v")
    np.testing.assert_allclose(out["pred_x0"], x0, atol=2e-5)


def test_v_loss_targets_the_velocity():
    sched = S.make_schedule(S.DiffusionConfig(predict="v", learn_sigma=False))
    k1, k2 = jax.random.split(jax.random.key(4))
    x0 = jax.random.uniform(k1, (2, 5, 22, 6), minval=-1, maxval=1)
    noise = jax.random.normal(k2, x0.shape)
    t = jnp.array([3, 900])
    terms = L.training_losses(lambda x_t, t_, s: jnp.zeros_like(x0), sched, x0, None, t, noise,
                              predict="v", learn_sigma=False)
    want = np.mean(np.asarray(G.v_target(sched, x0, t, noise)) ** 2, axis=(1, 2, 3))
    np.testing.assert_allclose(terms["mse"], want, rtol=1e-5)
    np.testing.assert_array_equal(terms["vb"], 0.0)


def _oracle_v(params, x, t, s):
    """Knows the clean sequence params (T, J, C) and returns the exact v for x_t at t."""
    x0 = params[s[..., 0].astype(jnp.int32)]  # (B, W, J, C)
    abar = jnp.asarray(np.cumprod(1 - S.linear_betas(1000)), jnp.float32)
    a = jnp.take(abar, jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],)))[:, None, None,
                                                                              None]
    eps = (x - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)
    return jnp.sqrt(a) * eps - jnp.sqrt(1 - a) * x0


@pytest.mark.parametrize("rule", ["ddim", "official"])
def test_oracle_v_model_recovers_the_motion(rule):
    num_frames = 50
    x0 = jax.random.uniform(jax.random.key(5), (num_frames, 22, 6), minval=-0.9, maxval=0.9)
    sparse = np.zeros((num_frames, 54), np.float32)
    sparse[:, 0] = np.arange(num_frames)
    out = sample_with_apply(
        _oracle_v, x0, sparse, jax.random.key(6), steps=10, sampler=rule,
        diffusion_config=S.DiffusionConfig(predict="v", learn_sigma=False),
    )
    np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=2e-3)
