"""Tests for bodiff_jax.geometry.rotations: round trips, special angles, scipy agreement, Jacobians.

Everything numeric runs under ``jax.jit``, in float32 and float64 (``with
jax.enable_x64(True):``, never the global flag). XLA compile time dominates this file, so the
checks read a few jitted pipelines that compile once per (batch shape, dtype).
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation, Slerp

from bodiff_jax.geometry import rotations as rot

SETTINGS = settings(max_examples=20, deadline=None)
DTYPES = ("float32", "float64")
SHAPES = ((), (1,), (3, 1, 2))
SPECIAL_ANGLES = (0.0, 1e-7, 1e-3, np.pi - 1e-6, np.pi)
EPS = {"float32": float(np.finfo(np.float32).eps), "float64": float(np.finfo(np.float64).eps)}

# Tolerances in units of the dtype's eps (float32 1.19e-7, float64 2.22e-16). In brackets: the
# largest error seen over 20k random plus edge-case rotations per dtype; each bound leaves at
# least 3x room over it.
# A 3x3 entry (or quaternion component) built from a few O(1) products and sums, each
# rounding by <= eps/2, compared with another such construction [<= 8.5 eps].
MAT_TOL = 25
# R^T R - I and det R - 1 sum 3 (det: 6) products of entries that each carry a few eps [10].
ORTHO_TOL = 30
# q from R (Shepperd): R's entries over a pivot 2|q_i| >= 1, then normalized [3].
QUAT_TOL = 10
# Rotation vectors and angles: atan2 of O(1) quantities; near pi the angle comes from a
# difference of two O(1) entries, so the error is absolute, not relative to pi - angle [6.6].
ANGLE_TOL = 20
# Near the identity the skew part of R is ~theta with RELATIVE rounding ~eps, and the series
# branches add none: relative to theta [1.5].
REL_SMALL_TOL = 10


def precision(dtype: str):
    """float64 needs x64 switched on for the duration of the test body only."""
    return jax.enable_x64(True) if dtype == "float64" else contextlib.nullcontext()


def _pipeline(aa: jax.Array) -> dict[str, jax.Array]:
    """Every conversion from one batch of rotation vectors (round trips, 6D, scipy checks)."""
    R = rot.axis_angle_to_matrix(aa)
    q = rot.axis_angle_to_quaternion(aa)
    d6 = rot.matrix_to_sixd(R)
    q_back = rot.matrix_to_quaternion(R)
    R2 = rot.axis_angle_to_matrix(jnp.roll(aa, 1, axis=-1) * 0.7)  # a second rotation
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), R.shape)
    return {
        "R": R, "q": q, "d6": d6, "q_back": q_back,
        "aa_back": rot.matrix_to_axis_angle(R),
        "aa_6d": rot.axis_angle_to_sixd(aa),
        "R_q": rot.quaternion_to_matrix(q),
        "R_q_back": rot.quaternion_to_matrix(q_back),
        "R_neg_q": rot.quaternion_to_matrix(-q),
        "R_3q": rot.quaternion_to_matrix(3.0 * q),
        "aa_q": rot.quaternion_to_axis_angle(q),
        "aa_neg_q": rot.quaternion_to_axis_angle(-q),
        "R_gs": rot.sixd_to_matrix(d6),
        "R_official": rot.sixd_to_matrix(d6, method="official"),
        "aa_d6": rot.sixd_to_axis_angle(d6),
        "geo": rot.geodesic_angle(R, R2),
        "geo_identity": rot.geodesic_angle(eye, R),
    }


PIPELINE = jax.jit(_pipeline)


def _pipeline_pairs(aa: jax.Array, aa2: jax.Array) -> dict[str, jax.Array]:
    """Quaternion algebra, slerp, relative rotation and geodesic on pairs of rotations."""
    R, R2 = rot.axis_angle_to_matrix(aa), rot.axis_angle_to_matrix(aa2)
    q, q2 = rot.axis_angle_to_quaternion(aa), rot.axis_angle_to_quaternion(aa2)
    rel = rot.relative_rotation(R, R2)
    R_mid = rot.quaternion_to_matrix(rot.quaternion_slerp(q, q2, 0.5))
    return {
        "R": R, "R2": R2, "q": q, "q2": q2, "rel": rel,
        "R_qq": rot.quaternion_to_matrix(rot.quaternion_multiply(q, q2)),
        "q_q_conj": rot.quaternion_multiply(q, rot.quaternion_conjugate(q)),
        "slerp_0": rot.quaternion_slerp(q, q2, 0.0),
        "slerp_1": rot.quaternion_slerp(q, q2, 1.0),
        "slerp_same": rot.quaternion_slerp(q, q, 0.3),
        "slerp_near": rot.quaternion_slerp(q, q + 1e-7, 0.5),
        "aa_rel": rot.matrix_to_axis_angle(rel),
        "geo": rot.geodesic_angle(R, R2),
        "geo_swapped": rot.geodesic_angle(R2, R),
        "geo_self": rot.geodesic_angle(R, R),
        "geo_mid_0": rot.geodesic_angle(R, R_mid),
        "geo_mid_1": rot.geodesic_angle(R_mid, R2),
    }


PIPELINE_PAIRS = jax.jit(_pipeline_pairs)
DECODE = jax.jit(rot.sixd_to_matrix, static_argnames="method")
TO_QUAT_AA = jax.jit(lambda R: (rot.matrix_to_quaternion(R), rot.matrix_to_axis_angle(R)))


def run(fn, dtype: str, *args) -> dict[str, np.ndarray]:
    """A jitted pipeline on ``args`` cast to ``dtype``; outputs as float64 numpy, dtype checked."""
    with precision(dtype):
        out = fn(*(jnp.asarray(np.asarray(a, dtype)) for a in args))
        assert all(v.dtype == jnp.dtype(dtype) for v in out.values())
        return {k: np.asarray(v, np.float64) for k, v in out.items()}


def assert_rotation(R, atol: float) -> None:
    R = np.asarray(R, dtype=np.float64)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


def assert_aa_close(got, want, atol: float) -> None:
    """Rotation vectors equal, allowing aa ~ -aa where the angle is (within 1e-3 of) pi."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    err = np.max(np.abs(got - want), axis=-1)
    near_pi = np.linalg.norm(want, axis=-1) > np.pi - 1e-3
    err_flip = np.where(near_pi, np.max(np.abs(got + want), axis=-1), np.inf)
    assert np.all(np.minimum(err, err_flip) <= atol), (got, want)


def assert_q_close(got, want, atol: float) -> None:
    """Quaternions equal up to the double cover q ~ -q."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    err = np.minimum(np.abs(got - want).max(-1), np.abs(got + want).max(-1))
    assert np.all(err <= atol), (got, want)


@st.composite
def rotvec_cases(draw):
    """(dtype, rotation vectors of a batch shape), angles in [0, pi] with special values."""
    dtype = draw(st.sampled_from(DTYPES))
    shape = draw(st.sampled_from(SHAPES))
    axis = draw(hnp.arrays(np.float64, shape + (3,), elements=st.floats(-1, 1)))
    angle = draw(
        hnp.arrays(
            np.float64,
            shape,
            elements=st.one_of(st.sampled_from(SPECIAL_ANGLES), st.floats(0, np.pi)),
        )
    )
    norm = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(norm > 1e-3, axis / np.maximum(norm, 1e-3), np.array([0.0, 0.6, 0.8]))
    # Cast once, so the reference is exactly the input the functions see.
    return dtype, np.asarray(axis * angle[..., None], dtype=dtype)


def random_rotvecs(seed: int, shape: tuple[int, ...] = (3, 1, 2)) -> np.ndarray:
    """Uniform random rotations as rotation vectors (*shape, 3); the default batch shape is
    one of SHAPES, so the pipelines reuse their compiled code."""
    n = int(np.prod(shape))
    return Rotation.random(n, random_state=seed).as_rotvec().reshape(shape + (3,))


# ----------------------------------------------------------------------------- round trips


@SETTINGS
@given(rotvec_cases())
def test_axis_angle_matrix_round_trip(case):
    dtype, aa = case
    out = run(PIPELINE, dtype, aa)
    assert out["R"].shape == aa.shape[:-1] + (3, 3)
    assert_rotation(out["R"], atol=ORTHO_TOL * EPS[dtype])
    assert_aa_close(out["aa_back"], aa, atol=ANGLE_TOL * EPS[dtype])
    # The angle is 2 atan2(|v|, w) with w >= 0: at most pi as rounded in this dtype (float32
    # pi is 8.7e-8 above the true pi), plus 2 eps for the norm's rounding.
    angle = np.linalg.norm(out["aa_back"], axis=-1)
    assert np.all(angle <= np.float64(np.asarray(np.pi, dtype)) * (1 + 2 * EPS[dtype]))


@SETTINGS
@given(rotvec_cases())
def test_quaternion_round_trips_and_double_cover(case):
    dtype, aa = case
    out = run(PIPELINE, dtype, aa)
    R = out["R"]
    np.testing.assert_allclose(out["R_q"], R, atol=MAT_TOL * EPS[dtype])  # aa->q->R vs aa->R
    assert np.all(out["q_back"][..., 0] >= 0)
    assert_q_close(out["q_back"], out["q"], atol=QUAT_TOL * EPS[dtype])  # R->q
    np.testing.assert_allclose(out["R_q_back"], R, atol=MAT_TOL * EPS[dtype])  # R->q->R
    # Double cover and scale invariance: -q and 3q are the same rotation.
    np.testing.assert_allclose(out["R_neg_q"], R, atol=MAT_TOL * EPS[dtype])
    np.testing.assert_allclose(out["R_3q"], R, atol=MAT_TOL * EPS[dtype])
    assert_aa_close(out["aa_q"], aa, atol=ANGLE_TOL * EPS[dtype])
    assert_aa_close(out["aa_neg_q"], aa, atol=ANGLE_TOL * EPS[dtype])


@SETTINGS
@given(rotvec_cases())
def test_sixd_round_trip(case):
    dtype, aa = case
    out = run(PIPELINE, dtype, aa)
    assert out["d6"].shape == aa.shape[:-1] + (6,)
    np.testing.assert_array_equal(out["d6"], out["aa_6d"])
    # Gram-Schmidt of nearly orthonormal columns moves them by R's orthogonality error.
    np.testing.assert_allclose(out["R_gs"], out["R"], atol=MAT_TOL * EPS[dtype])
    # Official decode: third column = cross product of two O(1) columns.
    np.testing.assert_allclose(out["R_official"], out["R"], atol=MAT_TOL * EPS[dtype])
    assert_aa_close(out["aa_d6"], aa, atol=ANGLE_TOL * EPS[dtype])


def test_sixd_layout_is_first_two_columns():
    R = jnp.arange(9.0).reshape(3, 3)
    np.testing.assert_array_equal(rot.matrix_to_sixd(R), [0.0, 3.0, 6.0, 1.0, 4.0, 7.0])


@SETTINGS
@given(
    st.sampled_from(DTYPES),
    st.sampled_from(SHAPES),
    st.integers(0, 2**32 - 1),
    st.floats(1e-2, 1e2),
)
def test_sixd_decode_orthonormal_from_arbitrary_input(dtype, shape, seed, scale):
    d6_np = np.random.default_rng(seed).normal(size=shape + (6,)) * scale
    a1, a2 = d6_np[..., :3], d6_np[..., 3:]
    # Exclude (nearly) parallel columns, where the decoded second axis is undetermined.
    cross = np.linalg.norm(np.cross(a1, a2), axis=-1)
    assume(np.all(cross > 1e-3 * np.linalg.norm(a1, axis=-1) * np.linalg.norm(a2, axis=-1)))
    with precision(dtype):
        d6 = jnp.asarray(np.asarray(d6_np, dtype))
        R = DECODE(d6)
        assert R.dtype == jnp.dtype(dtype)
    d6, R = np.asarray(d6, np.float64), np.asarray(R, np.float64)
    # Gram-Schmidt projects twice, so the columns are orthonormal to rounding [<= 4.6 eps].
    assert_rotation(R, atol=ORTHO_TOL * EPS[dtype])
    # The first column is a1's direction: one normalization [1.5 eps].
    a1_dir = d6[..., :3] / np.linalg.norm(d6[..., :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(R[..., :, 0], a1_dir, atol=QUAT_TOL * EPS[dtype])
    # a2 lies in the plane of columns 0 and 1: column 2 is orthogonal to a2 up to the
    # orthonormality error times |a2| [1.2 eps |a2|].
    a2 = d6[..., 3:]
    off_plane = np.sum(R[..., :, 2] * a2, axis=-1) / np.linalg.norm(a2, axis=-1)
    np.testing.assert_allclose(off_plane, 0.0, atol=QUAT_TOL * EPS[dtype])


def test_official_decode_equals_definition():
    d6 = np.random.default_rng(3).normal(size=(4, 6))
    with jax.enable_x64(True):
        R = np.asarray(DECODE(jnp.asarray(d6), method="official"))
    a1, a2 = d6[:, :3], d6[:, 3:]
    expected = np.stack([a1, a2, np.cross(a1, a2)], axis=-1)  # as columns
    # Columns 0, 1 are copies (exact); column 2 is a cross product of O(1) normals, with
    # the two sides summing products in a different order: a few eps.
    np.testing.assert_allclose(R, expected, atol=MAT_TOL * EPS["float64"])


def test_bad_method_and_shapes_raise():
    with pytest.raises(ValueError, match="method"):
        rot.sixd_to_matrix(jnp.zeros(6), method="rows")
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        rot.sixd_to_matrix(jnp.zeros((2, 5)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rot.matrix_to_axis_angle(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        rot.quaternion_to_matrix(jnp.zeros(3))


# ----------------------------------------------------------------------------- pairs


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_algebra_slerp_relative_geodesic(dtype):
    # Random pairs, plus an identical pair and a pair exactly pi apart.
    aa, aa2 = random_rotvecs(11), random_rotvecs(12)
    aa2[0, 0, 0] = aa[0, 0, 0]
    aa[0, 0, 1], aa2[0, 0, 1] = 0.0, [0.0, np.pi, 0.0]
    out = run(PIPELINE_PAIRS, dtype, aa, aa2)
    # Hamilton product matches the matrix product; q * conj(q) = 1.
    np.testing.assert_allclose(out["R_qq"], out["R"] @ out["R2"], atol=MAT_TOL * EPS[dtype])
    ident = np.broadcast_to([1.0, 0.0, 0.0, 0.0], out["q"].shape)
    np.testing.assert_allclose(out["q_q_conj"], ident, atol=MAT_TOL * EPS[dtype])
    # Slerp endpoints (frac = 1 may give -q2: the shortest path negates it) [<= 2 eps].
    np.testing.assert_allclose(out["slerp_0"], out["q"], atol=QUAT_TOL * EPS[dtype])
    assert_q_close(out["slerp_1"], out["q2"], atol=QUAT_TOL * EPS[dtype])
    # q0 == q1, and 1e-7 apart: the series branch, no 0/0 [<= 2 eps].
    np.testing.assert_allclose(out["slerp_same"], out["q"], atol=QUAT_TOL * EPS[dtype])
    q_near = out["q"] + 1e-7
    q_near /= np.linalg.norm(q_near, axis=-1, keepdims=True)
    mid = out["q"] + q_near  # the slerp midpoint of unit q0, q1 is normalize(q0 + q1)
    mid /= np.linalg.norm(mid, axis=-1, keepdims=True)
    np.testing.assert_allclose(out["slerp_near"], mid, atol=QUAT_TOL * EPS[dtype])
    # The slerp midpoint halves the geodesic.
    np.testing.assert_allclose(out["geo_mid_0"], out["geo"] / 2, atol=ANGLE_TOL * EPS[dtype])
    np.testing.assert_allclose(out["geo_mid_1"], out["geo"] / 2, atol=ANGLE_TOL * EPS[dtype])
    # relative = R^T R2, so R @ relative = R2 (two matrix products) [8 eps].
    np.testing.assert_allclose(out["R"] @ out["rel"], out["R2"], atol=MAT_TOL * EPS[dtype])
    # Geodesic = |log(relative)|, symmetric, 0 for equal inputs, pi for the pi pair.
    np.testing.assert_allclose(out["geo"], np.linalg.norm(out["aa_rel"], axis=-1),
                               atol=ANGLE_TOL * EPS[dtype])
    np.testing.assert_allclose(out["geo_swapped"], out["geo"], atol=ANGLE_TOL * EPS[dtype])
    np.testing.assert_allclose(out["geo_self"], 0.0, atol=ANGLE_TOL * EPS[dtype])
    np.testing.assert_allclose(out["geo"][0, 0], [0.0, np.pi], atol=ANGLE_TOL * EPS[dtype])


# ----------------------------------------------------------------------------- special angles


def _special_axes() -> np.ndarray:
    """Six unit axes shaped (3, 1, 2, 3), a batch shape the pipeline has compiled."""
    axes = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 2, 3], [-3, 1, -2]])
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes.reshape(3, 1, 2, 3)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("theta", [1e-7, 1e-12])
def test_near_identity_is_relatively_accurate(dtype, theta):
    aa = np.asarray(_special_axes() * theta, dtype)
    out = run(PIPELINE, dtype, aa)
    for key in ("aa_back", "aa_q", "aa_d6"):
        np.testing.assert_allclose(out[key], aa, rtol=0, atol=REL_SMALL_TOL * EPS[dtype] * theta)
    np.testing.assert_allclose(out["geo_identity"], theta, rtol=REL_SMALL_TOL * EPS[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("theta", [np.pi - 1e-6, np.pi])
def test_near_pi(dtype, theta):
    aa = np.asarray(_special_axes() * theta, dtype)
    out = run(PIPELINE, dtype, aa)
    for key in ("aa_back", "aa_q", "aa_d6"):
        assert_aa_close(out[key], aa, atol=ANGLE_TOL * EPS[dtype])
    # Geodesic from the identity recovers the angle (float32 pi rounds above pi, and the
    # geodesic of that rotation is 2 pi minus it).
    want = np.linalg.norm(aa.astype(np.float64), axis=-1)
    np.testing.assert_allclose(out["geo_identity"], np.minimum(want, 2 * np.pi - want),
                               atol=ANGLE_TOL * EPS[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_to_quaternion_every_trace_sign(dtype):
    # Traces from 3 (identity) down to -1 (pi), including pivot ties (pi about x + y), plus
    # the exact rotation by pi about x.
    angles = np.array([0.0, 0.5, 1.5, 2.0, 2.5, 3.0, np.pi, np.pi, np.pi])
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -2, 0.5], [0, 1, 1],
                     [0, 1, 0], [0, 0, 1], [1, 1, 0]], dtype=np.float64)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    ref = Rotation.from_rotvec(axes * angles[:, None])
    matrices = np.concatenate([ref.as_matrix(), np.diag([1.0, -1.0, -1.0])[None]])
    with precision(dtype):
        q, aa = TO_QUAT_AA(jnp.asarray(np.asarray(matrices, dtype)))
        q, aa_pi = np.asarray(q, np.float64), np.asarray(aa[-1])
    assert_q_close(q[:-1], ref.as_quat(canonical=True, scalar_first=True),
                   atol=QUAT_TOL * EPS[dtype])
    assert np.all(q[:, 0] >= 0)
    # Exactly pi about x (trace -1, w = 0): the x pivot gives (0, 1, 0, 0) exactly, and the
    # angle 2 atan2(1, 0) is pi as rounded in the dtype, exactly.
    np.testing.assert_array_equal(q[-1], [0.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(aa_pi, np.array([np.pi, 0, 0], dtype))


# ----------------------------------------------------------------------------- scipy


@SETTINGS
@given(rotvec_cases())
def test_agrees_with_scipy(case):
    dtype, aa = case
    out = run(PIPELINE, dtype, aa)
    aa64 = aa.astype(np.float64).reshape(-1, 3)
    ref = Rotation.from_rotvec(aa64)
    ref2 = Rotation.from_rotvec(np.roll(aa64, 1, axis=-1) * 0.7)
    np.testing.assert_allclose(out["R"].reshape(-1, 3, 3), ref.as_matrix(),
                               atol=MAT_TOL * EPS[dtype])
    # scipy quaternions are xyzw by default: ask for scalar first, w >= 0.
    assert_q_close(out["q_back"].reshape(-1, 4), ref.as_quat(canonical=True, scalar_first=True),
                   atol=QUAT_TOL * EPS[dtype])
    assert_aa_close(out["aa_back"].reshape(-1, 3), ref.as_rotvec(), atol=ANGLE_TOL * EPS[dtype])
    # Geodesic = magnitude of the relative rotation.
    np.testing.assert_allclose(out["geo"].reshape(-1), (ref.inv() * ref2).magnitude(),
                               atol=ANGLE_TOL * EPS[dtype])


def test_slerp_agrees_with_scipy():
    rots = Rotation.from_rotvec(random_rotvecs(5, (2,)))
    fracs = np.linspace(0.0, 1.0, 7)
    ref = Slerp([0.0, 1.0], rots)(fracs).as_quat(scalar_first=True)
    q = rots.as_quat(scalar_first=True)
    q1 = -q[1] if q[0] @ q[1] > 0 else q[1]  # the long way round: slerp must flip it back
    with jax.enable_x64(True):
        got = jax.jit(rot.quaternion_slerp)(jnp.asarray(q[0]), jnp.asarray(q1), fracs)
    # float64; scipy interpolates the rotation vector of the relative rotation instead
    # (a different formula), so the two agree to rounding of O(1) trig and products.
    assert_q_close(got, ref, atol=MAT_TOL * EPS["float64"])


@pytest.mark.parametrize("dtype", DTYPES)
def test_dtype_shape_and_vmap(dtype):
    """Every public function keeps the dtype and the leading axes, also under vmap and with
    broadcasting (abstract evaluation, no compile; the round trips check the numbers)."""
    with precision(dtype):

        def spec(*shape):
            return jax.ShapeDtypeStruct(shape, jnp.dtype(dtype))

        aa, R, q, d6, frac = spec(5, 3), spec(5, 3, 3), spec(5, 4), spec(5, 6), spec(5)
        cases = [
            (rot.axis_angle_to_matrix, (aa,), (5, 3, 3)),
            (rot.matrix_to_axis_angle, (R,), (5, 3)),
            (rot.matrix_to_quaternion, (R,), (5, 4)),
            (rot.quaternion_to_matrix, (q,), (5, 3, 3)),
            (rot.axis_angle_to_quaternion, (aa,), (5, 4)),
            (rot.quaternion_to_axis_angle, (q,), (5, 3)),
            (rot.matrix_to_sixd, (R,), (5, 6)),
            (rot.sixd_to_matrix, (d6,), (5, 3, 3)),
            (rot.axis_angle_to_sixd, (aa,), (5, 6)),
            (rot.sixd_to_axis_angle, (d6,), (5, 3)),
            (rot.relative_rotation, (R, R), (5, 3, 3)),
            (rot.geodesic_angle, (R, R), (5,)),
            (rot.quaternion_multiply, (q, q), (5, 4)),
            (rot.quaternion_conjugate, (q,), (5, 4)),
            (rot.quaternion_slerp, (q, q, frac), (5, 4)),
        ]
        for f, args, shape in cases:
            res = jax.eval_shape(f, *args)
            assert res.shape == shape and res.dtype == jnp.dtype(dtype), f.__name__
            vres = jax.eval_shape(jax.vmap(f), *args)
            assert vres.shape == shape and vres.dtype == jnp.dtype(dtype), f.__name__
        # Broadcasting of the two-argument functions: one rotation against a batch.
        assert jax.eval_shape(rot.relative_rotation, spec(3, 3), spec(2, 5, 3, 3)).shape == (
            2, 5, 3, 3)
        assert jax.eval_shape(rot.geodesic_angle, spec(5, 3, 3), spec(2, 1, 3, 3)).shape == (2, 5)
        assert jax.eval_shape(rot.quaternion_multiply, spec(4), spec(5, 4)).shape == (5, 4)
        assert jax.eval_shape(rot.quaternion_slerp, spec(4), spec(5, 4), 0.5).shape == (5, 4)
        # Integer input becomes the default float.
        int_res = jax.eval_shape(rot.axis_angle_to_matrix, jax.ShapeDtypeStruct((3,), jnp.int32))
        assert jnp.issubdtype(int_res.dtype, jnp.floating)


# ----------------------------------------------------------------------------- Jacobians


def _jacobian_points() -> dict[str, np.ndarray]:
    """Angle exactly 0, a small angle, random moderate rotations and an angle near pi, all away
    from Shepperd pivot ties (a tie switches which branch an off-manifold derivative follows)."""
    aa = np.concatenate(
        [np.zeros((1, 3)), [[1e-4, -2e-4, 3e-4]], random_rotvecs(7, (2,)) * 0.8,
         [[0.0, 0.0, np.pi - 1e-2]]]
    )
    R = Rotation.from_rotvec(aa).as_matrix()
    R[0] = np.eye(3)
    d6 = np.random.default_rng(8).normal(size=(3, 6))
    return {"aa": aa, "R": R, "d6": d6}


# The geodesic has a kink (|x|-like) where both rotations coincide: R_FIXED is none of the
# points above.
_R_FIXED = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
JACOBIAN_CASES = {
    "axis_angle_to_matrix": ("aa", rot.axis_angle_to_matrix),
    "matrix_to_axis_angle": ("R", rot.matrix_to_axis_angle),
    "sixd_to_matrix": ("d6", rot.sixd_to_matrix),
    "geodesic_angle": ("R", lambda R: rot.geodesic_angle(jnp.asarray(_R_FIXED), R)),
}


@pytest.mark.parametrize("name", sorted(JACOBIAN_CASES))
def test_jacobians_forward_reverse_numerical(name):
    kind, f = JACOBIAN_CASES[name]
    x = _jacobian_points()[kind]  # (P, *in)
    h = 1e-6
    n = int(np.prod(x.shape[1:]))
    steps = np.eye(n).reshape((n,) + x.shape[1:]) * h  # (n, *in)
    shifted = np.concatenate([x[:, None] + steps, x[:, None] - steps], axis=1)  # (P, 2n, *in)

    @jax.jit
    def derivatives(x, shifted):
        fwd = jax.vmap(jax.jacfwd(f))(x)  # (P, *out, *in)
        rev = jax.vmap(jax.jacrev(f))(x)
        return fwd, rev, jax.vmap(jax.vmap(f))(shifted)  # values (P, 2n, *out)

    with jax.enable_x64(True):
        fwd, rev, vals = (np.asarray(v) for v in derivatives(jnp.asarray(x), shifted))
    num = (vals[:, :n] - vals[:, n:]) / (2 * h)  # (P, n, *out)
    num = np.moveaxis(num, 1, -1).reshape(fwd.shape)  # (P, *out, *in)
    # Forward and reverse mode evaluate the same derivative formulas in another order:
    # float64 rounding of O(1) entries, a few eps; 1e-13 allows ~500 eps [seen 1.1e-16].
    np.testing.assert_allclose(fwd, rev, atol=1e-13)
    # Central differences, h = 1e-6: truncation ~h^2 |f'''| ~1e-12 plus rounding ~eps/h
    # ~2e-10 on O(1) values and derivatives; 2e-8 leaves ~60x room [seen 3.3e-10].
    np.testing.assert_allclose(fwd, num, atol=2e-8, rtol=0)
    if name == "axis_angle_to_matrix":
        # At aa = 0 exactly, dR[i, j]/d aa_k = -epsilon_ijk (the skew generator), exactly from
        # the series branch: 1e-15 for rounding only.
        levi = np.zeros((3, 3, 3))
        for i, j, k in [(0, 1, 2), (1, 2, 0), (2, 0, 1)]:
            levi[i, j, k], levi[j, i, k] = 1.0, -1.0
        np.testing.assert_allclose(fwd[0], -levi, atol=1e-15)


def _angle_points(dtype: str) -> dict[str, np.ndarray]:
    """Inputs at angle exactly 0 and exactly pi (and right next to them), stacked (4, *in)."""
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    aa = np.stack([axis * a for a in (0.0, 1e-7, np.pi - 1e-6, np.pi)])
    R = Rotation.from_rotvec(aa).as_matrix()
    R[0], R[-1] = np.eye(3), 2 * np.outer(axis, axis) - np.eye(3)  # exactly 0 and exactly pi
    q = np.array([[1.0, 0, 0, 0], [1.0, 1e-8, 0, 0], [1e-8, *axis], [0.0, *axis]])
    d6 = np.concatenate([R[:, :, 0], R[:, :, 1]], axis=-1)
    return {k: np.asarray(v, dtype) for k, v in {"aa": aa, "R": R, "q": q, "d6": d6}.items()}


def _identity_q(q):
    return jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0], q.dtype), q.shape)


# Every function that takes (or returns) an angle, grouped by input kind; each group is one
# compiled function (outputs flattened and concatenated). The bilinear quaternion_multiply and
# relative_rotation have no singular points and are left out.
ANGLE_FUNCTIONS = {
    "aa": (rot.axis_angle_to_matrix, rot.axis_angle_to_quaternion, rot.axis_angle_to_sixd),
    "R": (
        rot.matrix_to_axis_angle,
        rot.matrix_to_quaternion,
        lambda R: rot.geodesic_angle(jnp.eye(3, dtype=R.dtype), R),
        lambda R: rot.geodesic_angle(R, R),
    ),
    "q": (
        rot.quaternion_to_axis_angle,
        rot.quaternion_to_matrix,
        # q0 == -q1: the shortest-path flip, then equal quaternions (Omega = 0).
        lambda q: rot.quaternion_slerp(q, -q, 0.3),
        # From the identity: 0 apart (q = 1) and a rotation of pi apart (w = 0).
        lambda q: rot.quaternion_slerp(_identity_q(q), q, 0.3),
    ),
    "d6": (rot.sixd_to_axis_angle,),  # contains sixd_to_matrix
}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", sorted(ANGLE_FUNCTIONS))
def test_gradients_finite_at_zero_and_pi(kind, dtype):
    fns = ANGLE_FUNCTIONS[kind]
    x = _angle_points(dtype)[kind]

    def f(x):
        return jnp.concatenate([jnp.ravel(g(x)) for g in fns])

    # A dense tangent (every component nonzero), so a NaN in any input direction shows.
    tangent = np.linspace(-0.9, 0.7, int(np.prod(x.shape[1:]))).reshape(x.shape[1:])

    def derivatives(x):
        grad = jax.grad(lambda x: jnp.sum(jnp.sin(f(x))))(x)  # reverse mode
        # Forward mode in float64 only: it runs through the same double-where selections as
        # reverse mode, and the dtype only moves the series thresholds, which reverse mode
        # covers in both dtypes (this halves the float32 compile time).
        if x.dtype == jnp.float64:
            jvp = jax.jvp(f, (x,), (jnp.asarray(tangent, x.dtype),))[1]
        else:
            jvp = jnp.zeros(())
        return grad, jvp

    with precision(dtype):
        grad, jvp = jax.jit(jax.vmap(derivatives))(jnp.asarray(x))
        assert grad.dtype == jnp.dtype(dtype)
        grad, jvp = np.asarray(grad), np.asarray(jvp)
    assert np.all(np.isfinite(grad)) and np.all(np.isfinite(jvp)), (kind, grad, jvp)
