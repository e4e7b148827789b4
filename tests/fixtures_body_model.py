"""Fabricates small body model files in the SMPL-H / SMPL / SMPL-X layout (docs/REFERENCE.md section 3).

The licensed model files are never shipped; tests build look-alikes instead:

    from fixtures_body_model import make_fake_smplh  # tests/ is on sys.path under pytest
    path = make_fake_smplh(tmp_path / "model.npz", num_verts=60, seed=0)

The fake model is a plausible body: its 22 body joints at rest (J_regressor @ v_template)
are the default skeleton of docs/REFERENCE.md section 2 with the pelvis at PELVIS_REST (as in the real
models, where the pelvis is not at the origin), to float64 rounding; the hand joints hang
off the wrists, every J_regressor row is a convex combination of vertices, skinning weights
are convex, and shapedirs / posedirs are small random directions (so betas move joints by
millimetres to centimetres).
"""

from __future__ import annotations

import os
import pathlib
import pickle
import sys
import types

import numpy as np

from bodiff_jax.geometry.skeleton import SMPL_PARENTS, default_rest_offsets, rest_joints_from_offsets

PELVIS_REST = (0.001, -0.22, 0.028)  # rest position of the fake models' pelvis, metres
_ROOT = 4294967295  # how SMPL files store the root's parent in a uint32 kintree_table


def _hand_parents(wrist: int, first: int) -> list[int]:
    """Five fingers of three joints each, numbered from `first`, hanging off `wrist`."""
    parents = []
    for finger in range(5):
        base = first + 3 * finger
        parents += [wrist, base, base + 1]
    return parents


def model_parents(num_joints: int) -> tuple[int, ...]:
    """Parent table of a 24 (SMPL), 52 (SMPL-H), 55 (SMPL-X) or 22-joint model."""
    body = list(SMPL_PARENTS)
    if num_joints == 22:
        return tuple(body)
    if num_joints == 24:  # SMPL: one hand joint per wrist
        return tuple(body + [20, 21])
    if num_joints == 52:  # SMPL-H: left hand 22-36, right hand 37-51
        return tuple(body + _hand_parents(20, 22) + _hand_parents(21, 37))
    if num_joints == 55:  # SMPL-X: jaw, left eye, right eye, then the hands 25-54
        return tuple(body + [15, 15, 15] + _hand_parents(20, 25) + _hand_parents(21, 40))
    raise ValueError(f"num_joints {num_joints}: expected 22, 24, 52 or 55")


def _model_rest_offsets(parents: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    offsets = np.zeros((len(parents), 3))
    offsets[:22] = default_rest_offsets()
    # a small pelvis rest position, as in the real models (the pelvis is not at the origin)
    offsets[0] = PELVIS_REST
    for j in range(22, len(parents)):
        p = parents[j]
        side = 1.0 if rest_x_sign(p, parents) > 0 else -1.0
        if p in (20, 21):  # finger base: along the arm, fanned out in z
            offsets[j] = [side * 0.09, -0.005, rng.uniform(-0.04, 0.04)]
        elif p == 15:  # jaw / eyes
            offsets[j] = [rng.uniform(-0.03, 0.03), 0.02, 0.08]
        else:  # the next finger segment
            offsets[j] = [side * 0.03, -0.002, 0.0]
    return offsets


def rest_x_sign(j: int, parents: tuple[int, ...]) -> float:
    """+1 for joints on the body's left arm chain (through joint 20), -1 for the right."""
    while j not in (-1, 20, 21):
        j = parents[j]
    return 1.0 if j == 20 else -1.0


def fake_model_arrays(
    *, num_verts: int = 60, num_betas: int = 16, num_joints: int = 52, num_faces: int = 40,
    seed: int = 0,
) -> dict[str, np.ndarray]:  # fmt: skip
    """The docs/REFERENCE.md section 3 arrays of a small fake model (float64; kintree_table uint32)."""
    if num_verts < num_joints:
        raise ValueError(f"num_verts {num_verts} must be >= num_joints {num_joints}")
    rng = np.random.default_rng(seed)
    parents = model_parents(num_joints)
    target = rest_joints_from_offsets(_model_rest_offsets(parents, rng), parents)  # (Jm, 3)

    # vertices around the joints (vertex j sits on joint j, the rest near a random joint)
    owner = np.concatenate(
        [np.arange(num_joints), rng.integers(0, num_joints, num_verts - num_joints)]
    )
    v0 = target[owner] + rng.normal(scale=0.02, size=(num_verts, 3))
    v0[:num_joints] = target
    # J_regressor: row j is 0.6 on vertex j plus 0.4 spread over its three nearest other
    # vertices: a convex combination, diagonally dominant (well conditioned).
    j_regressor = np.zeros((num_joints, num_verts))
    for j in range(num_joints):
        dist = np.linalg.norm(v0 - target[j], axis=-1)
        dist[j] = np.inf
        others = np.argsort(dist)[:3]
        j_regressor[j, j] = 0.6
        j_regressor[j, others] = rng.dirichlet(np.ones(3)) * 0.4
    # the smallest change of the vertices that makes J_regressor @ v_template = target exactly
    v_template = v0 + np.linalg.pinv(j_regressor) @ (target - j_regressor @ v0)

    shapedirs = rng.normal(scale=0.005, size=(num_verts, 3, num_betas))
    posedirs = rng.normal(scale=0.002, size=(num_verts, 3, 9 * (num_joints - 1)))
    weights = np.zeros((num_verts, num_joints))
    for v in range(num_verts):
        second = parents[owner[v]] if parents[owner[v]] >= 0 else owner[v]
        weights[v, owner[v]] += 0.7
        weights[v, second] += 0.3
    faces = rng.integers(0, num_verts, size=(num_faces, 3)).astype(np.uint32)
    kintree = np.stack([np.array(parents, dtype=np.int64), np.arange(num_joints)])
    kintree[0, 0] = _ROOT
    return {
        "v_template": v_template,
        "f": faces,
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "J_regressor": j_regressor,
        "weights": weights,
        "kintree_table": kintree.astype(np.uint32),
    }


def write_npz(path, arrays: dict) -> pathlib.Path:
    """Writes arrays as an uncompressed .npz at path (atomic); returns the path."""
    path = os.fspath(path)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return pathlib.Path(path)


class _FakeCh:
    """Pickles like chumpy.ch.Ch: the class path is chumpy.ch.Ch and the state holds 'x'."""

    def __init__(self, x):
        self.x = np.asarray(x)
        self._dirty_vars = set()  # chumpy objects carry bookkeeping besides 'x'

    def __getstate__(self):
        return {"x": self.x, "_dirty_vars": self._dirty_vars}


def write_pkl(path, arrays: dict, *, chumpy_keys=("v_template", "shapedirs", "posedirs",
              "weights"), sparse_regressor: bool = True) -> pathlib.Path:  # fmt: skip
    """Writes arrays as an SMPL-style .pkl (protocol 2): chumpy objects for `chumpy_keys` and
    a scipy CSC matrix for J_regressor (when scipy is installed and sparse_regressor)."""
    path = os.fspath(path)
    data = dict(arrays)
    chumpy = types.ModuleType("chumpy")
    chumpy_ch = types.ModuleType("chumpy.ch")
    chumpy.ch = chumpy_ch
    saved_name = (_FakeCh.__module__, _FakeCh.__qualname__)
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    chumpy_ch.Ch = _FakeCh
    old = {name: sys.modules.get(name) for name in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, chumpy_ch
    try:
        for key in chumpy_keys:
            data[key] = _FakeCh(data[key])
        if sparse_regressor:
            import scipy.sparse

            data["J_regressor"] = scipy.sparse.csc_matrix(data["J_regressor"])
        data["bs_style"], data["bs_type"] = "lbs", "lrotmin"
        tmp = path + ".tmp"
        with open(tmp, "wb") as fh:
            pickle.dump(data, fh, protocol=2)
        os.replace(tmp, path)
    finally:
        _FakeCh.__module__, _FakeCh.__qualname__ = saved_name
        for name, module in old.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
    return pathlib.Path(path)


def make_fake_smplh(
    path, *, num_verts: int = 60, num_betas: int = 16, num_joints: int = 52, seed: int = 0
) -> pathlib.Path:
    """Writes a fake SMPL-H-layout model to path (.npz, or .pkl by suffix); returns the path.

    num_joints 52 gives SMPL-H, 24 SMPL, 55 SMPL-X layouts. Deterministic per seed.
    """
    arrays = fake_model_arrays(
        num_verts=num_verts, num_betas=num_betas, num_joints=num_joints, seed=seed
    )
    if os.fspath(path).endswith(".pkl"):
        return write_pkl(path, arrays)
    return write_npz(path, arrays)
