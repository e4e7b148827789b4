"""BVH and AMASS-npz export: Euler decomposition, round trips through FK, file layout."""

import os
from pathlib import Path

import jax
import numpy as np
import pytest

from bodiff_jax.io import export
from bodiff_jax.geometry.geometry_np import axis_angle_to_matrix
from bodiff_jax.geometry.kinematics import forward_kinematics
from bodiff_jax.geometry.skeleton import JOINT_NAMES, SMPL_PARENTS, default_rest_offsets

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def random_rotmats(shape, seed=0, scale=1.5):
    aa = np.random.default_rng(seed).normal(scale=scale, size=shape + (3,))
    return axis_angle_to_matrix(aa)


def fk_positions(rotmats, offsets, trans, parents=SMPL_PARENTS):
    with jax.enable_x64(True):
        _, pos = forward_kinematics(rotmats, offsets, parents, trans)
        return np.asarray(pos)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip(order):
    r = random_rotmats((200,), seed=1)
    back = export.euler_to_matrix(export.matrix_to_euler(r, order), order)
    np.testing.assert_allclose(back, r, atol=1e-12)  # float64 trig round-off


@pytest.mark.parametrize("order", ORDERS)
def test_euler_gimbal_lock(order):
    rng = np.random.default_rng(2)
    angles = np.stack([rng.uniform(-3, 3, 20), np.full(20, np.pi / 2), rng.uniform(-3, 3, 20)], -1)
    angles[10:, 1] = -np.pi / 2
    r = export.euler_to_matrix(angles, order)
    back = export.euler_to_matrix(export.matrix_to_euler(r, order), order)
    # at the lock cos(b) ~ 1e-16 and the split between a and c is arbitrary; the matrix is not
    np.testing.assert_allclose(back, r, atol=1e-9)


def test_euler_order_means_matrix_product():
    a, b, c = 0.3, -0.7, 1.1
    rz = export.euler_to_matrix(np.array([a, 0, 0]), "ZXY")
    rx = export.euler_to_matrix(np.array([b, 0, 0]), "XYZ")
    ry = export.euler_to_matrix(np.array([c, 0, 0]), "YXZ")
    assert rz[0, 1] == pytest.approx(-np.sin(a)) and rx[2, 1] == pytest.approx(np.sin(b))
    assert ry[0, 2] == pytest.approx(np.sin(c))
    np.testing.assert_allclose(
        export.euler_to_matrix(np.array([a, b, c]), "ZXY"), rz @ rx @ ry, atol=1e-15
    )
    with pytest.raises(ValueError, match="permutation"):
        export.matrix_to_euler(rz, "ZZY")


@pytest.mark.parametrize("z_up_to_y_up", [False, True])
def test_bvh_round_trip_gives_the_same_joint_positions(tmp_path, z_up_to_y_up):
    t = 6
    rot = random_rotmats((t, 22), seed=3)
    offsets = default_rest_offsets()
    trans = np.random.default_rng(4).normal(size=(t, 3))
    path = export.write_bvh(
        tmp_path / "m.bvh", rot, offsets, trans, fps=60, z_up_to_y_up=z_up_to_y_up
    )
    m = export.read_bvh(path, joint_names=JOINT_NAMES)
    assert m.names == JOINT_NAMES and m.parents == SMPL_PARENTS
    assert m.fps == pytest.approx(60.0, rel=1e-6)  # Frame Time printed with 8 decimals
    expected = fk_positions(rot, offsets, trans)
    if z_up_to_y_up:
        expected = expected[..., [0, 2, 1]] * [1, 1, -1]  # (x, y, z) -> (x, z, -y)
    got = fk_positions(m.local_rotmats, m.offsets, m.root_translation, m.parents)
    # 6 decimals in cm and degrees: 1e-8 m and 2e-8 rad over ~2 m of chain, well under 1e-4
    np.testing.assert_allclose(got, expected, atol=1e-4)
    # file order is depth-first, so reading without joint_names still rebuilds the body
    raw = export.read_bvh(path)
    assert raw.names[0] == "pelvis" and set(raw.names) == set(JOINT_NAMES)
    pos_raw = fk_positions(raw.local_rotmats, raw.offsets, raw.root_translation, raw.parents)
    perm = [raw.names.index(n) for n in JOINT_NAMES]
    np.testing.assert_allclose(pos_raw[:, perm], expected, atol=1e-4)  # as above


def test_bvh_round_trip_with_a_rest_pelvis_offset(tmp_path):
    # body models give offsets[0] = rest pelvis position; it goes into the root channels
    t = 3
    rot = random_rotmats((t, 22), seed=5, scale=0.5)
    offsets = default_rest_offsets().copy()
    offsets[0] = [0.001, -0.35, 0.02]
    trans = np.zeros((t, 3))
    path = export.write_bvh(tmp_path / "m.bvh", rot, offsets, trans, order="XYZ")
    m = export.read_bvh(path, joint_names=JOINT_NAMES)
    got = fk_positions(m.local_rotmats, m.offsets, m.root_translation)
    np.testing.assert_allclose(got, fk_positions(rot, offsets, trans), atol=1e-4)  # as above


def test_bvh_text_layout(tmp_path):
    t = 4
    rot = random_rotmats((t, 22), seed=6)
    path = export.write_bvh(
        tmp_path / "m.bvh", rot, default_rest_offsets(), np.zeros((t, 3)), fps=30
    )
    text = Path(path).read_text()
    lines = text.splitlines()
    assert lines[0] == "HIERARCHY" and lines[1] == "ROOT pelvis"
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" in text
    assert text.count("CHANNELS 3 Zrotation Xrotation Yrotation") == 21
    assert text.count("JOINT ") == 21
    assert text.count("End Site") == 5  # feet, head, wrists
    assert "Frames: 4" in text and "Frame Time: 0.03333333" in text
    motion = lines[lines.index("MOTION") + 3 :]
    assert len(motion) == t and all(len(row.split()) == 6 + 3 * 21 for row in motion)
    # offsets in cm: the left knee hangs 38.6 cm below the hip
    assert "OFFSET 4.345142 -38.646945 0.803700" in text


def test_bvh_rejects_bad_input_and_leaves_no_file(tmp_path):
    rot = random_rotmats((3, 22))
    off = default_rest_offsets()
    target = tmp_path / "bad.bvh"
    with pytest.raises(ValueError, match="local_rotmats"):
        export.write_bvh(target, rot[:, :21], off, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="root_translation"):
        export.write_bvh(target, rot, off, np.zeros((2, 3)))
    nan = rot.copy()
    nan[1, 4, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        export.write_bvh(target, nan, off, np.zeros((3, 3)))
    assert os.listdir(tmp_path) == []
    (tmp_path / "x.bvh").write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation")
    with pytest.raises(ValueError, match="end of file"):
        export.read_bvh(tmp_path / "x.bvh")


def test_amass_npz_round_trip(tmp_path):
    t = 7
    rng = np.random.default_rng(7)
    pose = rng.normal(size=(t, 22, 3))
    trans = rng.normal(size=(t, 3))
    path = export.write_amass_npz(
        tmp_path / "s_poses.npz", pose, trans, fps=60, gender="female", betas=np.arange(10.0)
    )
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"poses", "trans", "betas", "gender", "mocap_framerate", "dmpls"}
        assert z["poses"].shape == (t, 156) and z["poses"].dtype == np.float64
        np.testing.assert_array_equal(z["poses"][:, :66], pose.reshape(t, 66))
        assert not z["poses"][:, 66:].any()
        np.testing.assert_array_equal(z["trans"], trans)
        np.testing.assert_array_equal(z["betas"], np.r_[np.arange(10.0), np.zeros(6)])
        assert str(z["gender"]) == "female" and float(z["mocap_framerate"]) == 60.0
        assert z["dmpls"].shape == (t, 8) and not z["dmpls"].any()
    # (T, 66) input and default betas
    path = export.write_amass_npz(tmp_path / "b.npz", pose.reshape(t, 66), trans)
    with np.load(path) as z:
        assert z["betas"].shape == (16,) and str(z["gender"]) == "male"
    with pytest.raises(ValueError, match="pose_aa"):
        export.write_amass_npz(tmp_path / "c.npz", pose[:, :21], trans)
    with pytest.raises(ValueError, match="trans"):
        export.write_amass_npz(tmp_path / "c.npz", pose, trans[:3])
    with pytest.raises(ValueError, match="gender"):
        export.write_amass_npz(tmp_path / "c.npz", pose, trans, gender="m")
    assert not (tmp_path / "c.npz").exists()
    assert sorted(os.listdir(tmp_path)) == ["b.npz", "s_poses.npz"]  # no temporaries left


def test_amass_npz_loads_with_the_project_loader(tmp_path):
    from bodiff_jax.data import amass

    t = 5
    rng = np.random.default_rng(8)
    pose, trans = rng.normal(size=(t, 22, 3)), rng.normal(size=(t, 3))
    path = export.write_amass_npz(tmp_path / "s_poses.npz", pose, trans)
    seq = amass.load_amass_sequence(path)
    np.testing.assert_allclose(np.asarray(seq.poses)[:, :66], pose.reshape(t, 66))
    np.testing.assert_allclose(np.asarray(seq.trans), trans)
