"""Online, causal sampling at stride 1: `Streamer` (push one sparse frame (54,), get one pose
(22, 6)) and its documented presets `STREAMER_MODES` (`Streamer.for_mode`, `bodiff stream
--mode`). Whole sequences are `inference.sequence`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax import models
from bodiff_jax.diffusion import sampler as sampler_lib
from bodiff_jax.diffusion.gaussian import q_sample
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.inference.sequence import _bind, _schedule, step_options


def _stream_body(apply_fn, params, sched, buffer, frame, prev, key, count, *, opts, warm_index):
    """One push: shift the sparse buffer (W, S) by the new frame (S,), sample the window
    (cold: from noise; warm: prev (W, J, C) shifted by one frame, noised to respaced index
    warm_index) and return (last pose (J, C), new buffer, window result (W, J, C))."""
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


STREAM_STATIC = ("apply_fn", "opts", "warm_index")
_stream_core = jax.jit(_stream_body, static_argnames=STREAM_STATIC)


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
            apply_fn = models.sampler_apply(model_config, fast=fast, compute_dtype=compute_dtype)
        self._apply = apply_fn
        self._window = int(model_config.window)
        self._shape = (self._window, int(model_config.num_joints), int(model_config.feats))
        self._cond_dim = int(model_config.cond_dim)
        self._sched = _schedule(dc, steps)
        if hasattr(apply_fn, "prepare"):  # fold the weights (and time tables) once, not per push
            params = jax.jit(apply_fn.prepare)(params, self._sched.timestep_map)
        self._params = params
        self._opts = step_options(apply_fn, sampler, steps, eta=eta, clip_x0=clip_x0,
                                  diffusion_config=dc, window=self._window, chunk=1)
        num_reverse = self._opts.num_reverse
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
