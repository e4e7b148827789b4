"""The final tracker fit: wrists on the tracked controllers, head and wrists at the tracked
orientations, smooth, jit-compiled once per bucket, differentiable."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking
from bodiff_jax.inference import tracker_fit

OFFSETS = skeleton.default_rest_offsets()


def _motion(num_frames: int, seed: int):
    """A smooth random motion (T + 1 frames of local rotations) and its sparse signal."""
    rng = np.random.default_rng(seed)
    aa = np.cumsum(rng.normal(0.0, 0.03, (num_frames + 1, 22, 3)), axis=0) * 0.5
    local = rotations.axis_angle_to_matrix(jnp.asarray(aa, jnp.float32))
    glob, pos = kinematics.forward_kinematics(local, OFFSETS)
    sparse = tracking.sparse_signal(glob, pos)  # frames 1..T
    return np.asarray(rotations.matrix_to_sixd(local))[1:], np.asarray(sparse)


def _perturbed(local6d, seed: int, scale: float = 0.3):
    rng = np.random.default_rng(seed)
    t = local6d.shape[0]
    drift = np.cumsum(rng.normal(0.0, 0.02, (t, 22, 3)), axis=0) + rng.normal(0, scale, (1, 22, 3))
    rot = rotations.sixd_to_matrix(local6d) @ rotations.axis_angle_to_matrix(
        jnp.asarray(drift, jnp.float32))
    return np.asarray(rotations.matrix_to_sixd(rot))


def _placed(local6d, sparse):
    glob, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(local6d), OFFSETS)
    pos = tracking.head_align(pos, sparse[:, tracking.SPARSE_HEAD_POS])
    return np.asarray(glob), np.asarray(pos)


def _hand_error_cm(local6d, sparse):
    _, pos = _placed(local6d, sparse)
    tracked = sparse[:, tracking.SPARSE_POS].reshape(-1, 3, 3)[:, 1:]
    return float(np.linalg.norm(pos[:, [20, 21]] - tracked, axis=-1).mean() * 100)


def test_fit_puts_wrists_on_trackers_and_copies_orientations():
    gt, sparse = _motion(60, seed=0)
    pred = _perturbed(gt, seed=1, scale=0.15)
    before = _hand_error_cm(pred, sparse)
    out = np.asarray(tracker_fit.fit_to_trackers(pred, sparse))
    after = _hand_error_cm(out, sparse)
    assert before > 10.0  # the perturbation moved the hands far off
    assert after < 0.1 * before and after < 2.0, (before, after)
    glob, _ = _placed(out, sparse)
    tracked_rot = np.asarray(tracking.sparse_tracked(sparse)["rot"])  # (T, 3, 3, 3)
    np.testing.assert_allclose(glob[:, list(skeleton.TRACKED_JOINTS)], tracked_rot, atol=2e-5)
    # joints off the fitted chain keep their rotation exactly (legs, pelvis, spine1/2, neck)
    keep = [j for j in range(22) if j not in tracker_fit.FIT_JOINTS + skeleton.TRACKED_JOINTS]
    np.testing.assert_allclose(
        np.asarray(rotations.sixd_to_matrix(out))[:, keep],
        np.asarray(rotations.sixd_to_matrix(pred))[:, keep], atol=1e-5)


def test_fit_of_the_truth_changes_little():
    gt, sparse = _motion(40, seed=2)
    out = np.asarray(tracker_fit.fit_to_trackers(gt, sparse))
    angle = np.asarray(rotations.geodesic_angle(rotations.sixd_to_matrix(out),
                                                rotations.sixd_to_matrix(gt)))
    assert angle.max() < 1e-3


def test_fit_adds_no_jitter():
    gt, sparse = _motion(80, seed=3)
    pred = _perturbed(gt, seed=4, scale=0.2)
    out = np.asarray(tracker_fit.fit_to_trackers(pred, sparse))

    def jerk(x):
        _, pos = _placed(x, sparse)
        return float(np.abs(np.diff(pos, n=3, axis=0)).mean())

    assert jerk(out) < 1.5 * max(jerk(pred), jerk(gt))


def test_compiled_once_per_bucket_and_lengths_kept():
    gt, sparse = _motion(100, seed=5)
    opts = tracker_fit.TrackerFit(steps=3)
    a = tracker_fit.fit_to_trackers(gt[:97], sparse[:97], options=opts)
    size = tracker_fit.fit_frames._cache_size()
    b = tracker_fit.fit_to_trackers(gt[:100], sparse[:100], options=opts)  # same bucket (104)
    assert tracker_fit.fit_frames._cache_size() == size
    assert a.shape == (97, 22, 6) and b.shape == (100, 22, 6)


def test_gradients_are_finite():
    gt, sparse = _motion(8, seed=6)
    pred = jnp.asarray(_perturbed(gt, seed=7))
    opts = tracker_fit.TrackerFit(steps=3)

    def f(x):
        return jnp.sum(tracker_fit.fit_frames(x, jnp.asarray(sparse), jnp.asarray(OFFSETS),
                                              opts) ** 2)

    g = jax.grad(f)(pred)
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).sum()) > 0


@pytest.mark.parametrize("bad", [np.zeros((5, 21, 6)), np.zeros((5, 22, 9))])
def test_bad_shapes_are_named(bad):
    with pytest.raises(ValueError, match="local_6d"):
        tracker_fit.fit_to_trackers(bad, np.zeros((5, 54)))
    with pytest.raises(ValueError, match="sparse"):
        tracker_fit.fit_to_trackers(np.zeros((5, 22, 6)), np.zeros((4, 54)))
