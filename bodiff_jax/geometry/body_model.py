"""SMPL-family body models: betas -> rest joints, poses -> 22 body joints, optional skinning.

Reads the SMPL-H / SMPL / SMPL-X model layout (docs/REFERENCE.md section 3) from `.npz`, or from the original
`.pkl` release without chumpy: a restricted unpickler maps chumpy objects and scipy sparse
matrices to small stubs that give back plain numpy arrays (and refuses anything else, so a
model file cannot run code). With no file, `load_body_model()` returns the default model: the
default skeleton of docs/REFERENCE.md section 2 (zero betas, male average), with no mesh.

    rest joints   J(betas) = J_regressor @ (v_template + shapedirs . betas)      (Jm, 3)
    body joints   FK of the first 22 joints: p_0 = trans + J_0,
                  p_j = p_parent + R_glob[parent] @ (J_j - J_parent)
    vertices      linear blend skinning of v_shaped + posedirs . (R_1.. - I), all Jm joints

The 22 body joints do not depend on the hand (or jaw, eye) rotations, nor on pose correctives,
exactly as in the SMPL body model. All computation is jnp (differentiable, jit-compiled, any
leading batch axes) in the dtype of the pose.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pickle
import zipfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.geometry.kinematics import forward_kinematics
from bodiff_jax.geometry.rotations import axis_angle_to_matrix
from bodiff_jax.geometry.skeleton import (
    NUM_JOINTS,
    SMPL_PARENTS,
    default_rest_offsets,
    rest_joints_from_offsets,
    validate_parents,
)

REQUIRED_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights",
                 "kintree_table")  # fmt: skip
_KINDS = {24: "smpl", 52: "smplh", 55: "smplx"}


class BodyModelError(ValueError):
    """A body model file is missing, unreadable, or has a missing or mis-shaped key."""


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class BodyModel:
    """A body model as read-only numpy arrays (float64). Jm = all model joints, V = vertices.

    Fields:
      path: the file it came from (None for the default model).
      kind: "default", "smpl" (24 joints), "smplh" (52), "smplx" (55) or "generic".
      parents: Jm parent indices (the first 22 are SMPL_PARENTS).
      joint_template: (Jm, 3) rest joints for zero betas, J_regressor @ v_template.
      joint_shapedirs: (Jm, 3, S) J_regressor . shapedirs (S = 0 for the default model).
      v_template (V, 3), faces (F, 3), shapedirs (V, 3, S), posedirs (V, 3, 9 (Jm - 1)),
      J_regressor (Jm, V), weights (V, Jm): the mesh, or all None for the default model.
    """

    path: str | None
    kind: str
    parents: tuple[int, ...]
    joint_template: np.ndarray
    joint_shapedirs: np.ndarray
    v_template: np.ndarray | None = None
    faces: np.ndarray | None = None
    shapedirs: np.ndarray | None = None
    posedirs: np.ndarray | None = None
    J_regressor: np.ndarray | None = None
    weights: np.ndarray | None = None

    def __repr__(self) -> str:
        return (
            f"BodyModel(kind={self.kind!r}, path={self.path!r}, joints={self.num_joints}, "
            f"betas={self.num_betas}, verts={self.num_verts})"
        )

    @property
    def num_joints(self) -> int:
        """Jm, all joints of the model (22 for the default model, 52 for SMPL-H)."""
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        """Number of shape directions S (for SMPL-X these include the expression ones)."""
        return int(self.joint_shapedirs.shape[-1])

    @property
    def has_mesh(self) -> bool:
        return self.v_template is not None

    @property
    def num_verts(self) -> int:
        return 0 if self.v_template is None else int(self.v_template.shape[0])

    def _betas(self, betas, dtype) -> jax.Array | None:
        """(..., S') betas as jnp, S' <= S; None where they cannot change anything."""
        if betas is None or self.num_betas == 0:
            # the default model has no shape space: it is the zero-betas body
            return None
        betas = jnp.asarray(betas, dtype=dtype)
        if betas.ndim == 0 or betas.shape[-1] > self.num_betas:
            raise ValueError(
                f"betas has shape {betas.shape}, expected (..., S) with S <= {self.num_betas} "
                f"(the shape directions of {self.path}); slice betas[..., :{self.num_betas}] "
                "to drop the components this model does not have"
            )
        return betas

    def rest_joints(self, betas: jax.typing.ArrayLike | None = None) -> jax.Array:
        """(..., Jm, 3) rest positions of all model joints for betas (..., S') (None: zero)."""
        dtype = _float_dtype(betas)
        betas = self._betas(betas, dtype)
        return _rest_joints(
            jnp.asarray(self.joint_template, dtype), jnp.asarray(self.joint_shapedirs, dtype), betas
        )

    def rest_offsets(self, betas: jax.typing.ArrayLike | None = None) -> jax.Array:
        """(..., 22, 3) offsets of the 22 body joints from their parents at rest.

        Row 0 is the pelvis rest position itself (zero for the default model), so that
        `forward_kinematics(R, offsets, root_translation=trans)` puts the pelvis at
        trans + J_0, as the SMPL body model does.
        """
        joints = self.rest_joints(betas)[..., :NUM_JOINTS, :]
        return _offsets(joints, SMPL_PARENTS)

    def forward(
        self,
        pose_aa: jax.typing.ArrayLike,
        trans: jax.typing.ArrayLike | None = None,
        betas: jax.typing.ArrayLike | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Global rotations (..., 22, 3, 3) and world positions (..., 22, 3) of the body joints.

        Args:
          pose_aa: axis-angle (..., Jp, 3) with Jp >= 22, or flat (..., 3 Jp) (66, 72, 156,
            165, ...): root orientation first. Only the first 22 joints are used.
          trans: (..., 3) root translation, or None for zero.
          betas: (..., S') shape coefficients, S' <= num_betas, or None for zero.
        """
        pose = as_joint_pose(pose_aa)[..., :NUM_JOINTS, :]
        dtype = pose.dtype
        if trans is not None:
            trans = jnp.asarray(trans, dtype)
            if trans.shape[-1:] != (3,):
                raise ValueError(f"trans has shape {trans.shape}, expected (..., 3)")
        template = jnp.asarray(self.joint_template[:NUM_JOINTS], dtype)
        shapedirs = jnp.asarray(self.joint_shapedirs[:NUM_JOINTS], dtype)
        return _body_forward(template, shapedirs, pose, trans, self._betas(betas, dtype))

    def joints(
        self,
        pose_aa: jax.typing.ArrayLike,
        trans: jax.typing.ArrayLike | None = None,
        betas: jax.typing.ArrayLike | None = None,
    ) -> jax.Array:
        """World positions (..., 22, 3) of the 22 body joints; arguments as in `forward`."""
        return self.forward(pose_aa, trans, betas)[1]

    def vertices(
        self,
        pose_aa: jax.typing.ArrayLike,
        trans: jax.typing.ArrayLike | None = None,
        betas: jax.typing.ArrayLike | None = None,
    ) -> jax.Array:
        """Skinned mesh vertices (..., V, 3) by linear blend skinning with pose correctives.

        pose_aa (..., Jp, 3) or flat, Jp <= Jm: joints beyond Jp keep their rest rotation (a
        22-joint body pose leaves the hands of an SMPL-H model flat).
        """
        if not self.has_mesh:
            raise ValueError(
                "the default body model has no mesh: vertices need a model file "
                "(load_body_model('path/to/smplh/male/model.npz'))"
            )
        pose = as_joint_pose(pose_aa, min_joints=1)
        if pose.shape[-2] > self.num_joints:
            raise ValueError(
                f"pose has {pose.shape[-2]} joints, the model {self.path} has {self.num_joints}"
            )
        pad = [(0, 0)] * (pose.ndim - 2) + [(0, self.num_joints - pose.shape[-2]), (0, 0)]
        pose = jnp.pad(pose, pad)
        dtype = pose.dtype
        if trans is None:
            trans = jnp.zeros(3, dtype)
        trans = jnp.asarray(trans, dtype)
        mesh = (self.v_template, self.shapedirs, self.posedirs, self.J_regressor, self.weights)
        arrays = [jnp.asarray(a, dtype) for a in mesh]
        return _lbs(*arrays, pose, trans, self._betas(betas, dtype), parents=self.parents)


def _float_dtype(x) -> Any:
    if x is not None and jnp.issubdtype(jnp.result_type(x), jnp.floating):
        return jnp.result_type(x)
    return jnp.result_type(float)


def as_joint_pose(pose_aa: jax.typing.ArrayLike, *, min_joints: int = NUM_JOINTS) -> jax.Array:
    """Axis-angle pose in joint layout: (..., Jp, 3) as is, or flat (..., 3 Jp) reshaped.

    A floating dtype is kept (integers become the default float). Raises ValueError unless
    Jp >= min_joints.
    """
    pose = jnp.asarray(pose_aa)
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.result_type(float))
    if pose.ndim >= 2 and pose.shape[-1] == 3 and pose.shape[-2] >= min_joints:
        return pose
    if pose.ndim >= 1 and pose.shape[-1] % 3 == 0 and pose.shape[-1] >= 3 * max(min_joints, 2):
        return pose.reshape(pose.shape[:-1] + (pose.shape[-1] // 3, 3))
    raise ValueError(
        f"pose_aa has shape {pose.shape}, expected (..., J, 3) or flat (..., 3 J) axis-angle "
        f"with J >= {min_joints} (e.g. (..., 22, 3), (..., 52, 3), (..., 66), (..., 156))"
    )


def _offsets(joints: jax.Array, parents: tuple[int, ...]) -> jax.Array:
    """(..., J, 3) rest joints -> parent offsets; a root keeps its absolute position."""
    parent_idx = np.array([max(p, 0) for p in parents])
    is_root = np.array([p < 0 for p in parents])[:, None]
    return jnp.where(is_root, joints, joints - jnp.take(joints, parent_idx, axis=-2))


@jax.jit
def _rest_joints(joint_template, joint_shapedirs, betas):
    if betas is None:
        return joint_template
    s = betas.shape[-1]
    return joint_template + jnp.einsum("jcs,...s->...jc", joint_shapedirs[..., :s], betas)


@jax.jit
def _body_forward(joint_template, joint_shapedirs, pose, trans, betas):
    # one compiled program for pose -> rotations -> offsets -> FK (cheaper to compile than
    # the same ops dispatched one by one)
    rotmats = axis_angle_to_matrix(pose)  # (..., 22, 3, 3)
    offsets = _offsets(_rest_joints(joint_template, joint_shapedirs, betas), SMPL_PARENTS)
    return forward_kinematics(rotmats, offsets, SMPL_PARENTS, trans)


@functools.partial(jax.jit, static_argnames=("parents",))
def _lbs(v_template, shapedirs, posedirs, j_regressor, weights, pose, trans, betas, parents):
    rotmats = axis_angle_to_matrix(pose)  # (..., Jm, 3, 3)
    batch = jnp.broadcast_shapes(
        rotmats.shape[:-3], trans.shape[:-1], () if betas is None else betas.shape[:-1]
    )
    rotmats = jnp.broadcast_to(rotmats, batch + rotmats.shape[-3:])
    v_shaped = v_template  # (V, 3) or (..., V, 3)
    if betas is not None:
        s = betas.shape[-1]
        v_shaped = v_template + jnp.einsum("vcs,...s->...vc", shapedirs[..., :s], betas)
    joints = jnp.einsum("jv,...vc->...jc", j_regressor, v_shaped)  # (..., Jm, 3)
    # pose correctives from the rotations of every non-root joint, (R - I) flattened row-major
    pose_feature = (rotmats[..., 1:, :, :] - jnp.eye(3, dtype=rotmats.dtype)).reshape(
        batch + (-1,)
    )  # (..., 9 (Jm - 1))
    v_posed = v_shaped + jnp.einsum("vcp,...p->...vc", posedirs, pose_feature)  # (..., V, 3)
    g_rot, g_pos = forward_kinematics(rotmats, _offsets(joints, parents), parents)
    # skinning transform of joint j: x -> G_rot_j (x - J_j) + G_pos_j
    g_trans = g_pos - (g_rot @ joints[..., None])[..., 0]  # (..., Jm, 3)
    transform = jnp.concatenate([g_rot, g_trans[..., None]], axis=-1)  # (..., Jm, 3, 4)
    blended = jnp.einsum("vj,...jab->...vab", weights, transform)  # (..., V, 3, 4)
    verts = (blended[..., :3] @ v_posed[..., None])[..., 0] + blended[..., 3]  # (..., V, 3)
    return verts + trans[..., None, :]


# ----------------------------------------------------------------------------- construction


def default_body_model() -> BodyModel:
    """The default model: the docs/REFERENCE.md section 2 skeleton, pelvis at the origin, no shape, no mesh."""
    joints = rest_joints_from_offsets(default_rest_offsets())
    return BodyModel(
        path=None,
        kind="default",
        parents=SMPL_PARENTS,
        joint_template=_frozen(joints),
        joint_shapedirs=_frozen(np.zeros((NUM_JOINTS, 3, 0))),
    )


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64 if a.dtype.kind == "f" else a.dtype)  # a private copy
    a.setflags(write=False)
    return a


def _shape_str(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def body_model_from_arrays(arrays: Mapping[str, Any], *, source: str = "<arrays>") -> BodyModel:
    """Validates a mapping of the docs/REFERENCE.md section 3 keys and builds a BodyModel.

    Raises BodyModelError naming `source`, the key, the expected and the actual shape.
    """
    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise BodyModelError(
                f"{source}: missing key {key!r} (an SMPL-H / SMPL / SMPL-X model needs "
                f"{', '.join(REQUIRED_KEYS)}; found {', '.join(sorted(arrays)) or 'nothing'})"
            )

    def get(key, expected, kind="f"):
        """The array at key, checked against `expected` (ints, or None for any size)."""
        value = arrays[key]
        try:
            a = np.asarray(value)
        except Exception as err:  # any conversion failure is the file's fault
            raise BodyModelError(f"{source}: key {key!r} is not an array ({err})") from err
        want = _shape_str("?" if e is None else e for e in expected)
        ok = a.ndim == len(expected) and all(
            e is None or e == s for e, s in zip(expected, a.shape, strict=True)
        )
        if not ok:
            raise BodyModelError(f"{source}: key {key!r} has shape {a.shape}, expected {want}")
        if a.dtype.kind not in ("fiu" if kind == "f" else "iu"):
            raise BodyModelError(f"{source}: key {key!r} has dtype {a.dtype}, expected numbers")
        if kind == "f":
            a = a.astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise BodyModelError(f"{source}: key {key!r} has non-finite values")
        return a

    v_template = get("v_template", (None, 3))
    num_verts = v_template.shape[0]
    kintree = get("kintree_table", (2, None), kind="i").astype(np.int64)
    num_joints = kintree.shape[1]
    if num_joints < NUM_JOINTS:
        raise BodyModelError(
            f"{source}: key 'kintree_table' has shape {kintree.shape}, expected (2, Jm) with "
            f"Jm >= {NUM_JOINTS} joints"
        )
    raw = kintree[0]
    # the root's parent is stored as -1 or as uint32 4294967295
    parents = tuple(-1 if (p < 0 or p >= num_joints) and j == 0 else int(p) for j, p in
                    enumerate(raw))  # fmt: skip
    try:
        parents = validate_parents(parents)
    except ValueError as err:
        raise BodyModelError(f"{source}: key 'kintree_table' row 0 is not a tree: {err}") from err
    if parents[:NUM_JOINTS] != SMPL_PARENTS:
        raise BodyModelError(
            f"{source}: key 'kintree_table' row 0 starts {parents[:NUM_JOINTS]}, expected the "
            f"SMPL body tree {SMPL_PARENTS}"
        )
    j_regressor = get("J_regressor", (num_joints, num_verts))
    shapedirs = get("shapedirs", (num_verts, 3, None))
    posedirs = get("posedirs", (num_verts, 3, 9 * (num_joints - 1)))
    weights = get("weights", (num_verts, num_joints))
    faces = get("f", (None, 3), kind="i").astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= num_verts):
        raise BodyModelError(f"{source}: key 'f' indexes vertices outside [0, {num_verts})")
    return BodyModel(
        path=source,
        kind=_KINDS.get(num_joints, "generic"),
        parents=parents,
        joint_template=_frozen(j_regressor @ v_template),
        joint_shapedirs=_frozen(np.einsum("jv,vcs->jcs", j_regressor, shapedirs)),
        v_template=_frozen(v_template),
        faces=_frozen(faces),
        shapedirs=_frozen(shapedirs),
        posedirs=_frozen(posedirs),
        J_regressor=_frozen(j_regressor),
        weights=_frozen(weights),
    )


def load_body_model(path: str | os.PathLike | None = None) -> BodyModel:
    """Reads a body model file, or returns the default model for None / "default".

    Args:
      path: an SMPL-H / SMPL / SMPL-X `model.npz` or `.pkl`, or a folder holding
        `model.npz` (e.g. `smplh/male`), or None / "default".
    Raises:
      BodyModelError (a ValueError) naming the file and what is wrong with it.
    """
    if path is None or (isinstance(path, str) and path == "default"):
        return default_body_model()
    path = os.fspath(path)
    if os.path.isdir(path):
        for name in ("model.npz", "model.pkl"):
            if os.path.isfile(os.path.join(path, name)):
                path = os.path.join(path, name)
                break
        else:
            raise BodyModelError(f"{path}: a folder without model.npz or model.pkl")
    if not os.path.isfile(path):
        raise BodyModelError(f"{path}: no such body model file")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic.startswith(b"PK"):
        return _load_npz(path)
    if path.endswith(".pkl") or magic[:1] in (b"\x80", b"(", b"}"):
        return body_model_from_arrays(_read_pkl(path), source=path)
    raise BodyModelError(f"{path}: neither an .npz (zip) nor a pickle body model file")


def _load_npz(path: str) -> BodyModel:
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            arrays = {}
            for key in REQUIRED_KEYS:
                if key in names:
                    arrays[key] = npz[key]
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise BodyModelError(f"{path}: cannot read the .npz body model ({err})") from err
    return body_model_from_arrays(arrays, source=path)


# ------------------------------------------------------------------ .pkl without chumpy/scipy


class _ChumpyStub:
    """Stands in for a chumpy object while unpickling; its state holds the value at 'x'."""

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        self._state = None

    def __setstate__(self, state):
        self._state = state

    def to_numpy(self, where: str) -> np.ndarray:
        state = self._state
        if isinstance(state, dict) and isinstance(state.get("x"), np.ndarray):
            return state["x"]
        raise BodyModelError(f"{where}: a chumpy object with no stored value (no 'x' array)")


class _SparseStub:
    """Stands in for a scipy.sparse matrix while unpickling; densified afterwards."""

    _format = "csc"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        self._state = None

    def __setstate__(self, state):
        self._state = state

    def to_numpy(self, where: str) -> np.ndarray:
        st = self._state if isinstance(self._state, dict) else {}
        shape = st.get("_shape", st.get("shape"))
        try:
            shape = tuple(int(s) for s in shape)
            data = np.asarray(st["data"], dtype=np.float64)
            out = np.zeros(shape)
            if self._format in ("csc", "csr"):
                indices = np.asarray(st["indices"], dtype=np.int64)
                indptr = np.asarray(st["indptr"], dtype=np.int64)
                major = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
                rows, cols = (indices, major) if self._format == "csc" else (major, indices)
            elif self._format == "coo":
                rows, cols = st["coords"] if "coords" in st else (st["row"], st["col"])
            else:
                raise BodyModelError(f"{where}: unsupported sparse format {self._format!r}")
            np.add.at(out, (np.asarray(rows), np.asarray(cols)), data)
        except (KeyError, TypeError, ValueError, IndexError) as err:
            if isinstance(err, BodyModelError):
                raise
            raise BodyModelError(f"{where}: cannot rebuild a sparse matrix ({err!r})") from err
        return out


@functools.cache
def _sparse_stub(name: str) -> type:
    return type(f"_Sparse_{name}", (_SparseStub,), {"_format": name[:3]})


_NUMPY_NAMES = frozenset({"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"})
_BUILTIN_NAMES = frozenset(
    {"object", "set", "frozenset", "slice", "complex", "bytearray", "list", "dict", "tuple",
     "int", "float", "str", "bytes", "bool"}
)  # fmt: skip


class _ModelUnpickler(pickle.Unpickler):
    def __init__(self, fh, path: str):
        super().__init__(fh, encoding="latin1")
        self._path = path

    def find_class(self, module: str, name: str):
        if module == "chumpy" or module.startswith("chumpy."):
            return _ChumpyStub
        if module.startswith("scipy.sparse"):
            return _sparse_stub(name)
        allowed = (
            (module.split(".")[0] == "numpy" and name in _NUMPY_NAMES)
            or (module in ("copyreg", "copy_reg") and name == "_reconstructor")
            or (module in ("builtins", "__builtin__") and name in _BUILTIN_NAMES)
            or (module == "_codecs" and name == "encode")
            or (module == "collections" and name == "OrderedDict")
        )
        if not allowed:
            raise BodyModelError(
                f"{self._path}: the pickle refers to {module}.{name}, which a body model file "
                "does not contain (refusing to load it)"
            )
        return super().find_class(module, name)


def _read_pkl(path: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            data = _ModelUnpickler(fh, path).load()
    except BodyModelError:
        raise
    except Exception as err:  # a corrupt pickle raises many kinds of error
        raise BodyModelError(f"{path}: cannot read the .pkl body model ({err!r})") from err
    if not isinstance(data, dict):
        raise BodyModelError(f"{path}: the pickle holds a {type(data).__name__}, expected a dict")
    out = {}
    for key, value in data.items():
        key = key.decode("latin1") if isinstance(key, bytes) else str(key)
        if isinstance(value, (_ChumpyStub, _SparseStub)):
            value = value.to_numpy(f"{path}: key {key!r}")
        out[key] = value
    return out
