"""Temporal smoothing of predicted rotations: a Gaussian filter over frames in 6D space.

A diffusion model trained for minutes leaves frame-to-frame noise in its samples that the
jitter metric (the third difference of joint positions, times fps^3) amplifies; a centred
Gaussian of sigma = 1 frame removes most of it with MPJPE and MPJRE unchanged (the
measurement: docs/design_notes.md). It runs after sampling, before the tracker fit (so the
fitted wrists stay on the controllers; docs/ARCHITECTURE.md).

The filter averages the 6D vectors of neighbouring frames (edges padded with the first / last
frame) and maps the result back onto rotations with the 6D Gram-Schmidt (the first two
columns of the matrix, `rotations.sixd_to_matrix`): for the small frame-to-frame angles of
motion at 60 fps this is the rotation mean to second order. It is offline (non-causal): the
online `Streamer` does not use it.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.geometry import rotations

__all__ = ["DEFAULT_SIGMA", "gaussian_kernel", "smooth_rotations"]

DEFAULT_SIGMA = 1.0  # frames: the default where smoothing is on (docs/design_notes.md)


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalized Gaussian taps over [-r, r] frames, r = ceil(3 sigma); [1.0] for sigma 0."""
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"smoothing sigma must be a finite number of frames >= 0, got {sigma!r}")
    if sigma == 0:
        return np.ones(1)
    r = math.ceil(3.0 * sigma)
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return taps / taps.sum()


@functools.partial(jax.jit, static_argnames=("sigma",))
def _smooth(local_6d: jax.Array, sigma: float) -> jax.Array:
    taps = gaussian_kernel(sigma)
    r = taps.size // 2
    t = local_6d.shape[0]
    padded = jnp.concatenate([jnp.repeat(local_6d[:1], r, axis=0), local_6d,
                              jnp.repeat(local_6d[-1:], r, axis=0)], axis=0)
    mean = sum(float(w) * padded[i:i + t] for i, w in enumerate(taps))
    return rotations.matrix_to_sixd(rotations.sixd_to_matrix(mean))


def smooth_rotations(local_6d: jax.typing.ArrayLike, sigma: float) -> jax.Array:
    """(T, J, 6) local 6D rotations -> the same, Gaussian-filtered over T (sigma in frames).

    sigma 0 returns the input unchanged (as float32). T is padded to a power-of-two bucket
    (>= 16) with the last frame, which is what the filter's edge padding sees anyway, so
    sequences of different lengths share a few compiled programs.
    """
    x = jnp.asarray(local_6d, jnp.float32)
    if x.ndim != 3 or x.shape[-1] != 6 or x.shape[0] < 1:
        raise ValueError(f"local_6d must have shape (T, J, 6) with T >= 1, got {x.shape}")
    taps = gaussian_kernel(float(sigma))  # validates sigma
    if taps.size == 1:
        return x
    t = x.shape[0]
    size = max(16, 1 << (t - 1).bit_length())
    padded = jnp.concatenate([x, jnp.repeat(x[-1:], size - t, axis=0)], axis=0)
    return _smooth(padded, float(sigma))[:t]
