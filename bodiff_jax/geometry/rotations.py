"""Rotation conversions in pure ``jax.numpy``.

Every function accepts any number of leading axes (``...``), works under ``jax.jit``,
``jax.vmap`` and ``jax.grad``, and keeps the input's floating dtype (float32 stays float32,
float64 stays float64; integer input is promoted to JAX's default float).

Conventions (stated once, used everywhere):

* Rotation matrices ``R`` (..., 3, 3) act on column vectors: ``x' = R @ x``.
* Axis-angle ``aa`` (..., 3) = unit axis times angle in radians (a rotation vector).
* Quaternions (..., 4) are ``(w, x, y, z)`` (scalar first; scipy's default is ``xyzw``), with
  ``q = (cos(t/2), sin(t/2) * axis)``; ``q`` and ``-q`` are the same rotation.
* 6D (..., 6) = the first two COLUMNS of ``R``: ``[R00, R10, R20, R01, R11, R21]``
  (pytorch3d uses rows; copying that transposes every joint).

Singular points (angle 0, angle pi, q0 == q1 in slerp) are handled with the double-``where``
trick (as in jaxlie / roma): the branch that would be singular gets a harmless dummy input,
so both the value and the gradient stay finite; near angle 0 a Taylor series takes over.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = [
    "axis_angle_to_matrix",
    "axis_angle_to_quaternion",
    "axis_angle_to_sixd",
    "geodesic_angle",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "matrix_to_sixd",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_slerp",
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "relative_rotation",
    "sixd_to_axis_angle",
    "sixd_to_matrix",
]

SIXD_METHODS = ("gram_schmidt", "official")


# ----------------------------------------------------------------------------- helpers


def _as_float(x: ArrayLike, *others: ArrayLike) -> jax.Array:
    """``x`` as a floating jax array; the dtype is promoted with ``others`` (not converted)."""
    x = jnp.asarray(x)
    dtype = jnp.result_type(x, *others)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return x.astype(dtype)


def _check_trailing(x: jax.Array, trailing: tuple[int, ...], name: str) -> None:
    """Raise ValueError unless ``x.shape`` ends with ``trailing``."""
    n = len(trailing)
    if x.ndim < n or tuple(x.shape[x.ndim - n :]) != trailing:
        want = "(..., " + ", ".join(str(d) for d in trailing) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


def _taylor_threshold(dtype) -> float:
    """Squared-argument switch point between a Taylor series and the exact formula.

    At ``arg**2 < eps**(1/3)`` the series (kept to 4th order in ``arg``) has a truncation error
    ~``arg**6 ~ eps`` times a small coefficient, while the exact formula's derivative (which
    cancels like ``eps / arg``) is still accurate to ~``eps**(5/6)``.
    """
    return float(jnp.finfo(dtype).eps) ** (1.0 / 3.0)


def _safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient is finite (zero) at ``x == 0``."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    is_zero = sq == 0
    return jnp.where(is_zero, 0.0, jnp.sqrt(jnp.where(is_zero, 1.0, sq)))


def _safe_normalize(x: jax.Array) -> jax.Array:
    """``x / |x|`` over the last axis; zero vectors stay zero (with finite gradient)."""
    sq = jnp.sum(x * x, axis=-1, keepdims=True)
    is_zero = sq == 0
    norm = jnp.sqrt(jnp.where(is_zero, 1.0, sq))
    return jnp.where(is_zero, 0.0, x / norm)


def _half_angle_coeffs(theta_sq: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(cos(t/2), sin(t/2)/t)`` from ``theta_sq = t**2`` (..., ), finite gradients at t = 0."""
    small = theta_sq < _taylor_threshold(theta_sq.dtype)
    theta = jnp.sqrt(jnp.where(small, 1.0, theta_sq))  # dummy 1 where the series is used
    half = 0.5 * theta
    cos_exact = jnp.cos(half)
    sinc_exact = jnp.sin(half) / theta
    # cos(t/2) = 1 - t^2/8 + t^4/384; sin(t/2)/t = 1/2 - t^2/48 + t^4/3840.
    cos_taylor = 1.0 - theta_sq / 8.0 + theta_sq * theta_sq / 384.0
    sinc_taylor = 0.5 - theta_sq / 48.0 + theta_sq * theta_sq / 3840.0
    return jnp.where(small, cos_taylor, cos_exact), jnp.where(small, sinc_taylor, sinc_exact)


# Levi-Civita symbol: _LEVI[i, j, k] = +1 for (i, j, k) a cyclic shift of (0, 1, 2), -1 for
# an odd permutation. Broadcast products with it build skew matrices without per-entry slicing,
# which keeps the traced graphs (and their gradients) small and fast to compile.
_LEVI = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI[_i, _j, _k], _LEVI[_j, _i, _k] = 1.0, -1.0


def _skew(v: jax.Array) -> jax.Array:
    """(..., 3) -> (..., 3, 3) with ``skew(v) @ x == cross(v, x)``: K[i, j] = -eps_ijk v_k."""
    return jnp.sum(jnp.asarray(-_LEVI, v.dtype) * v[..., None, None, :], axis=-1)


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cross product over the last axis (..., 3), as ``skew(a) @ b`` (elementwise, exact)."""
    return jnp.sum(_skew(a) * b[..., None, :], axis=-1)


def _outer(a: jax.Array, b: jax.Array) -> jax.Array:
    """(..., 3), (..., 3) -> (..., 3, 3), a b^T."""
    return a[..., :, None] * b[..., None, :]


def _vee_skew_part(M: jax.Array) -> jax.Array:
    """(..., 3, 3) -> (..., 3): ``[M21 - M12, M02 - M20, M10 - M01]`` (= 2 sin(t) axis for a
    rotation)."""
    A = M - jnp.swapaxes(M, -1, -2)
    return jnp.stack([A[..., 2, 1], A[..., 0, 2], A[..., 1, 0]], axis=-1)


# ----------------------------------------------------------------------------- 6D


def matrix_to_sixd(R: ArrayLike) -> jax.Array:
    """First two columns of R: (..., 3, 3) -> (..., 6) ``[R00, R10, R20, R01, R11, R21]``."""
    R = _as_float(R)
    _check_trailing(R, (3, 3), "matrix_to_sixd")
    cols = jnp.swapaxes(R[..., :, :2], -1, -2)  # (..., 2, 3): rows are columns 0 and 1
    return cols.reshape(cols.shape[:-2] + (6,))


def sixd_to_matrix(d6: ArrayLike, *, method: str = "gram_schmidt") -> jax.Array:
    """6D (..., 6) -> rotation matrix (..., 3, 3), the 6D holding columns a1 = d6[:3], a2 = d6[3:].

    method:
      ``"gram_schmidt"`` (default): b1 = a1/|a1|, b2 = a2 minus its b1 component, normalized
          (the projection is done twice, so the columns are orthonormal to ~eps even for
          nearly parallel a1, a2), b3 = b1 x b2: orthonormal with det +1 for any input with
          non-parallel a1, a2 (a zero or exactly parallel input gives zero columns, not NaN).
      ``"official"``: the released BoDiffusion decode ``[a1, a2, a1 x a2]`` as columns,
          with no orthonormalization (only a rotation if the 6D already is one).
    """
    if method not in SIXD_METHODS:
        raise ValueError(f"sixd_to_matrix: method must be one of {SIXD_METHODS}, got {method!r}")
    d6 = _as_float(d6)
    _check_trailing(d6, (6,), "sixd_to_matrix")
    a1, a2 = d6[..., :3], d6[..., 3:]
    if method == "official":
        b1, b2 = a1, a2
    else:
        b1 = _safe_normalize(a1)
        b2 = a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1
        # Project once more ("twice is enough"): for nearly parallel a1, a2 the first pass
        # leaves ~eps/sin(angle) of b1 in b2; the second brings it down to ~eps.
        b2 = _safe_normalize(b2 - jnp.sum(b1 * b2, axis=-1, keepdims=True) * b1)
    b3 = _cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)  # columns -> (..., 3, 3)


# ----------------------------------------------------------------------------- axis-angle


def axis_angle_to_matrix(aa: ArrayLike) -> jax.Array:
    """Rotation vector (..., 3) -> rotation matrix (..., 3, 3) (Rodrigues).

    ``R = I + (sin t / t) K + ((1 - cos t) / t^2) K^2`` with K = skew(aa), t = |aa|; the two
    coefficients come from the half angle (``2 cos(t/2) s`` and ``2 s^2``, s = sin(t/2)/t), so
    there is no ``1 - cos`` cancellation, and a Taylor series near t = 0 keeps gradients finite.
    """
    aa = _as_float(aa)
    _check_trailing(aa, (3,), "axis_angle_to_matrix")
    theta_sq = jnp.sum(aa * aa, axis=-1)
    c, s = _half_angle_coeffs(theta_sq)
    a = (2.0 * c * s)[..., None, None]  # sin(t)/t
    b = (2.0 * s * s)[..., None, None]  # (1 - cos t)/t^2
    cos_t = 1.0 - b * theta_sq[..., None, None]  # 1 - 2 sin^2(t/2)
    # K^2 = aa aa^T - t^2 I, so R = cos(t) I + (sin t / t) K + ((1 - cos t) / t^2) aa aa^T.
    return cos_t * jnp.eye(3, dtype=aa.dtype) + a * _skew(aa) + b * _outer(aa, aa)


def matrix_to_axis_angle(R: ArrayLike) -> jax.Array:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3), angle |aa| in [0, pi].

    Goes through :func:`matrix_to_quaternion` (Shepperd branches, w >= 0) and
    :func:`quaternion_to_axis_angle` (``2 atan2(|v|, w)``), so it is accurate near angle 0
    (the skew part carries the axis) and near pi (the largest diagonal carries it). At exactly
    pi the sign of the axis is arbitrary (``aa`` and ``-aa`` are the same rotation).
    """
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def axis_angle_to_sixd(aa: ArrayLike) -> jax.Array:
    """Rotation vector (..., 3) -> 6D (..., 6) (first two columns of R)."""
    return matrix_to_sixd(axis_angle_to_matrix(aa))


def sixd_to_axis_angle(d6: ArrayLike, *, method: str = "gram_schmidt") -> jax.Array:
    """6D (..., 6) -> rotation vector (..., 3), decoding with :func:`sixd_to_matrix`."""
    return matrix_to_axis_angle(sixd_to_matrix(d6, method=method))


# ----------------------------------------------------------------------------- quaternions


def axis_angle_to_quaternion(aa: ArrayLike) -> jax.Array:
    """Rotation vector (..., 3) -> unit quaternion (..., 4) ``(cos(t/2), sin(t/2) axis)``.

    Not canonicalized: for angles above pi, w < 0.
    """
    aa = _as_float(aa)
    _check_trailing(aa, (3,), "axis_angle_to_quaternion")
    c, s = _half_angle_coeffs(jnp.sum(aa * aa, axis=-1))
    return jnp.concatenate([c[..., None], s[..., None] * aa], axis=-1)  # (..., 4)


def quaternion_to_axis_angle(q: ArrayLike) -> jax.Array:
    """Quaternion (..., 4) wxyz (any nonzero norm) -> rotation vector (..., 3), angle in [0, pi].

    q is first flipped to w >= 0, then angle = ``2 atan2(|v|, w)`` (scale invariant, no arccos)
    and ``aa = v * angle / |v|``; for small ``|v|/w`` the factor uses the series
    ``(2/w)(1 - r^2/3 + r^4/5)``, r = |v|/w, so gradients stay finite at angle 0. At w = 0
    (angle pi) the sign of the axis follows the sign of v. The zero quaternion gives aa = 0.
    """
    q = _as_float(q)
    _check_trailing(q, (4,), "quaternion_to_axis_angle")
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    n_sq = jnp.sum(v * v, axis=-1)
    small = n_sq < _taylor_threshold(q.dtype) * w * w  # r^2 below the switch point
    # Series branch: atan(r)/r = 1 - r^2/3 + r^4/5 - ...
    w_safe = jnp.where(small, w, 1.0)
    r_sq = jnp.where(small, n_sq / (w_safe * w_safe), 0.0)
    factor_taylor = (2.0 / w_safe) * (1.0 - r_sq / 3.0 + r_sq * r_sq / 5.0)
    # Exact branch (|v| bounded away from 0 unless q == 0, which maps to aa = 0).
    n = jnp.sqrt(jnp.where(small | (n_sq == 0), 1.0, n_sq))
    factor_exact = 2.0 * jnp.arctan2(n, w) / n
    factor = jnp.where(small, factor_taylor, factor_exact)
    return factor[..., None] * v


def matrix_to_quaternion(R: ArrayLike) -> jax.Array:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) wxyz with w >= 0.

    Shepperd's method. ``U = 4 q q^T`` is linear in R's entries; its diagonal holds the four
    candidates ``t_i = 4 q_i^2`` (``1 + tr`` for w, ``1 + 2 R_ii - tr`` for x, y, z). The
    largest is the pivot (selected with ``where``, no Python branching); the t_i sum to 4, so
    the pivot is >= 1 and nothing divides by a small number, for every sign of the trace.
    The pivot row ``4 q_i q`` is normalized, which also maps a slightly non-orthogonal R to a
    unit quaternion.
    """
    R = _as_float(R)
    _check_trailing(R, (3, 3), "matrix_to_quaternion")
    tr = jnp.trace(R, axis1=-2, axis2=-1)[..., None]  # (..., 1)
    skew = _vee_skew_part(R)  # (..., 3)
    eye = jnp.eye(3, dtype=R.dtype)
    # U = 4 q q^T written in R's entries: [[1 + tr, s^T], [s, R + R^T + (1 - tr) I]].
    top = jnp.concatenate([1.0 + tr, skew], axis=-1)  # (..., 4)
    bottom = jnp.concatenate(
        [skew[..., :, None], R + jnp.swapaxes(R, -1, -2) + (1.0 - tr[..., None]) * eye], axis=-1
    )  # (..., 3, 4)
    U = jnp.concatenate([top[..., None, :], bottom], axis=-2)  # (..., 4, 4)
    t = jnp.diagonal(U, axis1=-2, axis2=-1)  # (..., 4) = 4 (w^2, x^2, y^2, z^2)
    pivot = jnp.argmax(t, axis=-1)[..., None] == jnp.arange(4)  # (..., 4) one-hot
    u = jnp.sum(jnp.where(pivot[..., :, None], U, 0.0), axis=-2)  # the pivot row, 4 q_i q
    q = u / _safe_norm(u, keepdims=True)  # |u| >= t_pivot >= 1
    return jnp.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: ArrayLike) -> jax.Array:
    """Quaternion (..., 4) wxyz -> rotation matrix (..., 3, 3); q is normalized first
    (implicitly, via ``s = 2 / |q|^2``; the zero quaternion maps to the identity)."""
    q = _as_float(q)
    _check_trailing(q, (4,), "quaternion_to_matrix")
    w, v = q[..., 0, None, None], q[..., 1:]
    n_sq = jnp.sum(q * q, axis=-1)[..., None, None]
    s = 2.0 / jnp.where(n_sq > 0, n_sq, 1.0)
    # Unit q: R = I + 2 w K(v) + 2 K(v)^2 with K(v)^2 = v v^T - |v|^2 I; 2 -> 2 / |q|^2.
    v_sq = jnp.sum(v * v, axis=-1)[..., None, None]
    return (1.0 - s * v_sq) * jnp.eye(3, dtype=q.dtype) + s * (w * _skew(v) + _outer(v, v))


def quaternion_conjugate(q: ArrayLike) -> jax.Array:
    """(w, x, y, z) -> (w, -x, -y, -z), shape (..., 4); the inverse of a unit quaternion."""
    q = _as_float(q)
    _check_trailing(q, (4,), "quaternion_conjugate")
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quaternion_multiply(q1: ArrayLike, q2: ArrayLike) -> jax.Array:
    """Hamilton product q1 * q2, shapes (..., 4) broadcast against each other.

    Matches matrices: ``quaternion_to_matrix(q1 * q2) == R(q1) @ R(q2)``.
    """
    q1, q2 = _as_float(q1, q2), _as_float(q2, q1)
    _check_trailing(q1, (4,), "quaternion_multiply q1")
    _check_trailing(q2, (4,), "quaternion_multiply q2")
    w1, v1 = q1[..., :1], q1[..., 1:]
    w2, v2 = q2[..., :1], q2[..., 1:]
    w = w1 * w2 - jnp.sum(v1 * v2, axis=-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + _cross(v1, v2)
    return jnp.concatenate([w, v], axis=-1)  # (..., 4)


def quaternion_slerp(q0: ArrayLike, q1: ArrayLike, frac: ArrayLike) -> jax.Array:
    """Spherical linear interpolation along the shortest path.

    q0, q1: (..., 4) wxyz (normalized here); frac: (...) in [0, 1] (0 -> q0, 1 -> q1 or -q1),
    all broadcast together. Returns (..., 4) unit quaternions.

    If ``q0 . q1 < 0``, q1 is negated (same rotation, shorter arc). The arc angle
    ``Omega = 2 atan2(|q0 - q1|, |q0 + q1|)`` is accurate at small angles (no arccos), and
    for small Omega the weights ``sin(a Omega)/sin(Omega)`` use their series, so q0 == q1 is
    exact and has finite gradients.
    """
    q0, q1, frac = _as_float(q0, q1, frac), _as_float(q1, q0, frac), _as_float(frac, q0, q1)
    _check_trailing(q0, (4,), "quaternion_slerp q0")
    _check_trailing(q1, (4,), "quaternion_slerp q1")
    q0, q1 = _safe_normalize(q0), _safe_normalize(q1)
    q1 = jnp.where(jnp.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    omega = 2.0 * jnp.arctan2(_safe_norm(q0 - q1), _safe_norm(q0 + q1))  # (...) in [0, pi/2]
    # Both weights at once: a = (1 - frac, frac), shape (..., 2).
    a = jnp.stack(jnp.broadcast_arrays(1.0 - frac, frac), axis=-1)
    omega_sq = (omega * omega)[..., None]
    small = omega_sq < _taylor_threshold(omega.dtype)
    omega_safe = jnp.where(small, 1.0, omega[..., None])
    exact = jnp.sin(a * omega_safe) / jnp.sin(omega_safe)
    # sin(a W)/sin(W) = a [1 + (1 - a^2) W^2/6 + (7/360 - a^2/36 + a^4/120) W^4 + O(W^6)]
    a_sq = a * a
    taylor = a * (
        1.0
        + (1.0 - a_sq) * omega_sq / 6.0
        + (7.0 / 360.0 - a_sq / 36.0 + a_sq * a_sq / 120.0) * omega_sq * omega_sq
    )
    weights = jnp.where(small, taylor, exact)  # (..., 2)
    return weights[..., :1] * q0 + weights[..., 1:] * q1


# ----------------------------------------------------------------------------- relative


def relative_rotation(R_prev: ArrayLike, R_cur: ArrayLike) -> jax.Array:
    """``R_prev^T @ R_cur`` = inv(R_prev) R_cur, shapes (..., 3, 3) broadcast together.

    The rotation that takes frame t-1 to frame t (used by the sparse signal). Written as a
    broadcast multiply-and-sum rather than ``@``: accelerators may run float32 matmuls at
    reduced (TF32 / bf16) precision by default, which would cost ~3 digits here.
    """
    R_prev, R_cur = _as_float(R_prev, R_cur), _as_float(R_cur, R_prev)
    _check_trailing(R_prev, (3, 3), "relative_rotation R_prev")
    _check_trailing(R_cur, (3, 3), "relative_rotation R_cur")
    # out[i, j] = sum_k R_prev[k, i] R_cur[k, j]; (..., k, i, 1) * (..., k, 1, j) summed over k.
    return jnp.sum(R_prev[..., :, :, None] * R_cur[..., :, None, :], axis=-3)


def geodesic_angle(R1: ArrayLike, R2: ArrayLike) -> jax.Array:
    """Angle of ``R1^T R2`` in radians, in [0, pi]; shapes (..., 3, 3) -> (...).

    ``atan2(|skew part|, trace - 1)`` with ``|skew| = 2 sin t`` and ``trace - 1 = 2 cos t``:
    accurate at 0 and at pi (where arccos of the trace loses half the digits), and its gradient
    is finite everywhere (zero at exactly 0 and pi, where the angle has a kink).
    """
    M = relative_rotation(R1, R2)
    sin2 = _safe_norm(_vee_skew_part(M))  # 2 sin(t)
    cos2 = jnp.trace(M, axis1=-2, axis2=-1) - 1.0  # 2 cos(t)
    return jnp.arctan2(sin2, cos2)
