"""Device conventions: how a tracker source states poses, and the training frame they map to.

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
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bodiff_jax.vr.geometry import QUAT_ORDERS

DEVICES: tuple[str, ...] = ("head", "left", "right")
NUM_DEVICES = 3
CONVENTIONS = ("openxr", "unity", "generic", "smpl")

# OpenXR axes -> training (AMASS Z-up) axes; a proper rotation.
M_XR_TO_TRAIN = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
# SMPL (Y up, +Z forward) -> AMASS (Z up): +90 degrees about X (the canonical root orientation).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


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
        """(3, 3) basis A: the source's coordinates -> OpenXR's."""
        return np.asarray(self.basis, np.float64)

    def to_dict(self) -> dict:
        """A JSON-able description of the convention."""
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
