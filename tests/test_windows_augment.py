"""Window augmentation: every augmented field is FK-consistent with the augmented motion (checked
against the project's own JAX FK and sparse signal), mirroring is an involution and commutes
with FK on a symmetric skeleton, stretch by an integer factor picks source frames, noise and
dropouts touch only the sparse signal and look as they should."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.geometry import kinematics, rotations, tracking
from bodiff_jax.data import augment as A
from bodiff_jax.data.windows import WindowSampler
from bodiff_jax.geometry.skeleton import SMPL_PARENTS, default_rest_offsets

W = 41
# float32 storage of the prepared arrays: ~1e-7 relative, positions up to a few metres
F32 = 2e-5


@pytest.fixture(scope="module")
def split(three_sequence_split):
    return three_sequence_split  # tests/conftest.py


def span_of(split, start, n):
    """(1, n, 22, 6) local rotations (6D) and (1, n, 3) root positions of rows start..start+n
    (float64)."""
    rows = slice(start, start + n)
    return np.asarray(split.x0[rows], np.float64)[None], np.asarray(split.trans[rows], np.float64)[None]


def local_of(split, start, n):
    """As span_of, with (1, n, 22, 3, 3) rotation matrices."""
    sixd, root = span_of(split, start, n)
    return gnp.sixd_to_matrix(sixd), root


def jax_fields(x0, trans):
    """The project's own FK + sparse signal (float64) of windows x0 (B, W, 22, 6), trans."""
    with jax.enable_x64(True):
        local = rotations.sixd_to_matrix(np.asarray(x0, np.float64))
        glob, pos = kinematics.forward_kinematics(
            local, default_rest_offsets(), root_translation=np.asarray(trans, np.float64)
        )
        return np.asarray(pos), np.asarray(tracking.sparse_signal(glob, pos))


def test_offsets_estimated_from_the_split(split):
    est = A.estimate_offsets(split.x0[:32], split.positions[:32], split.trans[:32])
    np.testing.assert_allclose(est, default_rest_offsets(), atol=F32)


def test_no_augmentation_reproduces_the_prepared_window(split):
    # the NumPy FK + sparse signal equal what `bodiff prepare` stored (computed with JAX)
    local, root = span_of(split, 10, W + 1)
    m = A.augment_motion(np.random.default_rng(0), local, root, default_rest_offsets(),
                         A.AugmentConfig(), W)
    np.testing.assert_allclose(m["positions"][0, 1:], split.positions[11:11 + W], atol=F32)
    np.testing.assert_allclose(m["sparse"][0], split.sparse[11:11 + W], atol=F32)
    np.testing.assert_allclose(gnp.matrix_to_sixd(m["local"][0, 1:]), split.x0[11:11 + W],
                               atol=F32)


@pytest.mark.parametrize("aug", [
    A.AugmentConfig(yaw=True),
    A.AugmentConfig(mirror_prob=1.0),
    A.AugmentConfig(stretch=(0.8, 1.25)),
    A.AugmentConfig(yaw=True, mirror_prob=0.5, stretch=(0.8, 1.25)),
], ids=["yaw", "mirror", "stretch", "all"])
def test_augmented_fields_are_fk_consistent(split, aug):
    """The sampler's sparse signal and positions equal those the project computes from its
    augmented x0 and trans (frame 0 of the window has no predecessor inside it: skipped)."""
    sampler = WindowSampler(split, window=W, batch_size=6, seed=3, augment=aug,
                            fields=("x0", "sparse", "positions", "trans", "head_global"))
    x0, sparse, pos, trans, head = sampler.batch(0)
    want_pos, want_sparse = jax_fields(x0, trans)
    np.testing.assert_allclose(pos, want_pos, atol=F32)
    np.testing.assert_allclose(sparse[:, 1:], want_sparse, atol=5 * F32)  # 6D of products
    np.testing.assert_allclose(head[..., :3, 3], pos[:, :, 15], atol=0)
    # valid rotations: orthonormal, det +1
    r = gnp.sixd_to_matrix(x0.astype(np.float64))
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    # the augmentation is a pure function of (seed, batch index)
    for a, b in zip(sampler.batch(0), (x0, sparse, pos, trans, head)):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(sampler.batch(1)[1], sparse)


def test_yaw_rotates_about_the_up_axis_only(split):
    local, root = span_of(split, 20, W + 1)
    off = default_rest_offsets()
    plain = A.augment_motion(np.random.default_rng(1), local, root, off, A.AugmentConfig(), W)
    yawed = A.augment_motion(np.random.default_rng(1), local, root, off,
                             A.AugmentConfig(yaw=True), W)
    # heights, distances from the vertical axis and every non-root local rotation unchanged
    np.testing.assert_allclose(yawed["positions"][..., 2], plain["positions"][..., 2], atol=1e-9)
    radius = lambda p: np.linalg.norm(p[..., :2], axis=-1)
    np.testing.assert_allclose(radius(yawed["positions"]), radius(plain["positions"]), atol=1e-9)
    np.testing.assert_allclose(yawed["local"][:, :, 1:], plain["local"][:, :, 1:], atol=1e-12)
    # the rotation velocity inv(R_{t-1}) R_t of the trackers is invariant under a yaw
    np.testing.assert_allclose(yawed["sparse"][..., 18:36], plain["sparse"][..., 18:36],
                               atol=1e-9)
    assert not np.allclose(yawed["positions"][..., :2], plain["positions"][..., :2], atol=1e-3)


def test_mirror_twice_is_the_identity(split):
    local, root = local_of(split, 5, 30)
    l2, r2 = A.mirror_motion(*A.mirror_motion(local, root))
    np.testing.assert_array_equal(l2, local)
    np.testing.assert_array_equal(r2, root)
    assert sorted(A.MIRROR_JOINTS) == list(range(22))
    assert all(A.MIRROR_JOINTS[A.MIRROR_JOINTS[j]] == j for j in range(22))
    # left and right parents swap together: the mirrored tree is the same tree
    assert all(A.MIRROR_JOINTS[SMPL_PARENTS[j]] == SMPL_PARENTS[A.MIRROR_JOINTS[j]]
               for j in range(1, 22))


def test_mirrored_fk_is_the_mirror_of_the_fk(split):
    local, root = local_of(split, 40, 30)
    flip = np.array([-1.0, 1.0, 1.0])
    off = default_rest_offsets()
    sym = 0.5 * (off + off[list(A.MIRROR_JOINTS)] * flip)  # a left/right symmetric skeleton
    sym[0] = 0.0
    _, pos = gnp.forward_kinematics(local, sym, root)
    m_local, m_root = A.mirror_motion(local, root)
    _, m_pos = gnp.forward_kinematics(m_local, sym, m_root)
    np.testing.assert_allclose(m_pos, pos[..., list(A.MIRROR_JOINTS), :] * flip, atol=1e-12)
    # on the SMPL skeleton itself, within its left/right asymmetry (about 1 cm)
    _, pos = gnp.forward_kinematics(local, off, root)
    _, m_pos = gnp.forward_kinematics(m_local, off, m_root)
    assert np.abs(m_pos - pos[..., list(A.MIRROR_JOINTS), :] * flip).max() < 0.03
    np.testing.assert_allclose(np.linalg.det(m_local), 1.0, atol=1e-9)  # still rotations


def test_stretch_by_two_picks_every_other_frame(split):
    local, root = span_of(split, 0, A.AugmentConfig(stretch=(2.0, 2.0)).span(W))
    off = default_rest_offsets()
    m = A.augment_motion(np.random.default_rng(0), local, root, off,
                         A.AugmentConfig(stretch=(2.0, 2.0)), W)
    _, pos = gnp.forward_kinematics(gnp.sixd_to_matrix(local), off, root)
    np.testing.assert_allclose(m["positions"][0], pos[0, : 2 * W + 1 : 2], atol=1e-9)
    # a non-integer factor lies between its neighbours (slerp): 1.5 -> frame 1 at source 1.5
    m = A.augment_motion(np.random.default_rng(0), local, root, off,
                         A.AugmentConfig(stretch=(1.5, 1.5)), W)
    np.testing.assert_allclose(m["root"][0, 1], 0.5 * (root[0, 1] + root[0, 2]), atol=1e-12)
    # the fast path (6D lerp + Gram-Schmidt) is slerp through quaternions to within 0.1 deg:
    # it deviates by O(theta^2) for an inter-frame angle theta, and a fast joint turns about
    # 5 deg a frame at 60 fps
    i0, f = A.stretch_times(np.random.default_rng(5), A.AugmentConfig(stretch=(0.8, 1.25)), 1,
                            W, local.shape[1])
    fast, _ = A.resample(local, root, i0, f)
    exact, _ = A.resample(local, root, i0, f, exact=True)
    cos = (np.einsum("...ij,...ij->...", fast, exact) - 1.0) / 2.0  # (trace(A^T B) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.1
    # and lies between its neighbours: halfway in time is halfway in angle
    r0, r1 = gnp.sixd_to_matrix(local[0, 1]), gnp.sixd_to_matrix(local[0, 2])
    ang = lambda a, b: np.arccos(np.clip((np.einsum("...ij,...ij->...", a, b) - 1) / 2, -1, 1))
    # (to 1e-4 rad: the 6D interpolation, see above)
    np.testing.assert_allclose(ang(m["local"][0, 1], r0), ang(m["local"][0, 1], r1), atol=1e-4)


def test_noise_and_dropouts_touch_only_the_trackers(split):
    local, root = span_of(split, 0, W + 1)
    local, root = np.repeat(local, 64, 0), np.repeat(root, 64, 0)
    off = default_rest_offsets()
    clean = A.augment_motion(np.random.default_rng(0), local, root, off, A.AugmentConfig(), W)
    noisy = A.augment_motion(np.random.default_rng(0), local, root, off,
                             A.AugmentConfig(pos_noise_m=0.01, rot_noise_deg=2.0), W)
    np.testing.assert_array_equal(noisy["positions"], clean["positions"])
    err = noisy["sparse"][..., 36:45] - clean["sparse"][..., 36:45]
    assert 0.009 < err.std() < 0.011  # 64 x 41 x 9 samples of N(0, 1 cm): within 10%
    # deltas are those of the noisy positions (the frame before the window is noisy too)
    d = noisy["sparse"][:, 1:, 45:54]
    np.testing.assert_allclose(d, noisy["sparse"][:, 1:, 36:45] - noisy["sparse"][:, :-1, 36:45],
                               atol=1e-12)
    drop = A.augment_motion(np.random.default_rng(0), local, root, off,
                            A.AugmentConfig(dropout_prob=1.0, dropout_frames=(5, 5)), W)
    moved = drop["sparse"] != clean["sparse"]  # (B, W, 54)
    for b in range(64):
        trackers = {tracker_of(int(c)) for c in np.flatnonzero(moved[b].any(0))}
        assert len(trackers) == 1  # exactly one tracker affected
        k = trackers.pop()
        frozen = np.abs(drop["sparse"][b, :, 45 + 3 * k: 48 + 3 * k]).sum(-1) == 0
        assert frozen.sum() == 5  # five frames held: zero position delta


def tracker_of(column: int) -> int:
    """Which tracker (0 head, 1 left, 2 right wrist) a sparse column belongs to."""
    return column // 6 if column < 18 else (column - 18) // 6 if column < 36 else (
        (column - 36) // 3 if column < 45 else (column - 45) // 3)


def test_short_sequences_and_bad_configs(split):
    with pytest.raises(ValueError, match="frame before"):
        WindowSampler(split, window=len(split.x0), batch_size=2, seed=0,
                      augment=A.AugmentConfig(yaw=True))
    with pytest.raises(ValueError, match="stretch"):
        A.AugmentConfig(stretch=(0.3, 1.0))
    with pytest.raises(ValueError, match="mirror_prob"):
        A.AugmentConfig(mirror_prob=1.5)
    with pytest.raises(ValueError, match="dropout_frames"):
        A.AugmentConfig(dropout_frames=(0, 3))
    with pytest.raises(TypeError, match="AugmentConfig"):
        WindowSampler(split, window=W, batch_size=2, seed=0, augment={"yaw": True})
    # an inactive config is no augmentation at all (the same windows as without)
    a = WindowSampler(split, window=W, batch_size=4, seed=0, augment=A.AugmentConfig())
    b = WindowSampler(split, window=W, batch_size=4, seed=0)
    for x, y in zip(a.batch(2), b.batch(2)):
        np.testing.assert_array_equal(x, y)
