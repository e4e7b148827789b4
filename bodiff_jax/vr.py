"""VR tracker input: device conventions, device-to-joint mapping, calibration, the 54-D signal
frame by frame, and dropped-frame handling.

Everything here is NumPy float64 on the host (a handful of 3x3 matrices a frame: no device
dispatch on the per-frame path). The recorded-session reader and the record parser live in
`bodiff_jax.vr_session`; the `bodiff stream` command in `bodiff_jax.commands.stream`.

Frames
------
Training frame ("train"): the AMASS world as the data hold it, Z up (X, Y horizontal), joint
rotations mapping each joint's SMPL-local frame (Y up, +Z forward, +X the body's left) into
that world. A default-skeleton body with identity local rotations and root orientation
rot_x(+90 deg) stands upright there facing -Y, its left towards +X ("canonical" heading).

Device conventions (`convention(name, ...)`), each a basis change A into the OpenXR frame:

* ``openxr``: right-handed, +Y up, -Z forward, +X right, metres. A device at identity looks
  along -Z with +Y up (view space; controllers' grip space). Quaternions come as
  ``XrQuaternionf`` = (x, y, z, w): quat_order "xyzw" by default, "wxyz" accepted.
* ``unity``: left-handed, +Y up, +Z forward, +X right. Converted by mirroring Z in positions
  and rotations (p -> (x, y, -z); (qx, qy, qz, qw) -> (-qx, -qy, qz, qw)); quat_order "xyzw"
  (Unity's Quaternion(x, y, z, w)) by default.
* ``generic``: right-handed, with stated ``up`` and ``forward`` axes (e.g. up="+z",
  forward="+x" for ROS); right = forward x up. A device at identity looks along ``forward``
  with ``up`` up (the device-local axes follow the world's convention, as in OpenXR and Unity).
  quat_order "wxyz" by default.
* ``smpl``: already the training frame, poses are the joints' own (head joint, wrists):
  no device-to-joint mapping and no offsets (calibration still applies if given).

OpenXR -> training: ``M_XR_TO_TRAIN`` maps right (+X) -> -X, up (+Y) -> +Z, back (+Z) -> +Y,
so a user facing OpenXR's -Z faces the training frame's canonical -Y.

Device to joint
---------------
`DeviceToJoint`: per device a fixed rotation D (the joint's SMPL-local axes as columns, in the
device's OpenXR-convention axes) and an offset o (the joint's position in the device frame,
metres): ``R_joint = M R_xr D``, ``p_joint = M (p_xr + R_xr o)``. Nominal values:

* HMD: D = diag(-1, 1, -1) (the HMD looks along its -Z, the SMPL head forward is +Z; its +X
  is right, the head's +X is left); the head joint 6 cm below and 8 cm behind the HMD origin.
* Controllers (OpenXR grip: -Z along the tube of the closed fingers, little finger to thumb,
  +X normal to the palm, +Y = Z x X towards the forearm): D from a T-pose holding the
  controllers fist-closed, palms down, tubes pointing forward, where the SMPL wrists are at
  identity; the wrist joint 7 cm from the grip along +Y (up the forearm).

These are nominal: real hardware and grips differ, which the calibration's per-device
rotational offsets absorb.

Calibration
-----------
`Calibration` (height scale s, yaw psi about +Z, translation t, floor height, per-device
rotational offsets Q): ``R = Rz(psi) R_joint Q``, ``p = Rz(psi) s (p_joint - floor e_z) + t``.
`calibrate` estimates them from ~1 s of a user standing still in a T- or A-pose so that the
calibrated signal matches the default skeleton's pose (`reference_pose`).

Signal and dropouts
-------------------
`TrackerSignal` turns joint poses frame by frame into the 54-D layout of REFERENCE §4.
`Resampler` puts timestamped device samples (any rate, any device order) on a 60 fps grid
(linear positions, slerp rotations) and handles dropouts: a missing, NaN or silent device is
interpolated across a gap (when the next sample is known) or held at its last good pose, for up
to ``max_gap`` seconds, then flagged lost (still held). Every frame carries a status per device:
ok / interpolated / held / lost (`STATUS_NAMES`).
"""

from __future__ import annotations

import bisect
import dataclasses
import json
import math
import os
from collections.abc import Callable, Sequence

import numpy as np

from bodiff_jax import skeleton as sk

DEVICES: tuple[str, ...] = ("head", "left", "right")
NUM_DEVICES = 3
STATUS_NAMES: tuple[str, ...] = ("ok", "interpolated", "held", "lost")
OK, INTERPOLATED, HELD, LOST = 0, 1, 2, 3
QUAT_ORDERS = ("wxyz", "xyzw")
CONVENTIONS = ("openxr", "unity", "generic", "smpl")

# OpenXR axes -> training (AMASS Z-up) axes; a proper rotation.
M_XR_TO_TRAIN = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
# SMPL (Y up, +Z forward) -> AMASS (Z up): +90 degrees about X (the canonical root orientation).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Height of the SMPL foot joints (10, 11) above the floor when standing; the bundled synthetic
# set puts them on the floor (0.0); real AMASS fits have them a few centimetres up.
FOOT_JOINT_HEIGHT = 0.0
# Stature (top of the head) = head-joint height + this (an approximation for --height).
HEAD_JOINT_TO_CROWN = 0.16

_EPS_T = 1e-6  # seconds: timestamps this close are the same instant


class CalibrationError(ValueError):
    """The calibration frames cannot give a calibration (moving user, implausible scale)."""


# ----------------------------------------------------------------------------- quaternions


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


def _rot_axis(axis: int, angle: float) -> np.ndarray:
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


# ----------------------------------------------------------------------------- conventions


def parse_axis(text: str) -> np.ndarray:
    """'+y' / 'y' / '-z' -> the signed unit vector (3,)."""
    s = str(text).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in ("x", "y", "z"):
        raise ValueError(f"axis must be one of +x, -x, +y, -y, +z, -z, got {text!r}")
    v = np.zeros(3)
    v["xyz".index(s)] = sign
    return v


@dataclasses.dataclass(frozen=True, kw_only=True)
class Convention:
    """How a source states device poses.

    basis: (3, 3) as nested tuples, the orthogonal matrix A mapping the source's coordinates to
      OpenXR's (det -1 for a left-handed source); rotations map as ``A R A^T``.
    quat_order: the order of quaternion lists in this source ("wxyz" | "xyzw").
    joint_frames: the poses are already the tracked joints' (head, wrists) in the training
      frame (the "smpl" convention): basis, device-to-joint rotations and offsets unused.
    """

    name: str
    basis: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    quat_order: str = "wxyz"
    joint_frames: bool = False
    description: str = ""

    def __post_init__(self):
        A = self.matrix
        if A.shape != (3, 3) or not np.allclose(A @ A.T, np.eye(3), atol=1e-9):
            raise ValueError(f"convention {self.name!r}: basis must be an orthogonal 3x3, got {A}")
        if self.quat_order not in QUAT_ORDERS:
            raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {self.quat_order!r}")

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.basis, np.float64)

    def to_dict(self) -> dict:
        return {"name": self.name, "basis": [list(r) for r in self.basis],
                "quat_order": self.quat_order, "joint_frames": self.joint_frames}


def convention(
    name: str, *, up: str | None = None, forward: str | None = None, quat_order: str | None = None
) -> Convention:
    """A named convention ("openxr" | "unity" | "generic" | "smpl"); generic needs `up` and
    `forward` ("+y", "-z", ...); quat_order overrides the default order of quaternion lists."""
    name = name.lower()
    if name != "generic" and (up is not None or forward is not None):
        raise ValueError(f"up/forward apply to the generic convention only (got {name!r})")
    if name == "openxr":
        return Convention(name="openxr", quat_order=quat_order or "xyzw",
                          description="OpenXR: right-handed, +Y up, -Z forward, metres")
    if name == "unity":
        return Convention(name="unity", basis=((1.0, 0, 0), (0, 1.0, 0), (0, 0, -1.0)),
                          quat_order=quat_order or "xyzw",
                          description="Unity: left-handed, +Y up, +Z forward, metres")
    if name == "smpl":
        return Convention(name="smpl", quat_order=quat_order or "wxyz", joint_frames=True,
                          description="training frame (AMASS Z-up), joint poses")
    if name == "generic":
        if up is None or forward is None:
            raise ValueError("the generic convention needs up and forward axes (e.g. +z, +x)")
        u, f = parse_axis(up), parse_axis(forward)
        if abs(float(u @ f)) > 0.5:
            raise ValueError(f"generic convention: up {up!r} and forward {forward!r} must differ")
        right = np.cross(f, u)
        S = np.stack([right, u, f], axis=1)  # source columns
        T = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])  # OpenXR right, up, forward
        A = T @ S.T
        return Convention(name="generic", basis=tuple(map(tuple, A.tolist())),
                          quat_order=quat_order or "wxyz",
                          description=f"generic right-handed, up {up}, forward {forward}")
    raise ValueError(f"convention must be one of {CONVENTIONS}, got {name!r}")


# ----------------------------------------------------------------------------- device -> joint

# Joint axes (columns) in the device's OpenXR-convention axes, head / left / right.
NOMINAL_DEVICE_TO_JOINT = (
    ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0)),
    ((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
)
# The joint's position in the device frame (OpenXR axes), metres.
NOMINAL_OFFSETS = ((0.0, -0.06, 0.08), (0.0, 0.07, 0.0), (0.0, 0.07, 0.0))


@dataclasses.dataclass(frozen=True, kw_only=True)
class DeviceToJoint:
    """Fixed device-to-joint mapping, per device (head, left, right):
    rotations (3, 3, 3): the joint's SMPL-local axes as columns in device (OpenXR) axes;
    offsets (3, 3): the joint's position in the device frame, metres."""

    rotations: tuple = NOMINAL_DEVICE_TO_JOINT
    offsets: tuple = NOMINAL_OFFSETS

    def __post_init__(self):
        D = np.asarray(self.rotations, np.float64)
        o = np.asarray(self.offsets, np.float64)
        if D.shape != (3, 3, 3) or o.shape != (3, 3):
            raise ValueError(f"DeviceToJoint: rotations (3, 3, 3) and offsets (3, 3), got "
                             f"{D.shape} and {o.shape}")
        eye = np.broadcast_to(np.eye(3), (3, 3, 3))
        if not (np.allclose(D @ np.swapaxes(D, -1, -2), eye, atol=1e-6)
                and np.all(np.linalg.det(D) > 0)):
            raise ValueError("DeviceToJoint.rotations must be proper rotations")
        if not np.all(np.isfinite(o)):
            raise ValueError("DeviceToJoint.offsets must be finite")

    def replace_offsets(self, **by_device) -> DeviceToJoint:
        """A copy with offsets of some devices replaced: replace_offsets(head=(0, -0.05, 0.1))."""
        o = [list(r) for r in self.offsets]
        for name, value in by_device.items():
            if value is None:
                continue
            if name not in DEVICES:
                raise ValueError(f"unknown device {name!r}; expected one of {DEVICES}")
            v = np.asarray(value, np.float64)
            if v.shape != (3,):
                raise ValueError(f"offset of {name} must have 3 numbers, got {v.shape}")
            o[DEVICES.index(name)] = v.tolist()
        return dataclasses.replace(self, offsets=tuple(map(tuple, o)))


# ----------------------------------------------------------------------------- calibration

_IDENTITY_QUATS = ((1.0, 0.0, 0.0, 0.0),) * 3


@dataclasses.dataclass(frozen=True, kw_only=True)
class Calibration:
    """User calibration, applied after the device-to-joint mapping (training axes):
    ``R = Rz(yaw) R_joint Q_d``, ``p = Rz(yaw) scale (p_joint - floor e_z) + translation``.

    scale: the user-height scale against the default skeleton (default height / user height);
    yaw: radians about +Z; translation (3,) metres in the training frame; floor: the floor's
    height along the source's up axis, metres (OpenXR stage space: 0);
    rot_offsets: per device a wxyz quaternion Q_d (in the joint's local frame).
    """

    scale: float = 1.0
    yaw: float = 0.0
    translation: tuple = (0.0, 0.0, 0.0)
    floor: float = 0.0
    rot_offsets: tuple = _IDENTITY_QUATS

    def __post_init__(self):
        if not (np.isfinite(self.scale) and 0.2 <= self.scale <= 5.0):
            raise ValueError(f"Calibration.scale must be in [0.2, 5], got {self.scale}")
        if not (np.isfinite(self.yaw) and np.isfinite(self.floor)):
            raise ValueError("Calibration.yaw and floor must be finite")
        t = np.asarray(self.translation, np.float64)
        q = np.asarray(self.rot_offsets, np.float64)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"Calibration.translation must be 3 finite numbers, got {t}")
        bad_q = q.shape != (3, 4) or not np.all(np.isfinite(q))
        if bad_q or np.any(np.linalg.norm(q, axis=-1) < 1e-6):
            raise ValueError(f"Calibration.rot_offsets must be (3, 4) quaternions, got {q.shape}")

    @property
    def rot_offset_matrices(self) -> np.ndarray:
        return quat_to_matrix(np.asarray(self.rot_offsets))  # (3, 3, 3)

    def to_dict(self) -> dict:
        return {
            "scale": float(self.scale),
            "yaw_deg": math.degrees(self.yaw),
            "translation": [float(v) for v in self.translation],
            "floor": float(self.floor),
            "rot_offsets_wxyz": {d: [float(v) for v in q]
                                 for d, q in zip(DEVICES, self.rot_offsets)},
        }

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "calibration") -> Calibration:
        try:
            rot = d.get("rot_offsets_wxyz", {})
            return cls(
                scale=float(d.get("scale", 1.0)),
                yaw=math.radians(float(d.get("yaw_deg", 0.0))),
                translation=tuple(float(v) for v in d.get("translation", (0.0, 0.0, 0.0))),
                floor=float(d.get("floor", 0.0)),
                rot_offsets=tuple(tuple(float(v) for v in rot.get(n, (1.0, 0, 0, 0)))
                                  for n in DEVICES),
            )
        except (TypeError, AttributeError) as err:
            raise ValueError(f"{where}: malformed calibration ({err})") from None

    def save(self, path: str | os.PathLike, **extra) -> None:
        """Writes the calibration as JSON (atomically); `extra` keys are stored beside it."""
        path = os.fspath(path)
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump({**self.to_dict(), **extra}, f, indent=1)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Calibration:
        path = os.fspath(path)
        try:
            with open(path) as f:
                d = json.load(f)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a calibration JSON file ({err})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a JSON object")  # noqa: TRY004 (a user's file)
        return cls.from_dict(d, where=path)


def scale_for_height(height_m: float, *, foot_height: float = FOOT_JOINT_HEIGHT) -> float:
    """The height scale for a user of stature `height_m` (approximate: stature = head-joint
    height + HEAD_JOINT_TO_CROWN)."""
    if not (np.isfinite(height_m) and 0.5 <= height_m <= 2.6):
        raise ValueError(f"height must be a stature in metres (0.5..2.6), got {height_m}")
    default_stature = reference_head_height(foot_height=foot_height) + HEAD_JOINT_TO_CROWN
    return default_stature / height_m


# ----------------------------------------------------------------------------- adapter


class DeviceAdapter:
    """Device poses (source convention) <-> tracked joint poses in the training frame.

    Poses: positions (..., 3 devices, 3) metres and quaternions (..., 3 devices, 4) wxyz (use
    `reorder_quat` for lists in another order), devices in DEVICES order.
    """

    def __init__(
        self,
        conv: Convention,
        *,
        device_to_joint: DeviceToJoint | None = None,
        calibration: Calibration | None = None,
    ):
        self.convention = conv
        self.device_to_joint = DeviceToJoint() if device_to_joint is None else device_to_joint
        self.calibration = Calibration() if calibration is None else calibration
        self._A = conv.matrix
        self._D = np.asarray(self.device_to_joint.rotations, np.float64)  # (3, 3, 3)
        self._o = np.asarray(self.device_to_joint.offsets, np.float64)  # (3, 3)
        c = self.calibration
        self._Q = c.rot_offset_matrices  # (3, 3, 3)
        self._Rz = rot_z(c.yaw)
        self._t = np.asarray(c.translation, np.float64)
        self._floor = np.array([0.0, 0.0, c.floor])

    def with_calibration(self, calibration: Calibration) -> DeviceAdapter:
        return DeviceAdapter(self.convention, device_to_joint=self.device_to_joint,
                             calibration=calibration)

    # -- source <-> OpenXR (device frames)

    def to_xr(self, positions, quats) -> tuple[np.ndarray, np.ndarray]:
        """Source poses -> OpenXR-frame (positions (..., 3, 3), rotations (..., 3, 3, 3))."""
        A = self._A
        R = quat_to_matrix(quats)
        return np.asarray(positions, np.float64) @ A.T, A @ R @ A.T

    def from_xr(self, p_xr, R_xr) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of to_xr: (positions, wxyz quaternions) in the source convention."""
        A = self._A
        return np.asarray(p_xr) @ A, matrix_to_quat(A.T @ np.asarray(R_xr) @ A)

    # -- source -> joints

    def uncalibrated_joints(self, positions, quats) -> tuple[np.ndarray, np.ndarray]:
        """Joint rotations (..., 3, 3, 3) and positions (..., 3, 3) in training axes before the
        calibration (user metres, floor not removed)."""
        positions = np.asarray(positions, np.float64)
        quats = np.asarray(quats, np.float64)
        if positions.shape[-2:] != (3, 3) or quats.shape[-2:] != (3, 4):
            raise ValueError(f"positions (..., 3, 3) and quats (..., 3, 4) expected, got "
                             f"{positions.shape} and {quats.shape}")
        if self.convention.joint_frames:
            return quat_to_matrix(quats), positions
        p_xr, R_xr = self.to_xr(positions, quats)
        p = p_xr + np.einsum("...dij,dj->...di", R_xr, self._o)
        return M_XR_TO_TRAIN @ R_xr @ self._D, p @ M_XR_TO_TRAIN.T

    def joints_from_devices(self, positions, quats) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated joint rotations (..., 3, 3, 3) and positions (..., 3, 3), training frame."""
        R0, p0 = self.uncalibrated_joints(positions, quats)
        c = self.calibration
        R = self._Rz @ R0 @ self._Q
        p = c.scale * (p0 - self._floor) @ self._Rz.T + self._t
        return R, p

    # -- joints -> source (rendering test motions, mapping outputs back)

    def devices_from_joints(self, rot, pos) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of joints_from_devices: tracked joint rotations (..., 3, 3, 3) and positions
        (..., 3, 3) in the training frame -> device (positions, wxyz quaternions)."""
        rot = np.asarray(rot, np.float64)
        pos = np.asarray(pos, np.float64)
        c = self.calibration
        R0 = self._Rz.T @ rot @ np.swapaxes(self._Q, -1, -2)
        p0 = (pos - self._t) @ self._Rz / c.scale + self._floor
        if self.convention.joint_frames:
            return p0, matrix_to_quat(R0)
        R_xr = M_XR_TO_TRAIN.T @ R0 @ np.swapaxes(self._D, -1, -2)
        p_xr = p0 @ M_XR_TO_TRAIN - np.einsum("...dij,dj->...di", R_xr, self._o)
        return self.from_xr(p_xr, R_xr)

    def positions_to_device(self, points) -> np.ndarray:
        """Training-frame points (..., 3) -> the source world (inverse calibration and axes)."""
        p0 = (np.asarray(points, np.float64) - self._t) @ self._Rz / self.calibration.scale
        p0 = p0 + self._floor
        if self.convention.joint_frames:
            return p0
        return p0 @ M_XR_TO_TRAIN @ self._A


# ----------------------------------------------------------------------------- reference pose


def reference_pose(
    pose: str = "T", *, a_pose_deg: float = 45.0, foot_height: float = FOOT_JOINT_HEIGHT
) -> tuple[np.ndarray, np.ndarray]:
    """The default skeleton standing in a T- or A-pose in the training frame: facing -Y (root
    orientation rot_x(90)), pelvis above the origin, foot joints `foot_height` above the floor.
    A-pose: the shoulders lowered by `a_pose_deg`. Returns global rotations (22, 3, 3) and
    positions (22, 3)."""
    pose = pose.upper()
    if pose not in ("T", "A"):
        raise ValueError(f"calibration pose must be 'T' or 'A', got {pose!r}")
    local = np.broadcast_to(np.eye(3), (sk.NUM_JOINTS, 3, 3)).copy()
    local[0] = Y_UP_TO_Z_UP
    if pose == "A":
        a = math.radians(a_pose_deg)
        local[16] = _rot_axis(2, -a)  # left arm (+X) down about the forward axis
        local[17] = _rot_axis(2, a)
    rot, pos = forward_kinematics_np(local)
    pos = pos + np.array([0.0, 0.0, foot_height - pos[[10, 11], 2].min()])
    return rot, pos


def reference_head_height(*, foot_height: float = FOOT_JOINT_HEIGHT) -> float:
    """The default skeleton's head-joint height above the floor when standing (metres)."""
    return float(reference_pose("T", foot_height=foot_height)[1][sk.HEAD, 2])


def calibrate(
    adapter: DeviceAdapter,
    positions,
    quats,
    *,
    pose: str = "T",
    scale_from: str = "head",
    floor: float | None = None,
    a_pose_deg: float = 45.0,
    foot_height: float = FOOT_JOINT_HEIGHT,
    max_motion: float = 0.08,
) -> tuple[Calibration, dict]:
    """Estimates a Calibration from frames of a user standing still in a T- or A-pose.

    positions (N, 3, 3), quats (N, 3, 4) wxyz: device poses in the adapter's convention (its
    own calibration is ignored; its device-to-joint mapping is used).
    scale_from: "head" (head-joint height above the floor at `floor`, default the adapter's
      calibration floor: stage-space origins on the floor) or "span" (wrist-to-wrist distance:
      T-pose; the floor is then estimated from the head height).
    Estimates the height scale, the yaw (from the right-to-left wrist direction), a horizontal
    translation (head above the reference head) and per-device rotational offsets so that the
    calibrated mean pose equals `reference_pose`. Raises CalibrationError if a device moved
    more than `max_motion` metres or the scale is implausible.
    Returns (calibration, report) with report: scale, yaw_deg, floor, motion_m, and the
    per-device residual position error after calibration (metres).
    """
    if scale_from not in ("head", "span"):
        raise ValueError(f"scale_from must be 'head' or 'span', got {scale_from!r}")
    positions = np.asarray(positions, np.float64)
    quats = np.asarray(quats, np.float64)
    if positions.ndim != 3 or positions.shape[0] < 1:
        raise ValueError(f"calibration positions must be (N >= 1, 3, 3), got {positions.shape}")
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(quats))):
        raise CalibrationError("calibration frames contain NaN poses (a device was not tracked)")
    R0, p0 = adapter.uncalibrated_joints(positions, quats)  # (N, 3, 3, 3), (N, 3, 3)
    med = np.median(p0, axis=0)  # (3, 3)
    motion = float(np.max(np.linalg.norm(p0 - med, axis=-1)))
    if motion > max_motion:
        raise CalibrationError(
            f"a device moved {motion:.3f} m during calibration (limit {max_motion} m): "
            f"stand still in a {pose.upper()}-pose")
    ref_rot, ref_pos = reference_pose(pose, a_pose_deg=a_pose_deg, foot_height=foot_height)
    ref_rot, ref_pos = ref_rot[list(sk.TRACKED_JOINTS)], ref_pos[list(sk.TRACKED_JOINTS)]
    if scale_from == "head":
        floor = adapter.calibration.floor if floor is None else float(floor)
        head_h = med[0, 2] - floor
        if head_h <= 0.2:
            raise CalibrationError(
                f"head joint only {head_h:.3f} m above the floor at {floor:.3f} m: give the "
                "floor height (a stage-space origin is on the floor) or use scale_from='span'")
        scale = ref_pos[0, 2] / head_h
    else:
        span = float(np.linalg.norm(med[1] - med[2]))
        if span < 0.2:
            raise CalibrationError(f"wrists only {span:.3f} m apart: not a T-pose")
        scale = float(np.linalg.norm(ref_pos[1] - ref_pos[2])) / span
        floor = float(med[0, 2] - ref_pos[0, 2] / scale)
    if not 0.4 <= scale <= 2.5:
        raise CalibrationError(
            f"implausible height scale {scale:.3f} (user {1 / scale:.2f}x the default "
            "skeleton): check the floor height, the units (metres) and the pose")
    left = (med[1] - med[2])[:2]
    left_ref = (ref_pos[1] - ref_pos[2])[:2]
    yaw = math.atan2(left_ref[1], left_ref[0]) - math.atan2(left[1], left[0])
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    Rz = rot_z(yaw)
    scaled = scale * (med - np.array([0.0, 0.0, floor])) @ Rz.T
    translation = (ref_pos[0] - scaled[0]) * np.array([1.0, 1.0, 0.0])
    rot_offsets = []
    for d in range(NUM_DEVICES):
        rel = np.swapaxes(Rz @ R0[:, d], -1, -2) @ ref_rot[d]  # (N, 3, 3)
        rot_offsets.append(matrix_to_quat(rotation_mean(rel)))
    cal = Calibration(scale=float(scale), yaw=float(yaw), translation=tuple(translation.tolist()),
                      floor=float(floor), rot_offsets=tuple(tuple(q.tolist()) for q in rot_offsets))
    _, p_cal = adapter.with_calibration(cal).joints_from_devices(positions, quats)
    residual = np.linalg.norm(np.mean(p_cal, axis=0) - ref_pos, axis=-1)
    report = {
        "pose": pose.upper(),
        "frames": int(positions.shape[0]),
        "scale": float(scale),
        "user_height_m": float((ref_pos[0, 2] - foot_height + HEAD_JOINT_TO_CROWN) / scale),
        "yaw_deg": math.degrees(yaw),
        "floor": float(floor),
        "motion_m": motion,
        "residual_m": {n: float(r) for n, r in zip(DEVICES, residual)},
    }
    return cal, report


# ----------------------------------------------------------------------------- 54-D signal


class TrackerSignal:
    """Builds the 54-D sparse frames (REFERENCE §4) one frame at a time.

    push(rot (3, 3, 3), pos (3, 3)) of the tracked joints (head, left wrist, right wrist) in
    the training frame -> (54,) float64: [6D of R_t | 6D of R_{t-1}^T R_t | p_t | p_t - p_{t-1}].
    The first frame after construction or reset() has no predecessor: with first_frame="skip"
    (the training preprocessing drops frame 0) push returns None; with "zero_velocity" it
    returns the frame with identity rotation velocity and zero position differences.
    """

    def __init__(self, *, first_frame: str = "skip"):
        if first_frame not in ("skip", "zero_velocity"):
            raise ValueError(f"first_frame must be 'skip' or 'zero_velocity', got {first_frame!r}")
        self.first_frame = first_frame
        self.reset()

    def reset(self) -> None:
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def push(self, rot, pos) -> np.ndarray | None:
        rot = np.asarray(rot, np.float64)
        pos = np.asarray(pos, np.float64)
        if rot.shape != (3, 3, 3) or pos.shape != (3, 3):
            raise ValueError(f"rot (3, 3, 3) and pos (3, 3) expected, got {rot.shape}, {pos.shape}")
        prev = self._prev
        self._prev = (rot, pos)
        if prev is None:
            if self.first_frame == "skip":
                return None
            prev = (rot, pos)
        rot_prev, pos_prev = prev
        vel = np.swapaxes(rot_prev, -1, -2) @ rot
        return np.concatenate([sixd(rot).reshape(18), sixd(vel).reshape(18),
                               pos.reshape(9), (pos - pos_prev).reshape(9)])


# ----------------------------------------------------------------------------- resampling


@dataclasses.dataclass(frozen=True)
class DeviceFrame:
    """One frame on the output grid: index k, time t = t0 + k / fps (seconds), device
    positions (3, 3) and wxyz quaternions (3, 4) in the source convention, status (3,) int8
    (STATUS_NAMES), restart: the first frame after the grid restarted (a timestamp jump)."""

    index: int
    t: float
    positions: np.ndarray
    quats: np.ndarray
    status: np.ndarray
    restart: bool = False

    def status_names(self) -> dict[str, str]:
        return {d: STATUS_NAMES[int(s)] for d, s in zip(DEVICES, self.status)}


class Resampler:
    """Timestamped device samples (any rate and device order) -> frames on an `fps` grid.

    add(t, device, position (3,) | None, quat (4,) wxyz | None): a sample (None = the device
    reported no valid pose). Samples of one device must come in increasing time; an earlier
    or repeated time is dropped with a message. frames() returns the frames that are due:
    frame k (time t0 + k / fps, t0 = the first sample's time) once the latest sample time (the
    clock) reaches it plus `lookahead` (with no lookahead and the clock exactly at the frame's
    time: once every device has reported for that time); flush() returns the rest. Frames
    before every device has had a good sample are skipped (reported once).

    Per device at time t, with i the last good sample at or before t and j the next one:
    ok when t is within `normal_gap` of i, or i and j are at most normal_gap apart
    (interpolated linearly / by slerp); "interpolated" when i and j are further apart but at
    most `max_gap` (only possible once j has arrived: with lookahead, or when j arrives just
    in time); otherwise the last good pose is held ("held") until t - t_i exceeds `max_gap`,
    then "lost" (still held). A clock jump of more than `max_jump` seconds restarts the grid.
    """

    def __init__(
        self,
        *,
        fps: float = 60.0,
        lookahead: float = 0.0,
        normal_gap: float = 0.05,
        max_gap: float = 0.5,
        max_jump: float = 5.0,
        on_message: Callable[[str], None] | None = None,
    ):
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        if not (0 <= lookahead and 0 < normal_gap <= max_gap and max_jump > max_gap):
            raise ValueError(f"need 0 <= lookahead, 0 < normal_gap <= max_gap < max_jump, got "
                             f"{lookahead}, {normal_gap}, {max_gap}, {max_jump}")
        self.fps, self.lookahead = float(fps), float(lookahead)
        self.normal_gap, self.max_gap = float(normal_gap), float(max_gap)
        self.max_jump = float(max_jump)
        self._msg = on_message or (lambda m: None)
        self._samples: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[], [], []]
        self._last_t = [-math.inf] * 3
        self._t0: float | None = None
        self._k = 0  # next grid index
        self._index = 0  # next output frame index (continues over restarts)
        self._clock = -math.inf
        self._status = [OK] * 3
        self._waiting_reported = False
        self._restart = False
        self._pending: list[DeviceFrame] = []
        self.dropped_out_of_order = 0

    @property
    def clock(self) -> float:
        return self._clock

    def add(self, t: float, device: int, position=None, quat=None, *, where: str = "") -> bool:
        """Adds one sample; returns False if it was dropped (out of order)."""
        t = float(t)
        prefix = f"{where}: " if where else ""
        if t <= self._last_t[device] + _EPS_T * 0.5:
            self.dropped_out_of_order += 1
            self._msg(f"{prefix}{DEVICES[device]} timestamp {t:.6f} s is not after "
                      f"{self._last_t[device]:.6f} s: dropped (out of order)")
            return False
        self._last_t[device] = t
        if self._t0 is not None and t > self._clock + self.max_jump:
            self._msg(f"{prefix}timestamps jump by {t - self._clock:.3f} s: restarting the frame "
                      "grid (every device must report again)")
            self._pending.extend(self._emit(force=True))
            self._samples = [[], [], []]
            self._t0, self._k, self._restart = t, 0, True
            self._waiting_reported = False
        if self._t0 is None:
            self._t0 = t
        if position is not None and quat is not None:
            self._samples[device].append((t, np.asarray(position, np.float64),
                                          quat_normalize(quat)))
        self._clock = max(self._clock, t)
        return True

    def _due(self, force: bool) -> bool:
        if self._t0 is None:
            return False
        tk = self._t0 + self._k / self.fps
        if force:
            return tk <= self._clock + _EPS_T
        if tk + self.lookahead > self._clock + _EPS_T:
            return False
        if self.lookahead > 0 or self._clock > tk + _EPS_T:
            return True
        # the clock is exactly at tk: wait until every device has reported for tk (per-device
        # records of one instant arrive one by one) or a later sample arrives
        return all(t >= tk - _EPS_T for t in self._last_t)

    def frames(self) -> list[DeviceFrame]:
        """Frames that are due now (see the class docstring)."""
        out, self._pending = self._pending, []
        return out + self._emit(force=False)

    def flush(self) -> list[DeviceFrame]:
        """All remaining frames up to the clock (end of input)."""
        out, self._pending = self._pending, []
        return out + self._emit(force=True)

    def _emit(self, force: bool) -> list[DeviceFrame]:
        out = []
        while self._due(force):
            f = self._make(self._t0 + self._k / self.fps)
            self._k += 1
            if f is not None:
                out.append(f)
        return out

    def _make(self, tk: float) -> DeviceFrame | None:
        missing = [DEVICES[d] for d in range(3)
                   if not self._samples[d] or self._samples[d][0][0] > tk + _EPS_T]
        if missing:
            if not self._waiting_reported:
                self._msg(f"t={tk:.3f} s: waiting for {', '.join(missing)} (no pose yet): "
                          "frames skipped until every device has reported")
                self._waiting_reported = True
            return None
        if self._waiting_reported:
            self._msg(f"t={tk:.3f} s: every device has reported; streaming")
            self._waiting_reported = False
        pos = np.empty((3, 3))
        quat = np.empty((3, 4))
        status = np.empty(3, np.int8)
        for d in range(3):
            pos[d], quat[d], status[d] = self._device_at(d, tk)
        frame = DeviceFrame(self._index, tk, pos, quat, status, self._restart)
        self._index += 1
        self._restart = False
        for d in range(3):
            if status[d] != self._status[d]:
                self._report_status(d, int(status[d]), tk, frame.index)
                self._status[d] = int(status[d])
        return frame

    def _device_at(self, d: int, tk: float):
        s = self._samples[d]
        times = [x[0] for x in s]
        i = bisect.bisect_right(times, tk + _EPS_T) - 1  # last good sample at or before tk
        ti, pi, qi = s[i]
        if i > 0:
            del s[:i]  # earlier samples are never needed again (tk only grows)
            i = 0
        since = tk - ti
        if since <= _EPS_T:
            return pi, qi, OK
        if len(s) > i + 1:
            tj, pj, qj = s[i + 1]
            gap = tj - ti
            if gap <= self.max_gap:
                frac = since / gap
                p = pi + frac * (pj - pi)
                q = quat_slerp(qi, qj, frac)
                return p, q, OK if gap <= self.normal_gap else INTERPOLATED
        if since <= self.normal_gap:
            return pi, qi, OK
        return pi, qi, HELD if since <= self.max_gap else LOST

    def _report_status(self, d: int, status: int, tk: float, index: int) -> None:
        name = DEVICES[d]
        at = f"t={tk:.3f} s (frame {index})"
        if status == HELD:
            self._msg(f"{at}: {name} not tracked: holding its last pose (up to {self.max_gap:g} s)")
        elif status == INTERPOLATED:
            self._msg(f"{at}: {name} missing: interpolating across the gap")
        elif status == LOST:
            self._msg(f"{at}: {name} lost (no pose for more than {self.max_gap:g} s): holding its "
                      "last pose, frames flagged 'lost'")
        else:
            self._msg(f"{at}: {name} tracked again")


def resample_arrays(
    times: np.ndarray,
    positions: np.ndarray,
    quats: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    fps: float = 60.0,
    max_gap: float = 0.5,
    normal_gap: float = 0.05,
    on_message: Callable[[str], None] | None = None,
) -> list[DeviceFrame]:
    """Offline resampling of per-frame arrays: times (N,), positions (N, 3, 3), quats (N, 3, 4)
    wxyz, valid (N, 3) bool (default: finite) -> DeviceFrames at `fps` (lookahead = max_gap, so
    gaps up to max_gap are interpolated)."""
    times = np.asarray(times, np.float64)
    positions = np.asarray(positions, np.float64)
    quats = np.asarray(quats, np.float64)
    if valid is None:
        valid = np.isfinite(positions).all(-1) & np.isfinite(quats).all(-1)
    rs = Resampler(fps=fps, lookahead=max_gap, max_gap=max_gap, normal_gap=normal_gap,
                   on_message=on_message)
    out: list[DeviceFrame] = []
    for n in range(times.shape[0]):
        for d in range(3):
            ok = bool(valid[n, d])
            rs.add(times[n], d, positions[n, d] if ok else None, quats[n, d] if ok else None,
                   where=f"frame {n}")
        out.extend(rs.frames())
    out.extend(rs.flush())
    return out


def status_counts(frames: Sequence[DeviceFrame]) -> dict[str, dict[str, int]]:
    """Per device, how many frames had each status."""
    counts = {d: dict.fromkeys(STATUS_NAMES, 0) for d in DEVICES}
    for f in frames:
        for d, s in zip(DEVICES, f.status):
            counts[d][STATUS_NAMES[int(s)]] += 1
    return counts
