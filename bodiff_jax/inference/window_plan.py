"""Window plans: where the W-frame windows of a T-frame sequence go, and their padding.

Host-side NumPy / Python values computed once per call: `plan_windows` places windows at a
stride with the last one aligned to the sequence end (every frame covered), pads a sequence
shorter than W at the front, and rounds the window count up to a bucket (`bucket_windows`) so
that lengths of one bucket share a compiled sampler. `inference.sequence` runs the plans.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

DEFAULT_WINDOW_CHUNK = 256  # windows per network call on CPU (10k-row GEMMs; ~0.5 GB live)
DEFAULT_WINDOW_CHUNK_ACCELERATOR = 2048  # GPU / TPU: bigger batches fill the device


def default_window_chunk() -> int:
    """Windows per network call when the caller does not say: by the default backend."""
    return (
        DEFAULT_WINDOW_CHUNK if jax.default_backend() == "cpu" else DEFAULT_WINDOW_CHUNK_ACCELERATOR
    )


def bucket_windows(n: int) -> int:
    """The window count n rounded up to a bucket: the next integer with at most 4 significant
    bits (1..16, 18, 20, .., 32, 36, 40, ..): at most 12.5% padded windows, 8 buckets an octave.
    (Powers of two would waste up to half the compute, e.g. 19 windows at T = 400 -> 32.)"""
    if n <= 16:
        return max(int(n), 1)
    shift = n.bit_length() - 4
    return -(-n >> shift) << shift


def _largest_divisor_at_most(n: int, cap: int) -> int:
    best = 1
    for d in range(1, math.isqrt(n) + 1):
        if n % d == 0:
            for q in (d, n // d):
                if q <= cap and q > best:
                    best = q
    return best


class WindowPlan(NamedTuple):
    """Static placement of windows over a sequence (host-side NumPy / Python values)."""

    num_frames: int  # T, frames of the input
    front_pad: int  # frames prepended (copies of frame 0) when T < W
    padded_frames: int  # T_pad = (n_pad - 1) * stride + W, the length of the state
    window: int  # W
    stride: int
    num_windows: int  # n, real windows
    chunk: int  # windows per network call; divides n_pad
    starts: np.ndarray  # (n_pad,) int32 first frame of each window (padded ones start at 0)
    weights: np.ndarray  # (n_pad,) float32: 1 for real windows, 0 for bucket padding
    counts: np.ndarray  # (T_pad,) float32 real windows covering each frame

    @property
    def padded_windows(self) -> int:
        return int(self.starts.shape[0])


def window_starts(num_frames: int, window: int, stride: int) -> np.ndarray:
    """(n,) window starts 0, s, 2s, .., with the last window aligned to the sequence end
    (so every frame is covered); num_frames >= window."""
    if num_frames < window:
        raise ValueError(f"window_starts: {num_frames} frames < window {window}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    n = 1 + -(-(num_frames - window) // stride)
    starts = np.arange(n, dtype=np.int64) * stride
    starts[-1] = num_frames - window
    return starts.astype(np.int32)


def plan_windows(
    num_frames: int,
    window: int,
    stride: int,
    *,
    window_chunk: int | None = None,
    bucket: bool = True,
) -> WindowPlan:
    """Windows covering every frame of a T-frame sequence, padded to a bucket.

    T < W: the sequence is padded at the front with W - T copies of its first frame (the
    caller drops them). The window count is rounded up by `bucket_windows` and the state
    length T_pad depends on that bucket alone, so lengths of one bucket share a compile.
    """
    if num_frames < 1:
        raise ValueError(f"a sequence needs >= 1 frame, got {num_frames}")
    if window < 1 or stride < 1:
        raise ValueError(f"window and stride must be >= 1, got window={window}, stride={stride}")
    front_pad = max(window - num_frames, 0)
    eff = num_frames + front_pad
    starts = window_starts(eff, window, stride)
    n = starts.shape[0]
    n_pad = bucket_windows(n) if bucket else n
    t_pad = (n_pad - 1) * stride + window if bucket else eff
    cap = default_window_chunk() if window_chunk is None else int(window_chunk)
    if cap < 1:
        raise ValueError(f"window_chunk must be >= 1, got {window_chunk}")
    chunk = n_pad if n_pad <= cap else _largest_divisor_at_most(n_pad, cap)
    all_starts = np.zeros(n_pad, np.int32)
    all_starts[:n] = starts
    weights = np.zeros(n_pad, np.float32)
    weights[:n] = 1.0
    counts = np.zeros(t_pad, np.float32)
    for s in starts:  # host side, once per call: O(n W)
        counts[s : s + window] += 1.0
    return WindowPlan(
        num_frames=num_frames,
        front_pad=front_pad,
        padded_frames=t_pad,
        window=window,
        stride=stride,
        num_windows=n,
        chunk=chunk,
        starts=all_starts,
        weights=weights,
        counts=counts,
    )


def pad_sequence(x, plan: WindowPlan) -> np.ndarray:
    """(T, ...) -> (T_pad, ...) float32 on the host (NumPy: no per-shape device compiles):
    front copies of frame 0 (T < W), zeros after the end."""
    x = np.asarray(x, np.float32)
    out = np.zeros((plan.padded_frames,) + x.shape[1:], np.float32)
    out[: plan.front_pad] = x[:1]
    out[plan.front_pad : plan.front_pad + x.shape[0]] = x
    return out


def unpad_sequence(x: jax.Array, plan: WindowPlan) -> jax.Array:
    """(T_pad, ...) -> (T, ...)."""
    return x[plan.front_pad : plan.front_pad + plan.num_frames]
