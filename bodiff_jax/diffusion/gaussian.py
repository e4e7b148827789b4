"""Gaussian diffusion maths, pure functions of a Schedule: the forward process q, its
posterior, the network's p(x_{t-1} | x_t) and the variational-bound terms. The training loss
(bodiff_jax.training.losses) and the samplers (diffusion/sampler.py) are built from these; nothing
here knows a network.

Arrays: x0, x_t, eps (B, ..., C) with the batch first (for the DiT: (B, W, 22, 6)); t (B,)
int indices into the schedule. The network output has 2C channels when the variance is
learned: [..., :C] = eps_hat, [..., C:] = v, the learned-range interpolation in [-1, 1].

The loss these terms make (improved-diffusion's "hybrid" objective as the official code
trains it; see docs/REFERENCE.md section 7):
    mse = mean over non-batch dims of (eps - eps_hat)^2
    vb  = KL(q(x_{t-1} | x_t, x0) || p(x_{t-1} | x_t)) in bits per dimension, where p uses
          stop_gradient(eps_hat) (so vb trains only v); at t = 0 the discretized Gaussian
          negative log-likelihood of x0 instead. vb is multiplied by num_timesteps / 1000
          (improved-diffusion's convention; 1 at T = 1000).
    loss = mse_weight * mse + vb_weight * vb
With T = 1000 and both weights 1 this is improved-DDPM's L_simple + lambda L_vlb with
lambda = 0.001: L_vlb sums T terms, one term per uniformly drawn t is T times smaller.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from bodiff_jax.diffusion.schedule import Schedule

LOG2 = math.log(2.0)


def at_t(table: jax.Array, t: jax.Array, ndim: int) -> jax.Array:
    """table[t] reshaped to broadcast against a (B, ...) array of rank `ndim`; t (B,) or ()."""
    vals = jnp.take(table, t)
    return vals.reshape(vals.shape + (1,) * (ndim - vals.ndim))


def mean_flat(x: jax.Array) -> jax.Array:
    """(B, ...) -> (B,) mean over all non-batch dims."""
    return jnp.mean(x, axis=tuple(range(1, x.ndim)))


def q_sample(sched: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; x0, noise (B, ...), t (B,)."""
    return (
        at_t(sched.sqrt_alphas_cumprod, t, x0.ndim) * x0
        + at_t(sched.sqrt_one_minus_alphas_cumprod, t, x0.ndim) * noise
    )


def q_posterior_mean_variance(sched: Schedule, x0: jax.Array, x_t: jax.Array, t: jax.Array):
    """Mean, variance and clipped log variance of q(x_{t-1} | x_t, x0), each (B, ...)."""
    n = x_t.ndim
    mean = at_t(sched.posterior_mean_coef1, t, n) * x0 + at_t(sched.posterior_mean_coef2, t, n) * x_t
    var = jnp.broadcast_to(at_t(sched.posterior_variance, t, n), x_t.shape)
    log_var = jnp.broadcast_to(at_t(sched.posterior_log_variance_clipped, t, n), x_t.shape)
    return mean, var, log_var


def predict_x0_from_eps(sched: Schedule, x_t: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
    """x0_hat = x_t / sqrt(abar_t) - sqrt(1 / abar_t - 1) eps."""
    n = x_t.ndim
    return (
        at_t(sched.sqrt_recip_alphas_cumprod, t, n) * x_t
        - at_t(sched.sqrt_recipm1_alphas_cumprod, t, n) * eps
    )


def predict_eps_from_x0(sched: Schedule, x_t: jax.Array, t: jax.Array, x0: jax.Array) -> jax.Array:
    """eps = (x_t / sqrt(abar_t) - x0) / sqrt(1 / abar_t - 1)."""
    n = x_t.ndim
    return (at_t(sched.sqrt_recip_alphas_cumprod, t, n) * x_t - x0) / at_t(
        sched.sqrt_recipm1_alphas_cumprod, t, n
    )


def predict_x0_from_v(sched: Schedule, x_t: jax.Array, t: jax.Array, v: jax.Array) -> jax.Array:
    """x0_hat = sqrt(abar_t) x_t - sqrt(1 - abar_t) v, for v = sqrt(abar_t) eps - sqrt(1 - abar_t) x0
    (the "velocity" target of progressive distillation)."""
    n = x_t.ndim
    return (
        at_t(sched.sqrt_alphas_cumprod, t, n) * x_t
        - at_t(sched.sqrt_one_minus_alphas_cumprod, t, n) * v
    )


def v_target(sched: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """v = sqrt(abar_t) noise - sqrt(1 - abar_t) x0 (the target of predict="v")."""
    n = x0.ndim
    return (
        at_t(sched.sqrt_alphas_cumprod, t, n) * noise
        - at_t(sched.sqrt_one_minus_alphas_cumprod, t, n) * x0
    )


def pred_to_x0(sched: Schedule, x_t: jax.Array, t: jax.Array, pred: jax.Array,
               predict: str) -> jax.Array:
    """The x0 estimate of channels 0..C-1 of the network under each prediction target."""
    if predict == "x0":
        return pred
    if predict == "v":
        return predict_x0_from_v(sched, x_t, t, pred)
    return predict_x0_from_eps(sched, x_t, t, pred)


def model_log_variance(sched: Schedule, t: jax.Array, v: jax.Array | None, shape) -> jax.Array:
    """log Sigma_theta (B, ...): learned range frac * log beta_t + (1 - frac) * log beta_tilde_t
    with frac = (v + 1) / 2; v None -> the fixed posterior log variance (clipped)."""
    n = len(shape)
    min_log = at_t(sched.posterior_log_variance_clipped, t, n)
    if v is None:
        return jnp.broadcast_to(min_log, shape)
    max_log = at_t(sched.log_betas, t, n)
    frac = (v + 1.0) / 2.0
    return frac * max_log + (1.0 - frac) * min_log


def split_model_output(out: jax.Array, channels: int, learn_sigma: bool = True):
    """(B, ..., 2C) network output -> (eps_hat (B, ..., C), v (B, ..., C) or None)."""
    if learn_sigma:
        if out.shape[-1] != 2 * channels:
            raise ValueError(
                f"model output has {out.shape[-1]} channels, expected {2 * channels} (eps, v)"
            )
        return out[..., :channels], out[..., channels:]
    if out.shape[-1] < channels:
        raise ValueError(f"model output has {out.shape[-1]} channels, expected >= {channels}")
    return out[..., :channels], None


def p_mean_variance(
    sched: Schedule,
    x_t: jax.Array,
    t: jax.Array,
    eps: jax.Array,
    v: jax.Array | None,
    *,
    clip_x0: bool = False,
    predict: str = "eps",
):
    """p(x_{t-1} | x_t) from the network's (eps_hat, v): dict(mean, variance, log_variance,
    pred_x0), each (B, ...). x0 is predicted from eps (predict="eps"), is the network's
    output itself (predict="x0", then `eps` holds x0_hat), or comes from the velocity
    (predict="v", then `eps` holds v_hat), optionally clipped to [-1, 1] before the posterior
    mean is formed."""
    log_var = model_log_variance(sched, t, v, x_t.shape)
    x0 = pred_to_x0(sched, x_t, t, eps, predict)
    if clip_x0:
        x0 = jnp.clip(x0, -1.0, 1.0)
    mean, _, _ = q_posterior_mean_variance(sched, x0, x_t, t)
    return {"mean": mean, "variance": jnp.exp(log_var), "log_variance": log_var, "pred_x0": x0}


def normal_kl(mean1, logvar1, mean2, logvar2):
    """KL(N(mean1, e^logvar1) || N(mean2, e^logvar2)) elementwise, in nats."""
    return 0.5 * (
        -1.0
        + logvar2
        - logvar1
        + jnp.exp(logvar1 - logvar2)
        + (mean1 - mean2) ** 2 * jnp.exp(-logvar2)
    )


def approx_standard_normal_cdf(x):
    """improved-diffusion's tanh approximation of the standard normal CDF."""
    return 0.5 * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def discretized_gaussian_log_likelihood(
    x, means, log_scales, *, bin_half_width: float = 1.0 / 255.0
):
    """log P(x) elementwise for data in [-1, 1] discretized to bins of half-width 1/255
    (the outermost bins extend to -inf / +inf), in nats; log_scales = log std."""
    centered = x - means
    inv_stdv = jnp.exp(-log_scales)
    cdf_plus = approx_standard_normal_cdf(inv_stdv * (centered + bin_half_width))
    cdf_min = approx_standard_normal_cdf(inv_stdv * (centered - bin_half_width))
    log_cdf_plus = jnp.log(jnp.maximum(cdf_plus, 1e-12))
    log_one_minus_cdf_min = jnp.log(jnp.maximum(1.0 - cdf_min, 1e-12))
    log_cdf_delta = jnp.log(jnp.maximum(cdf_plus - cdf_min, 1e-12))
    return jnp.where(
        x < -0.999, log_cdf_plus, jnp.where(x > 0.999, log_one_minus_cdf_min, log_cdf_delta)
    )


def vb_terms_bpd(sched: Schedule, x0, x_t, t, eps, v, predict: str = "eps"):
    """(B,) the variational bound term in bits per dimension: KL at t > 0, NLL at t = 0."""
    true_mean, _, true_log_var = q_posterior_mean_variance(sched, x0, x_t, t)
    out = p_mean_variance(sched, x_t, t, eps, v, clip_x0=False, predict=predict)
    kl = mean_flat(normal_kl(true_mean, true_log_var, out["mean"], out["log_variance"])) / LOG2
    nll = (
        -mean_flat(discretized_gaussian_log_likelihood(x0, out["mean"], 0.5 * out["log_variance"]))
        / LOG2
    )
    return jnp.where(t == 0, nll, kl)
