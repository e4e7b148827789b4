"""The 54-D sparse signal (docs/REFERENCE.md section 4) built one frame at a time from tracked joint poses.

`tracking.sparse_signal` builds it for a whole sequence; `TrackerSignal` is its online form
for the streaming path (NumPy float64, a frame in, a frame out).
"""

from __future__ import annotations

import numpy as np

from bodiff_jax.geometry.geometry_np import matrix_to_sixd


class TrackerSignal:
    """Builds the 54-D sparse frames (docs/REFERENCE.md section 4) one frame at a time.

    push(rot (3, 3, 3), pos (3, 3)) of the tracked joints (head, left wrist, right wrist) in
    the training frame -> (54,) float64: [6D of R_t | 6D of R_{t-1}^T R_t | p_t | p_t - p_{t-1}].
    The first frame after construction or reset() has no predecessor: with first_frame="skip"
    (the training preprocessing drops frame 0) push returns None; with "zero_velocity" it
    returns the frame with identity rotation velocity and zero position differences.
    """

    def __init__(self, *, first_frame: str = "skip"):
        if first_frame not in ("skip", "zero_velocity"):
            raise ValueError(f"first_frame must be 'skip' or 'zero_velocity', got {first_frame!r}")
        self.first_frame = first_frame
        self.reset()

    def reset(self) -> None:
        """Forgets the previous frame (the next push starts a new signal)."""
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def push(self, rot, pos) -> np.ndarray | None:
        """rot (3, 3, 3) world rotations and pos (3, 3) positions of head, left and right
        wrist -> the (54,) sparse frame, or None for the first frame (no velocity yet)."""
        rot = np.asarray(rot, np.float64)
        pos = np.asarray(pos, np.float64)
        if rot.shape != (3, 3, 3) or pos.shape != (3, 3):
            raise ValueError(f"rot (3, 3, 3) and pos (3, 3) expected, got {rot.shape}, {pos.shape}")
        prev = self._prev
        self._prev = (rot, pos)
        if prev is None:
            if self.first_frame == "skip":
                return None
            prev = (rot, pos)
        rot_prev, pos_prev = prev
        vel = np.swapaxes(rot_prev, -1, -2) @ rot
        return np.concatenate([matrix_to_sixd(rot).reshape(18), matrix_to_sixd(vel).reshape(18),
                               pos.reshape(9), (pos - pos_prev).reshape(9)])
