"""User calibration: height scale, heading, floor and per-device rotational offsets.

`Calibration` (height scale s, yaw psi about +Z, translation t, floor height, per-device
rotational offsets Q), applied after the device-to-joint mapping in training axes:
``R = Rz(psi) R_joint Q``, ``p = Rz(psi) s (p_joint - floor e_z) + t``.
`calibrate` estimates them from ~1 s of a user standing still in a T- or A-pose so that the
calibrated signal matches the default skeleton's pose (`reference_pose`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Protocol

import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry.geometry_np import (
    forward_kinematics,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rot_axis,
    rot_z,
    rotation_mean,
)
from bodiff_jax.vr.conventions import DEVICES, NUM_DEVICES, Y_UP_TO_Z_UP

# Height of the SMPL foot joints (10, 11) above the floor when standing; the bundled synthetic
# set puts them on the floor (0.0); real AMASS fits have them a few centimetres up.
FOOT_JOINT_HEIGHT = 0.0
# Stature (top of the head) = head-joint height + this (an approximation for --height).
HEAD_JOINT_TO_CROWN = 0.16

_IDENTITY_QUATS = ((1.0, 0.0, 0.0, 0.0),) * 3


class CalibrationError(ValueError):
    """The calibration frames cannot give a calibration (moving user, implausible scale)."""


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
        return quaternion_to_matrix(np.asarray(self.rot_offsets))  # (3, 3, 3)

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
        fileio.write_json(path, {**self.to_dict(), **extra}, indent=1)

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
        local[16] = rot_axis(2, -a)  # left arm (+X) down about the forward axis
        local[17] = rot_axis(2, a)
    rot, pos = forward_kinematics(local)
    pos = pos + np.array([0.0, 0.0, foot_height - pos[[10, 11], 2].min()])
    return rot, pos


def reference_head_height(*, foot_height: float = FOOT_JOINT_HEIGHT) -> float:
    """The default skeleton's head-joint height above the floor when standing (metres)."""
    return float(reference_pose("T", foot_height=foot_height)[1][sk.HEAD, 2])


def scale_for_height(height_m: float, *, foot_height: float = FOOT_JOINT_HEIGHT) -> float:
    """The height scale for a user of stature `height_m` (approximate: stature = head-joint
    height + HEAD_JOINT_TO_CROWN)."""
    if not (np.isfinite(height_m) and 0.5 <= height_m <= 2.6):
        raise ValueError(f"height must be a stature in metres (0.5..2.6), got {height_m}")
    default_stature = reference_head_height(foot_height=foot_height) + HEAD_JOINT_TO_CROWN
    return default_stature / height_m


class JointAdapter(Protocol):
    """What `calibrate` needs of an adapter (`vr.adapter.DeviceAdapter` is one; adapter.py
    imports this module, so the type is named here by what it does)."""

    calibration: Calibration

    def uncalibrated_joints(self, positions, quats) -> tuple[np.ndarray, np.ndarray]: ...

    def with_calibration(self, calibration: Calibration) -> JointAdapter: ...

    def joints_from_devices(self, positions, quats) -> tuple[np.ndarray, np.ndarray]: ...


def calibrate(
    adapter: JointAdapter,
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
        rot_offsets.append(matrix_to_quaternion(rotation_mean(rel)))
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
