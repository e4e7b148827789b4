"""Training-time augmentation of motion windows (host-side NumPy, vectorized over the batch).

Options of `AugmentConfig` (all off by default), applied per window in this order:

* time stretch: the window is resampled from a span ``s`` times as long (``s`` log-uniform in
  ``stretch``), local rotations interpolated between neighbouring frames (slerp to within 0.1
  deg, see `resample`) and the root position linearly: the same motion faster (s > 1) or
  slower;
* mirror (probability ``mirror_prob``): left and right swapped. With M = diag(-1, 1, 1) the
  reflection of the body's X axis (SMPL: +X is the body's left) and S = diag(-1, 1, 1) that of
  the world's X axis, a local rotation becomes ``M R_swap(j) M`` (j > 0), the root's global
  rotation ``S R_0 M`` and the root position ``S r``: mirrored world motion on the same
  skeleton (exactly the mirror image of the joint positions when the skeleton is symmetric;
  the SMPL rest offsets are within a few millimetres of that);
* yaw (``yaw``): a rotation by a uniform angle about the world's up axis (Z in the AMASS world)
  applied to the root rotation and the root position;
* then FK on the split's own skeleton gives positions and global rotations, and the 54-D
  sparse signal is recomputed from them (rot6d, ``inv(R_{t-1}) R_t``, positions, ``p_t -
  p_{t-1}`` of head and both wrists), with one frame before the window for the velocities;
* tracker noise: Gaussian on the tracked positions (``pos_noise_m``, metres) and a random
  rotation of each tracked orientation (``rot_noise_deg``, per axis), per frame, before the
  sparse signal is formed (so velocities see the noise as real trackers' would);
* dropouts (probability ``dropout_prob`` a window): one tracker frozen for a run of
  ``dropout_frames`` frames (its last pose held, then a jump back, as a lost VR tracker
  looks).

Noise and dropouts touch only the sparse signal: the targets (x0, positions) stay clean.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from bodiff_jax.geometry.geometry_np import (
    axis_angle_to_matrix,
    forward_kinematics,
    matrix_to_quaternion,
    matrix_to_sixd,
    quaternion_slerp,
    quaternion_to_matrix,
    rot_axis,
    sixd_to_matrix,
)
from bodiff_jax.geometry.skeleton import HEAD, LEFT_WRIST, NUM_JOINTS, RIGHT_WRIST, SMPL_PARENTS

__all__ = [
    "MIRROR_JOINTS",
    "AugmentConfig",
    "augment_motion",
    "estimate_offsets",
    "mirror_motion",
    "sparse_from_tracked",
]

# left <-> right joint of each SMPL joint (centre joints map to themselves)
MIRROR_JOINTS: tuple[int, ...] = (
    0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20,
)  # fmt: skip
TRACKED = (HEAD, LEFT_WRIST, RIGHT_WRIST)
# M R M and S R M with M = S = diag(-1, 1, 1): flip the signs of the off-diagonal X entries
_MIRROR_SIGNS = np.array([[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]])


@dataclasses.dataclass(frozen=True, kw_only=True)
class AugmentConfig:
    """Window augmentations (see the module docstring); the default changes nothing.

    yaw: rotate each window by a uniform random angle about the world up axis (Z).
    mirror_prob: chance that a window is mirrored left/right.
    stretch: None, or (lo, hi) time-stretch factors (0.5 <= lo <= hi <= 2), log-uniform.
    pos_noise_m, rot_noise_deg: standard deviations of the tracker noise.
    dropout_prob: chance that a window has one tracker frozen for dropout_frames (lo, hi)
      frames (inclusive, 1 <= lo <= hi).
    up_axis: the world's up axis index (2: the AMASS Z-up world the prepared data uses).
    """

    yaw: bool = False
    mirror_prob: float = 0.0
    stretch: tuple[float, float] | None = None
    pos_noise_m: float = 0.0
    rot_noise_deg: float = 0.0
    dropout_prob: float = 0.0
    dropout_frames: tuple[int, int] = (3, 12)
    up_axis: int = 2

    def __post_init__(self):
        for name in ("mirror_prob", "dropout_prob"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"AugmentConfig.{name} = {v}: expected 0..1")
        for name in ("pos_noise_m", "rot_noise_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise ValueError(f"AugmentConfig.{name} = {v}: expected >= 0")
        if self.stretch is not None:
            lo, hi = self.stretch
            if not 0.5 <= lo <= hi <= 2.0:
                raise ValueError(f"AugmentConfig.stretch = {self.stretch}: expected 0.5 <= lo <= hi <= 2")
        lo, hi = self.dropout_frames
        if not (int(lo) == lo and int(hi) == hi and 1 <= lo <= hi):
            raise ValueError(f"AugmentConfig.dropout_frames = {self.dropout_frames}: expected 1 <= lo <= hi")
        if self.up_axis not in (0, 1, 2):
            raise ValueError(f"AugmentConfig.up_axis = {self.up_axis}: expected 0, 1 or 2")

    @property
    def active(self) -> bool:
        return bool(
            self.yaw or self.mirror_prob or self.stretch or self.pos_noise_m
            or self.rot_noise_deg or self.dropout_prob
        )  # fmt: skip

    def span(self, window: int) -> int:
        """Source rows an augmented window of `window` frames needs: one before it for the
        velocities, and the longest stretched span."""
        if self.stretch is None:
            return window + 1
        return math.ceil(window * self.stretch[1] - 1e-9) + 2


# ----------------------------------------------------------------------------- kinematics


def estimate_offsets(x0: np.ndarray, positions: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """The rest offsets (22, 3) of the skeleton a prepared split was made with, from some of
    its frames: x0 (T, 22, 6), positions (T, 22, 3), trans (T, 3) -> offset j =
    inv(G_parent) (p_j - p_parent), offset 0 = p_0 - trans, averaged over the frames."""
    local = sixd_to_matrix(np.asarray(x0, np.float64))
    glob, _ = forward_kinematics(local, np.zeros((NUM_JOINTS, 3)), np.zeros(local.shape[:-3] + (3,)))
    pos = np.asarray(positions, np.float64)
    out = np.zeros((NUM_JOINTS, 3))
    out[0] = np.mean(pos[:, 0] - np.asarray(trans, np.float64), axis=0)
    for j, p in enumerate(SMPL_PARENTS[1:], start=1):
        d = pos[:, j] - pos[:, p]  # (T, 3)
        out[j] = np.mean(np.einsum("tji,tj->ti", glob[:, p], d), axis=0)
    return out


def sparse_from_tracked(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The 54-D sparse signal (NumPy twin of `tracking.sparse_from_tracked`): rot
    (..., T, 3, 3, 3), pos (..., T, 3, 3) of head, left wrist, right wrist -> (..., T-1, 54)."""
    prev, cur = rot[..., :-1, :, :, :], rot[..., 1:, :, :, :]
    batch = cur.shape[:-3]
    vel = np.swapaxes(prev, -1, -2) @ cur  # inv(R_{t-1}) R_t
    parts = [
        matrix_to_sixd(cur).reshape(batch + (18,)),
        matrix_to_sixd(vel).reshape(batch + (18,)),
        pos[..., 1:, :, :].reshape(batch + (9,)),
        (pos[..., 1:, :, :] - pos[..., :-1, :, :]).reshape(batch + (9,)),
    ]
    return np.concatenate(parts, axis=-1)


def mirror_motion(local: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left/right mirror image: local (..., 22, 3, 3) -> M R_swap(j) M (root: S R_0 M), root
    position (..., 3) -> S r, with M = S = diag(-1, 1, 1). Its own inverse."""
    out = local[..., list(MIRROR_JOINTS), :, :] * _MIRROR_SIGNS
    return out, root * np.array([-1.0, 1.0, 1.0])


# ----------------------------------------------------------------------------- the pipeline


def stretch_times(rng: np.random.Generator, config: AugmentConfig, batch: int, window: int,
                  span: int) -> tuple[np.ndarray, np.ndarray]:
    """(B, W+1) source rows i0 and fractions f of the stretched frames (frame k at source
    time k * s, s log-uniform in config.stretch; frame 0 is the one before the window)."""
    lo, hi = config.stretch
    factor = np.exp(rng.uniform(math.log(lo), math.log(hi), batch))  # (B,)
    tau = np.arange(window + 1)[None, :] * factor[:, None]  # (B, W+1) source frame times
    i0 = np.minimum(np.floor(tau).astype(np.int64), span - 2)
    return i0, tau - i0


def resample(sixd: np.ndarray, root: np.ndarray, i0: np.ndarray, f: np.ndarray,
             exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Motion at fractional source frames: sixd (B, S, J, 6) local rotations, root (B, S, 3),
    i0 / f (B, K) -> local (B, K, J, 3, 3), root (B, K, 3). Rotations by slerp between the
    two neighbouring frames (exact=True: through quaternions; default: the 6D columns
    interpolated linearly and re-orthonormalized, which deviates from slerp by O(theta^2)
    for an inter-frame angle theta: under 0.1 deg for the few degrees a joint turns between
    two frames at 60 fps, at a fraction of the cost)."""
    bi = np.arange(sixd.shape[0])[:, None]
    fr = f[..., None, None].astype(sixd.dtype)
    a, b = sixd[bi, i0], sixd[bi, i0 + 1]  # (B, K, J, 6)
    if exact:
        qa, qb = matrix_to_quaternion(sixd_to_matrix(a)), matrix_to_quaternion(sixd_to_matrix(b))
        local = quaternion_to_matrix(quaternion_slerp(qa, qb, f[..., None]))
        local = local.astype(sixd.dtype)
    else:
        local = sixd_to_matrix(a + fr * (b - a))
    r = root[bi, i0] + f[..., None] * (root[bi, i0 + 1] - root[bi, i0])
    return local, r.astype(root.dtype)


def augment_motion(
    rng: np.random.Generator,
    sixd: np.ndarray,
    root: np.ndarray,
    offsets: np.ndarray,
    config: AugmentConfig,
    window: int,
    *,
    joints: Sequence[int] | None = None,
) -> dict[str, np.ndarray]:
    """Augmented windows from spans of source motion.

    sixd (B, S, 22, 6) local rotations (6D) and root (B, S, 3) root joint positions (trans +
    offsets[0]) of S = config.span(window) consecutive frames; offsets (22, 3). The dtype of
    sixd is the compute dtype (float32 in the sampler).
    Returns arrays over W + 1 frames (frame 0 is the one before the window):
    local (B, W+1, 22, 3, 3), root (B, W+1, 3), global (B, W+1, 22, 3, 3),
    positions (B, W+1, 22, 3); and sparse (B, W, 54) for the window's frames.
    joints: FK only for these joints and their ancestors (None: all; the tracked three are
    always included); global / positions of the others are then unset.
    """
    b, s = sixd.shape[:2]
    if s < config.span(window):
        raise ValueError(f"augment_motion: {s} source frames, need {config.span(window)}")
    if config.stretch is not None:
        i0, f = stretch_times(rng, config, b, window, s)
        local, root = resample(sixd, root, i0, f)
    else:
        local, root = sixd_to_matrix(sixd[:, : window + 1]), root[:, : window + 1].copy()
    if config.mirror_prob > 0:
        flip = rng.uniform(size=b) < config.mirror_prob
        if flip.any():
            local[flip], root[flip] = mirror_motion(local[flip], root[flip])
    if config.yaw:
        rz = rot_axis(config.up_axis, rng.uniform(-np.pi, np.pi, b)).astype(local.dtype)
        local[:, :, 0] = rz[:, None] @ local[:, :, 0]
        root = np.einsum("bij,btj->bti", rz, root)
    off = np.array(offsets, local.dtype)
    off[0] = 0.0  # root already holds the root joint's position
    need = None if joints is None else sorted(set(joints) | set(TRACKED))
    glob, pos = forward_kinematics(local, off, root, joints=need)
    t_rot, t_pos = glob[:, :, list(TRACKED)], pos[:, :, list(TRACKED)]  # (B, W+1, 3, ...)
    if config.pos_noise_m > 0:
        t_pos = t_pos + rng.normal(0.0, config.pos_noise_m, t_pos.shape)
    if config.rot_noise_deg > 0:
        omega = rng.normal(0.0, math.radians(config.rot_noise_deg), t_pos.shape)
        t_rot = axis_angle_to_matrix(omega).astype(t_rot.dtype) @ t_rot
    if config.dropout_prob > 0:
        t_rot, t_pos = _dropouts(rng, t_rot, t_pos, config)
    return {
        "local": local,
        "root": root,
        "global": glob,
        "positions": pos,
        "sparse": sparse_from_tracked(t_rot, t_pos),
    }


def _dropouts(rng, t_rot, t_pos, config):
    """One tracker of a window held still for a run of frames (then back), with probability
    config.dropout_prob a window. Frame 0 (before the window) is never frozen."""
    b, n = t_pos.shape[:2]
    lo, hi = config.dropout_frames
    hit = rng.uniform(size=b) < config.dropout_prob
    which = rng.integers(0, 3, b)
    length = np.minimum(rng.integers(lo, hi + 1, b), n - 1)
    start = 1 + (rng.uniform(size=b) * (n - length)).astype(np.int64)  # first frozen frame
    frames = np.arange(n)[None, :]
    frozen = hit[:, None] & (frames >= start[:, None]) & (frames < (start + length)[:, None])
    if not frozen.any():
        return t_rot, t_pos
    held = np.where(frozen, (start - 1)[:, None], frames)  # (B, W+1) source frame per frame
    bi = np.arange(b)[:, None]
    mask = np.zeros((b, n, 3), dtype=bool)
    mask[bi, frames, which[:, None]] = frozen
    t_rot = np.where(mask[..., None, None], t_rot[bi, held], t_rot)
    t_pos = np.where(mask[..., None], t_pos[bi, held], t_pos)
    return t_rot, t_pos
