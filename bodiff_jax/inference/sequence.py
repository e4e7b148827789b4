"""Inference over whole sequences: `sample_sequence` (diffusion), `regress_sequence`
(regressors), `predict_sequence` (either); online streaming is `inference.streamer`'s.

`sample_sequence` places overlapping W-frame windows (stride 20 by default) over a sparse
signal (T, 54) so that every frame is covered (the last window aligned to the end, a sequence
shorter than W padded at the front with copies of its first frame), and runs one jitted
program: a `lax.scan` over the reverse diffusion steps with per-step fusion of the windows
(diffusion/sampler.py). With sampler="official" and steps=N it reproduces the official test
script's "ddimN" run (docs/REFERENCE.md section 9; 49 reverse steps for N = 50); where the
official script
drops up to 19 tail frames, this covers them with one extra end-aligned window, so for
T = 41 + 20 k both agree exactly.

The jitted core is cached by jax.jit per (window-count bucket, static options): lengths
whose window counts share a bucket (sampler.bucket_windows) reuse one compile.

Lower level: `sample_with_apply(apply_fn, params, sparse, key, ...)` takes any hashable
pure `apply_fn(params, x_t (B, W, J, C), t (B,), sparse (B, W, S)) -> (B, W, J, 2C)`
(tests use fake denoisers there). An apply_fn with a `bind(params, sparse (T, S),
timesteps (N,)) -> (model_fn, features (T, F))` method gets a whole run at once: the sampler
then gathers `features` per window instead of the sparse signal and calls model_fn(x_w, t,
features_w). `models.sampler_apply(config)` gives the model's fast path where it has one
(the DiT's `dit_fast.FastDiTApply` binds that way: folded weights, the condition term once per
sequence frame, the adaLN modulations once per respaced timestep); `fast=False` selects
`models.DenoiseApply` (models.denoise on every call).

Regressors (AvatarPoser) predict a whole sequence with `regress_sequence` (one causal window a
frame, or stride-W windows), optionally refined by `ik_refine`; `predict_sequence` serves
both kinds. The window plans are bodiff_jax/inference/window_plan.py's.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking
from bodiff_jax import models
from bodiff_jax.diffusion import sampler as sampler_lib
from bodiff_jax.diffusion.schedule import DiffusionConfig, Schedule, sampling_schedule
from bodiff_jax.inference.smoothing import smooth_rotations
from bodiff_jax.inference.tracker_fit import fit_to_trackers
from bodiff_jax.inference.window_plan import pad_sequence, plan_windows, unpad_sequence


def _bind(apply_fn, params, sparse, timesteps):
    """(model_fn(x_w, t, s_w), per-frame features) for a sampling run of apply_fn."""
    if hasattr(apply_fn, "bind"):
        return apply_fn.bind(params, sparse, timesteps)
    return (lambda x_t, t, s: apply_fn(params, x_t, t, s)), sparse


@functools.lru_cache(maxsize=64)
def _schedule(config: DiffusionConfig, steps: int) -> Schedule:
    return sampling_schedule(config, steps)


SAMPLE_STATIC = ("apply_fn", "opts", "fusion", "frame_shape")


def _sample_body(
    apply_fn,
    params,
    sched,
    init,
    sparse,
    starts,
    weights,
    counts,
    key,
    *,
    opts,
    fusion,
    frame_shape,
):
    """The whole reverse process of one sequence. init (T_pad, J, C) or None (then drawn
    here from key, as are the step noises); sparse (T_pad, S); frame_shape (J, C); see
    sampler.sample_fused."""
    key_init, key_steps = jax.random.split(key)
    if init is None:
        init = jax.random.normal(key_init, (sparse.shape[0],) + frame_shape, jnp.float32)
    model_fn, features = _bind(apply_fn, params, sparse, sched.timestep_map)
    return sampler_lib.run_sampler(
        model_fn, sched, init, features, starts, weights, counts, key_steps, opts, fusion=fusion
    )


# The jitted core, one compile per (window-count bucket, static options); tests wrap
# _sample_body with chex.assert_max_traces to check that.
_sample_core = jax.jit(_sample_body, static_argnames=SAMPLE_STATIC)


def compiled_count() -> int:
    """How many programs the whole-sequence sampler holds compiled (benchmarks report it)."""
    return int(_sample_core._cache_size())


def step_options(apply_fn, sampler: str, steps: int, *, eta: float, clip_x0: bool,
                 diffusion_config: DiffusionConfig, window: int,
                 chunk: int, final_estimate: bool = False) -> sampler_lib.StepOptions:
    """The sampler's static StepOptions for one run of `apply_fn` (shared_t when the apply_fn
    says it takes one () timestep for the whole batch; final_estimate: see StepOptions)."""
    num_reverse = sampler_lib.num_reverse_steps(sampler, steps)
    return sampler_lib.StepOptions(
        rule=sampler,
        num_reverse=num_reverse,
        eta=float(eta),
        clip_x0=bool(clip_x0),
        learn_sigma=diffusion_config.learn_sigma,
        predict=diffusion_config.predict,
        window=window,
        chunk=chunk,
        shared_t=bool(getattr(apply_fn, "shared_t", False)),
        final_estimate=bool(final_estimate and num_reverse >= 2),
    )


def _check_sparse(sparse, cond_dim: int) -> np.ndarray:
    return tracking.check_sparse(sparse, where="sparse", dim=cond_dim)


def sample_with_apply(
    apply_fn: Callable,
    params,
    sparse,
    key: jax.Array,
    *,
    window: int = 41,
    joints: int = 22,
    feats: int = 6,
    cond_dim: int | None = None,
    steps: int = 50,
    stride: int = 20,
    sampler: str = "official",
    eta: float = 0.0,
    init_noise=None,
    clip_x0: bool = True,
    fusion: str = "step",
    window_chunk: int | None = None,
    diffusion_config: DiffusionConfig | None = None,
) -> jax.Array:
    """`sample_sequence` for any hashable apply_fn(params, x_t, t, sparse); (T, J, feats)."""
    dc = DiffusionConfig() if diffusion_config is None else diffusion_config
    if fusion not in sampler_lib.FUSIONS:
        raise ValueError(f"fusion must be one of {sampler_lib.FUSIONS}, got {fusion!r}")
    sparse = _check_sparse(sparse, np.shape(sparse)[-1] if cond_dim is None else cond_dim)
    num_frames = sparse.shape[0]
    plan = plan_windows(num_frames, window, stride, window_chunk=window_chunk)
    opts = step_options(apply_fn, sampler, steps, eta=eta, clip_x0=clip_x0,
                        diffusion_config=dc, window=window, chunk=plan.chunk,
                        final_estimate=dc.predict == "x0")
    shape = (num_frames, joints, feats)
    init = None
    if init_noise is not None:
        if np.shape(init_noise) != shape:
            raise ValueError(f"init_noise must have shape {shape}, got {np.shape(init_noise)}")
        init = pad_sequence(init_noise, plan)  # front copies of frame 0
    out = _sample_core(
        apply_fn,
        params,
        _schedule(dc, steps),
        init,
        pad_sequence(sparse, plan),
        plan.starts,
        plan.weights,
        plan.counts,
        key,
        opts=opts,
        fusion=fusion,
        frame_shape=(joints, feats),
    )
    chex.assert_shape(out, (plan.padded_frames, joints, feats))
    return unpad_sequence(out, plan)


def sample_sequence(
    params,
    model_config,
    sparse,
    key: jax.Array,
    *,
    steps: int = 50,
    stride: int = 20,
    sampler: str = "official",
    eta: float = 0.0,
    init_noise=None,
    clip_x0: bool = True,
    fusion: str | None = None,
    window_chunk: int | None = None,
    diffusion_config: DiffusionConfig | None = None,
    fast: bool = True,
    compute_dtype: str = "float32",
) -> jax.Array:
    """Sample local 6D rotations (T, 22, 6) for a sparse signal (T, 54).

    steps: respaced steps ("ddim{steps}"; the official sampler runs floor(999 steps / 1000)
        of them). stride: frames between window starts (W = model_config.window).
    sampler: "official" | "ddim" | "ddpm"; eta: DDIM's noise scale.
    init_noise: (T, 22, 6) starting noise (default: drawn from key); clip_x0: clip the
        predicted x0 to [-1, 1] at every step. fusion: "step" (official, fuse every step),
        "taper" (fuse every step, Hann-weighted within each window) or "end" (windows
        independent, averaged at the end); None: the diffusion config's. window_chunk: windows
        per network
        call (default 256 on CPU, 2048 on an accelerator; lower it to save memory).
    fast: a DiT runs on folded weights with the condition term computed once per sequence
        and the adaLN modulations once per step (FastDiTApply; equal to the reference path
        up to float32 rounding); False runs `models.denoise` per call (any denoiser).
    compute_dtype: "float32" or "bfloat16" GEMM operands on the fast path (bfloat16: about
        1.6x faster on AVX512-BF16 CPUs, ~1e-3 relative error per forward).
    """
    sparse = _check_sparse(sparse, model_config.cond_dim)  # before the model lookup
    if diffusion_config is None:  # the official process, with the model's own output layout
        diffusion_config = DiffusionConfig(
            learn_sigma=bool(getattr(model_config, "learn_sigma", True)))
    if fusion is None:
        fusion = diffusion_config.fusion
    return sample_with_apply(
        models.sampler_apply(model_config, fast=fast, compute_dtype=compute_dtype),
        params,
        sparse,
        key,
        window=model_config.window,
        joints=model_config.num_joints,
        feats=model_config.feats,
        cond_dim=model_config.cond_dim,
        steps=steps,
        stride=stride,
        sampler=sampler,
        eta=eta,
        init_noise=init_noise,
        clip_x0=clip_x0,
        fusion=fusion,
        window_chunk=window_chunk,
        diffusion_config=diffusion_config,
    )


# --------------------------------------------------------------------------- regressors


def regressor_window_rows(num_frames: int, config):
    """Static plan over a sequence of `num_frames`: rows (n, W) int64, the sparse frames of
    each window, and for predict="sequence" (win (T,), off (T,)), the window and position in it
    that give each frame (None for "last", whose window t gives frame t)."""
    t, w = num_frames, config.window
    if config.predict == "last":  # window t = frames t-W+1 .. t, frame 0 repeated before 0
        return np.maximum(np.arange(t)[:, None] - (w - 1) + np.arange(w)[None, :], 0), None
    padded = max(t, w)  # a sequence shorter than W is padded at the front with frame 0
    n = -(-padded // w)
    starts = np.minimum(np.arange(n) * w, padded - w)  # stride W, the last one ends at the end
    frames = np.arange(padded - t, padded)  # the real frames, in padded coordinates
    win = np.minimum(frames // w, n - 1)
    rows = np.maximum(starts[:, None] + np.arange(w)[None, :] - (padded - t), 0)  # (n, W)
    return rows, (win, frames - starts[win])


def pow2_bucket(n: int, chunk: int) -> int:
    """Batch size for n items: the power of two >= n, at most `chunk` (few distinct shapes)."""
    return min(chunk, 1 << max(n - 1, 0).bit_length())


def _traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


@functools.partial(jax.jit, static_argnames=("config",))
def _regress_windows(params, config, windows: jax.Array) -> jax.Array:
    return models.regress(params, config, windows)


def regress_sequence(params, config, sparse: jax.typing.ArrayLike, *,
                     chunk: int = 256) -> jax.Array:
    """Poses of a whole sequence: sparse (T, 54) -> local 6D (T, 22, 6) float32.

    "last": frame t is predicted from frames t-W+1 .. t (causal; frames before 0 repeat
    frame 0). "sequence": stride-W windows, the final one shifted back to end at frame T-1 (a
    sequence shorter than W is padded at the front with frame 0), each frame taken from the
    first window that covers it.

    The windows are gathered on the host and run in batches of up to `chunk` windows (powers
    of two), so sequences of any length share a handful of compiled shapes. Under jit (traced
    inputs) the same computation runs as one traced `lax.map` instead.
    """
    tracking.check_sparse(sparse, where="regress_sequence(sparse)", dim=config.cond_dim)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    rows, plan = regressor_window_rows(int(np.shape(sparse)[0]), config)
    n, w = rows.shape
    if _traced(params, sparse):
        windows = jnp.take(jnp.asarray(sparse), jnp.asarray(rows), axis=0)  # (n, W, 54)
        out = jax.lax.map(lambda s: models.regress(params, config, s[None])[0], windows,
                          batch_size=min(chunk, n))
        return out if plan is None else out[jnp.asarray(plan[0]), jnp.asarray(plan[1])]
    host = np.asarray(sparse, np.float32)
    size = pow2_bucket(n, chunk)
    count = -(-n // size)
    rows = np.concatenate([rows, np.zeros((count * size - n, w), rows.dtype)])  # whole batches
    out = np.concatenate([
        np.asarray(_regress_windows(params, config, host[rows[i * size:(i + 1) * size]]))
        for i in range(count)])[:n]  # (n, 22, 6) | (n, W, 22, 6)
    return jnp.asarray(out if plan is None else out[plan[0], plan[1]])  # (T, 22, 6)


# --------------------------------------------------------------------------- hand IK


ARM_JOINTS: tuple[int, ...] = (13, 14, 16, 17, 18, 19)  # collars, shoulders, elbows (L, R)


@functools.partial(jax.jit, static_argnames=("method",))
def _ik_jit(local_6d, sparse, rest_offsets, lr, steps, method: str):
    rot = rotations.sixd_to_matrix(local_6d, method=method)  # (T, 22, 3, 3)
    tracked = sparse[:, tracking.SPARSE_POS].reshape(sparse.shape[0], 3, 3)  # (T, 3, 3) head, lw, rw
    arm = np.asarray(ARM_JOINTS)

    def posed(delta):  # delta (T, 6, 3) axis-angle applied after each arm joint's rotation
        return rot.at[:, arm].set(rot[:, arm] @ rotations.axis_angle_to_matrix(delta))

    def loss(delta):
        _, pos = kinematics.forward_kinematics(posed(delta), rest_offsets)  # (T, 22, 3)
        pos = tracking.head_align(pos, tracked[:, 0])  # the head on the tracked head
        err = pos[:, list(skeleton.HAND_JOINTS)] - tracked[:, 1:]  # (T, 2, 3)
        return jnp.sum(err * err)  # frames are independent: a sum keeps per-frame gradients

    opt = optax.adam(lr)
    delta = jnp.zeros((rot.shape[0], arm.size, 3), rot.dtype)

    def step(_, carry):
        delta, state = carry
        grads = jax.grad(loss)(delta)
        updates, state = opt.update(grads, state, delta)
        return optax.apply_updates(delta, updates), state

    # a traced step count: one compile serves every `steps`
    delta, _ = jax.lax.fori_loop(0, steps, step, (delta, opt.init(delta)))
    return rotations.matrix_to_sixd(posed(delta))


def ik_refine(local_6d: jax.typing.ArrayLike, sparse: jax.typing.ArrayLike,
              rest_offsets: jax.typing.ArrayLike | None = None, *, steps: int = 5,
              lr: float = 0.02, method: str = "gram_schmidt", chunk: int = 1024) -> jax.Array:
    """Moves the arm joints (collars, shoulders, elbows: 13, 14, 16, 17, 18, 19) so the
    wrists approach the tracked controllers; returns refined local 6D (T, 22, 6).

    local_6d (T, 22, 6) predicted local rotations; sparse (T, 54) whose columns 36:45 are the
    tracked head, left-wrist and right-wrist world positions; rest_offsets (22, 3) (default:
    the SMPL default skeleton). The body is placed with its head on the tracked head, then
    `steps` Adam steps (learning rate `lr`, radians) on an axis-angle correction applied after
    each arm joint's local rotation minimise the squared wrist error. Every joint is returned
    as an orthonormal 6D (decoded with `method`); joints off the arm chain keep their rotation.
    Frames run in chunks of up to `chunk` (one compile for any T); jit-able as well.
    """
    local_6d = jnp.asarray(local_6d)
    sparse = jnp.asarray(sparse, local_6d.dtype)
    if local_6d.ndim != 3 or local_6d.shape[1:] != (skeleton.NUM_JOINTS, 6):
        raise ValueError(f"local_6d must have shape (T, 22, 6), got {local_6d.shape}")
    tracking.check_sparse(sparse, where="ik_refine(sparse)", frames=local_6d.shape[0])
    if isinstance(steps, int) and steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    offsets = jnp.asarray(skeleton.default_rest_offsets() if rest_offsets is None
                          else rest_offsets, local_6d.dtype)
    if offsets.shape != (skeleton.NUM_JOINTS, 3):
        raise ValueError(f"rest_offsets must have shape (22, 3), got {offsets.shape}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    lr = jnp.asarray(lr, local_6d.dtype)
    steps = jnp.asarray(steps, jnp.int32)
    if _traced(local_6d, sparse, offsets, lr, steps):
        return _ik_jit(local_6d, sparse, offsets, lr, steps, method)
    # Frames are independent (Adam is elementwise, the loss a sum over frames): run fixed-size
    # chunks, the last one padded by repeating its final frame, so any T reuses one compile.
    t = local_6d.shape[0]
    size = pow2_bucket(t, chunk)
    count = -(-t // size)
    idx = np.minimum(np.arange(count * size), t - 1)
    pose_h, sparse_h = np.asarray(local_6d)[idx], np.asarray(sparse)[idx]
    out = np.concatenate([
        np.asarray(_ik_jit(pose_h[i * size:(i + 1) * size], sparse_h[i * size:(i + 1) * size],
                           offsets, lr, steps, method)) for i in range(count)])
    return jnp.asarray(out[:t])


# --------------------------------------------------------------------------- both kinds


def default_stride(window: int) -> int:
    """Frames between window starts: 20 at W = 41 (the paper), else half a window."""
    return 20 if window == 41 else max(1, window // 2)


def predict_sequence(
    params,
    config,
    sparse,
    key: jax.Array,
    *,
    steps: int = 50,
    stride: int | None = None,
    sampler: str = "official",
    ik_steps: int = 0,
    rest_offsets=None,
    fit_trackers: bool = False,
    smooth_sigma: float = 0.0,
) -> jax.Array:
    """Local 6D rotations (T, 22, 6) for a sparse signal (T, 54), whatever the model.

    config: an ExperimentConfig (its diffusion config is used) or a bare model config.
    Denoisers: `sample_sequence(..., steps, stride, sampler)` (key drives the noise; stride
    None = default_stride(W)). Regressors: `regress_sequence` (deterministic; key unused),
    then `ik_steps` steps of hand IK refinement when > 0 (with `rest_offsets`, default
    skeleton if None). fit_trackers: afterwards put the wrists on the tracked controllers and
    the head and wrists at the tracked orientations (`tracker_fit.fit_to_trackers`).
    smooth_sigma: before the fit, a Gaussian filter over frames of this width (frames; 0 =
    off; `smoothing.smooth_rotations`).
    """
    model = getattr(config, "model", config)
    diffusion = getattr(config, "diffusion", None) if model is not config else None
    sparse = jnp.asarray(sparse, jnp.float32)
    if not models.is_denoiser(model):
        out = regress_sequence(params, model, sparse)
        if ik_steps:
            out = ik_refine(out, sparse, rest_offsets, steps=ik_steps)
    else:
        out = sample_sequence(
            params, model, sparse, key, steps=steps,
            stride=default_stride(model.window) if stride is None else stride,
            sampler=sampler, diffusion_config=diffusion)
    if smooth_sigma:
        out = smooth_rotations(out, smooth_sigma)
    if fit_trackers:
        out = fit_to_trackers(out, sparse, rest_offsets)
    return out
