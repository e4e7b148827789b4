"""The SMPL body skeleton: 22 joints, their tree, names, groups and default rest offsets.

Frame: SMPL (Y up, +Z forward, +X the body's left), metres. The default rest offsets are those
of the SMPL male-average body with zero betas (docs/REFERENCE.md section 2); they stand in for a licensed body
model file when none is present. Joint groups follow the AGRoL metric definitions (docs/REFERENCE.md
section 10).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

NUM_JOINTS = 22

JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)

# parent of each joint (-1 for the root); the collars hang off spine3 (9), not the neck.
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)  # fmt: skip

PELVIS = 0
HEAD = 15
LEFT_WRIST = 20
RIGHT_WRIST = 21
LEFT_ANKLE = 7
RIGHT_ANKLE = 8

# The three tracked joints (HMD and two controllers), in the order of the sparse signal.
TRACKED_JOINTS: tuple[int, ...] = (HEAD, LEFT_WRIST, RIGHT_WRIST)
HAND_JOINTS: tuple[int, ...] = (LEFT_WRIST, RIGHT_WRIST)
UPPER_JOINTS: tuple[int, ...] = (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
# AGRoL's lower body includes the pelvis; BoDiffusion's own code leaves it out.
LOWER_JOINTS: tuple[int, ...] = (0, 1, 2, 4, 5, 7, 8, 10, 11)
LOWER_JOINTS_NO_PELVIS: tuple[int, ...] = (1, 2, 4, 5, 7, 8, 10, 11)
ROOT_JOINTS: tuple[int, ...] = (PELVIS,)

# Offsets from each joint's parent at rest (docs/REFERENCE.md section 2); row 0 (the root) is zero.
_DEFAULT_REST_OFFSETS = np.array(
    [
        [0.00000000, 0.00000000, 0.00000000],
        [0.05858135, -0.08228004, -0.01766408],
        [-0.06030973, -0.09051332, -0.01354254],
        [0.00443945, 0.12440352, -0.03838522],
        [0.04345142, -0.38646945, 0.00803700],
        [-0.04325663, -0.38368791, -0.00484304],
        [0.00448844, 0.13795640, 0.02682033],
        [-0.01479032, -0.42687458, -0.03742800],
        [0.01905555, -0.42004550, -0.03456167],
        [-0.00226458, 0.05603239, 0.00285505],
        [0.04105436, -0.06028581, 0.12204243],
        [-0.03483987, -0.06210566, 0.13032329],
        [-0.01339020, 0.21163553, -0.03346758],
        [0.07170245, 0.11399969, -0.01889817],
        [-0.08295366, 0.11247234, -0.02370739],
        [0.01011321, 0.08893734, 0.05040987],
        [0.12292141, 0.04520509, -0.01904600],
        [-0.11322832, 0.04685326, -0.00847207],
        [0.25533190, -0.01564902, -0.02294649],
        [-0.26012748, -0.01436928, -0.03126873],
        [0.26570925, 0.01269811, -0.00737473],
        [-0.26910836, 0.00679372, -0.00602676],
    ],
    dtype=np.float64,
)
_DEFAULT_REST_OFFSETS.setflags(write=False)


def default_rest_offsets() -> np.ndarray:
    """Rest offsets of the default skeleton, a fresh writable copy each call.

    Returns:
      (22, 3) float64, metres, SMPL frame; row j is joint j's offset from its parent, row 0 is
      zero (the root sits at the origin at rest).
    """
    return _DEFAULT_REST_OFFSETS.copy()


def validate_parents(parents: Sequence[int]) -> tuple[int, ...]:
    """Checks a parent list describes a forest and returns it as a tuple of Python ints.

    Every joint's parent is -1 (a root) or another joint's index, and following parents from
    any joint reaches a root (no cycles). Raises ValueError otherwise.
    """
    parents = tuple(int(p) for p in parents)
    num = len(parents)
    if num == 0:
        raise ValueError("parents is empty")
    for j, p in enumerate(parents):
        if p < -1 or p >= num or p == j:
            raise ValueError(f"parents[{j}] = {p} is not -1 or another joint in [0, {num})")
    for j in range(num):
        seen, k = 0, j
        while k != -1:
            k = parents[k]
            seen += 1
            if seen > num:
                raise ValueError(f"parents has a cycle through joint {j}: {parents}")
    return parents


def joint_depths(parents: Sequence[int]) -> tuple[int, ...]:
    """Depth of each joint in the tree (roots are depth 0)."""
    parents = validate_parents(parents)
    depths: list[int] = []
    for j in range(len(parents)):
        d, k = 0, parents[j]
        while k != -1:
            d, k = d + 1, parents[k]
        depths.append(d)
    return tuple(depths)


def rest_joints_from_offsets(
    offsets: np.ndarray, parents: Sequence[int] = SMPL_PARENTS
) -> np.ndarray:
    """Absolute rest positions from parent-relative rest offsets.

    Args:
      offsets: (J, 3) offsets from each joint's parent; a root's row is its absolute position.
      parents: J parent indices (-1 for roots).
    Returns:
      (J, 3) float64 positions, p_j = p_parent(j) + offsets_j.
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    parents = validate_parents(parents)
    if offsets.shape != (len(parents), 3):
        raise ValueError(f"offsets has shape {offsets.shape}, expected ({len(parents)}, 3)")
    positions = np.zeros_like(offsets)
    # visit joints by depth so a parent is always placed before its children
    for j in sorted(range(len(parents)), key=joint_depths(parents).__getitem__):
        p = parents[j]
        positions[j] = offsets[j] + (positions[p] if p >= 0 else 0.0)
    return positions


def offsets_from_rest_joints(
    joints: np.ndarray, parents: Sequence[int] = SMPL_PARENTS
) -> np.ndarray:
    """Inverse of `rest_joints_from_offsets`: (J, 3) positions -> (J, 3) parent offsets.

    A root keeps its absolute position as its offset (so FK places it there).
    """
    joints = np.asarray(joints, dtype=np.float64)
    parents = validate_parents(parents)
    if joints.shape != (len(parents), 3):
        raise ValueError(f"joints has shape {joints.shape}, expected ({len(parents)}, 3)")
    idx = np.array([max(p, 0) for p in parents])
    is_root = np.array([p < 0 for p in parents])[:, None]
    return np.where(is_root, joints, joints - joints[idx])
