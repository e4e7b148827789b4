"""Fabricated BVH files: one SMPL motion written the ways real files differ.

:func:`fabricate` writes the motion of the default SMPL skeleton (procedural, so every joint
moves) as a BVH of a chosen rig: joint names (SMPL, Mixamo, CMU, Bandai Namco, Rigify, or
meaningless ones), rest frames (``tpose``: every joint frame aligned with the world at rest,
as T-pose rigs are; ``bones_x``: each joint's frame turned so that its bone lies along +X at
rest, as the Bandai Namco files are, the body folded into a line), units, up axis, Euler
order, position channels (root only; every joint absolute; every joint added to the OFFSET)
and extra joints (fingers, twist bones, a head-top end joint, a joint above the hips).

It returns the ground truth in the importer's world (Z up, metres): the joint positions and
the head / wrist rotations of the SMPL motion, so that tests can compare what the importer
and the retargeting make of the file with what was written.
"""

from __future__ import annotations

import numpy as np

from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.commands.fk import procedural_motion
from bodiff_jax.geometry.skeleton import JOINT_NAMES, SMPL_PARENTS, default_rest_offsets

RIGS = {
    "smpl": JOINT_NAMES,
    "mixamo": tuple("mixamorig:" + n for n in (
        "Hips", "LeftUpLeg", "RightUpLeg", "Spine", "LeftLeg", "RightLeg", "Spine1",
        "LeftFoot", "RightFoot", "Spine2", "LeftToeBase", "RightToeBase", "Neck",
        "LeftShoulder", "RightShoulder", "Head", "LeftArm", "RightArm", "LeftForeArm",
        "RightForeArm", "LeftHand", "RightHand")),
    "cmu": ("Hips", "LeftUpLeg", "RightUpLeg", "LowerBack", "LeftLeg", "RightLeg", "Spine",
            "LeftFoot", "RightFoot", "Spine1", "LeftToeBase", "RightToeBase", "Neck",
            "LeftShoulder", "RightShoulder", "Head", "LeftArm", "RightArm", "LeftForeArm",
            "RightForeArm", "LeftHand", "RightHand"),
    "bandai": ("Hips", "UpperLeg_L", "UpperLeg_R", "Spine", "LowerLeg_L", "LowerLeg_R",
               "Spine1", "Foot_L", "Foot_R", "Chest", "Toes_L", "Toes_R", "Neck",
               "Shoulder_L", "Shoulder_R", "Head", "UpperArm_L", "UpperArm_R", "LowerArm_L",
               "LowerArm_R", "Hand_L", "Hand_R"),
    "rigify": ("DEF-spine", "DEF-thigh.L", "DEF-thigh.R", "DEF-spine.001", "DEF-shin.L",
               "DEF-shin.R", "DEF-spine.002", "DEF-foot.L", "DEF-foot.R", "DEF-spine.003",
               "DEF-toe.L", "DEF-toe.R", "DEF-spine.004", "DEF-shoulder.L", "DEF-shoulder.R",
               "DEF-spine.006", "DEF-upper_arm.L", "DEF-upper_arm.R", "DEF-forearm.L",
               "DEF-forearm.R", "DEF-hand.L", "DEF-hand.R"),
    "opaque": tuple(f"j{i:02d}" for i in range(22)),
}
UP = {  # SMPL's Y-up world -> the file's world
    "y": np.eye(3),
    "z": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
    "x": np.array([[0, 1.0, 0], [-1.0, 0, 0], [0, 0, 1.0]]),
}
# Z-up training world <- SMPL's Y-up world
Y_TO_Z = UP["z"]


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction a onto direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:
        return gnp.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi]))
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def smpl_motion(frames: int, seed: int = 0):
    """(local (T, 22, 3, 3), trans (T, 3), global (T, 22, 3, 3), positions (T, 22, 3)) of a
    procedural motion on the default skeleton, SMPL's Y-up world, metres."""
    pose, trans = procedural_motion(frames, seed)
    local = gnp.axis_angle_to_matrix(pose)
    g, p = gnp.forward_kinematics(local, default_rest_offsets(), trans)
    return local, trans, g, p


def fabricate(path, *, rig: str = "smpl", rest: str = "tpose", unit: float = 100.0,
              up: str = "y", order: str = "ZXY", positions: str = "root", fps: float = 30.0,
              frames: int = 40, seed: int = 0, extras: bool = False, top_root: bool = False,
              rest_axes: str = "file", motion=None):
    """Write the file; returns (truth positions (T, 22, 3), truth global rotations
    (T, 22, 3, 3)) in the Z-up world, metres.

    positions: "root" (6 channels on the root, absolute, OFFSET 0), "absolute" (6 on every
    joint, replacing the OFFSET; the root's OFFSET is its first position), "additive" (6 on
    every joint, added to the OFFSET: 0 below the root). rest_axes: "file" (the rest pose
    stands along the file's up axis, as tools write it) or "smpl" (it stands along SMPL's Y
    whatever the file's up axis: a rest pose lying in the take's world)."""
    local, trans, g, p = smpl_motion(frames, seed) if motion is None else motion
    t = g.shape[0]
    m = UP[up]
    o = default_rest_offsets()
    kids = {j: [c for c, par in enumerate(SMPL_PARENTS) if par == j] for j in range(22)}
    # rig frames C_j: world frame of joint j = M G_j C_j
    base = m.T if rest_axes == "file" else np.eye(3)
    c = np.broadcast_to(base, (22, 3, 3)).copy()
    if rest == "bones_x":
        for j in range(22):
            child = {0: 3, 9: 12}.get(j, kids[j][0] if kids[j] else None)
            if child is not None:
                c[j] = base @ _min_rotation(np.array([1.0, 0, 0]), base.T @ o[child])
        c[15] = c[9]  # the importer's assumption for a rest pose that is no pose: the head's
        c[20], c[21] = c[18], c[19]  # frame is the chest's, a hand's its forearm's
        c[10], c[11] = c[7], c[8]
    w = np.einsum("ij,tkjl,klm->tkim", m, g, c)  # (T, 22, 3, 3) file-world frames
    names = list(RIGS[rig])
    parents = list(SMPL_PARENTS)
    offs = [c[SMPL_PARENTS[j]].T @ o[j] if j else np.zeros(3) for j in range(22)]
    loc = [w[:, 0]] + [np.swapaxes(w[:, SMPL_PARENTS[j]], -1, -2) @ w[:, j] for j in
                       range(1, 22)]
    root_pos = (p[:, 0] @ m.T)
    extra_rows = []
    if extras:  # a finger under each wrist and a twist bone beside each elbow: rotation 0
        for j, nm in ((20, "LeftHandIndex1"), (21, "RightHandIndex1"), (18, "LeftForeArmRoll"),
                      (19, "RightForeArmRoll"), (15, "HeadTop_End")):
            names.append(nm if rig != "opaque" else f"x{j}")
            parents.append(j)
            offs.append(np.array([0.05, 0.01, 0.0]))
            loc.append(np.broadcast_to(np.eye(3), (t, 3, 3)))
            extra_rows.append(j)
    if top_root:  # a joint above the hips, as Bandai Namco's joint_Root
        names = ["joint_Root"] + names
        parents = [-1] + [q + 1 if q >= 0 else 0 for q in parents]
        offs = [np.zeros(3)] + offs
        loc = [np.broadcast_to(np.eye(3), (t, 3, 3))] + loc
    nj = len(names)
    root = 0
    hips = 1 if top_root else 0
    offs = np.asarray(offs) * unit
    lines = ["HIERARCHY"]
    pos_ch = "Xposition Yposition Zposition "
    rot_ch = " ".join(f"{a}rotation" for a in order)
    chan_pos: dict[int, np.ndarray] = {}
    for j in range(nj):
        six = positions != "root" or j == hips or j == root
        if j == hips:
            if positions == "absolute":
                off = root_pos[0] * unit
                chan_pos[j] = root_pos * unit
            elif positions == "additive":
                off = np.array([0.0, 0.9, 0.0]) @ m.T * unit
                chan_pos[j] = root_pos * unit - off
            else:
                off = np.zeros(3)
                chan_pos[j] = root_pos * unit
        else:
            off = offs[j]
            if six:
                chan_pos[j] = (np.broadcast_to(off, (t, 3)) if positions == "absolute"
                               else np.zeros((t, 3)))
        offs[j] = off
    # the hierarchy, depth first (children in index order, as _dfs lists them)
    body: list[str] = []

    def emit(j: int, depth: int):
        pad = "  " * depth
        kw = "ROOT" if parents[j] < 0 else "JOINT"
        body.append(f"{pad}{kw} {names[j]}")
        body.append(f"{pad}{{")
        body.append(f"{pad}  OFFSET {offs[j][0]:.8f} {offs[j][1]:.8f} {offs[j][2]:.8f}")
        if j in chan_pos:
            body.append(f"{pad}  CHANNELS 6 {pos_ch}{rot_ch}")
        else:
            body.append(f"{pad}  CHANNELS 3 {rot_ch}")
        ch = [k for k in range(nj) if parents[k] == j]
        for k in ch:
            emit(k, depth + 1)
        if not ch:
            body.append(f"{pad}  End Site")
            body.append(f"{pad}  {{")
            body.append(f"{pad}    OFFSET 0 0 5")
            body.append(f"{pad}  }}")
        body.append(f"{pad}}}")

    emit(0, 0)
    written = [j for j in _dfs(parents)]
    lines += body
    lines.append("MOTION")
    lines.append(f"Frames: {t}")
    lines.append(f"Frame Time: {1.0 / fps:.8f}")
    loc = np.stack(loc, axis=1)  # (T, nj, 3, 3)
    euler = np.degrees(_to_euler(loc, order))
    cols = []
    for j in written:
        if j in chan_pos:
            cols.append(chan_pos[j])
        cols.append(euler[:, j])
    values = np.concatenate(cols, axis=1)
    lines += [" ".join(f"{v:.6f}" for v in row) for row in values]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    del extra_rows
    # the importer turns the file's up axis to +Z by the smallest turn: the truth likewise
    from bodiff_jax.data.bvh import up_rotation

    turn = up_rotation(m @ np.array([0.0, 1.0, 0.0]))[0] @ m
    return p @ turn.T, np.einsum("ij,tkjl->tkil", turn, g)


def _dfs(parents):
    out, stack = [], [0]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed([k for k in range(len(parents)) if parents[k] == j]))
    return out


def _to_euler(r: np.ndarray, order: str) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    # intrinsic rotations in the listed order = R_0 R_1 R_2 (capital letters in scipy)
    flat = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_euler(order.upper())
    return flat.reshape(r.shape[:-2] + (3,))
