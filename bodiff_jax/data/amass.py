"""Reading AMASS sequence files as they come, at 60 fps, and the protocol-1 split lists.

An AMASS sequence ``.npz`` (docs/REFERENCE.md section 3) holds ``poses`` (N, D) axis-angle with D =
156 (SMPL+H), 165 (SMPL-X), 72 (SMPL) or 66 (body only), ``trans`` (N, 3) metres in the Z-up
AMASS world, ``betas``, ``gender`` (0-d str or bytes) and the frame rate under
``mocap_framerate`` (SMPL+H release) or ``mocap_frame_rate`` (SMPL-X release).

:func:`load_amass_sequence` returns every sequence at 60 fps: 120 fps at stride 2 and 60 fps
at stride 1 exactly as protocol 1 does (any integer multiple of 60 likewise by stride); any
other rate (100, 250, 59.94, 30 ...) is resampled onto the 60 fps grid by quaternion slerp of
every joint rotation and linear interpolation of the translation. Files that hold no motion
(a subject's ``shape.npz``, a file without ``poses``) raise :class:`SkipSequence`; broken
files raise :class:`AmassFormatError`; both name the file and say why.

No axis change: poses and translations are used as they are (root orientation in the AMASS
Z-up world), as the official protocol-1 preprocessing does.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
import zlib
from importlib import resources
from pathlib import Path

import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.geometry.geometry_np import (
    axis_angle_to_quaternion,
    quaternion_slerp,
    quaternion_to_axis_angle,
)

TARGET_FPS = 60.0

# pose width -> number of axis-angle joints (first 22 are the SMPL body joints in all of them)
POSE_WIDTHS = {156: 52, 165: 55, 72: 24, 66: 22}

FRAME_RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")

# protocol 1 subsets, in AvatarPoser's preprocessing order
PROTOCOL1_SUBSETS = ("MPI_HDM05", "BioMotionLab_NTroje", "CMU")
SPLITS = ("train", "test")

# folder names of later AMASS releases (protocol lists use the original ones)
_SUBSET_ALIASES = {"BioMotionLab_NTroje": ("BMLrub",), "MPI_HDM05": ("HDM05",)}

# rates this close to a multiple of 60 fps are taken at a stride (AMASS stores 120.0 exactly;
# 59.94 is far outside and is resampled)
_RATE_ATOL = 1e-3


class SkipSequence(ValueError):
    """A file that holds no motion sequence (``shape.npz``, no ``poses``, no frames)."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: skipped: {reason}")


class AmassFormatError(ValueError):
    """A file that should be an AMASS sequence but cannot be read as one.

    transient: the file could not be read now (permission denied, an I/O error): a retry may
    succeed, so `bodiff prepare` does not remember it as a permanent skip."""

    def __init__(self, path: str | os.PathLike, reason: str, key: str | None = None, *,
                 transient: bool = False):
        self.path = str(path)
        self.key = key
        self.reason = reason
        self.transient = transient
        where = f" (key {key!r})" if key is not None else ""
        super().__init__(f"{self.path}{where}: {reason}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AmassSequence:
    """One AMASS sequence at 60 fps.

    poses: (N, D) float64 axis-angle, D as in the file (156, 165, 72 or 66); body = [:, :66].
    trans: (N, 3) float64 root translation, metres, AMASS Z-up world.
    betas: (K,) float64 shape coefficients as stored (unused by protocol 1, which takes 0).
    """

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    fps: float = TARGET_FPS
    source_fps: float
    source_frames: int
    path: str

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def body_pose(self) -> np.ndarray:
        """(N, 22, 3) axis-angle of the 22 SMPL body joints (root first)."""
        return self.poses[:, :66].reshape(-1, 22, 3)


# ----------------------------------------------------------------------------- loading


def _decode_gender(value: np.ndarray) -> str:
    """0-d str, 0-d bytes, a 1-element array of either, or an int code -> 'male'/'female'/..."""
    arr = np.asarray(value)
    if arr.size > 1 and arr.dtype.kind in "SU":  # an array of characters
        arr = np.asarray(
            b"".join(arr.ravel().tolist())
            if arr.dtype.kind == "S"
            else "".join(arr.ravel().tolist())
        )
    if arr.size != 1:
        return "unknown"
    item = arr.reshape(()).item()
    if isinstance(item, bytes):
        item = item.decode("utf-8", errors="replace")
    text = str(item).strip().strip("\x00").lower()
    return text or "unknown"


def _read_member(npz, path, key: str) -> np.ndarray:
    try:
        return np.asarray(npz[key])
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as err:
        raise AmassFormatError(path, f"cannot read array ({type(err).__name__}: {err})", key)
    except MemoryError:
        raise AmassFormatError(path, "array too large to load (MemoryError)", key) from None
    except OSError as err:
        raise AmassFormatError(path, f"cannot read array ({type(err).__name__}: {err})", key,
                               transient=True) from None


def _unreadable(path: Path) -> AmassFormatError:
    """The error for a path that is not a readable regular file, saying which case it is."""
    import errno

    try:
        st = path.stat()
    except FileNotFoundError:
        return AmassFormatError(path, "no such file")
    except OSError as err:
        if err.errno == errno.ELOOP:
            return AmassFormatError(path, "symbolic link loop (the link points back at itself)")
        return AmassFormatError(path, f"cannot be read ({type(err).__name__}: {err})",
                                transient=True)
    import stat

    if stat.S_ISDIR(st.st_mode):
        return AmassFormatError(path, "is a folder, not an .npz file")
    return AmassFormatError(path, "not a regular file")


def _read_frame_rate(npz, path) -> float:
    keys = [k for k in FRAME_RATE_KEYS if k in npz.files]
    if not keys:
        raise AmassFormatError(
            path,
            f"no frame-rate key (expected one of {list(FRAME_RATE_KEYS)}; file has "
            f"{sorted(npz.files)})",
            FRAME_RATE_KEYS[0],
        )
    key = keys[0]
    raw = _read_member(npz, path, key)
    try:
        fps = float(raw.reshape(()).item()) if raw.size == 1 else None
    except (TypeError, ValueError):
        fps = None
    if fps is None or not np.isfinite(fps) or fps <= 0:
        raise AmassFormatError(path, f"frame rate must be one positive number, got {raw!r}", key)
    return fps


def _as_float_array(arr: np.ndarray, path, key: str) -> np.ndarray:
    if arr.dtype.kind not in "fiu":
        raise AmassFormatError(path, f"expected a numeric array, got dtype {arr.dtype}", key)
    out = arr.astype(np.float64)
    bad = ~np.isfinite(out)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0]) if out.ndim else 0
        raise AmassFormatError(
            path, f"{int(bad.sum())} non-finite values (NaN/inf), first at frame {frame}", key
        )
    return out


def _check_poses(poses: np.ndarray, path) -> np.ndarray:
    if poses.ndim == 3 and poses.shape[2] == 3 and poses.shape[1] in POSE_WIDTHS.values():
        poses = poses.reshape(poses.shape[0], -1)  # (N, J, 3) -> (N, J*3)
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        raise AmassFormatError(
            path,
            f"shape {poses.shape}, expected (N, D) with D in {sorted(POSE_WIDTHS)} "
            "(SMPL 72, body 66, SMPL+H 156, SMPL-X 165)",
            "poses",
        )
    return poses


def load_amass_sequence(path: str | os.PathLike) -> AmassSequence:
    """Read one AMASS ``.npz`` and return it at 60 fps.

    Raises:
      SkipSequence: ``shape.npz``, a file without ``poses``, or a sequence with no frames.
      AmassFormatError: missing/unreadable/corrupt file, NaN/inf, wrong shapes, lengths that
        disagree, missing frame-rate key. The message names the file and the key.
    """
    path = Path(path)
    if path.name == "shape.npz":
        raise SkipSequence(path, "shape.npz (betas and gender only, no motion)")
    if not path.is_file():
        raise _unreadable(path)
    try:  # every array header against the file's size, before anything is allocated
        fileio.check_array_file(path)
    except fileio.ArrayFileError as err:
        raise AmassFormatError(path, err.reason, err.key) from None
    except OSError as err:
        raise AmassFormatError(path, f"cannot be read ({type(err).__name__}: {err})",
                               transient=True) from None
    try:
        npz = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as err:
        raise AmassFormatError(path, f"not a readable .npz ({type(err).__name__}: {err})")
    except OSError as err:
        raise AmassFormatError(path, f"cannot be read ({type(err).__name__}: {err})",
                               transient=True) from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise AmassFormatError(path, f"not an .npz archive (a single {type(npz).__name__})")
    with npz:
        if "poses" not in npz.files:
            raise SkipSequence(path, f"no 'poses' key (keys: {sorted(npz.files)})")
        if "trans" not in npz.files:
            raise AmassFormatError(path, "missing (poses without translations)", "trans")
        poses = _check_poses(_as_float_array(_read_member(npz, path, "poses"), path, "poses"), path)
        trans = _as_float_array(_read_member(npz, path, "trans"), path, "trans")
        if trans.ndim != 2 or trans.shape[1] != 3:
            raise AmassFormatError(path, f"shape {trans.shape}, expected (N, 3)", "trans")
        if trans.shape[0] != poses.shape[0]:
            raise AmassFormatError(
                path, f"{trans.shape[0]} frames but poses has {poses.shape[0]}", "trans"
            )
        fps = _read_frame_rate(npz, path)
        if "betas" in npz.files:
            betas = _as_float_array(_read_member(npz, path, "betas"), path, "betas")
        else:
            betas = np.zeros(16)
        gender = "unknown"
        if "gender" in npz.files:
            try:  # gender is informative only: an unreadable one is not fatal
                gender = _decode_gender(npz["gender"])
            except (ValueError, OSError, zipfile.BadZipFile, zlib.error, EOFError):
                gender = "unknown"
    if poses.shape[0] == 0:
        raise SkipSequence(path, "no frames")
    source_frames = int(poses.shape[0])
    poses, trans = to_60fps(poses, trans, fps)
    return AmassSequence(
        poses=poses,
        trans=trans,
        betas=betas,
        gender=gender,
        source_fps=fps,
        source_frames=source_frames,
        path=str(path),
    )


# ----------------------------------------------------------------------------- resampling


def resample_poses(
    poses: np.ndarray, trans: np.ndarray, source_fps: float, target_fps: float = TARGET_FPS
) -> tuple[np.ndarray, np.ndarray]:
    """Resample (N, J*3) axis-angle poses and (N, 3) translations onto a target_fps grid.

    Output frame i is at time i / target_fps for every time within the source duration
    (N - 1) / source_fps; rotations by slerp of each joint, translation linearly.
    Returns poses (M, J*3) and trans (M, 3), M = floor((N - 1) * target / source) + 1.
    """
    n = poses.shape[0]
    if n == 1:
        return poses.copy(), trans.copy()
    m = int(np.floor((n - 1) * target_fps / source_fps + 1e-9)) + 1
    src = np.arange(m) * (source_fps / target_fps)  # (M,) fractional source frame
    lo = np.minimum(np.floor(src).astype(np.int64), n - 2)
    frac = (src - lo)[:, None]  # (M, 1)
    trans_out = (1.0 - frac) * trans[lo] + frac * trans[lo + 1]
    q = axis_angle_to_quaternion(poses.reshape(n, -1, 3))  # (N, J, 4)
    q_out = quaternion_slerp(q[lo], q[lo + 1], frac)  # (M, J, 4)
    return quaternion_to_axis_angle(q_out).reshape(m, -1), trans_out


def to_60fps(poses: np.ndarray, trans: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Protocol-1 frame rate handling: stride for multiples of 60 fps, else resample."""
    ratio = fps / TARGET_FPS
    stride = round(ratio)
    if stride >= 1 and abs(fps - stride * TARGET_FPS) < _RATE_ATOL:
        return poses[::stride].copy(), trans[::stride].copy()
    return resample_poses(poses, trans, fps, TARGET_FPS)


# ----------------------------------------------------------------------------- protocol 1


def _canonical_subset(subset: str) -> str:
    for name, aliases in _SUBSET_ALIASES.items():
        if subset in aliases:
            return name
    if subset not in PROTOCOL1_SUBSETS:
        raise ValueError(
            f"unknown protocol-1 subset {subset!r}; expected one of {PROTOCOL1_SUBSETS}"
        )
    return subset


def read_split_file(path: str | os.PathLike) -> list[str]:
    """Lines of a split list (relative .npz paths), blank lines and '#' comments dropped."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{path}: split file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read split file ({err})") from None
    lines = [ln.strip().replace("\\", "/") for ln in text.splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def protocol1_split(subset: str, split: str) -> list[str]:
    """Relative paths (e.g. 'CMU/142/142_19_poses.npz') of one protocol-1 subset and split."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    subset = _canonical_subset(subset)
    ref = resources.files("bodiff_jax.data").joinpath("protocol1", subset, f"{split}_split.txt")
    with resources.as_file(ref) as p:
        return read_split_file(p)


def protocol1_relpaths(split: str) -> list[str]:
    """All protocol-1 relative paths of a split, subsets in AvatarPoser's order."""
    return [p for subset in PROTOCOL1_SUBSETS for p in protocol1_split(subset, split)]


def resolve_amass_path(amass_root: str | os.PathLike, relpath: str) -> Path:
    """<amass_root>/<relpath>, as AvatarPoser joins them; falls back to the later release's
    folder names (BMLrub for BioMotionLab_NTroje, HDM05 for MPI_HDM05) when the listed top
    folder is absent."""
    root = Path(amass_root)
    path = root / relpath
    top, _, rest = relpath.partition("/")
    if rest and not (root / top).exists():
        for alias in _SUBSET_ALIASES.get(top, ()):
            if (root / alias).exists():
                return root / alias / rest
    return path
