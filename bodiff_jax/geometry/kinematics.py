"""Forward kinematics on a joint tree: local rotations -> global rotations and positions.

    R_glob[j] = R_glob[parent(j)] @ R_loc[j]
    p[j]      = p[parent(j)] + R_glob[parent(j)] @ offset[j]
    p[root]   = root_translation + offset[root]

Joints are processed level by level (all joints at one tree depth in one batched matmul), so
the 22-joint SMPL tree costs 8 matmuls rather than 22, with no Python loop over frames. Any
leading axes `...` are batch axes. Pure, differentiable, jit-compiled (the tree is static).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.geometry.skeleton import SMPL_PARENTS, joint_depths, validate_parents


@functools.lru_cache(maxsize=32)
def _levels(parents: tuple[int, ...]):
    """Static plan: per depth, (joint indices, parent positions within the previous level).

    Returns (levels, order) where levels is a tuple of (joints, parents_in_prev_level) index
    tuples and order is the concatenated joint order (the permutation FK produces).
    """
    depths = joint_depths(parents)
    levels = []
    prev: tuple[int, ...] = ()
    for d in range(max(depths) + 1):
        joints = tuple(j for j in range(len(parents)) if depths[j] == d)
        local_parents = tuple(prev.index(parents[j]) for j in joints) if d else ()
        levels.append((joints, local_parents))
        prev = joints
    order = tuple(j for joints, _ in levels for j in joints)
    return tuple(levels), order


def _take(x: jax.Array, idx: tuple[int, ...], axis: int) -> jax.Array:
    """x[..., idx, ...] along `axis` (negative), as a slice when idx is a contiguous range."""
    axis = x.ndim + axis
    if idx == tuple(range(idx[0], idx[0] + len(idx))):
        return jax.lax.slice_in_dim(x, idx[0], idx[0] + len(idx), axis=axis)
    return jnp.take(x, np.asarray(idx), axis=axis)


@functools.partial(jax.jit, static_argnames=("parents",))
def _fk(local_rotmats, rest_offsets, root_translation, parents):
    levels, order = _levels(parents)
    offsets = jnp.broadcast_to(rest_offsets, local_rotmats.shape[:-2] + (3,))  # (..., J, 3)
    rot_levels, pos_levels = [], []
    for d, (joints, local_parents) in enumerate(levels):
        r_loc = _take(local_rotmats, joints, -3)  # (..., n, 3, 3)
        off = _take(offsets, joints, -2)  # (..., n, 3)
        if d == 0:
            r_glob = r_loc
            pos = off if root_translation is None else off + root_translation[..., None, :]
        else:
            r_par = _take(rot_levels[-1], local_parents, -3)  # (..., n, 3, 3)
            p_par = _take(pos_levels[-1], local_parents, -2)  # (..., n, 3)
            r_glob = r_par @ r_loc
            pos = p_par + (r_par @ off[..., None])[..., 0]
        rot_levels.append(r_glob)
        pos_levels.append(pos)
    rot = jnp.concatenate(rot_levels, axis=-3)
    pos = jnp.concatenate(pos_levels, axis=-2)
    if order != tuple(range(len(parents))):
        inverse = tuple(int(i) for i in np.argsort(order))
        rot, pos = _take(rot, inverse, -3), _take(pos, inverse, -2)
    return rot, pos


def forward_kinematics(
    local_rotmats: jax.typing.ArrayLike,
    rest_offsets: jax.typing.ArrayLike,
    parents: Sequence[int] = SMPL_PARENTS,
    root_translation: jax.typing.ArrayLike | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Global rotations and positions of every joint.

    Args:
      local_rotmats: (..., J, 3, 3) rotation of each joint relative to its parent (a root's is
        its global orientation).
      rest_offsets: (J, 3) or (..., J, 3) offset of each joint from its parent at rest, in the
        parent's frame; a root's row is its rest position (zero for the default skeleton, the
        pelvis rest position for a body model).
      parents: J parent indices, -1 for a root (default: the 22-joint SMPL tree).
      root_translation: (..., 3) added to the root position, or None for zero.
    Returns:
      global_rotmats (..., J, 3, 3) and positions (..., J, 3), in the dtype of local_rotmats
      (offsets and translation are cast to it).
    """
    parents = validate_parents(parents)
    num = len(parents)
    local_rotmats = jnp.asarray(local_rotmats)
    if local_rotmats.ndim < 3 or local_rotmats.shape[-3:] != (num, 3, 3):
        raise ValueError(
            f"local_rotmats has shape {local_rotmats.shape}, expected (..., {num}, 3, 3)"
        )
    if not jnp.issubdtype(local_rotmats.dtype, jnp.floating):
        local_rotmats = local_rotmats.astype(jnp.result_type(float))
    dtype = local_rotmats.dtype
    rest_offsets = jnp.asarray(rest_offsets, dtype=dtype)
    if rest_offsets.ndim < 2 or rest_offsets.shape[-2:] != (num, 3):
        raise ValueError(
            f"rest_offsets has shape {rest_offsets.shape}, expected ({num}, 3) or (..., {num}, 3)"
        )
    if root_translation is not None:
        root_translation = jnp.asarray(root_translation, dtype=dtype)
        if root_translation.shape[-1:] != (3,):
            raise ValueError(
                f"root_translation has shape {root_translation.shape}, expected (..., 3)"
            )
    batch = jnp.broadcast_shapes(
        local_rotmats.shape[:-3],
        rest_offsets.shape[:-2],
        () if root_translation is None else root_translation.shape[:-1],
    )
    local_rotmats = jnp.broadcast_to(local_rotmats, batch + (num, 3, 3))
    global_rotmats, positions = _fk(local_rotmats, rest_offsets, root_translation, parents)
    chex.assert_shape(global_rotmats, batch + (num, 3, 3))
    chex.assert_shape(positions, batch + (num, 3))
    return global_rotmats, positions


@functools.partial(jax.jit, static_argnames=("parents",))
def _g2l(global_rotmats, parents):
    parent_idx = np.array([max(p, 0) for p in parents])
    is_root = np.array([p < 0 for p in parents])
    r_par = jnp.take(global_rotmats, parent_idx, axis=-3)  # (..., J, 3, 3)
    local = jnp.swapaxes(r_par, -1, -2) @ global_rotmats
    return jnp.where(is_root[:, None, None], global_rotmats, local)


def global_to_local(
    global_rotmats: jax.typing.ArrayLike, parents: Sequence[int] = SMPL_PARENTS
) -> jax.Array:
    """Inverse of the rotation part of FK: R_loc[j] = R_glob[parent(j)]^T @ R_glob[j].

    Args:
      global_rotmats: (..., J, 3, 3) global rotations (assumed orthonormal).
      parents: J parent indices, -1 for a root (a root keeps its global rotation).
    Returns:
      (..., J, 3, 3) local rotations.
    """
    parents = validate_parents(parents)
    global_rotmats = jnp.asarray(global_rotmats)
    if global_rotmats.ndim < 3 or global_rotmats.shape[-3:] != (len(parents), 3, 3):
        raise ValueError(
            f"global_rotmats has shape {global_rotmats.shape}, expected (..., {len(parents)}, 3, 3)"
        )
    return _g2l(global_rotmats, parents)
