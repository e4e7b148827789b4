"""Device poses <-> tracked joint poses (head joint, wrists) in the training frame.

`DeviceToJoint`: per device a fixed rotation D (the joint's SMPL-local axes as columns, in the
device's OpenXR-convention axes) and an offset o (the joint's position in the device frame,
metres): ``R_joint = M R_xr D``, ``p_joint = M (p_xr + R_xr o)`` with M = `M_XR_TO_TRAIN`.
Nominal values:

* HMD: D = diag(-1, 1, -1) (the HMD looks along its -Z, the SMPL head forward is +Z; its +X
  is right, the head's +X is left); the head joint 6 cm below and 8 cm behind the HMD origin.
* Controllers (OpenXR grip: -Z along the tube of the closed fingers, little finger to thumb,
  +X normal to the palm, +Y = Z x X towards the forearm): D from a T-pose holding the
  controllers fist-closed, palms down, tubes pointing forward, where the SMPL wrists are at
  identity; the wrist joint 7 cm from the grip along +Y (up the forearm).

These are nominal: real hardware and grips differ, which the calibration's per-device
rotational offsets absorb. `DeviceAdapter` chains the source convention (`conventions`), the
device-to-joint mapping and a `Calibration`, both ways.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bodiff_jax.geometry.geometry_np import matrix_to_quaternion, quaternion_to_matrix, rot_z
from bodiff_jax.vr.calibration import Calibration
from bodiff_jax.vr.conventions import DEVICES, M_XR_TO_TRAIN, Convention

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
        """The same adapter with `calibration` applied."""
        return DeviceAdapter(self.convention, device_to_joint=self.device_to_joint,
                             calibration=calibration)

    # -- source <-> OpenXR (device frames)

    def to_xr(self, positions, quats) -> tuple[np.ndarray, np.ndarray]:
        """Source poses -> OpenXR-frame (positions (..., 3, 3), rotations (..., 3, 3, 3))."""
        A = self._A
        R = quaternion_to_matrix(quats)
        return np.asarray(positions, np.float64) @ A.T, A @ R @ A.T

    def from_xr(self, p_xr, R_xr) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of to_xr: (positions, wxyz quaternions) in the source convention."""
        A = self._A
        return np.asarray(p_xr) @ A, matrix_to_quaternion(A.T @ np.asarray(R_xr) @ A)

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
            return quaternion_to_matrix(quats), positions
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
            return p0, matrix_to_quaternion(R0)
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
