"""The diffusion maths and the training loss against independent NumPy formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bodiff_jax.training import losses as L
from bodiff_jax.diffusion import gaussian as G
from bodiff_jax.diffusion import schedule as S

SHAPE = (4, 5, 3, 6)  # (B, W, J, C): small stand-in for (B, 41, 22, 6)


def fake_model_np(x_t, t, sparse):
    """A deterministic stand-in network: eps and v depend on x_t, t and the condition."""
    eps = np.tanh(0.8 * x_t + 1e-3 * t[:, None, None, None] + 0.1 * sparse[..., None, :6])
    v = np.tanh(0.5 * x_t - 0.3 + 1e-4 * t[:, None, None, None])
    return np.concatenate([eps, v], axis=-1)


def fake_model_jax(x_t, t, sparse):
    eps = jnp.tanh(0.8 * x_t + 1e-3 * t[:, None, None, None] + 0.1 * sparse[..., None, :6])
    v = jnp.tanh(0.5 * x_t - 0.3 + 1e-4 * t[:, None, None, None])
    return jnp.concatenate([eps, v], axis=-1)


def reference_losses(betas, x0, sparse, t, noise):
    """improved-diffusion's hybrid loss written out in float64 NumPy from docs/REFERENCE.md section 7."""
    abar = np.cumprod(1 - betas)
    abar_prev = np.append(1.0, abar[:-1])
    post_var = betas * (1 - abar_prev) / (1 - abar)
    post_logvar = np.log(np.append(post_var[1], post_var[1:]))
    b = (slice(None),) + (None,) * 3
    a, ap, be = abar[t][b], abar_prev[t][b], betas[t][b]
    x_t = np.sqrt(a) * x0 + np.sqrt(1 - a) * noise
    out = fake_model_np(x_t, t, sparse)
    eps, v = out[..., :6], out[..., 6:]
    mse = ((noise - eps) ** 2).mean(axis=(1, 2, 3))

    def post_mean(x_start):
        return be * np.sqrt(ap) / (1 - a) * x_start + (1 - ap) * np.sqrt(1 - be) / (1 - a) * x_t

    true_mean, true_logvar = post_mean(x0), post_logvar[t][b]
    x0_hat = (x_t - np.sqrt(1 - a) * eps) / np.sqrt(a)
    frac = (v + 1) / 2
    logvar = frac * np.log(be) + (1 - frac) * post_logvar[t][b]
    mean = post_mean(x0_hat)
    kl = 0.5 * (
        -1
        + logvar
        - true_logvar
        + np.exp(true_logvar - logvar)
        + (true_mean - mean) ** 2 * np.exp(-logvar)
    )

    def cdf(z):
        return 0.5 * (1 + np.tanh(np.sqrt(2 / np.pi) * (z + 0.044715 * z**3)))

    std = np.exp(0.5 * logvar)
    hi, lo = cdf((x0 - mean + 1 / 255) / std), cdf((x0 - mean - 1 / 255) / std)
    logp = np.where(
        x0 < -0.999,
        np.log(np.maximum(hi, 1e-12)),
        np.where(x0 > 0.999, np.log(np.maximum(1 - lo, 1e-12)), np.log(np.maximum(hi - lo, 1e-12))),
    )
    bits = np.where(t == 0, -logp.mean(axis=(1, 2, 3)), kl.mean(axis=(1, 2, 3))) / np.log(2)
    return {"mse": mse, "vb": bits, "loss": mse + bits}


def _inputs(seed, t):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-1, 1, SHAPE)
    x0[0, 0, 0, :2] = [-1.0, 1.0]  # exercise both edge bins of the discretized likelihood
    noise = rng.standard_normal(SHAPE)
    sparse = rng.standard_normal(SHAPE[:2] + (54,))
    return x0, sparse, np.asarray(t), noise


def test_training_losses_match_numpy_including_t0():
    x0, sparse, t, noise = _inputs(0, [0, 1, 500, 999])
    ref = reference_losses(S.linear_betas(1000), x0, sparse, t, noise)
    with jax.enable_x64(True):
        sched = S.make_schedule(S.DiffusionConfig(), dtype=jnp.float64)
        got = L.training_losses(fake_model_jax, sched, x0, sparse, t, noise)
        got = {k: np.asarray(v) for k, v in got.items()}
    for name in ("mse", "vb", "loss"):
        # Both float64 from the same formulas in a different order: rounding only.
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-9, atol=1e-12, err_msg=name)
    assert got["vb"][0] > 0  # the t = 0 NLL branch is a positive number of bits


def test_loss_weights_and_float32_path():
    x0, sparse, t, noise = _inputs(1, [0, 3, 250, 998])
    ref = reference_losses(S.linear_betas(1000), x0, sparse, t, noise)
    sched = S.make_schedule(S.DiffusionConfig())
    f32 = [jnp.asarray(a, jnp.float32) for a in (x0, sparse)]
    got = L.training_losses(
        fake_model_jax,
        sched,
        f32[0],
        f32[1],
        jnp.asarray(t),
        jnp.asarray(noise, jnp.float32),
        mse_weight=2.0,
        vb_weight=0.5,
    )
    # float32 end to end: the KL at large t divides by 1 - abar ~ 1 and the NLL takes logs
    # of CDF differences of ~1e-2, so relative errors reach ~1e-4.
    np.testing.assert_allclose(got["mse"], ref["mse"], rtol=1e-5)
    np.testing.assert_allclose(got["vb"], ref["vb"], rtol=2e-4)
    np.testing.assert_allclose(got["loss"], 2 * ref["mse"] + 0.5 * ref["vb"], rtol=2e-4)


def test_vb_trains_only_v_and_mse_only_eps():
    x0, sparse, t, noise = _inputs(2, [0, 10, 400, 900])
    sched = S.make_schedule(S.DiffusionConfig())
    out0 = jnp.asarray(fake_model_np(x0, t, sparse), jnp.float32)

    def terms(delta):
        model = lambda x_t, tt, s: out0 + delta
        return L.training_losses(
            model, sched, jnp.asarray(x0, jnp.float32), sparse, t, jnp.asarray(noise, jnp.float32)
        )

    g_vb = jax.grad(lambda d: terms(d)["vb"].sum())(jnp.zeros_like(out0))
    g_mse = jax.grad(lambda d: terms(d)["mse"].sum())(jnp.zeros_like(out0))
    assert np.all(np.asarray(g_vb[..., :6]) == 0)  # stop_gradient on eps_hat: exactly zero
    assert np.any(np.asarray(g_vb[..., 6:]) != 0)
    assert np.all(np.asarray(g_mse[..., 6:]) == 0)


def test_model_sees_original_timestep_through_the_map():
    sched = S.respace(S.DiffusionConfig(), "ddim50")
    seen = []

    def model(x_t, t, sparse):
        seen.append(np.asarray(t))
        return jnp.zeros(x_t.shape[:-1] + (12,), x_t.dtype)

    x0, sparse, _, noise = _inputs(3, [0, 0, 0, 0])
    L.training_losses(
        model,
        sched,
        x0.astype(np.float32),
        sparse,
        jnp.asarray([0, 1, 2, 49]),
        noise.astype(np.float32),
    )
    np.testing.assert_array_equal(seen[0], [0, 20, 40, 980])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), t=st.integers(0, 999))
def test_lemma1_x0_error_is_scaled_eps_error(seed, t):
    # Paper's Lemma 1: ||x0_hat - x0||^2 = (1 - abar_t) / abar_t ||eps_hat - eps||^2.
    rng = np.random.default_rng(seed)
    x0, eps, eps_hat = (rng.standard_normal((1, 41, 22, 6)) for _ in range(3))
    with jax.enable_x64(True):
        sched = S.make_schedule(S.DiffusionConfig(), dtype=jnp.float64)
        tt = jnp.asarray([t])
        x_t = G.q_sample(sched, x0, tt, eps)
        x0_hat = np.asarray(G.predict_x0_from_eps(sched, x_t, tt, eps_hat))
        abar = float(sched.alphas_cumprod[t])
    lhs = np.sum((x0_hat - x0) ** 2)
    rhs = (1 - abar) / abar * np.sum((eps_hat - eps) ** 2)
    # float64; at t = 999 the factor is ~2e4 and x_t / sqrt(abar) amplifies rounding of x_t.
    np.testing.assert_allclose(lhs, rhs, rtol=1e-8)


def test_normal_kl_and_nll_basic_values():
    # KL of identical Gaussians is 0; KL(N(0,1) || N(1,1)) = 1/2 (exact).
    assert float(G.normal_kl(0.0, 0.0, 0.0, 0.0)) == 0.0
    assert float(G.normal_kl(0.0, 0.0, 1.0, 0.0)) == 0.5
    # A narrow Gaussian centred on an interior x puts almost all mass in its bin.
    logp = G.discretized_gaussian_log_likelihood(
        jnp.asarray(0.2), jnp.asarray(0.2), jnp.asarray(math.log(1e-4))
    )
    assert abs(float(logp)) < 1e-6  # tail mass beyond 40 sigma: far below float32 epsilon


def test_diffusion_loss_with_tiny_dit():
    import dataclasses

    from bodiff_jax import models

    config = dataclasses.replace(
        models.DiTConfig.tiny(), width=32, depth=1, heads=2
    )  # compile time
    # Random parameters of the right shapes: eval_shape is instant, eager init is slow here.
    shapes = jax.eval_shape(lambda k: models.init_params(k, config), jax.random.key(0))
    rng = np.random.default_rng(0)
    params = jax.tree.map(
        lambda x: jnp.asarray(0.05 * rng.standard_normal(x.shape), x.dtype), shapes
    )
    batch = {
        "x0": jnp.zeros((2, config.window, config.num_joints, config.feats)),
        "sparse": jnp.zeros((2, config.window, config.cond_dim)),
    }
    loss_fn = jax.jit(L.diffusion_loss, static_argnums=(1, 2))
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        params, config, S.DiffusionConfig(), jax.random.key(1), batch
    )
    assert np.isfinite(float(loss)) and set(metrics) == {"loss", "mse", "vb", "vel"}
    assert np.isclose(
        float(loss), float(metrics["mse"] + metrics["vb"]), rtol=1e-6
    )  # weights 1, float32
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_velocity_term_is_the_mse_of_frame_differences():
    """x0 prediction with velocity_weight: loss = mse + w * mean((dx0_hat - dx0)^2) over the
    window's frame differences, by hand in NumPy; 0 for eps prediction (not defined there)."""
    from bodiff_jax.diffusion.schedule import DiffusionConfig, make_schedule
    from bodiff_jax.training.losses import training_losses

    rng = np.random.default_rng(3)
    b, w, j, c = 2, 5, 3, 6
    x0 = rng.normal(size=(b, w, j, c)).astype(np.float32)
    pred = rng.normal(size=(b, w, j, c)).astype(np.float32)
    sched = make_schedule(DiffusionConfig(predict="x0", learn_sigma=False))
    t = np.array([3, 700])
    noise = rng.normal(size=x0.shape).astype(np.float32)

    def model_fn(x_t, t_orig, s):
        return jnp.asarray(pred)  # a "network" whose x0 estimate is fixed

    terms = training_losses(model_fn, sched, jnp.asarray(x0), None, jnp.asarray(t),
                            jnp.asarray(noise), learn_sigma=False, predict="x0",
                            velocity_weight=2.0)
    mse = ((pred - x0) ** 2).reshape(b, -1).mean(1)
    vel = ((np.diff(pred, axis=1) - np.diff(x0, axis=1)) ** 2).reshape(b, -1).mean(1)
    # float32 means of a few hundred terms: 1e-5 relative
    np.testing.assert_allclose(np.asarray(terms["vel"]), vel, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(terms["loss"]), mse + 2.0 * vel, rtol=1e-5)
    eps_terms = training_losses(model_fn, sched, jnp.asarray(x0), None, jnp.asarray(t),
                                jnp.asarray(noise), learn_sigma=False, predict="eps",
                                velocity_weight=2.0)
    assert np.all(np.asarray(eps_terms["vel"]) == 0)
