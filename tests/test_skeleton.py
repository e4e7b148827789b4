"""The SMPL skeleton: names, tree, groups and the default rest offsets (docs/REFERENCE.md section 2, section 10)."""

import numpy as np
import pytest

from bodiff_jax.geometry import skeleton as sk


def test_names_and_tree():
    assert sk.NUM_JOINTS == 22 == len(sk.JOINT_NAMES) == len(sk.SMPL_PARENTS)
    assert sk.SMPL_PARENTS == (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16,
                               17, 18, 19)  # fmt: skip
    # parents precede children, so a single forward pass over joint indices is valid
    assert all(p < j for j, p in enumerate(sk.SMPL_PARENTS))
    assert sk.JOINT_NAMES[sk.HEAD] == "head"
    assert sk.JOINT_NAMES[sk.LEFT_WRIST] == "left_wrist"
    assert sk.JOINT_NAMES[sk.RIGHT_WRIST] == "right_wrist"
    # the collars hang off spine3, not the neck
    for collar in ("left_collar", "right_collar"):
        assert sk.JOINT_NAMES[sk.SMPL_PARENTS[sk.JOINT_NAMES.index(collar)]] == "spine3"


def test_groups():
    assert sk.TRACKED_JOINTS == (15, 20, 21)
    assert sk.HAND_JOINTS == (20, 21)
    assert sk.UPPER_JOINTS == (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
    assert sk.LOWER_JOINTS == (0, 1, 2, 4, 5, 7, 8, 10, 11)
    assert sk.LOWER_JOINTS_NO_PELVIS == sk.LOWER_JOINTS[1:]
    # upper and lower partition the skeleton
    assert sorted(sk.UPPER_JOINTS + sk.LOWER_JOINTS) == list(range(22))


def test_default_offsets_are_fresh_float64_copies():
    a = sk.default_rest_offsets()
    assert a.shape == (22, 3) and a.dtype == np.float64
    assert np.all(a[0] == 0.0)
    a[1] = 99.0
    assert sk.default_rest_offsets()[1, 0] == pytest.approx(0.05858135)


def test_rest_sanity_numbers():
    joints = sk.rest_joints_from_offsets(sk.default_rest_offsets())
    y = joints[:, 1]
    # docs/REFERENCE.md section 2 says "head about 1.57 m above the ankles": that figure is the height above
    # the feet joints (10, 11), the lowest joints; the ankles (7, 8) are 6 cm higher.
    # Tolerance 1 cm: the reference figure is quoted to 1 cm.
    assert y[15] - y[10] == pytest.approx(1.57, abs=0.01)
    assert y[15] - y[11] == pytest.approx(1.57, abs=0.01)
    assert y[15] - y[7] == pytest.approx(1.51, abs=0.01)
    # wrist-to-wrist span about 1.44 m (quoted to 1 cm)
    assert np.linalg.norm(joints[20] - joints[21]) == pytest.approx(1.44, abs=0.01)
    # left is +X in the SMPL frame, up is +Y
    assert joints[20, 0] > 0.5 > -0.5 > joints[21, 0]
    assert y[15] == y.max()


def test_offsets_round_trip():
    off = sk.default_rest_offsets()
    joints = sk.rest_joints_from_offsets(off)
    # exact up to float64 summation rounding along a chain of <= 8 additions
    np.testing.assert_allclose(sk.offsets_from_rest_joints(joints), off, atol=1e-15)


def test_rest_joints_of_unsorted_tree():
    # joint 0 hangs off joint 2, which hangs off the root 1: parents come after children
    parents = (2, -1, 1)
    off = np.array([[1.0, 0, 0], [0, 5.0, 0], [0, 0, 1.0]])
    np.testing.assert_array_equal(
        sk.rest_joints_from_offsets(off, parents), [[1, 5, 1], [0, 5, 0], [0, 5, 1]]
    )
    assert sk.joint_depths(parents) == (2, 0, 1)


@pytest.mark.parametrize("parents", [(0,), (-1, 5), (-1, 2, 1), ()])
def test_bad_parents(parents):
    with pytest.raises(ValueError):
        sk.validate_parents(parents)


def test_bad_offset_shape():
    with pytest.raises(ValueError, match=r"\(21, 3\)"):
        sk.rest_joints_from_offsets(np.zeros((21, 3)))
