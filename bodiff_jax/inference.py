"""Inference: whole sequences (`sample_sequence`) and online streaming (`Streamer`).

`sample_sequence` places overlapping W-frame windows (stride 20 by default) over a sparse
signal (T, 54) so that every frame is covered (the last window aligned to the end, a sequence
shorter than W padded at the front with copies of its first frame), and runs one jitted
program: a `lax.scan` over the reverse diffusion steps with per-step fusion of the windows
(diffusion/sampler.py). With sampler="official" and steps=N it reproduces the official test
script's "ddimN" run (REFERENCE §9; 49 reverse steps for N = 50); where the official script
drops up to 19 tail frames, this covers them with one extra end-aligned window, so for
T = 41 + 20 k both agree exactly.

The jitted core is cached by jax.jit per (window-count bucket, static options): lengths
whose window counts share a bucket (sampler.bucket_windows) reuse one compile.

Lower level: `sample_with_apply(apply_fn, params, sparse, key, ...)` takes any hashable
pure `apply_fn(params, x_t (B, W, J, C), t (B,), sparse (B, W, S)) -> (B, W, J, 2C)`
(tests use fake denoisers there). An apply_fn with a `bind(params, sparse (T, S),
timesteps (N,)) -> (model_fn, features (T, F))` method gets a whole run at once: the sampler
then gathers `features` per window instead of the sparse signal and calls model_fn(x_w, t,
features_w). `FastDiTApply` (the default for a DiT, see models/dit_fast.py) binds that way:
folded weights, the condition term once per sequence frame, the adaLN modulations once per
respaced timestep; `fast=False` selects `DenoiseApply` (models.denoise on every call).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.diffusion import sampler as sampler_lib
from bodiff_jax.diffusion.losses import q_sample
from bodiff_jax.diffusion.schedule import DiffusionConfig, Schedule, sampling_schedule

# Number of times each jitted core was traced (compiled), keyed by its name; for tests.
TRACE_COUNTS: collections.Counter = collections.Counter()


@dataclasses.dataclass(frozen=True)
class DenoiseApply:
    """Hashable `apply_fn` for `models.denoise` with a fixed (hashable) model config (the
    reference path: every call runs the whole network from the raw sparse signal)."""

    config: Any

    def __call__(self, params, x_t, t, sparse):
        from bodiff_jax import models

        return models.denoise(params, self.config, x_t, t, sparse)


COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# Above this, FastDiTApply computes the condition term per window chunk instead of once per
# sequence (64 MiB: T ~ 43,000 frames at width 384; a one-hour sequence would need 330 MiB).
COND_TABLE_MAX_BYTES = 64 * 2**20


@dataclasses.dataclass(frozen=True)
class FastDiTApply:
    """The DiT on inference-prepared weights (models/dit_fast.py), the samplers' default.

    Besides being an `apply_fn`, it can `bind` a whole sampling run: the weights are folded
    once (`prepare`), the condition term is computed once per sequence frame, and the adaLN
    modulations once per respaced timestep; each step then runs only the x_t-dependent
    part of the network on all windows. compute_dtype "bfloat16" runs the GEMMs with
    bfloat16 operands (float32 accumulation; see dit_fast.prepare_inference).
    """

    config: Any
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"compute_dtype must be one of {sorted(COMPUTE_DTYPES)}, got {self.compute_dtype!r}"
            )

    def prepare(self, params, timesteps):
        """params (init_params layout) -> dit_fast.SamplerWeights (folded weights and the
        modulations of `timesteps` (N,)); already prepared weights pass through."""
        from bodiff_jax.models import dit_fast

        if isinstance(params, dit_fast.SamplerWeights):
            return params
        dtype = COMPUTE_DTYPES[self.compute_dtype]
        prepared = dit_fast.prepare_inference(params, self.config, dtype=dtype)
        return dit_fast.prepare_sampler(prepared, self.config, timesteps)

    def bind(self, params, sparse, timesteps):
        """(model_fn(x_w, t, features_w), per-frame features) for one sequence: the
        condition term (T, D) computed once, or for sequences whose term would exceed
        COND_TABLE_MAX_BYTES, the sparse signal itself (the term then per window chunk)."""
        from bodiff_jax.models import dit_fast

        weights = self.prepare(params, timesteps)
        small = sparse.shape[0] * self.config.width * 4 <= COND_TABLE_MAX_BYTES
        return dit_fast.sampler_model(weights, self.config, sparse, precompute_cond=small)

    def __call__(self, params, x_t, t, sparse):
        from bodiff_jax.models import dit_fast

        prepared = dit_fast.prepare_inference(
            params, self.config, dtype=COMPUTE_DTYPES[self.compute_dtype]
        )
        mods = dit_fast.time_modulations(prepared, self.config, t)
        cond = dit_fast.condition_term(prepared, self.config, sparse)
        return dit_fast.denoise_prepared(prepared, self.config, x_t, mods, cond)


def default_apply(model_config, *, fast: bool = True, compute_dtype: str = "float32"):
    """The apply_fn the samplers use for `model_config`: FastDiTApply for a DiT when `fast`,
    else DenoiseApply (models.denoise; any backbone)."""
    from bodiff_jax.models import DiTConfig

    if fast and isinstance(model_config, DiTConfig):
        return FastDiTApply(model_config, compute_dtype)
    if compute_dtype != "float32":
        raise ValueError(
            f"compute_dtype={compute_dtype!r} needs the fast DiT path (fast=True and a "
            f"DiTConfig), got fast={fast} with {type(model_config).__name__}"
        )
    return DenoiseApply(model_config)


def _bind(apply_fn, params, sparse, timesteps):
    """(model_fn(x_w, t, s_w), per-frame features) for a sampling run of apply_fn."""
    if hasattr(apply_fn, "bind"):
        return apply_fn.bind(params, sparse, timesteps)
    return (lambda x_t, t, s: apply_fn(params, x_t, t, s)), sparse


@functools.lru_cache(maxsize=64)
def _schedule(config: DiffusionConfig, steps: int) -> Schedule:
    return sampling_schedule(config, steps)


@functools.partial(jax.jit, static_argnames=("apply_fn", "opts", "fusion", "frame_shape"))
def _sample_core(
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
    TRACE_COUNTS["sample"] += 1  # runs at trace time only
    key_init, key_steps = jax.random.split(key)
    if init is None:
        init = jax.random.normal(key_init, (sparse.shape[0],) + frame_shape, jnp.float32)
    model_fn, features = _bind(apply_fn, params, sparse, sched.timestep_map)
    return sampler_lib.run_sampler(
        model_fn, sched, init, features, starts, weights, counts, key_steps, opts, fusion=fusion
    )


def _pad_host(x: np.ndarray, plan: sampler_lib.WindowPlan) -> np.ndarray:
    """sampler.pad_sequence on the host (NumPy: no per-shape device compiles)."""
    out = np.zeros((plan.padded_frames,) + x.shape[1:], np.float32)
    out[: plan.front_pad] = x[:1]
    out[plan.front_pad : plan.front_pad + x.shape[0]] = x
    return out


def _check_sparse(sparse, cond_dim: int) -> np.ndarray:
    arr = np.asarray(sparse)
    if arr.ndim != 2 or arr.shape[1] != cond_dim or arr.shape[0] < 1:
        raise ValueError(f"sparse must have shape (T >= 1, {cond_dim}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"sparse has a non-finite value at frame {bad[0]}, feature {bad[1]}")
    return arr.astype(np.float32, copy=False)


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
    plan = sampler_lib.plan_windows(num_frames, window, stride, window_chunk=window_chunk)
    opts = sampler_lib.StepOptions(
        rule=sampler,
        num_reverse=sampler_lib.num_reverse_steps(sampler, steps),
        eta=float(eta),
        clip_x0=bool(clip_x0),
        learn_sigma=dc.learn_sigma,
        predict=dc.predict,
        window=window,
        chunk=plan.chunk,
        shared_t=isinstance(apply_fn, (DenoiseApply, FastDiTApply)),
    )
    shape = (num_frames, joints, feats)
    init = None
    if init_noise is not None:
        if np.shape(init_noise) != shape:
            raise ValueError(f"init_noise must have shape {shape}, got {np.shape(init_noise)}")
        init = _pad_host(np.asarray(init_noise, np.float32), plan)  # front copies of frame 0
    out = _sample_core(
        apply_fn,
        params,
        _schedule(dc, steps),
        init,
        _pad_host(sparse, plan),
        plan.starts,
        plan.weights,
        plan.counts,
        key,
        opts=opts,
        fusion=fusion,
        frame_shape=(joints, feats),
    )
    return sampler_lib.unpad_sequence(out, plan)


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
    fusion: str = "step",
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
        predicted x0 to [-1, 1] at every step. fusion: "step" (official, fuse every step) or
        "end" (windows independent, averaged at the end). window_chunk: windows per network
        call (default 256 on CPU, 2048 on an accelerator; lower it to save memory).
    fast: a DiT runs on folded weights with the condition term computed once per sequence
        and the adaLN modulations once per step (FastDiTApply; equal to the reference path
        up to float32 rounding); False runs `models.denoise` per call (any backbone).
    compute_dtype: "float32" or "bfloat16" GEMM operands on the fast path (bfloat16: about
        1.6x faster on AVX512-BF16 CPUs, ~1e-3 relative error per forward).
    """
    return sample_with_apply(
        default_apply(model_config, fast=fast, compute_dtype=compute_dtype),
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


# --------------------------------------------------------------------------- streaming


@functools.partial(jax.jit, static_argnames=("apply_fn", "opts", "warm_index"))
def _stream_core(apply_fn, params, sched, buffer, frame, prev, key, count, *, opts, warm_index):
    """One push: shift the sparse buffer (W, S) by the new frame (S,), sample the window
    (cold: from noise; warm: prev (W, J, C) shifted by one frame, noised to respaced index
    warm_index) and return (last pose (J, C), new buffer, window result (W, J, C))."""
    TRACE_COUNTS["stream"] += 1
    buffer = jnp.concatenate([buffer[1:], frame[None]], axis=0)
    key_init, key_steps = jax.random.split(jax.random.fold_in(key, count))
    shape = prev.shape
    z = jax.random.normal(key_init, shape, prev.dtype)
    if warm_index is None:
        x_init = z
    else:
        shifted = jnp.concatenate([prev[1:], prev[-1:]], axis=0)  # (W, J, C)
        x_init = q_sample(sched, shifted[None], jnp.full((1,), warm_index), z[None])[0]
    window = shape[0]
    model_fn, features = _bind(apply_fn, params, buffer, sched.timestep_map)
    out = sampler_lib.sample_fused(
        model_fn,
        sched,
        x_init,
        features,
        jnp.zeros((1,), jnp.int32),
        jnp.ones((1,), jnp.float32),
        jnp.ones((window,), jnp.float32),
        key_steps,
        opts,
    )
    return out[-1], buffer, out


# Documented Streamer presets (`Streamer.for_mode`, `bodiff stream --mode`), each measured by
# benchmarks/streamer_fast.py (latency at the official size, accuracy against the 50-step
# sampler). "paper": the paper's 50 cold steps a frame. "fast": a 10-step schedule, every push
# after the first started from the previous window's result re-noised to the last respaced
# step: one network call a frame (the 60 fps mode on 2 CPU cores). "fast-bf16": the same with
# bfloat16 GEMM operands (float32 accumulation).
STREAMER_MODES: dict[str, dict[str, Any]] = {
    "paper": {"steps": 50, "warm_start": False, "compute_dtype": "float32"},
    "fast": {"steps": 10, "warm_start": True, "warm_start_frac": 0.1, "compute_dtype": "float32"},
    "fast-bf16": {
        "steps": 10, "warm_start": True, "warm_start_frac": 0.1, "compute_dtype": "bfloat16"
    },
}


class Streamer:
    """Online, causal sampling at stride 1: push one sparse frame (54,), get one pose (22, 6).

    Keeps the last W sparse frames (the first push fills the window with copies of its
    frame), samples that window and returns its last frame; every push is one jitted call.
    warm_start (fast mode): after the first push, start from the previous window's result
    shifted by one frame (its last frame repeated), noised by q_sample to respaced index
    k = m - 1 with m = max(1, round(warm_start_frac * N)) of the N reverse steps, and run only
    those last m steps (k .. 0): m network calls a push instead of N. E.g. steps=10,
    warm_start_frac=0.1 gives one call a push.
    """

    def __init__(
        self,
        params,
        model_config,
        *,
        steps: int = 50,
        sampler: str = "official",
        eta: float = 0.0,
        clip_x0: bool = True,
        warm_start: bool = False,
        warm_start_frac: float = 0.3,
        key: jax.Array,
        diffusion_config: DiffusionConfig | None = None,
        apply_fn: Callable | None = None,
        fast: bool = True,
        compute_dtype: str = "float32",
    ):
        dc = DiffusionConfig() if diffusion_config is None else diffusion_config
        if apply_fn is None:
            apply_fn = default_apply(model_config, fast=fast, compute_dtype=compute_dtype)
        self._apply = apply_fn
        self._window = int(model_config.window)
        self._shape = (self._window, int(model_config.num_joints), int(model_config.feats))
        self._cond_dim = int(model_config.cond_dim)
        self._sched = _schedule(dc, steps)
        if hasattr(apply_fn, "prepare"):  # fold the weights (and time tables) once, not per push
            params = jax.jit(apply_fn.prepare)(params, self._sched.timestep_map)
        self._params = params
        num_reverse = sampler_lib.num_reverse_steps(sampler, steps)
        self._opts = sampler_lib.StepOptions(
            rule=sampler,
            num_reverse=num_reverse,
            eta=float(eta),
            clip_x0=bool(clip_x0),
            learn_sigma=dc.learn_sigma,
            predict=dc.predict,
            window=self._window,
            chunk=1,
            shared_t=isinstance(self._apply, (DenoiseApply, FastDiTApply)),
        )
        self._warm_opts = None
        self._warm_index = None
        if warm_start:
            if not 0.0 < warm_start_frac <= 1.0:
                raise ValueError(f"warm_start_frac must be in (0, 1], got {warm_start_frac}")
            k = min(max(round(warm_start_frac * num_reverse), 1), num_reverse) - 1
            self._warm_index = k
            # The warm chain runs respaced indices k .. 0 with the same step rule (the official
            # noise rule then applies to this shorter chain: no noise under 50 steps).
            self._warm_opts = dataclasses.replace(self._opts, num_reverse=k + 1)
        self._key = key
        self._buffer = None
        self._prev = None
        self.num_pushed = 0

    @classmethod
    def for_mode(cls, params, model_config, mode: str = "fast", *, key: jax.Array, **overrides):
        """A Streamer with the settings of a preset in STREAMER_MODES ("paper", "fast",
        "fast-bf16"); keyword overrides (sampler, diffusion_config, ...) go to __init__."""
        if mode not in STREAMER_MODES:
            raise ValueError(f"mode must be one of {sorted(STREAMER_MODES)}, got {mode!r}")
        return cls(params, model_config, key=key, **{**STREAMER_MODES[mode], **overrides})

    def reset(self):
        """Forget the history (the next push primes a new window)."""
        self._buffer, self._prev, self.num_pushed = None, None, 0

    def push(self, sparse_frame) -> jax.Array:
        """One tracker frame (54,) -> the current pose (22, 6) (local 6D)."""
        frame = np.asarray(sparse_frame, np.float32)
        if frame.shape != (self._cond_dim,):
            raise ValueError(f"sparse_frame must have shape ({self._cond_dim},), got {frame.shape}")
        if not np.all(np.isfinite(frame)):
            raise ValueError(
                f"sparse_frame has a non-finite value at feature {np.argmax(~np.isfinite(frame))}"
            )
        if self._buffer is None:  # prime: the window holds copies of the first frame
            self._buffer = np.broadcast_to(frame, (self._window, self._cond_dim))
            self._prev = np.zeros(self._shape, np.float32)
        warm = self._warm_opts is not None and self.num_pushed > 0
        pose, self._buffer, self._prev = _stream_core(
            self._apply,
            self._params,
            self._sched,
            self._buffer,
            frame,
            self._prev,
            self._key,
            np.int32(self.num_pushed),
            opts=self._warm_opts if warm else self._opts,
            warm_index=self._warm_index if warm else None,
        )
        self.num_pushed += 1
        return pose
