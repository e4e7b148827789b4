"""Forward kinematics: rest pose, a hand-computed elbow bend, the inverse, batching, grads."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry.kinematics import forward_kinematics, global_to_local


def _rodrigues(aa):
    """Test-only reference: axis-angle (..., 3) -> rotation matrices (..., 3, 3), numpy."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)[..., None]  # (..., 1, 1)
    axis = aa / np.maximum(np.linalg.norm(aa, axis=-1, keepdims=True), 1e-300)
    k = np.zeros(aa.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _random_rotmats(rng, shape, scale=1.0):
    return _rodrigues(rng.normal(size=shape + (3,)) * scale)


def _naive_fk(local, offsets, parents, trans):
    """Test-only reference: one joint at a time, parents visited first."""
    local, offsets = np.asarray(local), np.broadcast_to(offsets, local.shape[:-2] + (3,))
    rot, pos = np.zeros_like(local), np.zeros(local.shape[:-2] + (3,))
    for j in sorted(range(len(parents)), key=sk.joint_depths(parents).__getitem__):
        p = parents[j]
        if p < 0:
            rot[..., j, :, :] = local[..., j, :, :]
            pos[..., j, :] = offsets[..., j, :] + trans
        else:
            rot[..., j, :, :] = rot[..., p, :, :] @ local[..., j, :, :]
            pos[..., j, :] = pos[..., p, :] + (rot[..., p, :, :] @ offsets[..., j, :, None])[..., 0]
    return rot, pos


def test_identity_pose_gives_rest_joints():
    off = sk.default_rest_offsets()
    trans = np.array([0.1, 0.9, -0.2])
    with jax.enable_x64(True):
        rot, pos = forward_kinematics(np.broadcast_to(np.eye(3), (22, 3, 3)), off,
                                      root_translation=trans)  # fmt: skip
        # float64 sums of <= 8 offsets: exact to 1e-12 m
        np.testing.assert_allclose(pos, sk.rest_joints_from_offsets(off) + trans, atol=1e-12)
        np.testing.assert_array_equal(rot, np.broadcast_to(np.eye(3), (22, 3, 3)))
        assert pos.dtype == jnp.float64


def test_elbow_bend_moves_the_wrist_to_a_hand_computed_point():
    off = sk.default_rest_offsets()
    rest = sk.rest_joints_from_offsets(off)
    local = np.broadcast_to(np.eye(3), (22, 3, 3)).copy()
    # left elbow (18) bent 90 degrees about +Y: (x, y, z) -> (z, y, -x)
    local[18] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
    with jax.enable_x64(True):
        _, pos = forward_kinematics(local, off)
        pos = np.asarray(pos)
    # wrist offset (0.26570925, 0.01269811, -0.00737473) becomes (-0.00737473, 0.01269811,
    # -0.26570925): the forearm now points backwards (-Z) from the elbow.
    expected_wrist = rest[18] + np.array([-0.00737473, 0.01269811, -0.26570925])
    np.testing.assert_allclose(pos[20], expected_wrist, atol=1e-12)  # float64 rounding
    # elbow rest position by hand: pelvis 0 + spine1 + spine2 + spine3 + collar + shoulder + elbow
    elbow_by_hand = np.array(
        [0.00443945 + 0.00448844 - 0.00226458 + 0.07170245 + 0.12292141 + 0.25533190,
         0.12440352 + 0.13795640 + 0.05603239 + 0.11399969 + 0.04520509 - 0.01564902,
         -0.03838522 + 0.02682033 + 0.00285505 - 0.01889817 - 0.01904600 - 0.02294649]
    )  # fmt: skip
    np.testing.assert_allclose(pos[18], elbow_by_hand, atol=1e-12)
    # every other joint stays at rest
    others = [j for j in range(22) if j != 20]
    np.testing.assert_allclose(pos[others], rest[others], atol=1e-12)


def test_root_rotation_rotates_the_whole_body():
    off = sk.default_rest_offsets()
    rest = sk.rest_joints_from_offsets(off)
    r = _rodrigues([0.3, -1.2, 0.5])
    local = np.broadcast_to(np.eye(3), (22, 3, 3)).copy()
    local[0] = r
    with jax.enable_x64(True):
        rot, pos = forward_kinematics(local, off, root_translation=[1.0, 2.0, 3.0])
    np.testing.assert_allclose(pos, rest @ r.T + [1.0, 2.0, 3.0], atol=1e-12)  # float64
    np.testing.assert_allclose(rot, np.broadcast_to(r, (22, 3, 3)), atol=1e-15)


@pytest.mark.parametrize("batch", [(), (1,), (2, 3)])
def test_matches_naive_reference_and_batches(batch):
    rng = np.random.default_rng(len(batch))
    local = _random_rotmats(rng, batch + (22,))
    off = sk.default_rest_offsets() + rng.normal(size=(22, 3)) * 0.01
    trans = rng.normal(size=batch + (3,))
    ref_rot, ref_pos = _naive_fk(local, off, sk.SMPL_PARENTS, trans)
    with jax.enable_x64(True):
        rot, pos = forward_kinematics(local, off, root_translation=trans)
        rot_b, pos_b = forward_kinematics(local, np.broadcast_to(off, batch + (22, 3)),
                                          root_translation=trans)  # fmt: skip
    # float64: 8 chained 3x3 products, rounding ~1e-15
    np.testing.assert_allclose(rot, ref_rot, atol=1e-12)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-12)
    np.testing.assert_allclose(pos_b, ref_pos, atol=1e-12)
    np.testing.assert_allclose(rot_b, ref_rot, atol=1e-12)
    assert rot.shape == batch + (22, 3, 3) and pos.shape == batch + (22, 3)


def test_float32_default_and_broadcast_translation():
    rng = np.random.default_rng(3)
    local = _random_rotmats(rng, (4, 22)).astype(np.float32)
    rot, pos = forward_kinematics(local, sk.default_rest_offsets(), root_translation=np.zeros(3))
    assert rot.dtype == pos.dtype == jnp.float32
    _, ref = _naive_fk(local.astype(np.float64), sk.default_rest_offsets(), sk.SMPL_PARENTS, 0.0)
    # float32 rounding (6e-8 relative) accumulated over 8 levels on a ~1 m body: 1e-5 m
    np.testing.assert_allclose(pos, ref, atol=1e-5)


def test_unsorted_tree_and_other_parents():
    # a tree whose joint order is not by depth: exercises the final permutation
    parents = (3, -1, 1, 1, 0, 3)
    rng = np.random.default_rng(4)
    local = _random_rotmats(rng, (2, 6))
    off = rng.normal(size=(6, 3))
    ref_rot, ref_pos = _naive_fk(local, off, parents, np.zeros(3))
    with jax.enable_x64(True):
        rot, pos = forward_kinematics(local, off, parents=list(parents))
        back = global_to_local(rot, parents)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-12)  # float64 rounding
    np.testing.assert_allclose(rot, ref_rot, atol=1e-12)
    np.testing.assert_allclose(back, local, atol=1e-12)


def test_global_to_local_round_trip_under_jit():
    rng = np.random.default_rng(5)
    local = _random_rotmats(rng, (3, 22))
    off = sk.default_rest_offsets()
    with jax.enable_x64(True):

        @jax.jit
        def round_trip(x):
            rot, _ = forward_kinematics(x, off)
            return global_to_local(rot)

        back = round_trip(local)
        # the other direction: global -> local -> FK gives the global rotations back
        glob = _random_rotmats(rng, (3, 22))
        again, _ = forward_kinematics(global_to_local(glob), off)
    # float64: products of 8 rotations and their transposes, ~1e-15 each
    np.testing.assert_allclose(back, local, atol=1e-12)
    np.testing.assert_allclose(again, glob, atol=1e-12)


def test_gradients_are_finite_and_match_finite_differences():
    rng = np.random.default_rng(6)
    aa = rng.normal(size=(2, 22, 3)) * 0.5
    off = sk.default_rest_offsets()
    weights = rng.normal(size=(2, 22, 3))
    with jax.enable_x64(True):

        def rodrigues_jnp(v):
            angle = jnp.linalg.norm(v, axis=-1)[..., None, None]  # (..., 1, 1)
            axis = v / angle[..., 0]  # (..., 3)
            k = jnp.cross(axis[..., None, :], -jnp.eye(3))  # (..., 3, 3) skew: k @ x = axis x x
            return jnp.eye(3) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)

        def loss(aa, off):
            _, pos = forward_kinematics(rodrigues_jnp(aa), off, root_translation=jnp.ones(3))
            return jnp.sum(pos * weights)

        np.testing.assert_allclose(rodrigues_jnp(aa), _rodrigues(aa), atol=1e-12)
        g_aa, g_off = jax.jit(jax.grad(loss, argnums=(0, 1)))(aa, off)
        assert np.all(np.isfinite(g_aa)) and np.all(np.isfinite(g_off))
        # central differences along one random direction: error O(h^2) ~ 1e-10 at h = 1e-5
        d_aa, d_off = rng.normal(size=aa.shape), rng.normal(size=off.shape)
        h = 1e-5
        fd = (loss(aa + h * d_aa, off + h * d_off) - loss(aa - h * d_aa, off - h * d_off)) / (2 * h)
        assert float(jnp.sum(g_aa * d_aa) + jnp.sum(g_off * d_off)) == pytest.approx(
            float(fd), rel=1e-7, abs=1e-8
        )


def test_shape_errors():
    off = sk.default_rest_offsets()
    with pytest.raises(ValueError, match="local_rotmats"):
        forward_kinematics(np.zeros((21, 3, 3)), off)
    with pytest.raises(ValueError, match="rest_offsets"):
        forward_kinematics(np.zeros((22, 3, 3)), off[:, :2])
    with pytest.raises(ValueError, match="root_translation"):
        forward_kinematics(np.zeros((22, 3, 3)), off, root_translation=np.zeros(2))
    with pytest.raises(ValueError, match="global_rotmats"):
        global_to_local(np.zeros((5, 3, 3)))


def test_fk_command_runs_and_is_deterministic(capsys):
    from bodiff_jax.commands import fk

    assert fk.main(["--frames", "6", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "(6, 22, 3, 3)" in out and "(5, 54)" in out
    assert "head 1.575 m above the feet, wrist span 1.441 m" in out
    a, ta = fk.procedural_motion(6, 3)
    b, tb = fk.procedural_motion(6, 3)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ta, tb)
    assert not np.array_equal(a, fk.procedural_motion(6, 4)[0])
