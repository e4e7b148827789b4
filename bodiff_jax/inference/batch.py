"""Many sequences through one compiled program: the evaluation's and `bodiff sample`'s runner.

`predict_sequences(params, config, sparses, keys, ...)` returns what `inference.predict_sequence`
returns for each (sparse, key) pair, computed in batches whose shapes do not depend on the
sequence lengths:

- sampling (denoisers, deterministic runs): the windows of several whole sequences are packed
  into one state, sequence after sequence, each with the windows, the coverage counts and the
  initial noise its own `inference.sample_sequence` run would use (its noise is drawn from
  the same key with the same shape, then cropped to the frames its windows cover). Windows
  never cross from one sequence into the next, so the per-step fusion is each sequence's own.
  A group holds up to `group_windows` windows (one network call of that many windows a step);
  its window count and frame count are rounded up to buckets, so a whole test split compiles
  a handful of programs. Runs that add noise (ddpm; official with more than 50 steps) or fuse
  at the end fall back to one `sample_sequence` call a sequence (their noise is drawn per
  state shape, which packing would change).
- smoothing: sequences of a batch padded with their last frame to a common power-of-two
  length and filtered by one vmapped program.
- the tracker fit: sequences sorted by length, vmapped in groups of `fit_group`, their frames
  fitted in chunks of `fit_chunk` frames with the per-sequence correction carried from one
  chunk to the next (the fit is a scan over frames, so this is the same computation as one
  scan over the whole sequence); a sequence's padding (its last frame repeated) comes after
  all its real frames and cannot change them. One compile serves every length; it runs in a
  background thread while the sequences are sampled.

Groups go round-robin to `devices` (default: jax.local_devices()); a group's result does not
depend on the device or the device count. Results agree with the per-sequence path up to
float32 rounding of GEMMs of different batch sizes (the tests bound it).
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.inference import sequence as inf
from bodiff_jax import models
from bodiff_jax.geometry import kinematics
from bodiff_jax.geometry import rotations
from bodiff_jax.geometry import skeleton
from bodiff_jax.geometry import tracking
from bodiff_jax.inference import tracker_fit as tf
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.inference.smoothing import gaussian_kernel
from bodiff_jax.inference.window_plan import (
    _largest_divisor_at_most,
    bucket_windows,
    default_window_chunk,
    pad_sequence,
    plan_windows,
)

__all__ = ["fit_group", "fit_to_trackers_many", "pack_windows", "predict_sequences", "sample_sequences",
           "smooth_many"]

skeleton_parents = np.asarray(skeleton.SMPL_PARENTS)
FIT_CHUNK = 256  # frames per tracker-fit call
FIT_GROUP = 16  # sequences vmapped together in the tracker fit


def _devices(devices):
    return list(jax.local_devices() if devices is None else devices)


def _put(tree, device):
    return jax.device_put(tree, device)


# --------------------------------------------------------------------------- sampling


@functools.partial(jax.jit, static_argnames=("shape",))
def _normal(key, shape):
    return jax.random.normal(key, shape, jnp.float32)


def _init_noise(key, frames: int, frame_shape) -> tuple[jax.Array, jax.Array]:
    """(initial noise (frames, J, C), step key) exactly as inference._sample_body draws them."""
    key_init, key_steps = jax.random.split(key)
    return _normal(key_init, (frames,) + tuple(frame_shape)), key_steps


def pack_windows(lengths: Sequence[int], window: int, stride: int, group_windows: int):
    """Groups of sequence indices whose real windows together are <= group_windows (a longer
    sequence alone), in order. Returns [(indices, plans)]."""
    groups, cur, cur_plans, used = [], [], [], 0
    for i, t in enumerate(lengths):
        plan = plan_windows(int(t), window, stride, window_chunk=group_windows)
        if cur and used + plan.num_windows > group_windows:
            groups.append((cur, cur_plans))
            cur, cur_plans, used = [], [], 0
        cur.append(i)
        cur_plans.append(plan)
        used += plan.num_windows
    if cur:
        groups.append((cur, cur_plans))
    return groups


def sample_sequences(
    params,
    model_config,
    sparses: Sequence[np.ndarray],
    keys: Sequence[jax.Array],
    *,
    steps: int = 50,
    stride: int = 20,
    sampler: str = "official",
    diffusion_config: DiffusionConfig | None = None,
    group_windows: int | None = None,
    devices=None,
) -> list[np.ndarray]:
    """`inference.sample_sequence(params, model_config, sparses[i], keys[i], steps=..,
    stride=.., sampler=..)` for every i, packed (module docstring); list of (T_i, J, C)."""
    dc = diffusion_config
    if dc is None:
        dc = DiffusionConfig(learn_sigma=bool(getattr(model_config, "learn_sigma", True)))
    sparses = [inf._check_sparse(s, model_config.cond_dim) for s in sparses]
    apply_fn = models.sampler_apply(model_config)
    window = int(model_config.window)
    frame_shape = (int(model_config.num_joints), int(model_config.feats))
    cap = default_window_chunk() if group_windows is None else int(group_windows)
    probe = inf.step_options(apply_fn, sampler, steps, eta=0.0, clip_x0=True,
                             diffusion_config=dc, window=window, chunk=1,
                             final_estimate=dc.predict == "x0")
    fusion = dc.fusion  # the model's window fusion ("step" official, "taper", "end")
    if probe.may_add_noise or fusion == "end":  # per-state noise / independent windows: keep
        return [np.asarray(inf.sample_sequence(params, model_config, s, k, steps=steps,
                                               stride=stride, sampler=sampler,
                                               diffusion_config=dc))
                for s, k in zip(sparses, keys)]  # each sequence's own program
    sched = inf._schedule(dc, steps)
    devs = _devices(devices)
    pending = []
    groups = pack_windows([len(s) for s in sparses], window, stride, cap)
    for g, (idx, plans) in enumerate(groups):
        starts, counts, sp, init, spans, offset = [], [], [], [], [], 0
        for i, plan in zip(idx, plans):
            eff = plan.num_frames + plan.front_pad  # frames the real windows cover
            noise, _ = _init_noise(keys[i], plan.padded_frames, frame_shape)
            starts.append(plan.starts[:plan.num_windows] + offset)
            counts.append(plan.counts[:eff])
            sp.append(pad_sequence(sparses[i], plan)[:eff])
            init.append(np.asarray(noise)[:eff])
            spans.append((offset + plan.front_pad, plan.num_frames))
            offset += eff
        n = sum(p.num_windows for p in plans)
        last = g == len(groups) - 1
        # full groups: cap windows (one shape); the last one, or one long sequence, a bucket
        n_pad = bucket_windows(n) if (last or n > cap) else cap
        f_pad = bucket_windows(offset)  # frames, rounded like window counts (<= 12.5%)
        chunk = n_pad if n_pad <= cap else _largest_divisor_at_most(n_pad, cap)
        all_starts = np.zeros(n_pad, np.int32)
        all_starts[:n] = np.concatenate(starts)
        weights = np.zeros(n_pad, np.float32)
        weights[:n] = 1.0
        cnt = np.zeros(f_pad, np.float32)
        cnt[:offset] = np.concatenate(counts)
        state = np.zeros((f_pad,) + frame_shape, np.float32)
        state[:offset] = np.concatenate(init)
        cond = np.zeros((f_pad, sparses[0].shape[1]), np.float32)
        cond[:offset] = np.concatenate(sp)
        opts = inf.step_options(apply_fn, sampler, steps, eta=0.0, clip_x0=True,
                                diffusion_config=dc, window=window, chunk=chunk,
                                final_estimate=dc.predict == "x0")
        dev = devs[g % len(devs)]
        out = inf._sample_core(apply_fn, _put(params, dev), _put(sched, dev), _put(state, dev),
                               _put(cond, dev), _put(all_starts, dev), _put(weights, dev),
                               _put(cnt, dev), _put(keys[idx[0]], dev), opts=opts,
                               fusion=fusion, frame_shape=frame_shape)
        pending.append((idx, spans, out))  # dispatched: devices run while we pack the next
    result: list[np.ndarray | None] = [None] * len(sparses)
    for idx, spans, out in pending:
        host = np.asarray(out)
        for i, (start, frames) in zip(idx, spans):
            result[i] = host[start:start + frames]
    return result  # type: ignore[return-value]


# --------------------------------------------------------------------------- smoothing


@functools.partial(jax.jit, static_argnames=("sigma",))
def _smooth_batch(x, sigma: float):
    taps = gaussian_kernel(sigma)
    r = taps.size // 2
    t = x.shape[1]
    padded = jnp.concatenate([jnp.repeat(x[:, :1], r, axis=1), x,
                              jnp.repeat(x[:, -1:], r, axis=1)], axis=1)
    mean = sum(float(w) * padded[:, i:i + t] for i, w in enumerate(taps))
    return rotations.matrix_to_sixd(rotations.sixd_to_matrix(mean))


def _pow2(n: int, floor: int = 1) -> int:
    return max(floor, 1 << max(n - 1, 0).bit_length())


def smooth_many(seqs: Sequence[np.ndarray], sigma: float, *, devices=None) -> list[np.ndarray]:
    """`smoothing.smooth_rotations(seqs[i], sigma)` for every i, in one vmapped program per
    power-of-two (count, length) bucket (padding: each sequence's last frame, which the
    filter's edge padding repeats anyway)."""
    taps = gaussian_kernel(float(sigma))
    if taps.size == 1 or not seqs:
        return [np.asarray(s, np.float32) for s in seqs]
    length = _pow2(max(len(s) for s in seqs), 16)
    batch = np.stack([np.asarray(s, np.float32)[np.minimum(np.arange(length), len(s) - 1)]
                      for s in seqs])
    size = _pow2(len(seqs))
    batch = np.concatenate([batch, np.repeat(batch[:1], size - len(seqs), axis=0)])
    out = np.asarray(_smooth_batch(_put(batch, _devices(devices)[0]), float(sigma)))
    return [out[i, :len(s)] for i, s in enumerate(seqs)]


# --------------------------------------------------------------------------- tracker fit


# The upper chain below spine2 (joint 6): every joint whose position the fit's residual reads
# (head 15, wrists 20 / 21) or whose rotation it corrects (FIT_JOINTS), by tree level.
_SPINE2, _LEVELS = 6, ((9,), (12, 13, 14), (15, 16, 17), (18, 19), (20, 21))
_FIT_INDEX = {j: k for k, j in enumerate(tf.FIT_JOINTS)}


def _chain_residual(delta_flat, rot, base, offsets, tracked_pos, opts):
    """tracker_fit._residual of one frame, with the forward kinematics of the joints the
    correction cannot move (pelvis .. spine2: `base` = their global rotation and position of
    spine2) done once a frame instead of in every Gauss-Newton iteration and tangent; the
    same products in the same order for the joints it can move."""
    r6, p6 = base
    corr = rot[np.asarray(tf.FIT_JOINTS)] @ rotations.axis_angle_to_matrix(
        delta_flat.reshape(len(tf.FIT_JOINTS), 3))  # corrected local rotations (8, 3, 3)
    glob, pos = {_SPINE2: r6}, {_SPINE2: p6}
    for level in _LEVELS:
        for j in level:
            parent = int(skeleton_parents[j])
            pos[j] = pos[parent] + (glob[parent] @ offsets[j][:, None])[:, 0]
            if j in _FIT_INDEX:
                glob[j] = glob[parent] @ corr[_FIT_INDEX[j]]
    head = pos[15]
    wrists = jnp.stack([pos[20] - head + tracked_pos[0], pos[21] - head + tracked_pos[0]])
    err = (wrists - tracked_pos[1:]).reshape(-1) / opts.pos_scale
    return jnp.concatenate([err, delta_flat / opts.prior_scale])


def _gauss_newton_chain(d, rot, base, offsets, tracked_pos, opts):
    n = d.shape[0]

    def step(d, _):
        r = _chain_residual(d, rot, base, offsets, tracked_pos, opts)
        jac = jax.jacfwd(_chain_residual)(d, rot, base, offsets, tracked_pos, opts)
        d = d - jnp.linalg.solve(jac.T @ jac + 1e-6 * jnp.eye(n, dtype=d.dtype), jac.T @ r)
        return d, None

    d, _ = jax.lax.scan(step, d, None, length=opts.steps)
    return d


def _fit_chunk_one(local_6d, sparse, offsets, d0, opts: tf.TrackerFit):
    """fit_frames on one chunk of one sequence, started from correction d0; (out, last d)."""
    rot = rotations.sixd_to_matrix(local_6d)
    tracked_rot, tracked_pos = tf._tracked(sparse)
    d_last = d0
    if opts.steps:
        glob, pos = kinematics.forward_kinematics(rot, offsets)  # the fixed part, once
        base = (glob[:, _SPINE2], pos[:, _SPINE2])

        def frame(d_prev, xs):
            d = _gauss_newton_chain(d_prev, xs[0], xs[1], offsets, xs[2], opts)
            return d, d

        d_last, delta = jax.lax.scan(frame, d0, (rot, base, tracked_pos))
        rot = jax.vmap(tf._posed)(rot, delta.reshape(rot.shape[0], len(tf.FIT_JOINTS), 3))
    if opts.orient:
        rot = tf._orient(rot, tracked_rot, offsets)
    return rotations.matrix_to_sixd(rot), d_last


@functools.partial(jax.jit, static_argnames=("opts",))
def _fit_chunk(local_6d, sparse, offsets, d0, opts: tf.TrackerFit):
    """(B, C, 22, 6), (B, C, 54), (22, 3), (B, 3 len(FIT_JOINTS)) -> (out, last d)."""
    return jax.vmap(_fit_chunk_one, (0, 0, None, 0, None))(local_6d, sparse, offsets, d0, opts)


def fit_group(count: int, most: int = FIT_GROUP) -> int:
    """Sequences per tracker-fit group for `count` sequences: at most `most`, the groups as
    even as possible (40 sequences: 3 groups of 14, not 16 + 16 + 8 padded to 16)."""
    groups = -(-max(count, 1) // most)
    return -(-max(count, 1) // groups)


def _warm_fit(rest_offsets, devices, *, options: tf.TrackerFit = tf.TrackerFit(),
              chunk: int = FIT_CHUNK, group: int = FIT_GROUP) -> threading.Thread:
    """Compiles the fit's program for every device in a background thread (one call on a
    chunk of zeros per device, through jit's cache), so that its compile overlaps the sampling
    that comes first; join() before fitting."""
    offsets = tf._offsets(rest_offsets)
    shapes = ((group, chunk, 22, 6), (group, chunk, 54), (group, 3 * len(tf.FIT_JOINTS)))

    def run():
        for dev in _devices(devices):
            z = [_put(np.zeros(shp, np.float32), dev) for shp in shapes]
            z[0] = z[0].at[..., 0].set(1.0).at[..., 4].set(1.0)  # identity rotations
            jax.block_until_ready(_fit_chunk(z[0], z[1], _put(offsets, dev), z[2], options))

    thread = threading.Thread(target=run, name="tracker-fit-compile", daemon=True)
    thread.start()
    return thread


def fit_to_trackers_many(seqs: Sequence[np.ndarray], sparses: Sequence[np.ndarray],
                         rest_offsets=None, *, options: tf.TrackerFit = tf.TrackerFit(),
                         chunk: int = FIT_CHUNK, group: int = FIT_GROUP,
                         devices=None) -> list[np.ndarray]:
    """`tracker_fit.fit_to_trackers(seqs[i], sparses[i], rest_offsets)` for every i (module
    docstring): sequences sorted by length and vmapped `group` at a time, frames in chunks."""
    if not seqs:
        return []
    offsets = tf._offsets(rest_offsets)
    devs = _devices(devices)
    lengths = [len(s) for s in seqs]
    for s, sp in zip(seqs, sparses):
        tf._check(np.asarray(s), sp)
    order = np.argsort(lengths, kind="stable")
    groups = [order[i:i + group] for i in range(0, len(order), group)]
    running = []
    for g, members in enumerate(groups):
        dev = devs[g % len(devs)]
        count = -(-max(lengths[m] for m in members) // chunk)
        rows = list(members) + [members[0]] * (group - len(members))  # whole groups
        idx = [np.minimum(np.arange(count * chunk), lengths[m] - 1) for m in rows]
        pose = np.stack([np.asarray(seqs[m], np.float32)[ix] for m, ix in zip(rows, idx)])
        sig = np.stack([np.asarray(sparses[m], np.float32)[ix] for m, ix in zip(rows, idx)])
        d = _put(jnp.zeros((group, 3 * len(tf.FIT_JOINTS)), jnp.float32), dev)
        off = _put(offsets, dev)
        parts = []
        for c in range(count):  # the carry goes from chunk to chunk on the device
            sl = slice(c * chunk, (c + 1) * chunk)
            out, d = _fit_chunk(_put(pose[:, sl], dev), _put(sig[:, sl], dev), off, d, options)
            parts.append(out)
        running.append((members, parts))
    result: list[np.ndarray | None] = [None] * len(seqs)
    for members, parts in running:
        full = np.concatenate([np.asarray(p) for p in parts], axis=1)
        for row, m in enumerate(members):
            result[m] = full[row, :lengths[m]]
    return result  # type: ignore[return-value]


# --------------------------------------------------------------------------- both kinds


def predict_sequences(
    params,
    config,
    sparses: Sequence[np.ndarray],
    keys: Sequence[jax.Array],
    *,
    steps: int = 50,
    stride: int | None = None,
    sampler: str = "official",
    ik_steps: int = 0,
    rest_offsets=None,
    fit_trackers: bool = False,
    smooth_sigma: float = 0.0,
    group_windows: int | None = None,
    devices=None,
) -> list[np.ndarray]:
    """`inference.predict_sequence(params, config, sparses[i], keys[i], ...)` for every i
    (same options), batched as the module docstring says; list of (T_i, 22, 6) float32."""
    if len(sparses) != len(keys):
        raise ValueError(f"{len(sparses)} sequences but {len(keys)} keys")
    model = getattr(config, "model", config)
    diffusion = getattr(config, "diffusion", None) if model is not config else None
    sparses = [tracking.check_sparse(s, where=f"sequence {i}", dim=model.cond_dim)
               for i, s in enumerate(sparses)]
    if not sparses:
        return []
    group = fit_group(len(sparses))
    warm = _warm_fit(rest_offsets, devices, group=group) if fit_trackers else None
    if models.is_denoiser(model):
        out = sample_sequences(
            params, model, sparses, keys, steps=steps,
            stride=inf.default_stride(model.window) if stride is None else stride,
            sampler=sampler, diffusion_config=diffusion, group_windows=group_windows,
            devices=devices)
    else:  # regressors: already a few bucketed shapes per sequence
        out = []
        for s in sparses:
            o = inf.regress_sequence(params, model, s)
            if ik_steps:
                o = inf.ik_refine(o, s, rest_offsets, steps=ik_steps)
            out.append(np.asarray(o))
    if smooth_sigma:
        out = smooth_many(out, smooth_sigma, devices=devices)
    if fit_trackers:
        warm.join()
        out = fit_to_trackers_many(out, sparses, rest_offsets, group=group, devices=devices)
    return [np.asarray(o, np.float32) for o in out]

