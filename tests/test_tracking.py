"""The 54-D sparse signal against values worked out by hand, batching, head alignment."""

import jax
import numpy as np
import pytest

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry.kinematics import forward_kinematics
from bodiff_jax.geometry.tracking import (
    head_align,
    sparse_from_tracked,
    sparse_head_positions,
    sparse_signal,
    sparse_tracked,
)

I3 = np.eye(3)
RY90 = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # 90 deg about +Y
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 deg about +Z
RX90 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90 deg about +X


def _three_frame_motion():
    """A 3-frame motion; only joints 15, 20, 21 are hand-set, the rest is random clutter."""
    rng = np.random.default_rng(0)
    rot = np.linalg.qr(rng.normal(size=(3, 22, 3, 3)))[0]  # orthogonal clutter
    pos = rng.normal(size=(3, 22, 3))
    # head: I, then 90 deg about Y, then a further 90 deg about its own (local) X
    rot[:, 15] = [I3, RY90, RY90 @ RX90]
    rot[:, 20] = [RZ90, RZ90, I3]  # left wrist turns back to identity in the last step
    rot[:, 21] = [I3, I3, I3]
    pos[:, 15] = [[0.0, 1.6, 0.0], [0.0, 1.6, 0.1], [0.2, 1.6, 0.1]]
    pos[:, 20] = [[0.7, 1.3, 0.0]] * 3
    pos[:, 21] = [[-0.7, 1.3, 0.0], [-0.7, 1.4, 0.0], [-0.7, 1.4, 0.0]]
    return rot, pos


# Worked out by hand. 6D = first two columns: RY90 -> (0,0,-1 | 0,1,0); RZ90 -> (0,1,0 | -1,0,0);
# RY90 @ RX90 = [[0,1,0],[0,0,-1],[-1,0,0]] -> (0,0,-1 | 1,0,0); its velocity
# inv(RY90) @ RY90 @ RX90 = RX90 -> (1,0,0 | 0,0,1) (the other order, R_t R_{t-1}^T, would give
# RZ(-90)); the left wrist's last velocity inv(RZ90) = RZ(-90) -> (0,-1,0 | 1,0,0).
EXPECTED = np.array(
    [
        # frame 1 (frames 0 -> 1)
        [0, 0, -1, 0, 1, 0,   0, 1, 0, -1, 0, 0,   1, 0, 0, 0, 1, 0,     # global 6D
         0, 0, -1, 0, 1, 0,   1, 0, 0, 0, 1, 0,    1, 0, 0, 0, 1, 0,     # velocity 6D
         0, 1.6, 0.1,   0.7, 1.3, 0,   -0.7, 1.4, 0,                     # positions
         0, 0, 0.1,     0, 0, 0,       0, 0.1, 0],                       # differences
        # frame 2 (frames 1 -> 2)
        [0, 0, -1, 1, 0, 0,   1, 0, 0, 0, 1, 0,    1, 0, 0, 0, 1, 0,
         1, 0, 0, 0, 0, 1,    0, -1, 0, 1, 0, 0,   1, 0, 0, 0, 1, 0,
         0.2, 1.6, 0.1,   0.7, 1.3, 0,   -0.7, 1.4, 0,
         0.2, 0, 0,       0, 0, 0,       0, 0, 0],
    ]
)  # fmt: skip


def test_sparse_signal_matches_hand_computed_values():
    rot, pos = _three_frame_motion()
    with jax.enable_x64(True):
        sparse = sparse_signal(rot, pos)
    assert sparse.shape == (2, 54)
    # float64 products of exact 0/1 matrices and decimal sums: 1e-12
    np.testing.assert_allclose(sparse, EXPECTED, atol=1e-12)


def test_float32_and_leading_batch_axes():
    rot, pos = _three_frame_motion()
    rot_b = np.stack([rot, rot])  # (2, 3, 22, 3, 3)
    pos_b = np.stack([pos, pos + 1.0])
    sparse = sparse_signal(rot_b.astype(np.float32), pos_b.astype(np.float32))
    assert sparse.shape == (2, 2, 54) and sparse.dtype == np.float32
    # float32 rounding of values up to ~2.6
    np.testing.assert_allclose(sparse[0], EXPECTED, atol=1e-6)
    shifted = EXPECTED.copy()
    shifted[:, 36:45] += 1.0  # a translation moves positions, not differences or rotations
    np.testing.assert_allclose(sparse[1], shifted, atol=1e-6)


def test_sparse_from_tracked_and_unpacking_round_trip():
    rot, pos = _three_frame_motion()
    with jax.enable_x64(True):
        sparse = sparse_from_tracked(rot[:, [15, 20, 21]], pos[:, [15, 20, 21]])
        parts = sparse_tracked(sparse)
        head = sparse_head_positions(sparse)
    np.testing.assert_allclose(sparse, EXPECTED, atol=1e-12)  # float64 as above
    np.testing.assert_allclose(parts["rot"], rot[1:, [15, 20, 21]], atol=1e-12)
    np.testing.assert_allclose(parts["rot_vel"][1, 0], RX90, atol=1e-12)
    np.testing.assert_allclose(parts["pos"], pos[1:, [15, 20, 21]], atol=1e-12)
    np.testing.assert_allclose(parts["pos_vel"], np.diff(pos[:, [15, 20, 21]], axis=0), atol=1e-12)
    np.testing.assert_allclose(head, pos[1:, 15], atol=0)  # a plain copy


def test_sparse_of_an_fk_motion_is_consistent():
    rng = np.random.default_rng(1)
    local = np.linalg.qr(rng.normal(size=(5, 22, 3, 3)))[0]
    local *= np.sign(np.linalg.det(local))[..., None, None]  # proper rotations
    with jax.enable_x64(True):
        rot, pos = forward_kinematics(local, sk.default_rest_offsets())
        sparse = np.asarray(sparse_signal(rot, pos))
    # cumulative sums of the differences rebuild the positions (float64 rounding)
    rebuilt = sparse[0, 36:45] + np.cumsum(sparse[:, 45:54], axis=0) - sparse[0, 45:54]
    np.testing.assert_allclose(rebuilt, sparse[:, 36:45], atol=1e-12)
    np.testing.assert_allclose(sparse[:, 36:39], pos[1:, 15], atol=1e-12)


def test_head_align_puts_the_head_on_the_tracked_head():
    rng = np.random.default_rng(2)
    pred = rng.normal(size=(2, 4, 22, 3))
    head = rng.normal(size=(2, 4, 3))
    aligned = np.asarray(head_align(pred, head))
    # float32 (default dtype) rounding of O(1) numbers
    np.testing.assert_allclose(aligned[..., 15, :], head, atol=1e-6)
    # a rigid translation per frame: bone vectors are unchanged
    np.testing.assert_allclose(aligned - aligned[..., :1, :], pred - pred[..., :1, :], atol=1e-6)


def test_errors():
    rot, pos = _three_frame_motion()
    with pytest.raises(ValueError, match="at least 2 frames"):
        sparse_signal(rot[:1], pos[:1])
    with pytest.raises(ValueError, match="global_rotmats"):
        sparse_signal(rot[:, :21], pos)
    with pytest.raises(ValueError, match="positions"):
        sparse_signal(rot, pos[..., :2])
    with pytest.raises(ValueError, match="disagree"):
        sparse_signal(rot, pos[:2])
    with pytest.raises(ValueError, match=r"\(\.\.\., 54\)"):
        sparse_tracked(np.zeros((3, 53)))
    with pytest.raises(ValueError, match="pred_positions"):
        head_align(np.zeros((4, 21, 3)), np.zeros((4, 3)))


# ----------------------------------------------------------------------------- the one check


def test_check_sparse_names_where_the_shape_and_the_first_bad_value():
    from bodiff_jax.errors import UserError
    from bodiff_jax.geometry.tracking import check_sparse

    ok = np.zeros((4, 54), np.float64)
    out = check_sparse(ok, where="a.npy")
    assert out.dtype == np.float32 and out.shape == (4, 54)
    with pytest.raises(UserError, match=r"^a\.npy: .*shape \(T >= 1, 54\), got \(4, 53\)$"):
        check_sparse(np.zeros((4, 53)), where="a.npy")
    with pytest.raises(UserError, match=r"shape \(5, 54\), got \(4, 54\)"):
        check_sparse(ok, where="w", frames=5)
    with pytest.raises(UserError, match=r"got \(0, 54\)"):
        check_sparse(np.zeros((0, 54)), where="w")
    with pytest.raises(UserError, match=r"got \(54,\)"):
        check_sparse(np.zeros(54), where="w")
    with pytest.raises(UserError, match="dtype <U1"):
        check_sparse(np.full((2, 54), "x"), where="w")
    bad = ok.copy()
    bad[2, 40] = np.inf
    bad[3, 1] = np.nan
    with pytest.raises(UserError, match=r"^k\['sparse'\]: non-finite value at frame 2, feature 40"):
        check_sparse(bad, where="k['sparse']")
    # under jit only the shape can be checked
    assert jax.jit(lambda s: check_sparse(s, where="w", frames=4) + 1)(ok).shape == (4, 54)


@pytest.mark.parametrize("caller", ["tracker_fit", "placement", "ik_refine"])
def test_library_callers_name_their_argument_and_shapes(caller):
    from bodiff_jax.inference import sequence as inference, placement, tracker_fit
    from bodiff_jax.errors import UserError

    local = np.tile(np.array([1.0, 0, 0, 0, 1, 0], np.float32), (5, 22, 1))
    fn = {"tracker_fit": tracker_fit.fit_to_trackers, "placement": placement.place_prediction,
          "ik_refine": inference.ik_refine}[caller]
    with pytest.raises(UserError, match=r"\(sparse\): .*shape \(5, 54\), got \(4, 54\)"):
        fn(local, np.zeros((4, 54)))
    bad = np.zeros((5, 54))
    bad[1, 3] = np.nan
    with pytest.raises(UserError, match="non-finite value at frame 1, feature 3"):
        fn(local, bad)


def test_bodiff_sample_input_names_the_file_and_key(tmp_path):
    from bodiff_jax.commands import sample
    from bodiff_jax.errors import UserError

    npy = tmp_path / "s.npy"
    np.save(npy, np.zeros((3, 50), np.float32))
    with pytest.raises(UserError, match=rf"{npy}: .*shape \(T >= 1, 54\), got \(3, 50\)"):
        sample.read_input(npy, None)
    bad = np.zeros((3, 54), np.float32)
    bad[2, 53] = np.nan
    npz = tmp_path / "s.npz"
    np.savez(npz, sparse=bad)
    with pytest.raises(UserError, match=rf"{npz}\['sparse'\]: non-finite value at frame 2, "
                                        "feature 53"):
        sample.read_input(npz, None)
    np.savez(npz, signal=np.zeros((2, 54), np.float64))
    assert sample.read_input(npz, None)["sparse"].dtype == np.float32
