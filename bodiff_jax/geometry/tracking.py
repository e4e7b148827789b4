"""The 54-D sparse tracking signal (head + two wrists) and the evaluation-time head alignment.

Sparse frame t (for t = 1..T-1 of a sequence; frame 0 has no predecessor and is dropped), in
the official order (docs/REFERENCE.md section 4), joints always in the order head 15, left wrist 20, right
wrist 21:

    [ 0:18]  global rotation 6D of the three joints (6 each; 6D = first two columns of R)
    [18:36]  rotation "velocity" 6D: inv(R_{t-1}) @ R_t
    [36:45]  world positions p_t (3 each)
    [45:54]  position differences p_t - p_{t-1} (per frame, not times fps)

Nothing is normalized.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.errors import UserError
from bodiff_jax.geometry.rotations import matrix_to_sixd, relative_rotation, sixd_to_matrix
from bodiff_jax.geometry.skeleton import HEAD, NUM_JOINTS, TRACKED_JOINTS

SPARSE_DIM = 54
SPARSE_ROT = slice(0, 18)
SPARSE_ROT_VEL = slice(18, 36)
SPARSE_POS = slice(36, 45)
SPARSE_POS_VEL = slice(45, 54)
SPARSE_HEAD_POS = slice(36, 39)


def sparse_from_tracked(
    tracked_rotmats: jax.typing.ArrayLike, tracked_positions: jax.typing.ArrayLike
) -> jax.Array:
    """The sparse signal from the three tracked joints alone (e.g. a tracker's own poses).

    Args:
      tracked_rotmats: (..., T, 3, 3, 3) global rotations of head, left wrist, right wrist.
      tracked_positions: (..., T, 3, 3) their world positions.
    Returns:
      (..., T-1, 54) sparse frames for frames 1..T-1.
    """
    rot = jnp.asarray(tracked_rotmats)
    pos = jnp.asarray(tracked_positions)
    if rot.ndim < 4 or rot.shape[-3:] != (3, 3, 3):
        raise ValueError(f"tracked_rotmats has shape {rot.shape}, expected (..., T, 3, 3, 3)")
    if pos.ndim < 3 or pos.shape[-2:] != (3, 3):
        raise ValueError(f"tracked_positions has shape {pos.shape}, expected (..., T, 3, 3)")
    if rot.shape[:-3] != pos.shape[:-2]:
        raise ValueError(
            f"rotations {rot.shape} and positions {pos.shape} disagree on the (..., T) axes"
        )
    if rot.shape[-4] < 2:
        raise ValueError(f"need at least 2 frames for a sparse signal, got T = {rot.shape[-4]}")
    return _sparse(rot, pos)


@jax.jit
def _sparse(rot, pos):
    batch = rot.shape[:-4] + (rot.shape[-4] - 1,)  # (..., T-1)
    rot_prev, rot_cur = rot[..., :-1, :, :, :], rot[..., 1:, :, :, :]  # (..., T-1, 3, 3, 3)
    pos_prev, pos_cur = pos[..., :-1, :, :], pos[..., 1:, :, :]  # (..., T-1, 3, 3)
    parts = [
        matrix_to_sixd(rot_cur).reshape(batch + (18,)),
        matrix_to_sixd(relative_rotation(rot_prev, rot_cur)).reshape(batch + (18,)),
        pos_cur.reshape(batch + (9,)),
        (pos_cur - pos_prev).reshape(batch + (9,)),
    ]
    return jnp.concatenate(parts, axis=-1)  # (..., T-1, 54)


def sparse_signal(
    global_rotmats: jax.typing.ArrayLike, positions: jax.typing.ArrayLike
) -> jax.Array:
    """The 54-D sparse input of docs/REFERENCE.md section 4 from a full-body motion.

    Args:
      global_rotmats: (..., T, 22, 3, 3) global joint rotations (FK output).
      positions: (..., T, 22, 3) world joint positions.
    Returns:
      (..., T-1, 54) for frames 1..T-1 (frame t uses frames t-1 and t).
    """
    rot = jnp.asarray(global_rotmats)
    pos = jnp.asarray(positions)
    if rot.ndim < 4 or rot.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"global_rotmats has shape {rot.shape}, expected (..., T, 22, 3, 3)")
    if pos.ndim < 3 or pos.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"positions has shape {pos.shape}, expected (..., T, 22, 3)")
    idx = jnp.asarray(TRACKED_JOINTS)
    return sparse_from_tracked(jnp.take(rot, idx, axis=-3), jnp.take(pos, idx, axis=-2))


def sparse_head_positions(sparse: jax.typing.ArrayLike) -> jax.Array:
    """(..., 54) sparse frames -> (..., 3) tracked head positions (columns 36:39)."""
    sparse = _check_sparse(sparse)
    return sparse[..., SPARSE_HEAD_POS]


def sparse_tracked(
    sparse: jax.typing.ArrayLike, *, method: str = "gram_schmidt"
) -> dict[str, jax.Array]:
    """Unpacks sparse frames (..., 54) into the tracked joints' quantities.

    Returns a dict of
      rot (..., 3, 3, 3): global rotations (decoded from 6D by `method`, see sixd_to_matrix),
      rot_vel (..., 3, 3, 3): inv(R_{t-1}) @ R_t,
      pos (..., 3, 3): world positions, pos_vel (..., 3, 3): p_t - p_{t-1};
    the axis of 3 before the last is head, left wrist, right wrist.
    """
    sparse = _check_sparse(sparse)
    batch = sparse.shape[:-1]
    return {
        "rot": sixd_to_matrix(sparse[..., SPARSE_ROT].reshape(batch + (3, 6)), method=method),
        "rot_vel": sixd_to_matrix(
            sparse[..., SPARSE_ROT_VEL].reshape(batch + (3, 6)), method=method
        ),
        "pos": sparse[..., SPARSE_POS].reshape(batch + (3, 3)),
        "pos_vel": sparse[..., SPARSE_POS_VEL].reshape(batch + (3, 3)),
    }


def head_align(
    pred_positions: jax.typing.ArrayLike, head_positions: jax.typing.ArrayLike
) -> jax.Array:
    """Translates each predicted frame so its head joint (15) sits on the tracked head.

    Args:
      pred_positions: (..., T, 22, 3) predicted joint positions (any root placement).
      head_positions: (..., T, 3) tracked head positions (e.g. `sparse_head_positions`).
    Returns:
      (..., T, 22, 3) positions, rigidly translated per frame.
    """
    pred = jnp.asarray(pred_positions)
    head = jnp.asarray(head_positions, dtype=pred.dtype)
    if pred.ndim < 2 or pred.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"pred_positions has shape {pred.shape}, expected (..., T, 22, 3)")
    if head.shape[-1:] != (3,):
        raise ValueError(f"head_positions has shape {head.shape}, expected (..., T, 3)")
    shift = head - pred[..., HEAD, :]  # (..., T, 3)
    return pred + shift[..., None, :]


def _check_sparse(sparse) -> jax.Array:
    sparse = jnp.asarray(sparse)
    if sparse.ndim < 1 or sparse.shape[-1] != SPARSE_DIM:
        raise ValueError(f"sparse has shape {sparse.shape}, expected (..., {SPARSE_DIM})")
    return sparse


def check_sparse(arr, *, where: str, frames: int | None = None,
                 dim: int = SPARSE_DIM) -> np.ndarray:
    """The one check of a sparse signal at a host boundary: `arr` must be (T >= 1, dim)
    (T = `frames` when given), numeric and finite. Returns it as float32 NumPy; raises
    UserError naming `where` (a file, a key, an argument), the shape got and the shape wanted,
    or the first non-finite frame and feature. Under jit (a traced `arr`) only the shape is
    checked and `arr` is returned as it is."""
    shape = tuple(np.shape(arr))
    rows = frames if frames is not None else "T >= 1"
    if (len(shape) != 2 or shape[1] != dim or shape[0] < 1
            or (frames is not None and shape[0] != frames)):
        raise UserError(f"{where}: expected a sparse signal of shape ({rows}, {dim}), "
                        f"got {shape}")
    if isinstance(arr, jax.core.Tracer):
        return arr
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fiu":
        raise UserError(f"{where}: expected a numeric sparse signal, got dtype {arr.dtype}")
    finite = np.isfinite(arr)
    if not finite.all():
        frame, feature = np.argwhere(~finite)[0]
        raise UserError(f"{where}: non-finite value at frame {frame}, feature {feature} "
                        f"of the sparse signal {shape}")
    return arr.astype(np.float32, copy=False)
