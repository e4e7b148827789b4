"""Put a predicted body's head and hands on the trackers: a final inverse-kinematics fit.

A model predicts local joint rotations; evaluation and every output place the body with its
head joint on the tracked head (see `placement`). Nothing makes the wrists land on the tracked
controllers, or the head and wrists take the tracked orientations, although the sparse signal
gives all of them. `fit_to_trackers` does, on a whole predicted sequence:

1. positions: an axis-angle correction `delta` applied after the local rotation of the upper
   chain (spine3, neck, both collars, shoulders, elbows) is fitted frame by frame, in order
   and each frame started from the previous one's solution, by `steps` Gauss-Newton
   iterations on
       |p_wrist(t) - tracked_wrist(t)|^2 / pos_scale^2  +  |delta(t)|^2 / prior_scale^2
   (both wrists; the body placed head-on-head, as evaluation places it). The prior keeps the
   correction small, so it is a smooth function of the (smooth) prediction and signal, and
   resolves the chain's redundancy (8 joints, 24 unknowns, 6 position residuals a frame);
2. orientations (`orient=True`): the head's and the wrists' local rotations are set in closed
   form so that their global rotations equal the tracked ones (each is a leaf of the
   22-joint tree, so this moves no other joint).

The sparse layout (rotations 6D at columns 0:18, positions at 36:45, joints head, left wrist,
right wrist) is described in docs/REFERENCE.md ("The sparse input"). Everything is one jitted
function of fixed-size arrays: the frame count is rounded up to a bucket (padded frames carry
the last frame; they come after every real one and are dropped), so sequences of similar
lengths share one compile.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking

__all__ = ["FIT_JOINTS", "TrackerFit", "fit_frames", "fit_to_trackers"]

# joints whose local rotation the position fit corrects: spine3, neck, collars, shoulders, elbows
FIT_JOINTS: tuple[int, ...] = (9, 12, 13, 14, 16, 17, 18, 19)
_WRIST_PARENTS = (18, 19)  # elbows
_NECK = 12


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrackerFit:
    """Options of `fit_to_trackers` (hashable: a static jit argument).

    steps: Gauss-Newton iterations of the position fit (0: orientations only).
    pos_scale: metres; the wrist error at which the position residual weighs 1.
    prior_scale: radians; how far the correction may move a joint at unit cost.
    orient: also set the head and wrists to the tracked global orientations.
    """

    steps: int = 4
    pos_scale: float = 0.01
    prior_scale: float = 0.5
    orient: bool = True

    def __post_init__(self):
        if self.steps < 0:
            raise ValueError(f"TrackerFit.steps must be >= 0, got {self.steps}")
        for name in ("pos_scale", "prior_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrackerFit.{name} must be > 0, got {getattr(self, name)}")


def _tracked(sparse):
    """(T, 54) -> tracked global rotations (T, 3, 3, 3) and positions (T, 3, 3)."""
    n = sparse.shape[0]
    rot = rotations.sixd_to_matrix(sparse[:, tracking.SPARSE_ROT].reshape(n, 3, 6))
    pos = sparse[:, tracking.SPARSE_POS].reshape(n, 3, 3)
    return rot, pos


def _posed(rot, delta):
    """One frame: local rotations (22, 3, 3) with delta (len(FIT_JOINTS), 3) applied."""
    joints = np.asarray(FIT_JOINTS)
    return rot.at[joints].set(rot[joints] @ rotations.axis_angle_to_matrix(delta))


def _residual(delta_flat, rot, offsets, tracked_pos, opts):
    """One frame's residual vector: wrist errors / pos_scale (6,), delta / prior_scale."""
    delta = delta_flat.reshape(len(FIT_JOINTS), 3)
    _, pos = kinematics.forward_kinematics(_posed(rot, delta), offsets)
    pos = pos - pos[skeleton.HEAD] + tracked_pos[0]  # head on the tracked head
    err = (pos[np.asarray(skeleton.HAND_JOINTS)] - tracked_pos[1:]).reshape(-1) / opts.pos_scale
    return jnp.concatenate([err, delta_flat / opts.prior_scale])


def _gauss_newton(d, rot, offsets, tracked_pos, opts):
    """`opts.steps` Gauss-Newton iterations on one frame from d (3 len(FIT_JOINTS),)."""
    n = d.shape[0]

    def step(d, _):
        r = _residual(d, rot, offsets, tracked_pos, opts)
        jac = jax.jacfwd(_residual)(d, rot, offsets, tracked_pos, opts)  # (6 + n, n)
        d = d - jnp.linalg.solve(jac.T @ jac + 1e-6 * jnp.eye(n, dtype=d.dtype), jac.T @ r)
        return d, None

    d, _ = jax.lax.scan(step, d, None, length=opts.steps)
    return d


@functools.partial(jax.jit, static_argnames=("opts",))
def fit_frames(local_6d, sparse, offsets, opts: TrackerFit):
    """The fit on fixed-size arrays: local_6d (T, 22, 6), sparse (T, 54), offsets (22, 3)
    -> (T, 22, 6). Frames are fitted in order, each started from the previous frame's
    correction, so the fit stays on one branch of the chain's solutions (no frame-to-frame
    flips) and a few iterations a frame suffice."""
    rot = rotations.sixd_to_matrix(local_6d)
    tracked_rot, tracked_pos = _tracked(sparse)
    if opts.steps:
        def frame(d_prev, xs):  # warm start from the previous frame: one solution branch
            d = _gauss_newton(d_prev, xs[0], offsets, xs[1], opts)
            return d, d

        d0 = jnp.zeros(3 * len(FIT_JOINTS), rot.dtype)
        _, delta = jax.lax.scan(frame, d0, (rot, tracked_pos))
        rot = jax.vmap(_posed)(rot, delta.reshape(rot.shape[0], len(FIT_JOINTS), 3))
    if opts.orient:
        rot = _orient(rot, tracked_rot, offsets)
    return rotations.matrix_to_sixd(rot)


def _orient(rot, tracked_rot, offsets):
    """Local rotations (T, 22, 3, 3) with the head and wrists set so that their global
    rotations are the tracked ones (T, 3, 3, 3)."""
    glob, _ = kinematics.forward_kinematics(rot, offsets)
    parents = jnp.stack([glob[:, _NECK], glob[:, _WRIST_PARENTS[0]],
                         glob[:, _WRIST_PARENTS[1]]], axis=1)  # (T, 3, 3, 3)
    local = jnp.swapaxes(parents, -1, -2) @ tracked_rot  # parent^T @ tracked global
    return rot.at[:, np.asarray(skeleton.TRACKED_JOINTS)].set(local)


def _bucket(n: int) -> int:
    """n rounded up to a number with at most 4 significant bits (<= 12.5% padding)."""
    if n <= 16:
        return n
    shift = n.bit_length() - 4
    return -(-n >> shift) << shift


def _check(local_6d, sparse):
    """(local_6d (T, 22, 6) float32, sparse (T, 54) float32) checked, or a ValueError."""
    local_6d = np.asarray(local_6d, np.float32)
    if local_6d.ndim != 3 or local_6d.shape[1:] != (skeleton.NUM_JOINTS, 6):
        raise ValueError(f"local_6d must have shape (T, 22, 6), got {local_6d.shape}")
    sparse = tracking.check_sparse(sparse, where="fit_to_trackers(sparse)",
                                   frames=local_6d.shape[0])
    return local_6d, sparse


def _offsets(rest_offsets) -> np.ndarray:
    """(22, 3) float32 rest offsets (None: the SMPL default skeleton), or a ValueError."""
    offsets = np.asarray(skeleton.default_rest_offsets() if rest_offsets is None
                         else rest_offsets, np.float32)
    if offsets.shape != (skeleton.NUM_JOINTS, 3):
        raise ValueError(f"rest_offsets must have shape (22, 3), got {offsets.shape}")
    return offsets


def fit_to_trackers(local_6d, sparse, rest_offsets=None, *,
                    options: TrackerFit = TrackerFit()) -> jax.Array:
    """Local 6D rotations (T, 22, 6) whose FK wrists (body head-on-head) reach the tracked
    wrist positions and, with options.orient, whose head and wrists take the tracked global
    orientations; see the module docstring.

    local_6d: (T, 22, 6) predicted local rotations (root first); sparse: (T, 54) the signal
    they were predicted from; rest_offsets: (22, 3) (default: the SMPL default skeleton).
    """
    local_6d, sparse = _check(local_6d, sparse)
    offsets = _offsets(rest_offsets)
    t = local_6d.shape[0]
    size = _bucket(t)
    idx = np.minimum(np.arange(size), t - 1)  # pad by repeating the last frame
    out = fit_frames(local_6d[idx], sparse[idx], offsets, options)
    return out[:t]


class FittedStreamer:
    """Wraps anything with push(sparse (54,)) -> (22, 6) and reset(): every pushed pose is
    put on the trackers by `fit_to_trackers` (one frame, so one compile for the stream)."""

    def __init__(self, streamer, rest_offsets=None, *, options: TrackerFit = TrackerFit()):
        self.streamer = streamer
        self.rest_offsets = rest_offsets
        self.options = options

    def reset(self) -> None:
        self.streamer.reset()

    def push(self, sparse_frame) -> jax.Array:
        pose = np.asarray(self.streamer.push(sparse_frame), np.float32)
        frame = np.asarray(sparse_frame, np.float32)
        return fit_to_trackers(pose[None], frame[None], self.rest_offsets,
                               options=self.options)[0]
