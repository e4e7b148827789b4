"""Gaussian diffusion for BoDiffusion: schedules, the training loss, and the samplers."""

from bodiff_jax.diffusion.losses import (
    diffusion_loss,
    discretized_gaussian_log_likelihood,
    normal_kl,
    p_mean_variance,
    predict_eps_from_x0,
    predict_x0_from_eps,
    q_posterior_mean_variance,
    q_sample,
    training_losses,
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
    "diffusion_loss",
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
    "training_losses",
]
