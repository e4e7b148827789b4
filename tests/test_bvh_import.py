"""The BVH importer and the retargeting onto SMPL, on fabricated files of every kind."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bodiff_jax.io import export
from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.data import bvh, bvh_prepare, bvh_rigs, retarget
from bodiff_jax.geometry.skeleton import default_rest_offsets
from tests.bvh_fixtures import fabricate, smpl_motion

# The files hold 6 decimals of centimetres (or of the unit) and of degrees: 1e-6 deg on a
# 1.5 m chain is 3e-8 m, so joint positions and rotations come back to float64 round-off of
# the Euler conversions; 1e-5 m / 1e-3 deg leave room for inches and metres (6 decimals of a
# metre = 1e-6 m) without hiding a wrong bone (centimetres).
POS_TOL_M = 1e-5
ROT_TOL_DEG = 1e-3


def _imported(path):
    scene = bvh.load_bvh(path)
    motion = retarget.retarget(scene)
    g, p = gnp.forward_kinematics(gnp.axis_angle_to_matrix(motion.pose_aa),
                                  default_rest_offsets(), motion.trans)
    return scene, motion, g, p


def _pelvis_relative_error(p, truth):
    return float(np.abs((p - p[:, :1]) - (truth - truth[:, :1])).max())


def _angle_deg(a, b):
    return np.degrees(gnp.geodesic_angle(a, b))


CASES = [
    dict(),  # the default: SMPL names, T-pose rest, cm, Y up, ZXY, root positions
    dict(rig="mixamo", unit=1.0, up="z", extras=True),
    dict(rig="cmu", order="XYZ", unit=39.37007874),  # inches
    dict(rig="rigify", order="YZX", positions="additive"),
    dict(rig="bandai", rest="bones_x", positions="absolute", top_root=True),
    dict(rig="bandai", rest="bones_x", positions="additive", order="YXZ", unit=1000.0),  # mm
    dict(rig="smpl", up="x", order="ZYX"),
    dict(rig="smpl", up="z", rest_axes="smpl"),  # a rest pose standing along another axis
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: ",".join(f"{k}={v}" for k, v in
                                                             c.items()) or "default")
def test_every_kind_of_file_gives_the_motion_that_was_written(tmp_path, case):
    truth_p, truth_g = fabricate(tmp_path / "take.bvh", **case)
    scene, motion, g, p = _imported(tmp_path / "take.bvh")
    assert scene.up == "+Z" if case.get("up") == "z" else scene.up[1] == case.get("up", "y").upper()
    expected_mode = "absolute" if case.get("positions") == "absolute" else "additive"
    assert scene.mode == expected_mode
    # the same skeleton: every SMPL joint where the source put it (bone directions fitted)
    assert _pelvis_relative_error(p, truth_p) < POS_TOL_M
    assert np.all(motion.error_cm < 100 * POS_TOL_M)
    # the head (what the headset measures) exactly
    assert _angle_deg(g[:, 15], truth_g[:, 15]).max() < ROT_TOL_DEG
    if case.get("rest", "tpose") == "tpose" and case.get("rest_axes", "file") == "file":
        # a standing rest pose fixes the hands' frames: exact
        assert motion.leaf_alignment.startswith("rest pose")
        assert _angle_deg(g[:, 20:22], truth_g[:, 20:22]).max() < ROT_TOL_DEG
    else:
        # the rest pose is no pose (bones along X) or lies in the take's world:
        # the hand's roll about the forearm comes from the take's mean (a constant), its
        # pointing direction is exact
        assert motion.leaf_alignment.startswith("motion")
        o = default_rest_offsets()
        for wrist, fore in ((20, o[20]), (21, o[21])):
            u = fore / np.linalg.norm(fore)
            cos = np.einsum("ti,ti->t", g[:, wrist] @ u, truth_g[:, wrist] @ u)
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < ROT_TOL_DEG
    # feet on the floor, first frame's pelvis above the origin
    assert abs(np.percentile(p[:, [7, 8, 10, 11], 2].min(axis=1), 5)) < 1e-9
    assert np.abs(p[0, 0, :2]).max() < 1e-9


def test_round_trip_with_the_projects_own_bvh_export(tmp_path):
    local, trans, g_true, p_true = smpl_motion(30, seed=4)
    export.write_bvh(tmp_path / "own.bvh", local, default_rest_offsets(), trans, fps=60.0)
    scene, motion, g, p = _imported(tmp_path / "own.bvh")
    turn = bvh.up_rotation(np.array([0.0, 1.0, 0.0]))[0]  # the file is Y-up as written
    truth_p = p_true @ turn.T
    assert scene.unit == "cm" and scene.up == "+Y" and scene.fps == pytest.approx(60.0)
    assert _pelvis_relative_error(p, truth_p) < POS_TOL_M
    truth_g = np.einsum("ij,tkjl->tkil", turn, g_true)
    assert _angle_deg(g[:, [15, 20, 21]], truth_g[:, [15, 20, 21]]).max() < ROT_TOL_DEG


def test_units_are_found_from_the_skeleton_and_a_giant_is_refused(tmp_path):
    for unit, name in ((1.0, "m"), (100.0, "cm"), (1000.0, "mm"), (1 / 0.0254, "in")):
        fabricate(tmp_path / "u.bvh", unit=unit, frames=4)
        assert bvh.load_bvh(tmp_path / "u.bvh").unit == name
    fabricate(tmp_path / "giant.bvh", unit=2600.0, frames=4)  # 40 m in cm, 4 m in mm ...
    with pytest.raises(bvh.BvhError, match="giant.bvh.*no unit makes it a person"):
        bvh.load_bvh(tmp_path / "giant.bvh")
    # an explicit scale is taken, within a person's size
    assert bvh.load_bvh(tmp_path / "giant.bvh", scale=1 / 2600.0).scale == pytest.approx(
        1 / 2600.0)


def test_up_axis_given_against_the_file_is_refused(tmp_path):
    fabricate(tmp_path / "y.bvh", frames=4)
    assert bvh.load_bvh(tmp_path / "y.bvh", up="y").up == "+Y"
    with pytest.raises(bvh.BvhError, match="not above the ankles"):
        bvh.load_bvh(tmp_path / "y.bvh", up="-y")


def test_joint_names_of_common_rigs():
    cases = {
        "mixamorig:LeftForeArm": ("left", "forearm"), "Shoulder_L": ("left", "shoulder"),
        "upper_arm.L": ("left", "upperarm"), "DEF-thigh.R": ("right", "thigh"),
        "Bip01 L UpperArm": ("left", "upperarm"), "RightUpLeg": ("right", "upleg"),
        "LHipJoint": ("left", "hip"), "Armature|Head": (None, "head"),
        "right_wrist": ("right", "wrist"), "spine.001": (None, "spine"),
    }
    for name, expected in cases.items():
        assert bvh_rigs.side_and_part(name) == expected, name


def test_a_rig_without_recognisable_names_needs_a_joint_map(tmp_path):
    truth_p, _ = fabricate(tmp_path / "opaque.bvh", rig="opaque", frames=10)
    with pytest.raises(bvh_rigs.JointMapError, match="opaque.bvh: no joint looks like the "
                                                     "left wrist.*--joint-map"):
        bvh.load_bvh(tmp_path / "opaque.bvh")
    roles = {"head": "j15", "left_wrist": "j20", "right_wrist": "j21", "left_ankle": "j07",
             "right_ankle": "j08", "left_elbow": "j18", "right_elbow": "j19",
             "left_shoulder": "j16", "right_shoulder": "j17", "left_collar": "j13",
             "right_collar": "j14", "left_knee": "j04", "right_knee": "j05", "left_hip": "j01",
             "right_hip": "j02", "left_foot": "j10", "right_foot": "j11", "neck": "j12"}
    (tmp_path / "map.json").write_text(json.dumps(roles))
    scene = bvh.load_bvh(tmp_path / "opaque.bvh",
                         joint_map=bvh_rigs.load_joint_map(tmp_path / "map.json"))
    p = retarget.retarget(scene)
    _, fk = gnp.forward_kinematics(gnp.axis_angle_to_matrix(p.pose_aa), default_rest_offsets(),
                                   p.trans)
    assert _pelvis_relative_error(fk, truth_p) < POS_TOL_M
    (tmp_path / "bad.json").write_text(json.dumps({"torso": "j03"}))
    with pytest.raises(bvh_rigs.JointMapError, match="unknown roles"):
        bvh_rigs.load_joint_map(tmp_path / "bad.json")


@pytest.mark.parametrize("fps", [24.0, 30.0, 120.0])
def test_frame_rates_become_60_fps(tmp_path, fps):
    fabricate(tmp_path / "r.bvh", fps=fps, frames=25)
    seq = bvh_prepare.load_bvh_sequence(tmp_path / "r.bvh")
    assert seq.source_fps == pytest.approx(fps, rel=1e-6)
    # 25 frames span 24 / fps seconds -> floor(24 / fps * 60) + 1 frames at 60 fps
    assert seq.num_frames == int(np.floor(24 / fps * 60 + 1e-6)) + 1


def test_malformed_files_are_named_with_the_reason(tmp_path):
    fabricate(tmp_path / "ok.bvh", frames=5)
    text = (tmp_path / "ok.bvh").read_text()
    (tmp_path / "cut.bvh").write_text(text[: int(len(text) * 0.8)])
    with pytest.raises(bvh.BvhError, match=r"cut.bvh: MOTION has .* \(truncated\?\)"):
        bvh.parse_bvh(tmp_path / "cut.bvh")
    lines = text.split("\n")
    row = lines[-3].split()  # frame 3 of 5 (the last line is empty)
    row[4] = "nan"
    lines[-3] = " ".join(row)
    (tmp_path / "nan.bvh").write_text("\n".join(lines))
    with pytest.raises(bvh.BvhError, match="nan.bvh: MOTION frame 3: value 4 is nan"):
        bvh.parse_bvh(tmp_path / "nan.bvh")
    (tmp_path / "no.bvh").write_text("hello world\n")
    with pytest.raises(bvh.BvhError, match="no.bvh: no MOTION section"):
        bvh.parse_bvh(tmp_path / "no.bvh")
    (tmp_path / "zero.bvh").write_text(text.replace("Frame Time: 0.03333333",
                                                    "Frame Time: 0"))
    with pytest.raises(bvh.BvhError, match="Frame Time 0.0 must be > 0"):
        bvh.parse_bvh(tmp_path / "zero.bvh")


def test_position_mode_vote():
    def file_with(offsets, positions):
        t = positions.shape[0]
        motion = np.concatenate([positions.reshape(t, -1), np.zeros((t, 3 * len(offsets)))], 1)
        chans = tuple(("Xposition", "Yposition", "Zposition") for _ in offsets)
        # positions first for every joint, then rotations: columns laid out per joint
        cols = []
        for j in range(len(offsets)):
            cols.append(motion[:, 3 * j: 3 * j + 3])
        return bvh.BvhFile(path="v.bvh", names=tuple(f"j{j}" for j in range(len(offsets))),
                           parents=tuple(range(-1, len(offsets) - 1)),
                           offsets=np.asarray(offsets, float), end_sites={}, channels=chans,
                           motion=np.concatenate(cols, 1), frame_time=1 / 30)

    offs = [[0, 90.0, 0], [10.0, 0, 0], [0, 20.0, 0]]
    same = np.broadcast_to(np.asarray(offs), (4, 3, 3)).copy()
    same[:, 0] += np.arange(4)[:, None]  # the root moves
    assert bvh.position_mode(file_with(offs, same)) == "absolute"
    zero = np.zeros((4, 3, 3))
    zero[:, 0, 0] = np.arange(4)
    assert bvh.position_mode(file_with(offs, zero)) == "additive"


def test_a_folder_of_takes_is_prepared_and_a_bad_file_skipped(tmp_path):
    from bodiff_jax.data.splits import open_split

    root = tmp_path / "takes"
    (root / "a").mkdir(parents=True)
    for i, kw in enumerate([dict(rig="mixamo"), dict(rig="bandai", rest="bones_x",
                                                     positions="absolute"), dict(rig="cmu")]):
        fabricate(root / "a" / f"take{i}.bvh", frames=40, seed=i, **kw)
    (root / "broken.bvh").write_text("HIERARCHY\nROOT x\n{\n")
    (root / "splits").mkdir()
    (root / "splits" / "train_split.txt").write_text("a/take0.bvh\na/take1.bvh\nbroken.bvh\n")
    (root / "splits" / "test_split.txt").write_text("a/take2.bvh\n")
    out = tmp_path / "prepared"
    summary = bvh_prepare.prepare_bvh_dataset(root, out, progress=False)
    assert summary.splits["train"].prepared == 2 and summary.splits["test"].prepared == 1
    assert [rel for rel, _ in summary.splits["train"].skipped] == ["broken.bvh"]
    train = open_split(out, "train")
    assert len(train) == 2 and train.sequence(0)["sparse"].shape[1] == 54
    # 40 frames at 30 fps = 79 at 60 fps, frame 0 only feeds the first velocity
    assert train.sequence(0)["x0"].shape == (78, 22, 6)
    again = bvh_prepare.prepare_bvh_dataset(root, out, progress=False)
    assert again.splits["train"].reused == 2 and again.splits["train"].prepared == 0


def test_default_splits_hold_out_one_take_in_ten(tmp_path):
    for i in range(30):
        (tmp_path / f"t{i:02d}.bvh").write_text("x")
    lists = bvh_prepare.bvh_split_lists(tmp_path)
    assert set(lists["train"]) | set(lists["test"]) == {f"t{i:02d}.bvh" for i in range(30)}
    assert not set(lists["train"]) & set(lists["test"])
    assert 1 <= len(lists["test"]) <= 8  # ~3 expected of 30 by the hash rule
