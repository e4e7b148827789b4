"""Body model: loading (.npz, .pkl without chumpy), rest joints, posed joints, skinning, errors.

All on small fabricated model files (tests/fixtures_body_model.py); never a licensed model.
"""

import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fixtures_body_model import (
    PELVIS_REST,
    fake_model_arrays,
    make_fake_smplh,
    write_npz,
    write_pkl,
)

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry.body_model import (
    BodyModelError,
    _sparse_stub,
    as_joint_pose,
    body_model_from_arrays,
    load_body_model,
)
from bodiff_jax.geometry.kinematics import forward_kinematics
from bodiff_jax.geometry.rotations import axis_angle_to_matrix


def _rodrigues(aa):
    """Test-only reference: axis-angle (..., 3) -> (..., 3, 3), numpy float64."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)[..., None]
    axis = aa / np.maximum(np.linalg.norm(aa, axis=-1, keepdims=True), 1e-300)
    k = np.zeros(aa.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _naive_lbs(arrays, pose, trans, betas):
    """Test-only reference: SMPL skinning for one frame, one joint and one vertex at a time."""
    parents = [-1] + [int(p) for p in arrays["kintree_table"][0, 1:]]
    v_shaped = arrays["v_template"] + arrays["shapedirs"][:, :, : len(betas)] @ betas
    joints = arrays["J_regressor"] @ v_shaped
    rot = _rodrigues(pose)
    feature = np.concatenate([(rot[j] - np.eye(3)).ravel() for j in range(1, len(parents))])
    v_posed = v_shaped + arrays["posedirs"] @ feature
    world = []  # 4x4 transform of each joint
    for j, p in enumerate(parents):
        local = np.eye(4)
        local[:3, :3] = rot[j]
        local[:3, 3] = joints[j] - (joints[p] if p >= 0 else 0.0)
        world.append(local if p < 0 else world[p] @ local)
    out = np.zeros_like(v_posed)
    for v in range(len(v_posed)):
        blend = np.zeros((4, 4))
        for j in range(len(parents)):
            unposed = np.eye(4)
            unposed[:3, 3] = -joints[j]
            blend += arrays["weights"][v, j] * (world[j] @ unposed)
        out[v] = (blend @ np.append(v_posed[v], 1.0))[:3]
    return out + trans, np.array([w[:3, 3] for w in world]) + trans


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    return make_fake_smplh(tmp_path_factory.mktemp("bm") / "model.npz", num_verts=60, seed=0)


@pytest.fixture(scope="module")
def arrays():
    return fake_model_arrays(num_verts=60, seed=0)


@pytest.fixture(scope="module")
def model(model_file):
    return load_body_model(model_file)


def test_load_npz(model, model_file, arrays):
    assert model.kind == "smplh" and model.num_joints == 52 and model.num_betas == 16
    assert model.path == str(model_file) and model.num_verts == 60
    assert model.parents[0] == -1 and model.parents[:22] == sk.SMPL_PARENTS
    np.testing.assert_array_equal(model.v_template, arrays["v_template"])
    assert not model.v_template.flags.writeable  # frozen arrays
    # loading a folder finds model.npz in it
    assert load_body_model(model_file.parent).kind == "smplh"


def test_zero_pose_reproduces_the_regressed_rest_joints(model, arrays):
    expected = arrays["J_regressor"] @ arrays["v_template"]
    with jax.enable_x64(True):
        joints = model.joints(np.zeros((52, 3)), np.zeros(3))
        trans = np.array([0.3, -0.1, 2.0])
        moved = model.joints(np.zeros((2, 156)), trans)
    np.testing.assert_allclose(joints, expected[:22], atol=1e-12)  # float64 rounding
    np.testing.assert_allclose(
        moved, np.broadcast_to(expected[:22] + trans, (2, 22, 3)), atol=1e-12
    )
    # the fixture's body is the default skeleton with the pelvis at PELVIS_REST
    rest = sk.rest_joints_from_offsets(sk.default_rest_offsets()) + PELVIS_REST
    np.testing.assert_allclose(joints, rest, atol=1e-12)


def test_betas_move_joints_by_the_regressed_shape_directions(model, arrays):
    betas = np.random.default_rng(1).normal(size=16)
    expected_delta = np.einsum("jv,vcs,s->jc", arrays["J_regressor"], arrays["shapedirs"], betas)
    with jax.enable_x64(True):
        delta = model.rest_joints(betas) - model.rest_joints()
        posed_delta = model.joints(np.zeros((22, 3)), None, betas) - model.joints(np.zeros((22, 3)))
        # fewer betas than the model has: the missing ones are zero
        short = model.rest_joints(betas[:10]) - model.rest_joints(np.pad(betas[:10], (0, 6)))
        batched = model.rest_joints(np.stack([betas, 2 * betas]))
    np.testing.assert_allclose(delta, expected_delta, atol=1e-12)  # float64 rounding
    np.testing.assert_allclose(posed_delta, expected_delta[:22], atol=1e-12)
    np.testing.assert_allclose(short, 0.0, atol=1e-15)
    np.testing.assert_allclose(batched[1] - batched[0], expected_delta, atol=1e-12)
    assert np.abs(expected_delta).max() > 1e-3  # the test would be vacuous otherwise
    with pytest.raises(ValueError, match=r"S <= 16"):
        model.rest_joints(np.zeros(17))


def test_fk_and_body_model_agree(model, arrays):
    rng = np.random.default_rng(2)
    pose = rng.normal(size=(3, 52, 3)) * 0.4
    trans = rng.normal(size=(3, 3))
    betas = rng.normal(size=16)
    with jax.enable_x64(True):
        joints = model.joints(pose, trans, betas)
        rot, pos = forward_kinematics(
            axis_angle_to_matrix(pose[:, :22]), model.rest_offsets(betas), root_translation=trans
        )
        # the hand rotations do not move the body joints
        no_hands = model.joints(pose[:, :22], trans, betas)
        glob, pos2 = model.forward(pose.reshape(3, 156), trans, betas)
    np.testing.assert_allclose(joints, pos, atol=1e-12)  # same float64 computation
    np.testing.assert_allclose(joints, no_hands, atol=1e-12)
    np.testing.assert_allclose(pos2, pos, atol=1e-12)
    np.testing.assert_allclose(glob, rot, atol=1e-12)
    # and both agree with an independent one-joint-at-a-time SMPL reference
    _, ref_joints = _naive_lbs(arrays, pose[0], trans[0], betas)
    np.testing.assert_allclose(joints[0], ref_joints[:22], atol=1e-10)  # float64, 8 levels


def test_hand_computed_elbow_bend(model):
    pose = np.zeros((22, 3))
    pose[18] = [0.0, np.pi / 2, 0.0]  # left elbow 90 degrees about +Y: (x, y, z) -> (z, y, -x)
    with jax.enable_x64(True):
        joints = np.asarray(model.joints(pose, np.zeros(3)))
        rest = np.asarray(model.joints(np.zeros((22, 3)), np.zeros(3)))
    # wrist offset (0.26570925, 0.01269811, -0.00737473) turned to point backwards (-Z)
    expected = rest[18] + np.array([-0.00737473, 0.01269811, -0.26570925])
    # float64 sin/cos of pi/2 (cos(pi/2) = 6e-17): 1e-12 m
    np.testing.assert_allclose(joints[20], expected, atol=1e-12)
    np.testing.assert_allclose(joints[:20], rest[:20], atol=1e-12)


@pytest.mark.parametrize(
    "shape", [(4, 22, 3), (4, 52, 3), (4, 66), (4, 156), (4, 165), (4, 72), (2, 2, 156)]
)
def test_pose_layouts(model, shape):
    rng = np.random.default_rng(3)
    body = rng.normal(size=(4, 22, 3)) * 0.3
    flat = np.zeros((4, max(shape[-1] // 3 if shape[-1] != 3 else shape[-2], 22), 3))
    flat[:, :22] = body
    pose = flat.reshape(shape) if shape[-1] != 3 else flat
    joints = model.joints(pose.astype(np.float32), np.zeros(3, np.float32))
    ref = model.joints(body.astype(np.float32), np.zeros(3, np.float32))
    # float32 rounding on a ~1.5 m body
    np.testing.assert_allclose(np.asarray(joints).reshape(4, 22, 3), ref, atol=1e-6)
    assert joints.dtype == jnp.float32


@pytest.mark.parametrize("shape", [(4, 21, 3), (4, 5), (4, 63), (3,)])
def test_bad_pose_layouts(shape):
    with pytest.raises(ValueError, match="pose_aa has shape"):
        as_joint_pose(np.zeros(shape))


def test_vertices_match_a_naive_lbs_reference(model, arrays):
    rng = np.random.default_rng(4)
    pose = rng.normal(size=(52, 3)) * 0.5
    trans = np.array([0.1, 0.2, 0.3])
    betas = rng.normal(size=16)
    with jax.enable_x64(True):
        verts = model.vertices(np.stack([pose, -pose]), trans, betas)  # (2, 60, 3)
    for frame, p in enumerate([pose, -pose]):
        ref, _ = _naive_lbs(arrays, p, trans, betas)
        np.testing.assert_allclose(verts[frame], ref, atol=1e-10)  # float64, ~100 products


def test_vertices_rigid_root_rotation(model, arrays):
    # only the root turns: no pose correctives, every vertex moves rigidly about the pelvis
    r_aa = np.array([0.2, -0.7, 0.4])
    pose = np.zeros((22, 3))
    pose[0] = r_aa
    pelvis = (arrays["J_regressor"] @ arrays["v_template"])[0]
    with jax.enable_x64(True):
        verts = model.vertices(pose, np.array([1.0, 0.0, -1.0]))  # hands padded flat
        rest = model.vertices(np.zeros((52, 3)))
    expected = (arrays["v_template"] - pelvis) @ _rodrigues(r_aa).T + pelvis + [1.0, 0.0, -1.0]
    np.testing.assert_allclose(verts, expected, atol=1e-12)  # float64 rounding
    np.testing.assert_allclose(rest, arrays["v_template"], atol=1e-12)


def test_gradients_finite_under_jit(model):
    rng = np.random.default_rng(5)
    pose = jnp.asarray(rng.normal(size=(2, 22, 3)) * 0.3, jnp.float32)
    pose = pose.at[0, 5].set(0.0)  # a zero rotation: the axis-angle gradient must stay finite
    betas = jnp.zeros(16, jnp.float32)

    @jax.jit
    def loss(pose, betas):
        return jnp.sum(model.joints(pose, jnp.ones(3), betas) ** 2)

    g_pose, g_betas = jax.grad(loss, argnums=(0, 1))(pose, betas)
    assert np.all(np.isfinite(g_pose)) and np.all(np.isfinite(g_betas))
    assert np.abs(g_betas).max() > 0


def test_default_model():
    for path in (None, "default"):
        m = load_body_model(path)
        assert m.kind == "default" and not m.has_mesh and m.num_betas == 0
    rest = sk.rest_joints_from_offsets(sk.default_rest_offsets())
    with jax.enable_x64(True):
        np.testing.assert_allclose(m.joints(np.zeros((66,)), None), rest, atol=1e-12)
        # no shape space: betas are accepted and change nothing
        np.testing.assert_allclose(m.joints(np.zeros((66,)), None, np.ones(16)), rest, atol=1e-12)
        np.testing.assert_allclose(m.rest_offsets(), sk.default_rest_offsets(), atol=1e-15)
    with pytest.raises(ValueError, match="no mesh"):
        m.vertices(np.zeros((22, 3)))


@pytest.mark.parametrize("num_joints,kind", [(24, "smpl"), (55, "smplx")])
def test_other_layouts(tmp_path, num_joints, kind):
    path = make_fake_smplh(tmp_path / "m.npz", num_joints=num_joints, num_verts=64, num_betas=20)
    m = load_body_model(path)
    assert m.kind == kind and m.num_joints == num_joints
    pose = np.zeros((num_joints * 3,))
    np.testing.assert_allclose(m.joints(pose, None), m.rest_joints()[:22], atol=1e-6)  # float32
    if kind == "smplx":  # 55 joints: jaw, eyes, hands all skinned
        assert m.vertices(pose, None, np.zeros(10)).shape == (64, 3)


def test_pkl_round_trip_without_chumpy(tmp_path, arrays, model):
    path = write_pkl(tmp_path / "model.pkl", arrays)
    with open(path, "rb") as fh:  # the file really names chumpy and scipy classes
        raw = fh.read()
    assert b"chumpy.ch" in raw and b"scipy.sparse" in raw
    m = load_body_model(path)
    assert m.kind == "smplh"
    for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "faces"):
        np.testing.assert_array_equal(getattr(m, name), getattr(model, name))
    assert m.parents == model.parents
    # a dense J_regressor and a pickle with no chumpy objects also load
    plain = load_body_model(
        write_pkl(tmp_path / "p.pkl", arrays, chumpy_keys=(), sparse_regressor=False)
    )
    np.testing.assert_array_equal(plain.J_regressor, model.J_regressor)


@pytest.mark.parametrize("fmt", ["csc", "csr", "coo_new", "coo_old"])
def test_sparse_stub_densifies_old_and_new_layouts(fmt):
    dense = np.array([[0.0, 1.5, 0.0], [2.0, 0.0, 0.25]])
    stub = _sparse_stub(fmt[:3] + "_matrix")()
    rows, cols = np.nonzero(dense)
    if fmt == "coo_new":  # scipy >= 1.13 keeps coords
        state = {"_shape": (2, 3), "coords": (rows, cols), "data": dense[rows, cols]}
    elif fmt == "coo_old":  # Python 2 era scipy kept row / col and a public shape
        state = {"shape": (2, 3), "row": rows, "col": cols, "data": dense[rows, cols]}
    else:
        major = dense.T if fmt == "csc" else dense
        indptr = np.concatenate([[0], np.cumsum((major != 0).sum(1))])
        r, c = np.nonzero(major)
        state = {"shape": (2, 3), "indices": c, "indptr": indptr, "data": major[r, c],
                 "format": fmt, "maxprint": 50}  # fmt: skip
    stub.__setstate__(state)
    np.testing.assert_array_equal(stub.to_numpy("x"), dense)


def test_missing_key_names_file_and_key(tmp_path, arrays):
    broken = dict(arrays)
    del broken["posedirs"]
    path = write_npz(tmp_path / "nopose.npz", broken)
    with pytest.raises(BodyModelError, match=r"nopose\.npz.*missing key 'posedirs'"):
        load_body_model(path)


@pytest.mark.parametrize(
    "key,bad,expected",
    [
        ("shapedirs", np.zeros((60, 2, 16)), r"'shapedirs' has shape \(60, 2, 16\), expected \(60, 3, \?\)"),
        ("J_regressor", np.zeros((52, 59)), r"'J_regressor' has shape \(52, 59\), expected \(52, 60\)"),
        ("posedirs", np.zeros((60, 3, 10)), r"'posedirs' has shape \(60, 3, 10\), expected \(60, 3, 459\)"),
        ("v_template", np.zeros((60,)), r"'v_template' has shape \(60,\), expected \(\?, 3\)"),
        ("kintree_table", np.zeros((2, 52), np.int64), r"'kintree_table'"),
        ("f", np.full((4, 3), 99), r"'f' indexes vertices"),
        ("weights", np.full((60, 52), np.nan), r"'weights' has non-finite"),
    ],
)  # fmt: skip
def test_mis_shaped_key_names_file_key_and_shapes(tmp_path, arrays, key, bad, expected):
    broken = dict(arrays)
    broken[key] = bad
    path = write_npz(tmp_path / "bad.npz", broken)
    with pytest.raises(BodyModelError, match=r"bad\.npz: key " + expected):
        load_body_model(path)
    # the same checks apply to in-memory arrays
    with pytest.raises(ValueError, match=expected):
        body_model_from_arrays(broken, source="mem")


def test_corrupt_and_missing_files(tmp_path, model_file):
    with pytest.raises(BodyModelError, match="no such body model file"):
        load_body_model(tmp_path / "absent.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a model" * 10)
    with pytest.raises(BodyModelError, match=r"garbage\.npz"):
        load_body_model(garbage)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(model_file.read_bytes()[:2000])
    with pytest.raises(BodyModelError, match=r"truncated\.npz: cannot read"):
        load_body_model(truncated)
    bad_pkl = tmp_path / "bad.pkl"
    bad_pkl.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))}, protocol=2)[:-20])
    with pytest.raises(BodyModelError, match=r"bad\.pkl: cannot read"):
        load_body_model(bad_pkl)
    with pytest.raises(BodyModelError, match="folder without model.npz"):
        load_body_model(tmp_path)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo should-never-run",))


def test_pickle_with_foreign_globals_is_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(BodyModelError, match=r"evil\.pkl: the pickle refers to .*system"):
        load_body_model(path)
