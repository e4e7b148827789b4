"""The training step and its pieces, each usable on its own:

- `TrainState` (params, opt_state, ema_params, step) and `init_train_state`.
- `make_optimizer(train_config, num_devices)`: AdamW (official: lr 1e-5 x devices, no weight
  decay) with optional linear warmup, cosine decay and global-norm clipping.
- `make_train_step(loss_fn, optimizer, ...)`: one pure update over any
  `loss_fn(params, key, batch) -> (scalar loss, metrics)`; the loss of each model comes from
  `bodiff_jax.training.losses.make_loss_fn` (the diffusion loss for denoisers, AvatarPoser's L1 loss),
  the initial parameters from the model table (`bodiff_jax.models.init_params`).
- Data parallel: a Mesh over all devices (of all processes) with one axis 'data'; the batch is
  sharded over it, params / optimizer state replicated. Several processes (hosts):
  `train_and_evaluate(..., distributed=DistributedSettings)` (what `bodiff train
  --coordinator --num-processes --process-id` passes), else the settings that
  `bodiff_jax.training.distributed.resolve` finds in the environment (JAX_COORDINATOR_ADDRESS /
  JAX_NUM_PROCESSES / JAX_PROCESS_ID, a SLURM step, Open MPI; BODIFF_MULTIHOST=1 leaves the
  detection to JAX). The global batch is train.batch_size x jax.device_count() whatever the
  number of processes: every process draws the same global batch of windows and feeds its
  devices their rows, so one process with 2 devices and two with one each train alike.
  Checkpoints are written once (Orbax; process 0 writes the manifest) and restore on any
  number of processes / devices; logs, metrics and the progress bar come from process 0.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from bodiff_jax.training import distributed as dist_lib
from bodiff_jax import models
from bodiff_jax.config import ExperimentConfig, TrainConfig
from bodiff_jax.training.losses import LossFn

__all__ = [
    "TrainState",
    "init_train_state",
    "lr_at",
    "make_eval_step",
    "make_init_fn",
    "make_lr_schedule",
    "make_mesh",
    "make_optimizer",
    "make_train_step",
    "maybe_initialize_distributed",
    "shard_batch",
]

PyTree = Any


class TrainState(NamedTuple):
    """The training state: params, opt_state, ema_params (the same tree as params) and step."""
    params: PyTree  # model parameters, float32 leaves
    opt_state: PyTree  # optax state of make_optimizer
    ema_params: PyTree  # exponential moving average of params (decay train.ema_decay)
    step: jax.Array  # () int32, optimizer updates applied so far


def make_init_fn(config: ExperimentConfig) -> Callable[[jax.Array], PyTree]:
    """key -> fresh parameters of config.model (from the model table)."""
    return lambda key: models.init_params(key, config.model)


# ---------------------------------------------------------------------------------------------
# Optimiser


def lr_at(tc: TrainConfig, step, total_steps, warmup_steps, num_devices: int = 1):
    """Learning rate of update `step` (0-based) of a run of `total_steps` updates whose warm-up
    lasts `warmup_steps`: linear from 0 to the peak, then constant or cosine to 0 at
    `total_steps`. step, total_steps and warmup_steps may be traced int arrays, so that a jitted
    step takes the schedule's length as an argument and changing it does not recompile (what
    a time budget does once it has estimated its number of steps)."""
    peak = jnp.float32(tc.lr * (num_devices if tc.lr_scale_by_devices else 1))
    s = jnp.asarray(step, jnp.float32)
    warm = jnp.asarray(warmup_steps, jnp.float32)
    rising = peak * s / jnp.maximum(warm, 1.0)
    if tc.lr_schedule == "cosine":
        span = jnp.maximum(jnp.asarray(total_steps, jnp.float32), warm + 1.0) - warm
        frac = jnp.clip((s - warm) / span, 0.0, 1.0)
        after = 0.5 * peak * (1.0 + jnp.cos(jnp.float32(np.pi) * frac))
    else:
        after = peak
    return jnp.where(s < warm, rising, after)


def make_lr_schedule(tc: TrainConfig, num_devices: int = 1,
                     total_steps: int | None = None) -> optax.Schedule:
    """Learning rate at each update over `total_steps` (default tc.num_steps) updates: linear
    warmup from 0 over tc.warmup_steps, then constant or cosine to 0 (`lr_at`)."""
    total = tc.num_steps if total_steps is None else total_steps
    return lambda step: lr_at(tc, step, total, tc.warmup_steps, num_devices)


def make_optimizer(tc: TrainConfig, num_devices: int = 1, *,
                   unit_lr: bool = False) -> optax.GradientTransformation:
    """AdamW (PyTorch defaults b1 .9, b2 .999, eps 1e-8) on make_lr_schedule, with
    clip_by_global_norm(grad_clip) first when grad_clip is set.

    unit_lr: learning rate 1 (the state has the same structure): the caller multiplies the
    updates by the learning rate itself, as `make_train_step(..., lr_fn=...)` does."""
    lr = (lambda count: jnp.ones((), jnp.float32)) if unit_lr else make_lr_schedule(
        tc, num_devices)
    tx = optax.adamw(lr, b1=tc.adam_b1, b2=tc.adam_b2, eps=tc.adam_eps,
                     weight_decay=tc.weight_decay)
    if tc.grad_clip is not None:
        tx = optax.chain(optax.clip_by_global_norm(tc.grad_clip), tx)
    return tx


def init_train_state(key: jax.Array, init_fn: Callable[[jax.Array], PyTree],
                     optimizer: optax.GradientTransformation) -> TrainState:
    """A fresh TrainState: params = init_fn(key), the optimizer's initial state, the EMA
    equal to params, step 0."""
    params = init_fn(key)
    return TrainState(params=params, opt_state=optimizer.init(params),
                      ema_params=jax.tree.map(jnp.copy, params),
                      step=jnp.zeros((), jnp.int32))


def make_train_step(loss_fn: LossFn, optimizer: optax.GradientTransformation, *,
                    ema_decay: float, ema_warmup: bool = False,
                    lr_schedule: optax.Schedule | None = None,
                    lr_fn: Callable | None = None, default_schedule: tuple[int, int] = (1, 0),
                    compute_dtype: str = "float32"):
    """train_step(state, key_train, batch, schedule=None) -> (state, metrics): one AdamW
    update and EMA (decay ema_decay, or min(ema_decay, (1 + step) / (10 + step)) with
    ema_warmup).

    The step's key is fold_in(key_train, state.step). metrics is flat: loss, the loss_fn's
    metrics (mse, vb for diffusion), grad_norm (before clipping), lr (of this update).
    lr_fn(step, total_steps, warmup_steps) -> lr: the optimizer has unit learning rate
    (make_optimizer(unit_lr=True)) and the updates are scaled by lr_fn here; `schedule` is
    an int32 array (total_steps, warmup_steps), traced, so a new schedule length does not
    recompile (default: `default_schedule`). Without lr_fn, lr_schedule(step) only feeds the
    "lr" metric and the optimizer applies its own schedule. compute_dtype "bfloat16": the
    loss sees weight matrices (ndim >= 2) cast to bfloat16, the gradient flows back to the
    float32 master weights (TrainConfig.compute_dtype)."""
    cast = None
    if compute_dtype != "float32":
        dtype = jnp.dtype(compute_dtype)

        def cast(params):
            return jax.tree.map(lambda a: a.astype(dtype) if a.ndim >= 2 else a, params)

    def grad_loss(params, key, batch):
        return loss_fn(params if cast is None else cast(params), key, batch)

    def train_step(state: TrainState, key_train: jax.Array, batch: dict, schedule=None):
        key = jax.random.fold_in(key_train, state.step)
        (loss, aux), grads = jax.value_and_grad(grad_loss, has_aux=True)(state.params, key,
                                                                          batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        lr = None
        if lr_fn is not None:
            sched = jnp.asarray(default_schedule if schedule is None else schedule, jnp.int32)
            lr = jnp.asarray(lr_fn(state.step, sched[0], sched[1]), jnp.float32)
            updates = jax.tree.map(lambda u: u * lr.astype(u.dtype), updates)
        elif lr_schedule is not None:
            lr = jnp.asarray(lr_schedule(state.step), jnp.float32)
        params = optax.apply_updates(state.params, updates)
        decay = ema_decay
        if ema_warmup:
            step = state.step.astype(jnp.float32)
            decay = jnp.minimum(ema_decay, (1.0 + step) / (10.0 + step))
        ema = optax.incremental_update(params, state.ema_params, step_size=1.0 - decay)
        metrics = {"loss": loss, **{k: jnp.mean(v) for k, v in aux.items() if k != "loss"},
                   "grad_norm": optax.tree.norm(grads)}
        if lr is not None:
            metrics["lr"] = lr
        new_state = TrainState(params=params, opt_state=opt_state, ema_params=ema,
                               step=state.step + 1)
        return new_state, metrics

    return train_step


def make_eval_step(loss_fn: LossFn):
    """eval_step(params, key, batch) -> {'loss': (), other metrics of loss_fn averaged to ()}
    (no gradient; jit it with the caller's shardings)."""
    def eval_step(params, key, batch):
        loss, aux = loss_fn(params, key, batch)
        return {"loss": loss, **{k: jnp.mean(v) for k, v in aux.items() if k != "loss"}}

    return eval_step


# ---------------------------------------------------------------------------------------------
# Devices


def maybe_initialize_distributed(settings: dist_lib.DistributedSettings | None = None) -> None:
    """jax.distributed.initialize when `settings` (default: `distributed.resolve` of the
    environment) name several processes; with BODIFF_MULTIHOST=1 and nothing resolved, JAX's
    own cluster detection (TPU pods, Kubernetes, ...). Raises UserError for bad settings."""
    if jax.distributed.is_initialized():
        return
    if settings is None:
        settings = dist_lib.resolve(environ=os.environ)
    if settings.distributed:
        dist_lib.initialize(settings)
    elif os.environ.get("BODIFF_MULTIHOST") == "1":
        jax.distributed.initialize()


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis 'data' over `devices` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Process-local numpy batch (leading axis B_local) -> global arrays sharded on 'data'."""
    sharding = NamedSharding(mesh, P("data"))
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
            for k, v in batch.items()}


# ---------------------------------------------------------------------------------------------
# Logging helpers
