"""Host-side rotation and kinematics helpers in NumPy: the one copy every host path uses (data
preparation, the synthetic set, augmentation, metrics, the VR per-frame path).

The same conventions as `bodiff_jax.geometry.rotations` (its names too, so that one reads as the other):
matrices act on column vectors; 6D = the first two COLUMNS of R, ``[R00, R10, R20, R01, R11,
R21]``; axis-angle = unit axis times angle (radians); quaternions (w, x, y, z). Quaternion
orders of device conventions live in `bodiff_jax.vr.geometry`.

Dtypes: the matrix <-> 6D conversions and forward kinematics keep a floating input's dtype
(augmentation runs them in float32); the others compute in float64.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bodiff_jax.geometry.skeleton import (
    HEAD,
    LEFT_ANKLE,
    RIGHT_ANKLE,
    SMPL_PARENTS,
    default_rest_offsets,
)

_EPS = 1e-9


def _float(x) -> np.ndarray:
    """x as a floating array (float64 unless already floating)."""
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


# ----------------------------------------------------------------------------- quaternions


def quaternion_normalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> unit quaternions (float64); a zero quaternion gives NaNs."""
    q = np.asarray(q, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz (normalized here) -> (..., 3, 3)."""
    w, x, y, z = np.moveaxis(quaternion_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) wxyz with w >= 0 (Shepperd's pivot: the
    largest of the four 4 q_i^2, stable at any angle)."""
    R = np.asarray(R, np.float64)
    r = [[R[..., i, j] for j in range(3)] for i in range(3)]
    t = np.stack(
        [
            1 + r[0][0] + r[1][1] + r[2][2],
            1 + r[0][0] - r[1][1] - r[2][2],
            1 - r[0][0] + r[1][1] - r[2][2],
            1 - r[0][0] - r[1][1] + r[2][2],
        ],
        -1,
    )
    cands = np.stack(
        [
            np.stack([t[..., 0], r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]], -1),
            np.stack([r[2][1] - r[1][2], t[..., 1], r[0][1] + r[1][0], r[0][2] + r[2][0]], -1),
            np.stack([r[0][2] - r[2][0], r[0][1] + r[1][0], t[..., 2], r[1][2] + r[2][1]], -1),
            np.stack([r[1][0] - r[0][1], r[0][2] + r[2][0], r[1][2] + r[2][1], t[..., 3]], -1),
        ],
        -2,
    )  # (..., 4 pivots, 4): row i is 4 q_i q
    pivot = np.argmax(t, axis=-1)[..., None, None]
    u = np.take_along_axis(cands, pivot, axis=-2)[..., 0, :]
    q = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit wxyz, smooth at angle 0."""
    aa = np.asarray(aa, np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half) / angle = 0.5 * sinc(half / pi)
    return np.concatenate([np.cos(half), aa * (0.5 * np.sinc(half / np.pi))], axis=-1)


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit wxyz -> (..., 3) axis-angle with the angle in [0, pi]."""
    q = np.asarray(q, np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    w, xyz = q[..., :1], q[..., 1:]
    sin_half = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, w)
    small = sin_half < 1e-12  # angle / sin(angle / 2) -> 2 / w
    scale = np.where(small, 2.0 / np.maximum(w, 1e-12), angle / np.where(small, 1.0, sin_half))
    return xyz * scale


def quaternion_slerp(q0: np.ndarray, q1: np.ndarray, frac) -> np.ndarray:
    """Shortest-path slerp of (..., 4) wxyz quaternions (normalized here); frac (...) in [0, 1],
    broadcast against the quaternions' leading axes."""
    q0, q1 = quaternion_normalize(q0), quaternion_normalize(q1)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    frac = np.asarray(frac, np.float64)[..., None]
    # the angle between them from the chord lengths: accurate near 0 and near pi
    omega = 2.0 * np.arctan2(np.linalg.norm(q0 - q1, axis=-1, keepdims=True),
                             np.linalg.norm(q0 + q1, axis=-1, keepdims=True))
    small = omega < 1e-8
    so = np.where(small, 1.0, np.sin(omega))
    w0 = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * omega) / so)
    w1 = np.where(small, frac, np.sin(frac * omega) / so)
    return quaternion_normalize(w0 * q0 + w1 * q1)


# ----------------------------------------------------------------------------- matrices


def rot_axis(axis: int, angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotations about coordinate axis `axis` (0 x, 1 y, 2 z)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def rot_x(angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotations about +X."""
    return rot_axis(0, angle)


def rot_y(angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotations about +Y."""
    return rot_axis(1, angle)


def rot_z(angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotations about +Z."""
    return rot_axis(2, angle)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: (..., 3) radians -> (..., 3, 3); exact near angle 0."""
    aa = np.asarray(aa, dtype=np.float64)
    theta2 = np.sum(aa * aa, axis=-1)[..., None, None]  # (..., 1, 1)
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta)
    # sin(t)/t and (1-cos(t))/t^2 with their Taylor series near 0
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    zero = np.zeros_like(x)
    k = np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )  # (..., 3, 3) cross-product matrix
    return np.broadcast_to(np.eye(3), k.shape) + a * k + b * (k @ k)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis-angle, the angle in [0, pi]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) rotation angle in [0, pi], accurate at 0 and at pi: atan2 of the
    skew part's norm and (trace - 1) / 2 (arccos of the trace alone loses half the digits
    near 0)."""
    R = np.asarray(R, np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, cos)


def geodesic_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle of R1^T R2 in radians, (..., 3, 3) x2 -> (...)."""
    return rotation_angle(np.swapaxes(np.asarray(R1), -1, -2) @ np.asarray(R2))


def rotation_mean(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> their chordal L2 mean (3, 3) (SVD projection of the sum)."""
    u, _, vt = np.linalg.svd(np.sum(R, axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


# ----------------------------------------------------------------------------- 6D


def matrix_to_sixd(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns ``[R00, R10, R20, R01, R11, R21]``."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def sixd_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (the default decoder of `rotations`), in the
    input's floating dtype. Degenerate inputs (a zero first column, or parallel columns: an
    untrained model can emit them) still give a rotation: the missing axis is completed with
    the basis axis least aligned with the first column."""
    d6 = _float(d6)
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.sqrt(np.einsum("...i,...i->...", a1, a1))[..., None]
    if np.all(n1 > _EPS):
        b1 = a1 / n1
    else:
        b1 = np.where(n1 > _EPS, a1 / np.where(n1 > _EPS, n1, 1.0),
                      np.array([1.0, 0.0, 0.0], d6.dtype))
    a2 = a2 - np.einsum("...i,...i->...", b1, a2)[..., None] * b1
    n2 = np.sqrt(np.einsum("...i,...i->...", a2, a2))[..., None]
    if np.all(n2 > _EPS):
        b2 = a2 / n2
    else:
        e = np.eye(3, dtype=d6.dtype)[np.argmin(np.abs(b1), axis=-1)]
        e = e - np.sum(b1 * e, axis=-1, keepdims=True) * b1
        e = e / np.linalg.norm(e, axis=-1, keepdims=True)
        b2 = np.where(n2 > _EPS, a2 / np.where(n2 > _EPS, n2, 1.0), e)
    out = np.empty(d6.shape[:-1] + (3, 3), dtype=d6.dtype)
    out[..., :, 0], out[..., :, 1] = b1, b2
    x1, y1, z1 = b1[..., 0], b1[..., 1], b1[..., 2]
    x2, y2, z2 = b2[..., 0], b2[..., 1], b2[..., 2]
    out[..., 0, 2] = y1 * z2 - z1 * y2
    out[..., 1, 2] = z1 * x2 - x1 * z2
    out[..., 2, 2] = x1 * y2 - y1 * x2
    return out


# ----------------------------------------------------------------------------- kinematics


def _chains(targets: Sequence[int], parents: Sequence[int]) -> list[int]:
    """The joints on the paths from the root to targets, in tree order."""
    need = set()
    for j in targets:
        while j >= 0 and j not in need:
            need.add(j)
            j = parents[j]
    return sorted(need)


# below this many poses the per-joint batched matmul is faster than the structure of arrays
_SOA_MIN = 32


def forward_kinematics(
    local: np.ndarray, offsets: np.ndarray | None = None, root: np.ndarray | None = None,
    parents: Sequence[int] = SMPL_PARENTS, joints: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """`kinematics.forward_kinematics` on the host: (..., J, 3, 3) local rotations, (J, 3) rest
    offsets (default: the default skeleton), (..., 3) root translation (default 0) -> global
    rotations (..., J, 3, 3), positions (..., J, 3), in the input's floating dtype. The root
    joint sits at ``root + offsets[0]``; parents are topologically ordered (parent < child).
    joints: compute only these and their ancestors (the others are left unset)."""
    local = _float(local)
    batch, nj = local.shape[:-3], local.shape[-3]
    offsets = np.asarray(default_rest_offsets() if offsets is None else offsets, local.dtype)
    order = range(len(parents)) if joints is None else _chains(joints, parents)
    lo = local.reshape(-1, nj, 3, 3)
    n = lo.shape[0]
    rt = (np.zeros((n, 3), local.dtype) if root is None
          else np.broadcast_to(np.asarray(root, local.dtype), batch + (3,)).reshape(-1, 3))
    if n < _SOA_MIN:
        g = np.zeros((n, nj, 3, 3), local.dtype)
        q = np.zeros((n, nj, 3), local.dtype)
        for j in order:
            p = parents[j]
            if p < 0:
                g[:, j], q[:, j] = lo[:, j], rt + offsets[j]
            else:
                g[:, j] = g[:, p] @ lo[:, j]
                q[:, j] = q[:, p] + g[:, p] @ offsets[j]
        return g.reshape(batch + (nj, 3, 3)), q.reshape(batch + (nj, 3))
    # structure of arrays: (J, 3, 3, N) so that each product is 27 vector operations over all
    # poses (numpy's batched 3 x 3 matmul is several times slower on many poses)
    lo = np.moveaxis(lo, 0, -1)  # (J, 3, 3, N)
    g = np.zeros((nj, 3, 3, n), local.dtype)
    q = np.zeros((nj, 3, n), local.dtype)
    rt = rt.T  # (3, N)
    for j in order:
        p = parents[j]
        if p < 0:
            g[j] = lo[j]
            q[j] = rt + offsets[j][:, None]
            continue
        gp, lj, o = g[p], lo[j], offsets[j]
        for i in range(3):
            for k in range(3):
                g[j, i, k] = gp[i, 0] * lj[0, k] + gp[i, 1] * lj[1, k] + gp[i, 2] * lj[2, k]
            q[j, i] = q[p, i] + gp[i, 0] * o[0] + gp[i, 1] * o[1] + gp[i, 2] * o[2]
    glob = np.moveaxis(g, -1, 0).reshape(batch + (nj, 3, 3))
    pos = np.moveaxis(q, -1, 0).reshape(batch + (nj, 3))
    return glob, pos


def detect_up_axis(positions: np.ndarray) -> tuple[int, float]:
    """(T, 22, 3) joint positions -> (axis index 0/1/2, sign +-1.0) of the world's up: the
    coordinate axis along which the head is furthest above the ankles' midpoint on average."""
    p = np.asarray(positions, np.float64)
    v = (p[:, HEAD] - 0.5 * (p[:, LEFT_ANKLE] + p[:, RIGHT_ANKLE])).mean(axis=0)  # (3,)
    axis = int(np.argmax(np.abs(v)))
    return axis, (1.0 if v[axis] >= 0 else -1.0)
