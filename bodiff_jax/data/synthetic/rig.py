"""NumPy rigging helpers for the synthetic motion generator (private to the generator, `motion_set`).

Orthonormal frames and closed-form two-bone inverse kinematics over any number of leading
axes, in float64 NumPy (generation runs on the host; JAX is not needed here); rotations and
forward kinematics are `bodiff_jax.geometry.geometry_np`.
Conventions: matrices act on column vectors, axis-angle = unit axis times angle (radians),
SMPL frame (Y up, +Z forward, +X the body's left).
"""

from __future__ import annotations

import numpy as np

from bodiff_jax.geometry.geometry_np import axis_angle_to_matrix

_EPS = 1e-9


def normalize(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> unit vectors (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, _EPS)


def frame_from(primary: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """Orthonormal frame with columns [p, h', p x h'] where h' is `hint` made orthogonal to p.

    primary, hint: (..., 3). Returns (..., 3, 3), a proper rotation. Where the hint is
    (nearly) parallel to the primary axis a perpendicular fallback is used.
    """
    p = normalize(primary)
    h = hint - np.sum(hint * p, axis=-1, keepdims=True) * p
    bad = np.linalg.norm(h, axis=-1, keepdims=True) < 1e-6
    if np.any(bad):
        alt = np.where(np.abs(p[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        alt = alt - np.sum(alt * p, axis=-1, keepdims=True) * p
        h = np.where(bad, alt, h)
    h = normalize(h)
    return np.stack([p, h, np.cross(p, h)], axis=-1)


class Hinge:
    """A two-bone chain root -> hinge -> end with a 1-DOF hinge about a fixed local axis.

    a: (3,) offset root -> hinge in the root's local frame; b: (3,) offset hinge -> end in the
    hinge's frame; axis: (3,) unit hinge axis (positive angle = anatomical flexion);
    pole_local: (3,) the side of the root->end line the hinge joint lies on when flexed, in the
    root's local frame. The reachable root->end distance as a function of the flexion angle is
    |a + R(axis, theta) b| = sqrt(c0 + 2 m cos(theta - delta)).
    """

    def __init__(self, a, b, axis, pole_local, theta_min: float, theta_max: float):
        self.a = np.asarray(a, np.float64)
        self.b = np.asarray(b, np.float64)
        self.k = normalize(np.asarray(axis, np.float64))
        self.pole_local = np.asarray(pole_local, np.float64)
        ak, kb = self.a @ self.k, self.k @ self.b
        k0 = ak * kb
        big_a = self.a @ self.b - k0
        big_b = self.a @ np.cross(self.k, self.b)
        self._m = float(np.hypot(big_a, big_b))
        self._delta = float(np.arctan2(big_b, big_a))
        self._c0 = float(self.a @ self.a + self.b @ self.b + 2.0 * k0)
        self.theta_min, self.theta_max = float(theta_min), float(theta_max)

    def distance(self, theta) -> np.ndarray:
        """(...,) flexion -> (...,) root-to-end distance."""
        return np.sqrt(
            np.maximum(self._c0 + 2.0 * self._m * np.cos(np.asarray(theta) - self._delta), 0.0)
        )

    @property
    def max_reach(self) -> float:
        return float(self.distance(self.theta_min))

    def angle_for(self, dist) -> np.ndarray:
        """(...,) desired distance -> (...,) flexion in [theta_min, theta_max] (clamped)."""
        cos = (np.asarray(dist) ** 2 - self._c0) / (2.0 * self._m)
        theta = self._delta + np.arccos(np.clip(cos, -1.0, 1.0))
        return np.clip(theta, self.theta_min, self.theta_max)

    def soft_distance(self, dist, lo=0.97, hi=0.995):
        """(...,) distances -> the same below lo * max_reach, saturating smoothly toward
        hi * max_reach above it (near full extension the hinge angle is very sensitive to the
        distance, so a hard limit makes the joint snap straight)."""
        d0, d1 = lo * self.max_reach, hi * self.max_reach
        return np.where(dist > d0, d0 + (d1 - d0) * np.tanh((dist - d0) / (d1 - d0)), dist)

    def solve(self, root_pos, target, parent_global, pole_world, soft_weight=0.0):
        """Two-bone IK.

        root_pos, target, pole_world: (T, 3) world; parent_global: (T, 3, 3) global rotation
        of the root joint's parent; soft_weight: scalar or (T,) in [0, 1], how much of
        `soft_distance` to apply. Returns (root_local (T,3,3), hinge_local (T,3,3),
        root_global (T,3,3), theta (T,)). The end lands on the target when it is reachable
        (and soft_weight is 0 or the target is within 97% of the reach), else on the
        root->target ray at a reachable distance.
        """
        v = target - root_pos
        dist = np.linalg.norm(v, axis=-1)
        dist = dist + soft_weight * (self.soft_distance(dist) - dist)
        theta = self.angle_for(dist)
        hinge_local = axis_angle_to_matrix(self.k * theta[:, None])
        v_local = self.a + hinge_local @ self.b  # (T, 3)
        e = frame_from(v_local, np.broadcast_to(self.pole_local, v_local.shape))
        f = frame_from(v, pole_world)
        root_global = f @ np.swapaxes(e, -1, -2)
        root_local = np.swapaxes(parent_global, -1, -2) @ root_global
        return root_local, hinge_local, root_global, theta
