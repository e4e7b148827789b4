"""Host-side geometry for the per-frame path: quaternions, 6D, axis-angle and forward kinematics
in NumPy float64.

The tracker path handles a handful of 3x3 matrices a frame; doing it in NumPy keeps device
dispatch off it. Quaternions are (w, x, y, z) unless an order is named ("wxyz" | "xyzw"); 6D =
the first two columns of R; radians.
"""

from __future__ import annotations

import math

import numpy as np

from bodiff_jax import skeleton as sk

QUAT_ORDERS = ("wxyz", "xyzw")


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> unit quaternions (same order); a zero quaternion gives NaNs."""
    q = np.asarray(q, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return q / np.linalg.norm(q, axis=-1, keepdims=True)


def reorder_quat(q: np.ndarray, order: str) -> np.ndarray:
    """(..., 4) in `order` ("wxyz" | "xyzw") -> wxyz."""
    q = np.asarray(q, np.float64)
    if order == "wxyz":
        return q
    if order == "xyzw":
        return q[..., [3, 0, 1, 2]]
    raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {order!r}")


def quat_to_order(q: np.ndarray, order: str) -> np.ndarray:
    """(..., 4) wxyz -> `order`."""
    q = np.asarray(q, np.float64)
    if order == "wxyz":
        return q
    if order == "xyzw":
        return q[..., [1, 2, 3, 0]]
    raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {order!r}")


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz (normalized here) -> (..., 3, 3)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) wxyz with w >= 0 (Shepperd's pivot)."""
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
    )  # (..., 4 pivots, 4)
    pivot = np.argmax(t, axis=-1)[..., None, None]
    u = np.take_along_axis(cands, pivot, axis=-2)[..., 0, :]
    q = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, frac: float | np.ndarray) -> np.ndarray:
    """Shortest-path slerp of (..., 4) wxyz quaternions; frac (...) in [0, 1]."""
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    frac = np.asarray(frac, np.float64)[..., None]
    omega = 2.0 * np.arctan2(np.linalg.norm(q0 - q1, axis=-1, keepdims=True),
                             np.linalg.norm(q0 + q1, axis=-1, keepdims=True))
    small = omega < 1e-8
    so = np.where(small, 1.0, np.sin(omega))
    w0 = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * omega) / so)
    w1 = np.where(small, frac, np.sin(frac * omega) / so)
    return quat_normalize(w0 * q0 + w1 * q1)


def rot_z(angle: float) -> np.ndarray:
    """(3, 3) rotation by `angle` radians about +Z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: int, angle: float) -> np.ndarray:
    """(3, 3) rotation by `angle` radians about coordinate axis `axis` (0 x, 1 y, 2 z)."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    if axis == 1:  # keep the right-handed sign for Y (z -> x)
        R = R.T
    return R


def rotation_mean(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> their chordal L2 mean (3, 3) (SVD projection of the sum)."""
    u, _, vt = np.linalg.svd(np.sum(R, axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def sixd(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns [R00, R10, R20, R01, R11, R21]."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def sixd_to_matrix_gs(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (the default decoder of rotations.py). Degenerate
    inputs (a zero first column, or parallel columns: an untrained model can emit them) still
    give a rotation: the missing axis is completed with a fixed perpendicular direction."""
    d6 = np.asarray(d6, np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = np.where(n1 > 1e-9, a1 / np.where(n1 > 1e-9, n1, 1.0), [1.0, 0.0, 0.0])
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2, axis=-1, keepdims=True)
    # fallback: the basis axis least aligned with b1, orthogonalized
    e = np.eye(3)[np.argmin(np.abs(b1), axis=-1)]
    e = e - np.sum(b1 * e, axis=-1, keepdims=True) * b1
    e = e / np.linalg.norm(e, axis=-1, keepdims=True)
    b2 = np.where(n2 > 1e-9, a2 / np.where(n2 > 1e-9, n2, 1.0), e)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def matrix_to_axis_angle_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis-angle (angle in [0, pi])."""
    q = matrix_to_quat(R)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return np.where(s > 1e-12, v * angle / np.where(s > 1e-12, s, 1.0), 2.0 * v)


def axis_angle_to_matrix_np(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotations (Rodrigues)."""
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.where(theta > 1e-12, theta, 1.0)
    K = np.zeros(aa.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def forward_kinematics_np(
    local_rotmats: np.ndarray,
    rest_offsets: np.ndarray | None = None,
    root_translation: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """kinematics.forward_kinematics in NumPy (for per-frame use): (..., 22, 3, 3) local
    rotations -> (global rotations (..., 22, 3, 3), positions (..., 22, 3)); default offsets:
    the default skeleton."""
    local = np.asarray(local_rotmats, np.float64)
    offsets = sk.default_rest_offsets() if rest_offsets is None else np.asarray(rest_offsets)
    glob = np.empty_like(local)
    pos = np.empty(local.shape[:-1], np.float64)
    for j, p in enumerate(sk.SMPL_PARENTS):
        if p < 0:
            glob[..., j, :, :] = local[..., j, :, :]
            pos[..., j, :] = offsets[j]
            if root_translation is not None:
                pos[..., j, :] = pos[..., j, :] + root_translation
        else:
            glob[..., j, :, :] = glob[..., p, :, :] @ local[..., j, :, :]
            pos[..., j, :] = pos[..., p, :] + np.einsum(
                "...ij,j->...i", glob[..., p, :, :], offsets[j])
    return glob, pos
