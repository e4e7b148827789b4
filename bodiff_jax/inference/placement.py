"""Placement of a prediction in the world: FK of predicted local rotations, the head joint
put on the tracked head (the official evaluation's alignment), and the root translation that
reproduces it. Used by evaluation, `bodiff sample`, the exporters and the experiments.
"""

from __future__ import annotations

import jax
import numpy as np

from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking

__all__ = ["place_prediction"]

_PLACE_CHUNK = 256  # frames per FK call: one compiled shape for every sequence length


@jax.jit
def _place_chunk(rot6d, head, offsets):
    """(C, 22, 6) local 6D, (C, 3) tracked head, (22, 3) offsets -> rotmats, positions, aa."""
    rotm = rotations.sixd_to_matrix(rot6d)  # (C, 22, 3, 3), Gram-Schmidt: always a rotation
    _, pos = kinematics.forward_kinematics(rotm, offsets)  # (C, 22, 3), pelvis at rest
    pos = tracking.head_align(pos, head)  # (C, 22, 3) head joint on the tracked head
    return rotm, pos, rotations.matrix_to_axis_angle(rotm)  # aa (C, 22, 3)


def place_prediction(rot6d, sparse, rest_offsets=None) -> dict[str, np.ndarray]:
    """FK of predicted local rotations and head alignment to the tracked head.

    Args:
      rot6d: (T, 22, 6) predicted local 6D (root first = global orientation).
      sparse: (T, 54) the sparse signal it was predicted from (head position: columns 36:39).
      rest_offsets: (22, 3) body model rest offsets (row 0 = rest pelvis); None = default
        skeleton.
    Returns:
      dict of float32 numpy arrays: positions (T, 22, 3) head-aligned world joints,
      pose_aa (T, 22, 3) local axis-angle, local_rotmats (T, 22, 3, 3), trans (T, 3) the root
      translation that puts FK(rotations, offsets, trans) there, rot6d (T, 22, 6).
    """
    rot6d = np.asarray(rot6d, np.float32)
    if rot6d.ndim != 3 or rot6d.shape[1:] != (22, 6):
        raise ValueError(f"rot6d must have shape (T, 22, 6), got {rot6d.shape}")
    sparse = tracking.check_sparse(sparse, where="place_prediction(sparse)",
                                   frames=rot6d.shape[0])
    offsets = np.asarray(skeleton.default_rest_offsets() if rest_offsets is None
                         else rest_offsets, np.float32)
    if offsets.shape != (22, 3):
        raise ValueError(f"rest_offsets must have shape (22, 3), got {offsets.shape}")
    head = sparse[:, tracking.SPARSE_HEAD_POS]  # (T, 3)
    num = rot6d.shape[0]
    parts: list[list[np.ndarray]] = [[], [], []]
    for start in range(0, num, _PLACE_CHUNK):
        idx = np.minimum(np.arange(start, start + _PLACE_CHUNK), num - 1)  # pad: last frame
        outs = _place_chunk(rot6d[idx], head[idx], offsets)
        keep = min(_PLACE_CHUNK, num - start)
        for p, o in zip(parts, outs):
            p.append(np.asarray(o)[:keep])
    rotm, pos, aa = (np.concatenate(p) for p in parts)
    return {"positions": pos, "pose_aa": aa, "local_rotmats": rotm,
            "trans": pos[:, 0] - offsets[0], "rot6d": rot6d}
