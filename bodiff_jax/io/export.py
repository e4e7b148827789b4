"""Export motions to BVH (Blender, MotionBuilder, ...) and to AMASS-layout .npz.

BVH written here:
  * ``ROOT pelvis`` with 6 channels (``Xposition Yposition Zposition`` then the rotations),
    every other joint a ``JOINT`` with 3 rotation channels, an ``End Site`` under each leaf
    joint (feet, head, wrists) 10 cm along the leaf's bone direction.
  * Rotation channels in the declared Euler order (default ``ZXY``, the usual mocap order):
    channels ``Zrotation Xrotation Yrotation`` mean R_local = Rz(z) @ Rx(x) @ Ry(y) acting on
    column vectors, angles in degrees, which is how BVH readers (Blender's included) compose
    them.
  * Lengths in CENTIMETRES (``scale=100`` from our metres). Blender's BVH importer takes a
    "Scale" option: use 0.01 to get metres back. ``read_bvh`` uses ``scale=0.01`` by default.
  * The root's OFFSET is 0 and its position channels carry the absolute pelvis position
    (rest pelvis + translation), so readers that add or ignore the root OFFSET agree.
  * Axes: the data are written as they are. AMASS motions are Z-up; Blender's BVH importer
    assumes Y-up unless you set "Up: Z" (or pass ``z_up_to_y_up=True`` here, which rotates the
    world by -90 degrees about X so the default import stands the body up).

AMASS .npz: the SMPL+H G layout of docs/REFERENCE.md section 3 (poses (T,156) with zero hands, trans, betas
(16,), gender, mocap_framerate, dmpls zeros), loadable with ``np.load(allow_pickle=False)``.

All writes are atomic (temporary file in the same directory, then os.replace).
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from bodiff_jax.data.bvh import euler_matrices, local_motion, parse_bvh
from bodiff_jax.io import fileio
from bodiff_jax.geometry.geometry_np import rot_axis
from bodiff_jax.geometry.skeleton import JOINT_NAMES, SMPL_PARENTS

_AXES = {"X": 0, "Y": 1, "Z": 2}
END_SITE_LENGTH = 0.10  # metres


# ----------------------------------------------------------------------------- Euler angles


def _check_order(order: str) -> str:
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of 'XYZ', got {order!r}")
    return order


def euler_to_matrix(angles: np.ndarray, order: str = "ZXY") -> np.ndarray:
    """(..., 3) radians, angle k about axis order[k] -> R = R_order[0] R_order[1] R_order[2]."""
    order = _check_order(order)
    return euler_matrices(np.degrees(np.asarray(angles, np.float64)), order)


def matrix_to_euler(rotmats: np.ndarray, order: str = "ZXY") -> np.ndarray:
    """(..., 3, 3) -> (..., 3) radians with R = R_i(a) R_j(b) R_k(c), (i, j, k) = order.

    Tait-Bryan decomposition: b in [-pi/2, pi/2], a and c in (-pi, pi]; at gimbal lock
    (|b| = pi/2) c is set to 0 and a carries the whole remaining rotation.
    """
    order = _check_order(order)
    i, j, k = (_AXES[a] for a in order)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for the cyclic orders XYZ, YZX, ZXY
    r = np.asarray(rotmats, np.float64)
    sin_b = sign * r[..., i, k]
    cos_b = np.sqrt(r[..., i, i] ** 2 + r[..., i, j] ** 2)
    b = np.arctan2(sin_b, cos_b)
    a = np.arctan2(-sign * r[..., j, k], r[..., k, k])
    c = np.arctan2(-sign * r[..., i, j], r[..., i, i])
    locked = cos_b < 1e-9
    if np.any(locked):
        a_lock = np.arctan2(sign * r[..., k, j], r[..., j, j])
        a = np.where(locked, a_lock, a)
        c = np.where(locked, 0.0, c)
    return np.stack([a, b, c], axis=-1)


# ----------------------------------------------------------------------------- BVH


def _children(parents: Sequence[int]) -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    return kids


def write_bvh(
    path: str | os.PathLike,
    local_rotmats,
    offsets,
    root_translation,
    fps: float = 60.0,
    joint_names: Sequence[str] = JOINT_NAMES,
    *,
    parents: Sequence[int] = SMPL_PARENTS,
    order: str = "ZXY",
    scale: float = 100.0,
    z_up_to_y_up: bool = False,
) -> str:
    """Write a BVH file.

    Args:
      path: output file (.bvh).
      local_rotmats: (T, J, 3, 3) local rotations, root = global orientation.
      offsets: (J, 3) rest offsets from the parent in metres (row 0 = rest pelvis position),
        as for kinematics.forward_kinematics.
      root_translation: (T, 3) metres, added to the rest pelvis position.
      fps: frame rate (Frame Time = 1 / fps).
      joint_names: J names (no whitespace).
      parents: J parent indices with a single root, parents before children.
      order: Euler order of the rotation channels.
      scale: metres -> file units (100: centimetres).
      z_up_to_y_up: rotate the world from Z-up (AMASS) to Y-up (BVH/Blender default).

    Returns:
      the path written.
    """
    path = os.fspath(path)
    order = _check_order(order)
    rot = np.asarray(local_rotmats, np.float64)
    off = np.asarray(offsets, np.float64)
    trans = np.asarray(root_translation, np.float64)
    parents = tuple(int(p) for p in parents)
    num = len(parents)
    if rot.ndim != 4 or rot.shape[1:] != (num, 3, 3):
        raise ValueError(f"local_rotmats: expected (T, {num}, 3, 3), got {rot.shape}")
    t = rot.shape[0]
    if t < 1:
        raise ValueError("local_rotmats: no frames")
    if off.shape != (num, 3):
        raise ValueError(f"offsets: expected ({num}, 3), got {off.shape}")
    if trans.shape != (t, 3):
        raise ValueError(f"root_translation: expected ({t}, 3), got {trans.shape}")
    if len(joint_names) != num or any(re.search(r"\s", n) or not n for n in joint_names):
        raise ValueError(f"joint_names: need {num} non-empty names without spaces")
    roots = [j for j, p in enumerate(parents) if p < 0]
    if roots != [0] or any(p >= j for j, p in enumerate(parents) if p >= 0):
        raise ValueError(
            f"parents: need one root at index 0 and parents before children, got {parents}"
        )
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    for name, a in (("local_rotmats", rot), ("offsets", off), ("root_translation", trans)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")

    root_pos = trans + off[0]  # (T, 3) absolute pelvis position
    root_rot = rot[:, 0]
    if z_up_to_y_up:
        conv = rot_axis(0, np.asarray(-np.pi / 2))  # (x, y, z) -> (x, z, -y)
        root_pos = root_pos @ conv.T
        root_rot = conv @ root_rot
    rot = rot.copy()
    rot[:, 0] = root_rot
    euler_deg = np.degrees(matrix_to_euler(rot, order))  # (T, J, 3)

    kids = _children(parents)
    axis_names = " ".join(f"{a}rotation" for a in order)
    out = io.StringIO()
    out.write("HIERARCHY\n")
    dfs: list[int] = []

    def fmt(v) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        dfs.append(j)
        if j == 0:
            out.write(f"ROOT {joint_names[j]}\n{pad}{{\n")
            out.write(f"{pad}  OFFSET {fmt((0.0, 0.0, 0.0))}\n")
            out.write(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {axis_names}\n")
        else:
            out.write(f"{pad}JOINT {joint_names[j]}\n{pad}{{\n")
            out.write(f"{pad}  OFFSET {fmt(off[j] * scale)}\n")
            out.write(f"{pad}  CHANNELS 3 {axis_names}\n")
        if kids[j]:
            for c in kids[j]:
                emit(c, depth + 1)
        else:
            bone = off[j]
            norm = np.linalg.norm(bone)
            end = (
                bone / norm * END_SITE_LENGTH if norm > 1e-8 else np.array([0, END_SITE_LENGTH, 0])
            )
            out.write(
                f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {fmt(end * scale)}\n{pad}  }}\n"
            )
        out.write(f"{pad}}}\n")

    emit(0, 0)
    out.write("MOTION\n")
    out.write(f"Frames: {t}\n")
    out.write(f"Frame Time: {1.0 / fps:.8f}\n")
    values = np.concatenate([root_pos[:, None, :] * scale, euler_deg[:, dfs, :]], axis=1).reshape(
        t, -1
    )  # (T, 3 + 3J): root position, then rotations in hierarchy order
    for row in values:
        out.write(fmt(row) + "\n")
    fileio.write_bytes(path, out.getvalue().encode("ascii"))
    return path


class BvhMotion(NamedTuple):
    """A parsed BVH file, joints in the file's hierarchy order (or the order asked for)."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray  # (J, 3) metres (root row: the root OFFSET)
    local_rotmats: np.ndarray  # (T, J, 3, 3)
    root_translation: np.ndarray  # (T, 3) metres, the root's position channels (0 if none)
    fps: float


def read_bvh(
    path: str | os.PathLike, *, scale: float = 0.01, joint_names: Sequence[str] | None = None
) -> BvhMotion:
    """Parse a BVH file as it is written (`bodiff_jax.data.bvh.parse_bvh`: any Euler order
    per joint, position channels on any joint; a non-root joint's channels move it only per
    `local_motion`, its row of ``offsets`` stays the OFFSET).

    Lengths are multiplied by ``scale`` (0.01: centimetres -> metres). With ``joint_names``,
    joints are reordered to that order (every name must be present; parents remapped).
    ``forward_kinematics(m.local_rotmats, m.offsets, m.parents, m.root_translation)`` rebuilds
    the joint positions.
    """
    bvh = parse_bvh(path)
    rotmats, local_trans = local_motion(bvh)
    names = list(bvh.names)
    parents = list(bvh.parents)
    offsets = bvh.offsets
    # the root's position channels: what local_motion placed minus its OFFSET (0 if none)
    root_translation = local_trans[:, 0] - offsets[0]
    offs = np.asarray(offsets, np.float64) * scale
    root_translation = root_translation * scale
    parents_t = tuple(parents)
    if joint_names is not None:
        missing = [n for n in joint_names if n not in names]
        if missing or len(joint_names) != len(names):
            raise ValueError(f"{path}: joints {missing} not in the file (has {names})")
        perm = [names.index(n) for n in joint_names]
        inv = {old: new for new, old in enumerate(perm)}
        parents_t = tuple(inv[parents[o]] if parents[o] >= 0 else -1 for o in perm)
        offs = offs[perm]
        rotmats = rotmats[:, perm]
        names = list(joint_names)
    return BvhMotion(
        names=tuple(names),
        parents=parents_t,
        offsets=offs,
        local_rotmats=rotmats,
        root_translation=root_translation,
        fps=1.0 / bvh.frame_time,
    )


# ----------------------------------------------------------------------------- AMASS npz

AMASS_POSE_DIM = 156  # SMPL+H: 52 joints x 3
NUM_BETAS = 16
NUM_DMPLS = 8


def write_amass_npz(
    path: str | os.PathLike,
    pose_aa,
    trans,
    fps: float = 60.0,
    gender: str = "male",
    betas=None,
) -> str:
    """Write a motion in the AMASS SMPL+H G layout.

    Args:
      pose_aa: (T, 22, 3) or (T, 66) local axis-angle, radians (root first); the 30 hand
        joints are written as zeros. (T, 156) is accepted as it is.
      trans: (T, 3) root translation, metres.
      fps: stored as mocap_framerate.
      gender: "male", "female" or "neutral".
      betas: None (zeros) or up to 16 shape coefficients (padded with zeros to 16).

    Returns:
      the path written. Keys: poses (T,156) f64, trans (T,3) f64, betas (16,) f64, gender
      (0-d str), mocap_framerate (0-d f64), dmpls (T,8) f64 zeros.
    """
    path = os.fspath(path)
    pose = np.asarray(pose_aa, np.float64)
    if pose.ndim == 3 and pose.shape[1:] == (22, 3):
        pose = pose.reshape(pose.shape[0], 66)
    if pose.ndim != 2 or pose.shape[1] not in (66, AMASS_POSE_DIM):
        raise ValueError(f"pose_aa: expected (T, 22, 3), (T, 66) or (T, 156), got {pose.shape}")
    t = pose.shape[0]
    trans = np.asarray(trans, np.float64)
    if trans.shape != (t, 3):
        raise ValueError(f"trans: expected ({t}, 3), got {trans.shape}")
    if gender not in ("male", "female", "neutral"):
        raise ValueError(f"gender must be 'male', 'female' or 'neutral', got {gender!r}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    b = np.zeros((NUM_BETAS,))
    if betas is not None:
        betas = np.asarray(betas, np.float64).reshape(-1)
        if betas.shape[0] > NUM_BETAS:
            raise ValueError(f"betas: at most {NUM_BETAS} values, got {betas.shape[0]}")
        b[: betas.shape[0]] = betas
    for name, a in (("pose_aa", pose), ("trans", trans), ("betas", b)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
    poses = np.zeros((t, AMASS_POSE_DIM))
    poses[:, : pose.shape[1]] = pose
    arrays = {
        "poses": poses,
        "trans": trans,
        "betas": b,
        "gender": np.asarray(gender),
        "mocap_framerate": np.asarray(float(fps)),
        "dmpls": np.zeros((t, NUM_DMPLS)),
    }
    fileio.write_npz(path, arrays)
    return path
