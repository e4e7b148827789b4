"""The training losses of every model, beside the trainer that minimises them.

    loss_fn = make_loss_fn(experiment_config)        # (params, key, batch) -> (loss, metrics)

- Denoisers (DiT, UNet): `diffusion_loss`, improved-diffusion's hybrid objective (MSE of the
  network's eps or x0 + the variational bound that trains the learned variance), built from
  the Gaussian maths of bodiff_jax.diffusion.gaussian (see docs/REFERENCE.md section 7).
- Regressors (AvatarPoser): `avatarposer_loss`, L1 on the root and joint 6D rotations and on
  the root-relative FK joint positions.

batch = dict(x0 (B, W, 22, 6) local 6D targets, sparse (B, W, 54)). All pure; jit with the
configs static.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from bodiff_jax.geometry import kinematics, rotations, skeleton
from bodiff_jax import models
from bodiff_jax.config import ExperimentConfig
from bodiff_jax.diffusion.gaussian import (
    mean_flat,
    q_sample,
    split_model_output,
    v_target,
    vb_terms_bpd,
)
from bodiff_jax.diffusion.schedule import DiffusionConfig, Schedule, make_schedule
from bodiff_jax.models import AvatarPoserConfig

__all__ = [
    "LossFn",
    "avatarposer_loss",
    "diffusion_loss",
    "make_loss_fn",
    "pose_loss_terms",
    "training_losses",
]

# loss_fn(params, key, batch) -> (scalar loss, dict of scalar metrics); batch = dict(x0, sparse)
LossFn = Callable[[Any, jax.Array, dict], tuple[jax.Array, dict]]


def make_loss_fn(config: ExperimentConfig) -> LossFn:
    """The trainer's loss of `config.model`: diffusion_loss for a denoiser, avatarposer_loss
    for AvatarPoser (its key unused: a deterministic model without dropout)."""
    model = config.model
    if models.is_denoiser(model):
        def loss_fn(params, key, batch):
            return diffusion_loss(params, model, config.diffusion, key, batch)
    elif isinstance(model, AvatarPoserConfig):
        def loss_fn(params, key, batch):
            del key
            return avatarposer_loss(params, model, batch)
    else:
        raise ValueError(f"no training loss for the regressor {type(model).__name__}")
    return loss_fn


# ---------------------------------------------------------------------------------------------
# Diffusion (denoisers)


def training_losses(
    model_fn,
    sched: Schedule,
    x0: jax.Array,
    sparse: jax.Array,
    t: jax.Array,
    noise: jax.Array,
    *,
    mse_weight: float = 1.0,
    vb_weight: float = 1.0,
    learn_sigma: bool = True,
    num_timesteps: int | None = None,
    predict: str = "eps",
    velocity_weight: float = 0.0,
) -> dict:
    """Per-example losses dict(loss, mse, vb, vel), each (B,).

    velocity_weight (x0 prediction only): adds that many times the mean squared error of the
    predicted frame-to-frame differences x0_hat[:, w + 1] - x0_hat[:, w] against the true
    ones over the window axis (axis 1), so errors that flicker from frame to frame cost
    twice what steady ones do (as MDM's velocity loss).

    model_fn(x_t (B, ...), t_orig (B,) int, sparse) -> (B, ..., 2C) sees the ORIGINAL
    timestep `sched.timestep_map[t]`. vb is scaled by num_timesteps / 1000 (num_timesteps
    defaults to the schedule's length; see the module docstring); vb = 0 when
    learn_sigma is False (fixed variance, MSE only).
    """
    x_t = q_sample(sched, x0, t, noise)
    out = model_fn(x_t, jnp.take(sched.timestep_map, t), sparse)
    eps, v = split_model_output(out, x0.shape[-1], learn_sigma)  # eps: x0_hat / v_hat if asked
    if predict == "x0":
        target = x0
    elif predict == "v":
        target = v_target(sched, x0, t, noise)
    else:
        target = noise
    mse = mean_flat((target - eps) ** 2)
    if velocity_weight and predict == "x0":
        vel = mean_flat((jnp.diff(eps, axis=1) - jnp.diff(x0, axis=1)) ** 2)
    else:
        vel = jnp.zeros_like(mse)
    if learn_sigma:
        steps = sched.num_steps if num_timesteps is None else num_timesteps
        vb = vb_terms_bpd(sched, x0, x_t, t, jax.lax.stop_gradient(eps), v, predict)
        vb = vb * (steps / 1000.0)
    else:
        vb = jnp.zeros_like(mse)
    return {"loss": mse_weight * mse + vb_weight * vb + velocity_weight * vel, "mse": mse,
            "vb": vb, "vel": vel}


def diffusion_loss(params, model_config, diff_config: DiffusionConfig, key: jax.Array, batch: dict):
    """The training objective on one batch: (scalar mean loss, dict of scalar metrics).

    batch: dict(x0 (B, W, 22, 6), sparse (B, W, 54)); t ~ U{0..T-1} and the noise are drawn
    from `key`. Jit with model_config and diff_config static (both hashable).
    """
    x0, sparse = batch["x0"], batch["sparse"]
    sched = make_schedule(diff_config)
    key_t, key_noise = jax.random.split(key)
    t = jax.random.randint(key_t, (x0.shape[0],), 0, diff_config.num_timesteps)
    noise = jax.random.normal(key_noise, x0.shape, x0.dtype)

    def model_fn(x_t, t_orig, s):
        return models.denoise(params, model_config, x_t, t_orig, s)

    terms = training_losses(
        model_fn,
        sched,
        x0,
        sparse,
        t,
        noise,
        mse_weight=diff_config.mse_weight,
        vb_weight=diff_config.vb_weight,
        learn_sigma=diff_config.learn_sigma,
        predict=diff_config.predict,
        velocity_weight=diff_config.velocity_weight,
    )
    metrics = {name: jnp.mean(val) for name, val in terms.items()}
    return metrics["loss"], metrics


# ---------------------------------------------------------------------------------------------
# AvatarPoser (regressors)


def _root_relative_positions(local_6d: jax.Array, offsets: jax.Array) -> jax.Array:
    """(..., 22, 6) -> (..., 22, 3) FK positions with zero root translation."""
    _, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(local_6d), offsets)
    return pos


def avatarposer_loss(params, config: AvatarPoserConfig, batch: dict,
                     rest_offsets: jax.typing.ArrayLike | None = None):
    """AvatarPoser's L1 loss on one batch -> (scalar loss, dict of scalar metrics).

    batch: x0 (B, W, 22, 6) local 6D targets, sparse (B, W, 54). "last" compares with
    x0[:, -1], "sequence" with every frame. rest_offsets (22, 3) default: the SMPL default
    skeleton. Metrics: orient_l1, rot_l1 (6D units), pos_l1_m (metres, per coordinate),
    mpjpe_rootrel_cm (mean joint distance, root-relative, cm).
    """
    x0 = jnp.asarray(batch["x0"])
    sparse = jnp.asarray(batch["sparse"])
    if x0.ndim != 4 or x0.shape[2:] != (config.num_joints, config.feats):
        raise ValueError(f"batch['x0'] must have shape (B, W, {config.num_joints}, "
                         f"{config.feats}), got {x0.shape}")
    if sparse.shape != x0.shape[:2] + (config.cond_dim,):
        raise ValueError(f"batch['sparse'] must have shape {x0.shape[:2] + (config.cond_dim,)} "
                         f"for x0 {x0.shape}, got {sparse.shape}")
    pred = models.regress(params, config, sparse)  # (B, 22, 6) | (B, W, 22, 6)
    target = x0[:, -1] if config.predict == "last" else x0
    terms = pose_loss_terms(pred, target, rest_offsets)
    loss = (config.orient_weight * terms["orient_l1"] + config.rot_weight * terms["rot_l1"]
            + config.pos_weight * terms["pos_l1_m"])
    return loss, terms


def pose_loss_terms(pred: jax.Array, target: jax.Array,
                    rest_offsets: jax.typing.ArrayLike | None = None) -> dict[str, jax.Array]:
    """The unweighted terms of AvatarPoser's loss for local 6D poses pred, target (..., 22, 6).

    orient_l1: mean |6D error| of the root (global orientation); rot_l1: the same over joints
    1..21; pos_l1_m: mean |coordinate error| [m] of the FK joint positions (rest_offsets (22, 3),
    default the SMPL default skeleton; zero root translation for both); mpjpe_rootrel_cm: the
    mean joint distance of those positions [cm] (a metric, no gradient).
    """
    offsets = jnp.asarray(skeleton.default_rest_offsets() if rest_offsets is None
                          else rest_offsets, pred.dtype)
    orient = jnp.mean(jnp.abs(pred[..., 0, :] - target[..., 0, :]))
    rot = jnp.mean(jnp.abs(pred[..., 1:, :] - target[..., 1:, :]))
    pos_pred = _root_relative_positions(pred, offsets)  # (..., 22, 3)
    pos_gt = jax.lax.stop_gradient(_root_relative_positions(target, offsets))
    pos = jnp.mean(jnp.abs(pos_pred - pos_gt))
    mpjpe = jnp.mean(jnp.linalg.norm(pos_pred - pos_gt, axis=-1)) * 100.0
    return {"orient_l1": orient, "rot_l1": rot, "pos_l1_m": pos,
            "mpjpe_rootrel_cm": jax.lax.stop_gradient(mpjpe)}
