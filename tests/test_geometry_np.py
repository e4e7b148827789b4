"""The host-side NumPy geometry: round trips, orthonormality, agreement with the JAX
`rotations` / `kinematics` functions on random inputs (angles near 0 and near pi included),
degenerate 6D, slerp end points."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.geometry import kinematics, rotations
from bodiff_jax.geometry import skeleton as sk

# float64 chains of a few 3x3 products and conversions: ~1e-15 each; 1e-10 leaves room for
# positions of a few metres. The brief's bar for agreement with the JAX functions is 1e-5.
TIGHT = 1e-10
AGREE = 1e-5


def _axis_angles(rng, n: int = 60) -> np.ndarray:
    """Random rotation vectors: angles uniform in [0, pi), and some within 1e-7 of 0 and pi."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(0.0, np.pi, n)
    angle[:10] = rng.uniform(0.0, 1e-7, 10)
    angle[10:20] = np.pi - rng.uniform(1e-7, 1e-6, 10)
    angle[20] = 0.0
    return axis * angle[:, None]


def _jax64(fn, *args):
    with jax.enable_x64(True):  # one jitted call: op-by-op dispatch compiles every op
        out = jax.jit(fn)(*args)
        return jax.tree.map(np.asarray, out)


def _same_rotation_vector(a, b, atol):
    """Axis-angle vectors equal, or (angle pi) each other's negative."""
    close = np.all(np.abs(a - b) <= atol, axis=-1)
    at_pi = np.abs(np.linalg.norm(a, axis=-1) - np.pi) < 1e-5
    flipped = np.all(np.abs(a + b) <= atol, axis=-1)
    assert np.all(close | (at_pi & flipped)), np.abs(a - b).max()


def test_axis_angle_matrix_quaternion_agree_with_rotations_module():
    aa = _axis_angles(np.random.default_rng(0))
    R_ref, q_ref, aa_ref = _jax64(lambda a: (
        rotations.axis_angle_to_matrix(a), rotations.axis_angle_to_quaternion(a),
        rotations.matrix_to_axis_angle(rotations.axis_angle_to_matrix(a))), aa)
    R = gnp.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(R, R_ref, atol=AGREE)
    q = gnp.axis_angle_to_quaternion(aa)
    np.testing.assert_allclose(q, q_ref, atol=AGREE)
    # matrix -> quaternion has a sign (w >= 0 here): compare as rotations
    np.testing.assert_allclose(gnp.quaternion_to_matrix(gnp.matrix_to_quaternion(R)), R,
                               atol=TIGHT)
    _same_rotation_vector(gnp.matrix_to_axis_angle(R), aa_ref, AGREE)
    _same_rotation_vector(gnp.matrix_to_axis_angle(R), aa, 1e-6)
    _same_rotation_vector(gnp.quaternion_to_axis_angle(q), aa, 1e-9)


def test_quaternion_matrix_and_slerp_agree_with_rotations_module():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    R_ref, q_ref, s_ref = _jax64(lambda q: (
        rotations.quaternion_to_matrix(q),
        rotations.matrix_to_quaternion(rotations.quaternion_to_matrix(q)),
        rotations.quaternion_slerp(q[:10], q[10:], 0.3)), q)
    np.testing.assert_allclose(gnp.quaternion_to_matrix(q), R_ref, atol=TIGHT)
    np.testing.assert_allclose(gnp.matrix_to_quaternion(R_ref), q_ref, atol=TIGHT)
    got = gnp.quaternion_slerp(q[:10], q[10:], 0.3)
    # q and -q are one rotation: compare as matrices
    np.testing.assert_allclose(gnp.quaternion_to_matrix(got), gnp.quaternion_to_matrix(s_ref),
                               atol=1e-9)


def test_slerp_end_points_midpoint_and_shortest_arc():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = -np.array([np.cos(0.5), np.sin(0.5), 0.0, 0.0])  # 1 rad about x, other sign
    np.testing.assert_allclose(gnp.quaternion_slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(gnp.quaternion_slerp(q0, q1, 1.0), -q1, atol=1e-12)
    mid = gnp.quaternion_slerp(q0, q1, np.array([0.5]))
    # shortest arc: 0.5 rad about x; float64 trig, 1e-12
    np.testing.assert_allclose(mid, [[np.cos(0.25), np.sin(0.25), 0, 0]], atol=1e-12)
    np.testing.assert_allclose(gnp.quaternion_slerp(q0, q0, 0.7), q0, atol=1e-15)


def test_sixd_round_trip_agreement_and_degenerate_input():
    rng = np.random.default_rng(2)
    d6 = rng.normal(size=(30, 6))
    R_ref = _jax64(rotations.sixd_to_matrix, d6)
    R = gnp.sixd_to_matrix(d6)
    np.testing.assert_allclose(R, R_ref, atol=TIGHT)
    np.testing.assert_allclose(gnp.sixd_to_matrix(gnp.matrix_to_sixd(R)), R, atol=TIGHT)
    np.testing.assert_allclose(gnp.matrix_to_sixd(R), _jax64(rotations.matrix_to_sixd, R),
                               atol=0)
    # 6D = the first two columns
    np.testing.assert_array_equal(gnp.matrix_to_sixd(R)[:, :3], R[:, :, 0])
    np.testing.assert_array_equal(gnp.matrix_to_sixd(R)[:, 3:], R[:, :, 1])
    # float32 in, float32 out (augmentation's compute dtype)
    assert gnp.sixd_to_matrix(d6.astype(np.float32)).dtype == np.float32
    bad = np.array([[-1.0, -1, -1, -1, -1, -1], [0, 0, 0, 0, 1, 0], [0] * 6])
    for d in (bad, np.concatenate([bad, d6])):
        Rb = gnp.sixd_to_matrix(d)
        np.testing.assert_allclose(Rb @ np.swapaxes(Rb, -1, -2),
                                   np.broadcast_to(np.eye(3), Rb.shape), atol=TIGHT)
        np.testing.assert_allclose(np.linalg.det(Rb), 1.0, atol=TIGHT)
    np.testing.assert_allclose(gnp.sixd_to_matrix(np.concatenate([bad, d6]))[3:], R, atol=0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_axis_rotations_are_right_handed_and_orthonormal(axis):
    angle = np.array([0.3, -1.2, np.pi])
    R = gnp.rot_axis(axis, angle)
    e = np.zeros(3)
    e[axis] = 1.0
    np.testing.assert_allclose(R, gnp.axis_angle_to_matrix(e * angle[:, None]), atol=TIGHT)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=TIGHT)
    np.testing.assert_allclose(gnp.rot_axis(axis, 0.7), [gnp.rot_x, gnp.rot_y, gnp.rot_z][axis](
        0.7), atol=0)


def test_angles_and_geodesic_are_accurate_at_0_and_pi():
    aa = _axis_angles(np.random.default_rng(3))
    R = gnp.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(gnp.rotation_angle(R), np.linalg.norm(aa, axis=-1), atol=1e-7)
    R2 = gnp.axis_angle_to_matrix(aa[::-1])
    ref = _jax64(rotations.geodesic_angle, R, R2)
    np.testing.assert_allclose(gnp.geodesic_angle(R, R2), ref, atol=AGREE)
    tiny = gnp.axis_angle_to_matrix(np.array([1e-9, 0.0, 0.0]))
    assert abs(gnp.geodesic_angle(np.eye(3), tiny) - 1e-9) < 1e-15


def test_rotation_mean_of_a_symmetric_spread_is_the_centre():
    centre = gnp.axis_angle_to_matrix(np.array([0.2, -0.4, 1.0]))
    spread = gnp.axis_angle_to_matrix(np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0],
                                                [0, -0.1, 0]]))
    np.testing.assert_allclose(gnp.rotation_mean(centre @ spread), centre, atol=TIGHT)


@pytest.mark.parametrize("frames", [3, 40])  # both code paths (batched matmul, structure of arrays)
def test_forward_kinematics_matches_kinematics(frames):
    rng = np.random.default_rng(4)
    aa = rng.normal(scale=0.5, size=(frames, 22, 3))
    trans = rng.normal(size=(frames, 3))
    local = gnp.axis_angle_to_matrix(aa)
    with jax.enable_x64(True):
        R_ref, p_ref = map(np.asarray, kinematics.forward_kinematics(
            local, sk.default_rest_offsets(), root_translation=trans))
    R, p = gnp.forward_kinematics(local, None, trans)
    np.testing.assert_allclose(R, R_ref, atol=TIGHT)
    np.testing.assert_allclose(p, p_ref, atol=TIGHT)
    # leading axes, a subset of joints, float32
    _, p2 = gnp.forward_kinematics(local.reshape(1, frames, 22, 3, 3), None,
                                    trans.reshape(1, frames, 3), joints=[sk.HEAD])
    chain = [0, 3, 6, 9, 12, 15]
    np.testing.assert_allclose(p2[0][:, chain], p_ref[:, chain], atol=TIGHT)
    _, p3 = gnp.forward_kinematics(local.astype(np.float32), None, trans)
    assert p3.dtype == np.float32
    np.testing.assert_allclose(p3, p_ref, atol=1e-5)
    # no root translation: the root joint sits at its rest offset
    _, p4 = gnp.forward_kinematics(local)
    np.testing.assert_allclose(p4[:, 0], np.broadcast_to(sk.default_rest_offsets()[0],
                                                         (frames, 3)), atol=0)
