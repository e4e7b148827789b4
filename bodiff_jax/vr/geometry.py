"""Quaternion orders of the device conventions: trackers send (w, x, y, z) or (x, y, z, w).

Everything else of the host-side geometry (quaternions, 6D, axis-angle, forward kinematics in
NumPy) is `bodiff_jax.geometry.geometry_np`, which works in (w, x, y, z).
"""

from __future__ import annotations

import numpy as np

QUAT_ORDERS = ("wxyz", "xyzw")


def reorder_quat(q: np.ndarray, order: str) -> np.ndarray:
    """(..., 4) in `order` ("wxyz" | "xyzw") -> wxyz."""
    q = np.asarray(q, np.float64)
    if order == "wxyz":
        return q
    if order == "xyzw":
        return q[..., [3, 0, 1, 2]]
    raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {order!r}")


def quat_to_order(q: np.ndarray, order: str) -> np.ndarray:
    """(..., 4) wxyz -> `order`."""
    q = np.asarray(q, np.float64)
    if order == "wxyz":
        return q
    if order == "xyzw":
        return q[..., [1, 2, 3, 0]]
    raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {order!r}")
