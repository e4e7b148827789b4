"""Gaussian diffusion for BoDiffusion: schedules, the Gaussian maths, and the samplers.

Nothing in this package knows a network: the samplers take a `model_fn`, and the training
loss that calls a model lives in bodiff_jax.training.losses.
"""

from bodiff_jax.diffusion.gaussian import (
    discretized_gaussian_log_likelihood,
    normal_kl,
    p_mean_variance,
    predict_eps_from_x0,
    predict_x0_from_eps,
    q_posterior_mean_variance,
    q_sample,
    vb_terms_bpd,
)
from bodiff_jax.diffusion.schedule import (
    DiffusionConfig,
    Schedule,
    make_schedule,
    respace,
    sampling_schedule,
    space_timesteps,
)

__all__ = [
    "DiffusionConfig",
    "Schedule",
    "discretized_gaussian_log_likelihood",
    "make_schedule",
    "normal_kl",
    "p_mean_variance",
    "predict_eps_from_x0",
    "predict_x0_from_eps",
    "q_posterior_mean_variance",
    "q_sample",
    "respace",
    "sampling_schedule",
    "space_timesteps",
    "vb_terms_bpd",
]
