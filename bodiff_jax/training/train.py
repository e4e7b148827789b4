"""The training loop: `train_and_evaluate(config, workdir) -> TrainState`.

    from bodiff_jax.configs import get_config
    state = train_and_evaluate(get_config("tiny"), "runs/tiny")

The pieces of a step (the state, the optimizer, the update, the mesh) are
`bodiff_jax.training.steps`'s.

The loop resumes from the newest complete checkpoint in `workdir/checkpoints` (see
bodiff_jax.training.checkpoint), draws windows with a seeded `WindowSampler` whose state is
checkpointed (`train_sampler`: the training windows, augmented per config.data.augment),
uses the key `fold_in(key_train, step)` at step `step`, and so gives bitwise the
same parameters whether or not it was interrupted (on CPU). It writes `workdir/config.json`,
`workdir/metrics.jsonl` and TensorBoard events under `workdir/tb/`; on resume the records after
the resumed step (a killed run's) are dropped, so every step is logged once. A resume is
refused before anything is written when the checkpoint belongs to another experiment, and when
every checkpoint step is damaged (unless `restart=True`); a loss or parameters that turn NaN /
inf stop the run before they are saved; one run at a time holds `workdir/.bodiff-train.lock`.
With train.snapshot_at_s, the state is also saved when the training clock first passes each
mark, to `workdir/snapshots/<mark>s/` (never pruned; see `train_clock.Snapshots`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from bodiff_jax.training import checkpoint as ckpt_lib
from bodiff_jax import config as config_lib
from bodiff_jax.training import distributed as dist_lib
from bodiff_jax.io import fileio
from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking
from bodiff_jax import machine, models
from bodiff_jax.training import train_clock, train_log
from bodiff_jax.config import ExperimentConfig, TrainConfig
from bodiff_jax.data.prepare import prepare_synthetic_default
from bodiff_jax.data.splits import open_split
from bodiff_jax.data.windows import Prefetcher, WindowSampler
from bodiff_jax.errors import UserError
from bodiff_jax.inference.sequence import sample_sequence
from bodiff_jax.training.losses import LossFn, make_loss_fn
from bodiff_jax.training.steps import (
    TrainState,
    init_train_state,
    lr_at,
    make_eval_step,
    make_init_fn,
    make_mesh,
    make_optimizer,
    make_train_step,
    maybe_initialize_distributed,
    shard_batch,
    PyTree,
)

__all__ = [
    "TrainingDivergedError",
    "train_and_evaluate",
    "train_sampler",
]

def _mean_metrics(history: list[dict]) -> dict[str, float]:
    fetched = jax.device_get(history)
    return {k: float(np.mean([m[k] for m in fetched])) for k in fetched[0]}


def _sample_mpjpe(config: ExperimentConfig, params, split, key, frames: int, steps: int):
    """MPJPE [cm] of one sampled validation clip (head-aligned, default skeleton). A cheap
    progress signal, not the benchmark: `bodiff evaluate` gives the real metrics."""
    seq = split.sequence(0)
    n = min(frames, len(seq["sparse"]))
    sparse = jnp.asarray(seq["sparse"][:n])
    gt = np.asarray(seq["positions"][:n])
    local6d = sample_sequence(params, config.model, sparse, key, steps=steps, sampler="ddim",
                              stride=max(1, config.data.window // 2),
                              diffusion_config=config.diffusion)
    _, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(local6d),
                                           jnp.asarray(skeleton.default_rest_offsets()))
    pos = np.asarray(tracking.head_align(pos, gt[:, skeleton.HEAD]))  # docs/REFERENCE.md section 9
    return float(np.mean(np.linalg.norm(pos - gt, axis=-1)) * 100.0)


def _summary_line(tc: TrainConfig, step: int, total_steps: int,
                   warmup_steps: int, num_devices: int, plan: train_clock.BudgetPlan | None) -> str:
    """The run's last line: where it stopped, the lr it ended with, and any warning."""
    last_lr = float(lr_at(tc, max(step - 1, 0), total_steps, warmup_steps, num_devices))
    peak = tc.lr * (num_devices if tc.lr_scale_by_devices else 1)
    line = f"[train] stopped at step {step}"
    if plan is not None:
        line += (f" after {plan.elapsed(time.monotonic()):.0f} s of a {plan.budget:.0f} s "
                 f"budget (schedule over {total_steps} steps)")
    line += f"; last lr {last_lr:.3g} (peak {peak:.3g})"
    warnings = []
    if step < train_clock.MIN_STEPS:
        warnings.append(f"only {step} steps (< {train_clock.MIN_STEPS}): the model is barely trained")
    if step < warmup_steps:
        warnings.append(f"ended inside the warm-up (step {step} of {warmup_steps}: lr still "
                        "rising)")
    return line + ("; WARNING: " + "; ".join(warnings) if warnings else "")


def _open_splits(config: ExperimentConfig):
    root = config.data.root if config.data.root is not None else prepare_synthetic_default()
    train_split = open_split(root, config.data.train_split)
    try:
        val_split = open_split(root, config.data.val_split)
    except (FileNotFoundError, ValueError) as err:
        print(f"[train] no validation split {config.data.val_split!r} in {root}: {err}",
              file=sys.stderr)
        val_split = None
    return train_split, val_split


def _build_step_fns(loss_fn: LossFn, tc: TrainConfig, mesh: Mesh):
    """(optimizer, jitted train_step, jitted eval_step) for data parallelism over `mesh`."""
    replicated = NamedSharding(mesh, P())
    optimizer = make_optimizer(tc, mesh.size, unit_lr=True)
    train_step = make_train_step(
        loss_fn, optimizer, ema_decay=tc.ema_decay, ema_warmup=tc.ema_warmup,
        lr_fn=functools.partial(lr_at, tc, num_devices=mesh.size),
        default_schedule=(tc.num_steps, tc.warmup_steps), compute_dtype=tc.compute_dtype)
    step_fn = jax.jit(train_step, donate_argnums=(0,), out_shardings=(replicated, replicated))
    eval_fn = jax.jit(make_eval_step(loss_fn), out_shardings=replicated)
    return optimizer, step_fn, eval_fn


def train_sampler(config: ExperimentConfig, split, batch_size: int,
                  process_index: int = 0, num_processes: int = 1) -> WindowSampler:
    """The training batches of one process: its `batch_size` rows of each global batch of
    batch_size x num_processes windows of `split`, with config.data.augment applied (off by
    default: the windows as prepared). The sampler's state is (seed, batch index) and batch k
    feeds step k, so the windows at a step are a pure function of the training seed, the step
    and the global batch size (not of how it is split over processes): a resumed run draws
    what it would have drawn, with any number of processes. (The augmentation's random
    numbers also depend on the process and the number of processes.)"""
    return WindowSampler(split, window=config.data.window,
                         batch_size=batch_size * num_processes, seed=config.train.seed,
                         augment=config.data.augment, shard=(process_index, num_processes))


def _step_key(config: ExperimentConfig) -> ExperimentConfig:
    """`config` with every field that cannot change the compiled step reset, so repeated runs
    (resume, demo, notebooks) reuse the compiled step instead of compiling it again."""
    tc = config.train
    keep = ("lr", "lr_scale_by_devices", "weight_decay", "adam_b1", "adam_b2", "adam_eps",
            "ema_decay", "ema_warmup", "warmup_steps", "lr_schedule", "grad_clip", "compute_dtype")
    # num_steps is left out: the schedule's length is a traced argument of the step
    train = TrainConfig(**{k: getattr(tc, k) for k in keep})
    data = dataclasses.replace(config.data, root=None, augment=type(config.data.augment)())
    return dataclasses.replace(config, name="", train=train, data=data)


def resolve_compute_dtype(config: ExperimentConfig, platform: str,
                          flags: frozenset[str] | None = None) -> str:
    """TrainConfig.compute_dtype with "auto" resolved for a JAX platform: "bfloat16" for a
    DiT where bfloat16 GEMMs are native (`machine.native_bfloat16`: GPUs, CPUs with
    AVX512-BF16 / AMX-BF16; `flags` default this CPU's), else "float32". Only the DiT's
    block GEMMs take bfloat16 operands, so the other backbones stay float32 under "auto"."""
    dtype = config.train.compute_dtype
    if dtype != "auto":
        return dtype
    dit = getattr(config.model, "backbone", None) == "dit"
    return "bfloat16" if dit and machine.native_bfloat16(platform, flags) else "float32"


@functools.lru_cache(maxsize=4)
def _cached_step_fns(key: ExperimentConfig, mesh: Mesh):
    dtype = resolve_compute_dtype(key, mesh.devices.flat[0].platform)
    return _build_step_fns(make_loss_fn(key),
                           dataclasses.replace(key.train, compute_dtype=dtype), mesh)


@functools.lru_cache(maxsize=4)
def _cached_custom_step_fns(loss_fn: LossFn, tc: TrainConfig, mesh: Mesh):
    """The step functions of a caller's loss_fn, reused by the next run with the same loss_fn
    object (a resume, a longer run) instead of compiled again."""
    return _build_step_fns(loss_fn, tc, mesh)


# ---------------------------------------------------------------------------------------------
# Resume, divergence and the workdir lock

WORKDIR_LOCK = ".bodiff-train.lock"


class TrainingDivergedError(UserError):
    """The loss or the parameters became NaN / inf: training stopped before saving them."""


def _resume_or_init(store, abstract, config: ExperimentConfig, init_state: Callable[[], Any],
                    sampler, *, lead: bool, restart: bool):
    """(state, Restored | None): the newest verified checkpoint step, else a fresh state.

    Refuses (UserError) to start again at step 0 when the workdir had checkpoint steps and
    none is restorable (all damaged), unless `restart`. A checkpoint of another experiment
    raises CheckpointMismatchError (a UserError) before anything is written."""
    corrupt = store.directory.parent / (store.directory.name + ".corrupt")
    had_steps = bool(store.steps()) or (corrupt.is_dir() and any(corrupt.iterdir()))
    restored = store.restore_latest(abstract, config)
    if restored is None:
        if had_steps and not restart:
            raise UserError(
                f"{store.directory}: no checkpoint step can be restored (damaged steps are in "
                f"{corrupt}); refusing to start again at step 0: pass --restart (restart=True) "
                "to do so, or use a new --workdir")
        return init_state(), None
    if restored.data_state:
        sampler.restore(restored.data_state)
    if lead:
        print(f"[train] resumed from step {restored.step} ({restored.path})", flush=True)
        before = (restored.data_state or {}).get("global_batch")
        if before is not None and int(before) != sampler.batch_size:
            print(f"[train] note: the checkpoint was trained with a global batch of "
                  f"{int(before)}, this run's is {sampler.batch_size} (train.batch_size x "
                  f"{jax.device_count()} devices)", flush=True)
    return restored.state, restored


def _refuse_mismatched_resume(workdir: Path, config: ExperimentConfig) -> None:
    """Raises CheckpointMismatchError (a UserError) when the newest readable checkpoint step
    in `workdir` was written for another experiment: before anything is loaded or written."""
    root = workdir / "checkpoints"
    if not root.is_dir():
        return
    steps = sorted((int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit()),
                   reverse=True)
    for step in steps:
        try:
            saved = ckpt_lib.read_config(root / str(step))
        except ckpt_lib.CheckpointMismatchError:
            raise
        except (ckpt_lib.CorruptCheckpointError, OSError):
            continue  # a damaged step: the restore reports it
        ckpt_lib.check_config(saved, config, root / str(step))
        return


def _agreed(values: tuple, multi: bool) -> tuple:
    """Process 0's `values` (bools, ints below 2**24, floats) on every process when `multi`:
    the decisions taken from a clock (the budget's schedule and end, snapshot marks) must be
    the same on all processes, or they would leave the loop at different steps and wait for
    each other in a collective. `values` as they are in a one-process run."""
    if not multi:
        return tuple(values)
    from jax.experimental import multihost_utils

    out = np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(values, np.float32)))
    return tuple(type(v)(x) for v, x in zip(values, out.tolist(), strict=True))


@jax.jit
def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _diverged(step: int, what: str, restored) -> TrainingDivergedError:
    since = (f" after resuming from step {restored.step} ({restored.path})"
             if restored is not None else "")
    return TrainingDivergedError(
        f"training diverged: {what} at step {step}{since}; stopped without saving, the "
        "existing checkpoint steps are kept (lower --train.lr, or resume from an earlier step)")


def _check_loss(step: int, record: dict, restored) -> None:
    loss = record.get("loss")
    if loss is not None and not np.isfinite(loss):
        raise _diverged(step, f"loss {loss}", restored)


def _save_checked(store, step: int, state: TrainState, config: ExperimentConfig, sampler,
                  restored) -> None:
    """store.save, refused when the parameters are not finite: a NaN state never rotates the
    verified steps out."""
    if not bool(_all_finite((state.params, state.ema_params))):
        raise _diverged(step, "non-finite parameters", restored)
    store.save(step, state, config, {**sampler.state(), "global_batch": sampler.batch_size})


def train_and_evaluate(config: ExperimentConfig, workdir: str | os.PathLike, *,
                       loss_fn: LossFn | None = None,
                       init_fn: Callable[[jax.Array], PyTree] | None = None,
                       splits=None, restart: bool = False,
                       distributed: dist_lib.DistributedSettings | None = None) -> TrainState:
    """Trains `config` in `workdir` (created; resumed if it holds checkpoints).

    loss_fn / init_fn / splits ((train, val) PreparedSplit-like) override the registry and the
    data config, for tests and custom experiments. restart: start again at step 0 when every
    checkpoint step is damaged (refused otherwise). distributed: the processes that train
    together (default: resolved from the environment; see the module docstring); every
    process calls this with the same config and workdir (a shared file system). A second run
    on the same workdir is refused (a lock naming the holder's pid; a dead holder's lock is
    taken over). A multi-process run whose collectives fail because another process stopped
    raises distributed.PeerLostError. Returns the final TrainState."""
    maybe_initialize_distributed(distributed)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    lock = (fileio.exclusive_lock(workdir / WORKDIR_LOCK, f"workdir {workdir} (bodiff train)")
            if jax.process_index() == 0 else contextlib.nullcontext())
    with lock:
        return _train_and_evaluate(config, workdir, loss_fn=loss_fn, init_fn=init_fn,
                                   splits=splits, restart=restart)


def _train_and_evaluate(config: ExperimentConfig, workdir: Path, *, loss_fn, init_fn, splits,
                        restart: bool) -> TrainState:
    tc = config.train
    lead = jax.process_index() == 0
    _refuse_mismatched_resume(workdir, config)
    resolved = config_lib.to_dict(config)
    if lead:
        print(json.dumps(resolved, indent=2), flush=True)

    mesh = make_mesh()
    num_devices = mesh.size
    replicated = NamedSharding(mesh, P())
    if loss_fn is None:
        optimizer, step_fn, eval_fn = _cached_step_fns(_step_key(config), mesh)
    else:
        optimizer, step_fn, eval_fn = _cached_custom_step_fns(loss_fn, _step_key(config).train,
                                                              mesh)
    init_fn = init_fn or make_init_fn(config)

    key_init, key_train, key_eval = jax.random.split(jax.random.key(tc.seed), 3)
    train_split, val_split = splits if splits is not None else _open_splits(config)
    local_batch = tc.batch_size * jax.local_device_count()
    sampler = train_sampler(config, train_split, local_batch, jax.process_index(),
                            jax.process_count())

    init = functools.partial(init_train_state, init_fn=init_fn, optimizer=optimizer)
    abstract = jax.eval_shape(init, key_init)
    state_sharding = jax.tree.map(lambda _: replicated, abstract)
    abstract = jax.tree.map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=replicated), abstract)

    store = ckpt_lib.CheckpointStore(workdir / "checkpoints", keep=tc.keep_checkpoints)
    try:
        # eager init (op by op) is far quicker than compiling the initialiser, then replicate
        state, restored = _resume_or_init(
            store, abstract, config, lambda: jax.device_put(init(key_init), state_sharding),
            sampler, lead=lead, restart=restart)
    except BaseException:
        store.close()
        raise
    if lead:  # only now: a refused resume leaves the previous config.json as it was
        fileio.write_json(workdir / "config.json", resolved, indent=2)
    step = int(jax.device_get(state.step))
    if lead:
        n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(abstract.params))
        print(f"[train] {type(config.model).__name__} {n_params:,} parameters; "
              f"{num_devices} device(s) ({jax.devices()[0].platform})"
              + (f" over {jax.process_count()} processes" if jax.process_count() > 1 else "")
              + "; global batch "
              f"{tc.batch_size * num_devices}; steps {step} -> {tc.num_steps}; compute "
              f"{resolve_compute_dtype(config, jax.devices()[0].platform)}"
              f"{' (auto)' if tc.compute_dtype == 'auto' else ''}", flush=True)
        if jax.devices()[0].platform == "cpu" and not machine.freed_memory_retained():
            print("[train] note: glibc's allocator defaults (bodiff_jax.machine."
                  "retain_freed_memory() was not called before JAX started): small CPU steps "
                  "run up to 1.5x slower; the `bodiff` commands call it", flush=True)

    val_batches: list[dict] = []  # a fixed validation set, drawn at the first evaluation
    sample_failed: list[Exception] = []

    def evaluate(state: TrainState, step: int) -> dict[str, float]:
        out: dict[str, float] = {}
        if val_split is not None and tc.val_batches > 0:
            if not val_batches:
                val = WindowSampler(val_split, window=config.data.window,
                                    batch_size=local_batch * jax.process_count(),
                                    seed=tc.seed + 1,
                                    shard=(jax.process_index(), jax.process_count()))
                for _ in range(tc.val_batches):
                    x0, sparse = val.next()
                    val_batches.append(shard_batch({"x0": x0, "sparse": sparse}, mesh))
            for name, params in (("val", state.params), ("val_ema", state.ema_params)):
                hist = [eval_fn(params, jax.random.fold_in(key_eval, i), batch)
                        for i, batch in enumerate(val_batches)]
                out.update({f"{name}/{k}": v for k, v in _mean_metrics(hist).items()})
        if (val_split is not None and tc.eval_sample_frames > 0 and lead
                and models.is_denoiser(config.model) and not sample_failed):
            # this process's copy of the replicated EMA params: a local computation
            local = jax.tree.map(lambda x: x.addressable_data(0), state.ema_params)
            try:
                mpjpe = _sample_mpjpe(config, local, val_split,
                                      jax.random.fold_in(key_eval, 10**6 + step),
                                      tc.eval_sample_frames, tc.eval_sample_steps)
            except Exception as err:  # noqa: BLE001 - optional: must not stop training
                sample_failed.append(err)
                print(f"[train] validation sampling disabled: {err!r}", file=sys.stderr)
                mpjpe = None
            if mpjpe is not None:
                out["val_ema/sample_mpjpe_cm"] = mpjpe
        return out

    logger = train_log.MetricsLogger(workdir, enabled=lead, resume_step=step)
    if lead:
        print(f"[train] {logger.tensorboard}", flush=True)
    from tqdm.auto import tqdm

    budget = tc.time_budget_s
    plan = train_clock.BudgetPlan(tc, step) if budget is not None else None
    snaps = train_clock.Snapshots(tc, workdir, step, lead) if tc.snapshot_at_s else None

    def save_snapshot(store, at_step, at_state):
        _save_checked(store, at_step, at_state, config, sampler, restored)
    multi = jax.process_count() > 1  # the clock's decisions are then process 0's (_agreed)
    total_steps = tc.num_steps if plan is None else plan.total_steps
    warmup_steps = tc.warmup_steps
    schedule = jax.device_put(np.asarray([total_steps, warmup_steps], np.int32), replicated)
    bar = tqdm(total=None if plan is not None else tc.num_steps, initial=step,
               disable=not (tc.progress_bar and lead), dynamic_ncols=True, mininterval=1.0,
               file=sys.stderr, desc=config.name, unit="step")
    history: list[dict] = []
    start_step = step
    t_loop = last_time = time.monotonic()
    last_step = step
    paused = 0.0  # seconds spent in evaluation / checkpointing since the last log
    saved_step = step if restored is not None else -1
    in_flight = None  # the previous step's metrics: at most one step runs ahead of the host
    # augmented batches are made in a background thread while the device trains
    batches = Prefetcher(sampler) if sampler.augment is not None else sampler
    try:
        while step < total_steps:
            x0, sparse = batches.next()
            state, metrics = step_fn(state, key_train, shard_batch({"x0": x0, "sparse": sparse},
                                                                    mesh), schedule)
            if in_flight is not None:
                jax.block_until_ready(in_flight)  # the clock sees finished steps only
            in_flight = metrics
            step += 1
            history.append(metrics)
            bar.update(1)
            if step == start_step + 1:  # keep compilation out of steps/s and the budget
                jax.block_until_ready(metrics)
                last_time, last_step = time.monotonic(), step
                if plan is not None:
                    plan.start(last_time, step)
                if snaps is not None:
                    snaps.start(last_time)
                if lead:
                    bar.write(f"[train] first step (with compilation) done "
                              f"{last_time - t_loop:.1f} s after the loop started"
                              + (f"; the {budget:.0f} s budget starts now" if plan else ""))
            out_of_time = False
            if plan is not None:
                now = time.monotonic()
                if _agreed((plan.wants_estimate(now, step),), multi)[0]:
                    jax.block_until_ready(metrics)
                    total_steps, warmup_steps = _agreed(
                        plan.estimate(time.monotonic(), step), multi)
                    plan.total_steps, plan.warmup_steps = total_steps, warmup_steps
                    schedule = jax.device_put(
                        np.asarray([total_steps, warmup_steps], np.int32), replicated)
                    bar.total = total_steps
                    bar.refresh()
                    if lead:
                        again = " (measured again)" if plan.estimates > 1 else ""
                        bar.write(f"[train] {plan.step_s * 1e3:.0f} ms a step{again}: the "
                                  f"budget fits ~{total_steps} steps; lr schedule laid over "
                                  f"{total_steps} steps (warm-up {warmup_steps})")
                out_of_time = _agreed((plan.out_of_time(now),), multi)[0]
            if snaps is not None and _agreed((snaps.due(time.monotonic()),), multi)[0]:
                jax.block_until_ready(metrics)  # the seconds of finished steps
                seconds = _agreed((snaps.elapsed(time.monotonic()),), multi)[0]
                lr = float(lr_at(tc, step - 1, total_steps, warmup_steps, num_devices))
                # a mark at or past the budget is the final state: wait for the budget's own
                # decision (its clock was read a moment earlier) rather than save a step early
                marks = [m for m in snaps.pending if m <= seconds and (
                    plan is None or out_of_time or m < plan.budget)]
                spent = snaps.save(marks, step, state, lr, seconds, True, save_snapshot)
                paused += spent  # saving stops the clocks, as checkpointing does
                snaps.pause(spent)
                if plan is not None:
                    plan.pause(spent)
            final = step == total_steps
            if step % tc.log_every == 0 or final or out_of_time:
                record = _mean_metrics(history)  # waits for the step: timing is honest
                now = time.monotonic()
                if step > last_step:
                    record["steps_per_s"] = (step - last_step) / max(now - last_time - paused,
                                                                     1e-9)
                    record["samples_per_s"] = record["steps_per_s"] * tc.batch_size * num_devices
                last_time, last_step, history, paused = now, step, [], 0.0
                _check_loss(step, record, restored)
                logger.write(step, record)
                bar.set_postfix(loss=f"{record['loss']:.4f}",
                                steps_s=f"{record.get('steps_per_s', 0.0):.2f}")
            if tc.eval_every and (step % tc.eval_every == 0 or final or out_of_time):
                t0 = time.monotonic()
                record = evaluate(state, step)
                if record:
                    record["eval_s"] = time.monotonic() - t0
                    logger.write(step, record)
                    if lead:
                        bar.write(f"[eval] step {step}: " + ", ".join(
                            f"{k} {v:.4f}" for k, v in record.items()))
                paused += time.monotonic() - t0  # steps/s counts training only
                if plan is not None:
                    plan.pause(time.monotonic() - t0)
                if snaps is not None:
                    snaps.pause(time.monotonic() - t0)
            if (tc.ckpt_every and step % tc.ckpt_every == 0) or final or out_of_time:
                t0 = time.monotonic()
                _save_checked(store, step, state, config, sampler, restored)
                saved_step = step
                paused += time.monotonic() - t0
                if plan is not None:
                    plan.pause(time.monotonic() - t0)
                if snaps is not None:
                    snaps.pause(time.monotonic() - t0)
            if out_of_time:
                break
        if saved_step != step:  # e.g. num_steps already reached on a resumed run
            _save_checked(store, step, state, config, sampler, restored)
        if snaps is not None and snaps.pending:  # the run ended at or before these marks
            lr = float(lr_at(tc, max(step - 1, 0), total_steps, warmup_steps, num_devices))
            seconds = _agreed((snaps.elapsed(time.monotonic()),), multi)[0]
            spent = 0.0
            for reached in (True, False):
                marks = [m for m in snaps.pending if (m <= seconds) == reached]
                spent += snaps.save(marks, step, state, lr, seconds, reached, save_snapshot)
            if plan is not None:  # the summary line's seconds are training seconds
                plan.pause(spent)
    except Exception as err:
        if (jax.process_count() > 1 and not isinstance(err, UserError)
                and dist_lib.is_peer_failure(err)):
            raise dist_lib.PeerLostError(
                f"process {jax.process_index()} of {jax.process_count()}: lost the other "
                f"training processes near step {step} (one stopped or crashed; its own log "
                f"says why); "
                + (f"the checkpoint of step {saved_step} is kept: " if saved_step >= 0
                   else "no checkpoint was written: ")
                + " ".join(str(err).split())[:300]) from err
        raise
    finally:
        if batches is not sampler:
            batches.close()
        bar.close()
        logger.close()
        store.close()
    if lead:
        print(_summary_line(tc, step, total_steps, warmup_steps, num_devices, plan),
              flush=True)
    return state
