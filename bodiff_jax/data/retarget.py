"""A BVH take retargeted onto the SMPL 22-joint body: local rotations and root translation.

Nothing is assumed about the source's rest pose (T-pose, A-pose, bones laid along an axis):
the SMPL rotations are fitted to where the source's joints ARE in each frame.

1. Target positions (T, 22, 3) for the SMPL joints: the source joints of the same part
   (:mod:`bodiff_jax.data.bvh_rigs`); spine1 and spine2 placed along the source's spine
   between the pelvis and the chest at SMPL's proportions, the neck (and the collars) likewise
   when the source has none.
2. Global rotations from bone directions, per frame: each joint's rotation takes its SMPL rest
   bone onto the direction to its child's target exactly, and a second direction fixes the
   twist: the line between the hips (pelvis) or the shoulders (spine, neck); for the limbs the
   hinge of the knee or elbow (the normal of the plane of the bent limb, so that the knee and
   the elbow turn about their hinge axis), falling back to the parent's frame as the limb
   straightens; collars and ankles keep their parent's forward / side axis.
3. The head and the wrists (leaves of the 22-joint body, and what the trackers measure) take
   the source's own world orientation, expressed in the SMPL frame by a constant rotation
   (:func:`leaf_alignments`): from the rest pose when it is a standing T- or A-pose, else from
   the take, mapping the source's chest (forearm) frame onto the fitted SMPL spine3 (elbow).
   The chest rather than the neck holds the head because skeletons disagree most about where
   the head joint sits over the neck (SMPL's 30 degrees forward of it, most rigs' above it).
4. Root translation: the source pelvis, scaled by SMPL's leg length over the source's (steps
   cover the ground they covered), then moved so that the feet rest on z = 0.

:func:`retarget_error_cm` measures the result against the source: per-joint distance between
SMPL forward kinematics and the source joints (both pelvis-centred), as they are (which
includes the difference in bone lengths between the two skeletons) and with the source scaled
to SMPL's size (head-to-ankle path), which leaves the differences in proportion and fit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.data.bvh import BvhScene, path_between
from bodiff_jax.geometry.skeleton import NUM_JOINTS, SMPL_PARENTS, default_rest_offsets

_X, _Z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
# SMPL joint -> BVH role giving its target position (None: placed along a chain)
_DIRECT = {0: "pelvis", 1: "left_hip", 2: "right_hip", 4: "left_knee", 5: "right_knee",
           7: "left_ankle", 8: "right_ankle", 9: "chest", 10: "left_foot", 11: "right_foot",
           12: "neck", 13: "left_collar", 14: "right_collar", 15: "head",
           16: "left_shoulder", 17: "right_shoulder", 18: "left_elbow", 19: "right_elbow",
           20: "left_wrist", 21: "right_wrist"}
_PATH_M = float(sum(np.linalg.norm(default_rest_offsets()[j]) for j in (15, 12, 9, 6, 3, 1, 4, 7)))
VERSION = 1  # bump when the retargeting changes (prepared caches depend on it)


@dataclasses.dataclass(frozen=True)
class SmplMotion:
    """A take on the SMPL body: pose_aa (T, 22, 3) local axis-angle (root = global, Z-up
    world), trans (T, 3) metres (the pelvis; the default skeleton's rest pelvis is at 0), fps,
    and the source's joint positions it was fitted to (T, 22, 3; NaN where the source has no
    such joint) with their per-joint error (cm)."""

    pose_aa: np.ndarray
    trans: np.ndarray
    fps: float
    targets: np.ndarray
    error_cm: np.ndarray
    error_scaled_cm: np.ndarray
    leaf_alignment: str = ""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _triad(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """(..., 3) x2 -> (..., 3, 3) orthonormal frame, first column along primary, second in the
    plane of primary and secondary."""
    e1 = _unit(primary)
    e3 = _unit(np.cross(e1, secondary))
    e2 = np.cross(e3, e1)
    return np.stack([e1, e2, e3], axis=-1)


def _align(rest_p, rest_s, world_p, world_s) -> np.ndarray:
    """The rotation (..., 3, 3) taking rest_p onto world_p's direction exactly and rest_s as
    near world_s as that allows."""
    return _triad(world_p, world_s) @ np.swapaxes(_triad(rest_p, rest_s), -1, -2)


def _along(points: list[np.ndarray], fraction: float) -> np.ndarray:
    """The point at ``fraction`` of the arc length of a polyline of (T, 3) points."""
    seg = [np.linalg.norm(b - a, axis=-1) for a, b in zip(points[:-1], points[1:])]
    total = np.maximum(sum(seg), 1e-12)
    goal = fraction * total
    out = points[-1].copy()
    done = np.zeros_like(total, dtype=bool)
    acc = np.zeros_like(total)
    for a, b, s in zip(points[:-1], points[1:], seg):
        inside = ~done & (acc + s >= goal)
        w = np.clip((goal - acc) / np.maximum(s, 1e-12), 0.0, 1.0)[:, None]
        out = np.where(inside[:, None], a + w * (b - a), out)
        done |= inside
        acc = acc + s
    return out


def target_positions(scene: BvhScene) -> np.ndarray:
    """(T, 22, 3) world targets for the SMPL joints (see the module docstring, step 1)."""
    r, pos = scene.roles, scene.positions
    rest = default_rest_offsets()
    length = np.linalg.norm(rest, axis=-1)
    out = np.full((pos.shape[0], NUM_JOINTS, 3), np.nan)
    for j, role in _DIRECT.items():
        if role in r:
            out[:, j] = pos[:, r[role]]
    spine = [pos[:, j] for j in path_between(scene.parents, r["pelvis"], r["chest"])]
    l1, l2, l3 = length[3], length[6], length[9]
    out[:, 3] = _along(spine, l1 / (l1 + l2 + l3))
    out[:, 6] = _along(spine, (l1 + l2) / (l1 + l2 + l3))
    if "neck" not in r:
        up = [pos[:, j] for j in path_between(scene.parents, r["chest"], r["head"])]
        out[:, 12] = _along(up, length[12] / (length[12] + length[15]))
    for j, sh in ((13, 16), (14, 17)):
        if np.isnan(out[:, j, 0]).any():
            out[:, j] = out[:, 9] + length[j] / (length[j] + length[sh]) * (out[:, sh] - out[:, 9])
    return out


def _chordal_mean(r: np.ndarray) -> np.ndarray:
    """The rotation nearest the mean of (T, 3, 3) rotations (Frobenius)."""
    u, _, vt = np.linalg.svd(r.sum(axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _hinge(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normal of the plane of two bones, scaled by the sine of their angle."""
    return np.cross(a, b) / np.maximum(
        np.linalg.norm(a, axis=-1, keepdims=True) * np.linalg.norm(b, axis=-1, keepdims=True),
        1e-12)


def global_rotations(scene: BvhScene, p: np.ndarray,
                     leaf_align: dict[int, np.ndarray] | None) -> np.ndarray:
    """(T, 22, 3, 3) SMPL global rotations fitted to the targets p (step 2); the head and the
    wrists from the source's rotations @ leaf_align (step 3; None: as their parents)."""
    o = default_rest_offsets()
    t = p.shape[0]
    g = np.zeros((t, NUM_JOINTS, 3, 3))
    straight = 0.2  # sine of the bend (~12 deg) below which a limb's twist follows its parent
    g[:, 0] = _align(o[1] - o[2], o[3], p[:, 1] - p[:, 2], p[:, 3] - p[:, 0])
    # the chest's side: the collars' origins (rigid on the chest) when the source has collars
    lat_hips = p[:, 1] - p[:, 2]
    if scene.roles.keys() >= {"left_collar", "right_collar"}:
        lat_chest, lat_rest = p[:, 13] - p[:, 14], o[13] - o[14]
    else:
        lat_chest, lat_rest = p[:, 16] - p[:, 17], (o[13] + o[16]) - (o[14] + o[17])
    for j, child, w in ((3, 6, 1 / 3), (6, 9, 2 / 3)):
        lat = (1 - w) * _unit(lat_hips) + w * _unit(lat_chest)
        g[:, j] = _align(o[child], _X, p[:, child] - p[:, j], lat)
    g[:, 9] = _align(o[12], lat_rest, p[:, 12] - p[:, 9], lat_chest)
    g[:, 12] = _align(o[15], lat_rest, p[:, 15] - p[:, 12], lat_chest)
    for collar, sh in ((13, 16), (14, 17)):
        g[:, collar] = _align(o[sh], _Z, p[:, sh] - p[:, collar], g[:, 9] @ _Z)
    # limbs: (top, middle, end, parent of top, rest bend direction of the lower bone)
    limbs = ((16, 18, 20, 13, _Z), (17, 19, 21, 14, _Z), (1, 4, 7, 0, -_Z), (2, 5, 8, 0, -_Z))
    for top, mid, end, par, bend in limbs:
        # the rest hinge by the same rule as the fitted one, so that SMPL's rest pose (arms and
        # legs a few degrees from straight) is fitted by identity rotations
        side = np.cross(_unit(o[mid]), bend)  # the hinge of a straight limb, parent's frame
        hinge_rest = _unit(_hinge(o[mid], o[end]) + straight * side)
        upper, lower = p[:, mid] - p[:, top], p[:, end] - p[:, mid]
        fallback = g[:, par] @ side
        hinge = _hinge(upper, lower) + straight * fallback
        g[:, top] = _align(o[mid], hinge_rest, upper, hinge)
        g[:, mid] = _align(o[end], hinge_rest, lower, hinge)
    for ankle, knee, foot in ((7, 4, 10), (8, 5, 11)):
        if np.isnan(p[0, foot, 0]):
            g[:, ankle] = g[:, knee]
        else:
            g[:, ankle] = _align(o[foot], _X, p[:, foot] - p[:, ankle], g[:, knee] @ _X)
        g[:, foot] = g[:, ankle]
    if leaf_align is None:
        return g
    r, w = scene.roles, scene.rotations
    for leaf, role in ((15, "head"), (20, "left_wrist"), (21, "right_wrist")):
        g[:, leaf] = w[:, r[role]] @ leaf_align[leaf]
    return g


_LEAVES = ((15, "head", 9, "chest"), (20, "left_wrist", 18, "left_elbow"),
           (21, "right_wrist", 19, "right_elbow"))


def rest_is_standing(scene: BvhScene) -> bool:
    """Whether the file's rest pose (every rotation channel zero) is a person standing (a T- or
    A-pose): the head at least 60% of the head-to-ankle path above the ankles and the hands
    no lower than the knees."""
    q, r = scene.rest_positions, scene.roles
    ankles = 0.5 * (q[r["left_ankle"], 2] + q[r["right_ankle"], 2])
    knees = max(q[r["left_knee"], 2], q[r["right_knee"], 2])
    hands = min(q[r["left_wrist"], 2], q[r["right_wrist"], 2])
    return bool(q[r["head"], 2] - ankles > 0.6 * scene.path_m and hands > knees)


def leaf_alignments(scene: BvhScene, g: np.ndarray) -> tuple[dict[int, np.ndarray], str]:
    """For the head and the wrists: the constant rotation A with SMPL global = source world
    rotation @ A, and how it was found (step 3).

    A standing rest pose (:func:`rest_is_standing`) is taken as SMPL's neutral pose: the head
    as the chest and each hand as its forearm stand there, so A comes from the SMPL rotations
    fitted to the rest pose. Otherwise (bones laid along an axis) the rest frames say nothing
    about the body, and A is the rotation that best maps the source's chest (forearm) frame onto
    the fitted SMPL chest (elbow) over the take (chordal mean), i.e. the source's
    head-on-chest and hand-on-forearm rotations carry over as they are."""
    r = scene.roles
    if rest_is_standing(scene):
        rest = dataclasses.replace(scene, positions=scene.rest_positions[None],
                                   rotations=np.broadcast_to(
                                       scene.rest_turn, (1, len(scene.names), 3, 3)))
        g_rest = global_rotations(rest, target_positions(rest), None)[0]
        return ({leaf: scene.rest_turn.T @ g_rest[holder] for leaf, _, holder, _ in _LEAVES},
                "rest pose (standing)")
    out = {}
    for leaf, _, holder, holder_role in _LEAVES:
        src = scene.rotations[:, r.get(holder_role, r["chest"])]
        out[leaf] = _chordal_mean(np.swapaxes(src, -1, -2) @ g[:, holder])
    return out, "motion (rest pose not standing)"


def retarget_error_cm(positions: np.ndarray, targets: np.ndarray,
                      scale: float = 1.0) -> np.ndarray:
    """(22,) mean distance (cm) between SMPL joints and the source's, both pelvis-centred, the
    source's scaled by ``scale`` about its pelvis; NaN for joints the source does not have."""
    a = positions - positions[:, :1]
    b = (targets - targets[:, :1]) * scale
    return 100.0 * np.linalg.norm(a - b, axis=-1).mean(axis=0)


def retarget(scene: BvhScene) -> SmplMotion:
    """The SMPL motion of a :class:`~bodiff_jax.data.bvh.BvhScene` (module docstring)."""
    p = target_positions(scene)
    g = global_rotations(scene, p, None)
    align, how = leaf_alignments(scene, g)
    g = global_rotations(scene, p, align)
    local = np.empty_like(g)
    local[:, 0] = g[:, 0]
    for j in range(1, NUM_JOINTS):
        local[:, j] = np.swapaxes(g[:, SMPL_PARENTS[j]], -1, -2) @ g[:, j]
    o = default_rest_offsets()
    leg_smpl = np.linalg.norm(o[[4, 7, 5, 8]], axis=-1).sum() / 2
    leg_src = np.nanmean(np.linalg.norm(p[:, [4, 7, 5, 8]] - p[:, [1, 4, 2, 5]], axis=-1)
                         .sum(axis=-1)) / 2
    trans = p[:, 0] * (leg_smpl / leg_src)
    _, fk = gnp.forward_kinematics(local, o, trans)
    floor = float(np.percentile(fk[:, [7, 8, 10, 11], 2].min(axis=1), 5))
    trans[:, 2] -= floor
    fk[..., 2] -= floor
    pose = gnp.matrix_to_axis_angle(local)
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(trans))):
        raise ValueError(f"{scene.path}: retargeting produced NaN (degenerate skeleton?)")
    return SmplMotion(pose_aa=pose, trans=trans, fps=scene.fps, targets=p,
                      error_cm=retarget_error_cm(fk, p),
                      error_scaled_cm=retarget_error_cm(fk, p, _PATH_M / scene.path_m),
                      leaf_alignment=how)
