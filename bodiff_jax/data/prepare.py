"""AMASS (or synthetic) sequences -> training/test arrays, resumable and atomic.

Per sequence (official protocol-1 preprocessing, docs/REFERENCE.md section 3 and section 4), from the
60 fps poses of :func:`~bodiff_jax.data.amass.load_amass_sequence`:

* local rotations of the 22 body joints from the axis-angle poses (root = global orientation,
  AMASS Z-up world as is), forward kinematics with the body model's rest offsets (betas 0) and
  the root translation -> global rotations;
* ground-truth joint positions ``BodyModel.joints`` (checked against the FK positions);
* for frames 1..N-1 (frame 0 only feeds the first velocity): ``x0`` local 6D (T, 22, 6),
  ``sparse`` the 54-D tracker signal (T, 54), ``positions`` (T, 22, 3), ``head_global``
  (T, 4, 4) head rotation and position, ``pose_aa`` (T, 22, 3) and ``trans`` (T, 3); T = N - 1.

Sequences with fewer than 42 frames at 60 fps are skipped (as the official code does: they
give no 41-frame training window).

On disk (``out_dir``)::

    .bodiff-prepare.json                  the ownership marker: what in out_dir prepare wrote
    .bodiff-prepare.lock                  held while a run writes (a second run is refused)
    .bodiff-prepare.tmp/                  scratch: split folders being written, old ones
    cache/<split>/<safe_name>.npz        one per prepared sequence (resume: never redone)
    cache/<split>/<safe_name>.skip.json  why a file was skipped (redone if the file changes)
    <split>/{x0,sparse,positions,pose_aa,head_global,trans}.npy  all sequences concatenated
    <split>/offsets.npy (S + 1,) int64   sequence s = rows offsets[s]:offsets[s + 1]
    <split>/names.json, <split>/meta.json
    summary.json                          the last run's counts and skipped files

Every file is written to a temporary name in the same folder and moved into place with
``os.replace`` (a split folder as a whole), so a killed run leaves no half-written output;
temporaries left by a killed run are removed by the next one. A cached sequence is valid while
its source file (size, mtime), the body model and the preprocessing version are unchanged.

Ownership: prepare replaces or deletes only what its marker lists (``cache/``, the split
folders, ``summary.json``, its scratch folder): an existing entry of those names that the marker
does not list (a folder of the user's, an AMASS subset called ``train/``) makes it refuse, and
an ``--out`` that equals, contains or lies inside the AMASS root is refused. Output of an
earlier version (no marker, but its own ``summary.json`` / ``meta.json``) is adopted.
A file that cannot be read now (permission denied, an I/O error) is skipped for this run only.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import sys
import time
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.geometry import kinematics, rotations, tracking
from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.amass import (
    SPLITS,
    AmassFormatError,
    AmassSequence,
    SkipSequence,
    load_amass_sequence,
    protocol1_relpaths,
    read_split_file,
    resolve_amass_path,
)
from bodiff_jax.data.prepare_store import (
    LOCK,
    MARKER,
    SCRATCH,
    TMP_RE,
    Ownership,
    body_model_fingerprint,
    check_no_overlap,
    digest,
    listed_digest,
    remove_stale_tmp,
    safe_name,
    source_stamp,
    write_sequence_cache,
)
from bodiff_jax.data.prepare_summary import PrepareSummary, SplitSummary
from bodiff_jax.data.splits import FIELD_SHAPES, FIELDS, PREP_VERSION
from bodiff_jax.errors import UserError

MIN_FRAMES = 42  # official: sequences shorter than 42 frames (41 prepared) are skipped
HEAD = 15
CHUNK = 256  # frames per device call: one compiled shape for every sequence length
# FK of the body model's rest offsets and BodyModel.joints are the same computation; allow
# float32 rounding at AMASS distances (tens of metres from the origin at most): 0.1 mm.
_FK_AGREEMENT_TOL_M = 1e-4
_SPLIT_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")


# ----------------------------------------------------------------------------- one sequence


def _features_fn(body_model):
    """A jitted chunk function of one body model: (C,22,3) aa, (C,3) trans, (22,3) offsets ->
    6D (C,22,6), global rotmats (C,22,3,3), FK positions, model positions (C,22,3), sparse
    (C-1,54). One compile per body model (by fingerprint: reloading the same file reuses it),
    dtype and chunk size."""
    key = (type(body_model).__qualname__, body_model_fingerprint(body_model))
    hit = _FEATURE_FNS.get(key)
    if hit is not None:
        return hit[1]

    def fn(pose_aa, trans, offsets):
        local = rotations.axis_angle_to_matrix(pose_aa)  # (C, 22, 3, 3)
        glob, fk_pos = kinematics.forward_kinematics(local, offsets, root_translation=trans)
        positions = body_model.joints(pose_aa, trans)  # (C, 22, 3)
        sparse = tracking.sparse_signal(glob, positions)  # (C - 1, 54)
        return rotations.matrix_to_sixd(local), glob, fk_pos, positions, sparse

    jitted = jax.jit(fn)
    if len(_FEATURE_FNS) > 8:
        _FEATURE_FNS.clear()
    _FEATURE_FNS[key] = (body_model, jitted)
    return jitted


_FEATURE_FNS: dict[tuple[str, str], tuple[Any, Any]] = {}


def prepare_sequence(
    seq: AmassSequence | Mapping[str, Any], body_model, *, chunk: int = CHUNK
) -> dict[str, np.ndarray]:
    """Training arrays of one 60 fps sequence (frame 0 dropped, T = N - 1).

    seq: an AmassSequence or a mapping with ``poses`` (N, >=66) and ``trans`` (N, 3).
    Returns float32 x0 (T,22,6), sparse (T,54), positions (T,22,3), head_global (T,4,4),
    pose_aa (T,22,3), trans (T,3). Computed in float64, chunked so that every sequence
    length reuses the same compiled functions.
    """
    import jax

    poses = np.asarray(seq.poses if isinstance(seq, AmassSequence) else seq["poses"], np.float64)
    trans = np.asarray(seq.trans if isinstance(seq, AmassSequence) else seq["trans"], np.float64)
    name = seq.path if isinstance(seq, AmassSequence) else seq.get("path", "sequence")
    n = poses.shape[0]
    if poses.ndim != 2 or poses.shape[1] < 66 or trans.shape != (n, 3):
        raise ValueError(
            f"{name}: poses {poses.shape} / trans {trans.shape}, expected (N, >=66) and (N, 3)"
        )
    if n < 2:
        raise ValueError(f"{name}: {n} frame(s); need at least 2 (frame 0 is dropped)")
    if chunk < 2:
        raise ValueError(f"chunk must be >= 2, got {chunk}")
    pose_aa = poses[:, :66].reshape(n, 22, 3)
    outs = {k: [] for k in ("sixd", "glob", "fk", "pos", "sparse")}
    features = _features_fn(body_model)
    with jax.enable_x64(True):
        offsets = np.asarray(body_model.rest_offsets(None), np.float64)  # (22, 3)
        start = 0
        while True:  # chunks [start, start + chunk) overlap by one frame (for the velocity)
            stop = min(start + chunk, n)
            idx = np.minimum(np.arange(start, start + chunk), n - 1)  # pad with the last frame
            sixd, glob, fk, pos, sparse = (
                np.asarray(a) for a in features(pose_aa[idx], trans[idx], offsets)
            )
            keep = slice(1, stop - start)  # frames start+1 .. stop-1
            for k, v in zip(("sixd", "glob", "fk", "pos"), (sixd, glob, fk, pos)):
                outs[k].append(v[keep])
            outs["sparse"].append(sparse[: stop - start - 1])
            if stop == n:
                break
            start = stop - 1
    sixd, glob, fk, pos, sparse = (np.concatenate(outs[k]) for k in outs)
    err = float(np.max(np.abs(fk - pos)))
    if not err <= _FK_AGREEMENT_TOL_M:
        raise ValueError(
            f"{name}: body model joints disagree with forward kinematics of its rest offsets "
            f"by {err:.3g} m (tolerance {_FK_AGREEMENT_TOL_M} m): inconsistent body model"
        )
    t = n - 1
    head = np.zeros((t, 4, 4))
    head[:, :3, :3] = glob[:, HEAD]
    head[:, :3, 3] = pos[:, HEAD]
    head[:, 3, 3] = 1.0
    out = {
        "x0": sixd,
        "sparse": sparse,
        "positions": pos,
        "head_global": head,
        "pose_aa": pose_aa[1:],
        "trans": trans[1:],
    }
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}


# ----------------------------------------------------------------------------- inputs


def _load_body_model(body_model):
    if isinstance(body_model, (str, os.PathLike)) or body_model is None:
        return load_body_model(body_model), str(body_model)
    return body_model, type(body_model).__name__


def resolve_splits(
    amass_root: str | os.PathLike,
    splits: str | os.PathLike | Mapping[str, Sequence[str]] | None = None,
) -> dict[str, list[str]]:
    """Split name -> relative paths under amass_root.

    splits: None (the root's own ``splits/{train,test}_split.txt`` when present, as the
    synthetic set has, else protocol 1), ``"protocol1"``, a folder holding
    ``{train,test}_split.txt``, or a mapping split -> relative paths.
    """
    if isinstance(splits, Mapping):
        return {str(k): [str(p) for p in v] for k, v in splits.items()}
    if splits is None:
        own = Path(amass_root) / "splits"
        splits = own if (own / "train_split.txt").is_file() else "protocol1"
    if str(splits) == "protocol1":
        return {s: protocol1_relpaths(s) for s in SPLITS}
    folder = Path(splits)
    if not folder.is_dir():
        raise ValueError(
            f"{folder}: splits must be 'protocol1' or a folder holding "
            "train_split.txt and test_split.txt"
        )
    return {s: read_split_file(folder / f"{s}_split.txt") for s in SPLITS}


# ----------------------------------------------------------------------------- dataset


def _cached_entry(cache_file: Path, stamp, fingerprint: str) -> int | None:
    """Frame count of a valid cached sequence, or None (absent, stale or unreadable)."""
    if not cache_file.is_file():
        return None
    try:
        with np.load(cache_file, allow_pickle=False) as z:
            if (
                str(z["fingerprint"]) != fingerprint
                or z["stamp"].tolist() != stamp
                or int(z["version"]) != PREP_VERSION
            ):
                return None
            return int(z["num_frames"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error):
        # a damaged cache file is simply redone
        return None


def _cached_skip(skip_file: Path, stamp, min_frames: int) -> str | None:
    if not skip_file.is_file():
        return None
    try:
        info = json.loads(skip_file.read_text())
    except (OSError, ValueError):
        return None
    if info.get("stamp") != stamp or info.get("version") != PREP_VERSION:
        return None
    if info.get("min_frames", min_frames) != min_frames:
        return None
    return str(info["reason"])


def _prepare_split(
    amass_root: Path,
    relpaths: Sequence[str],
    split: str,
    body_model,
    fingerprint: str,
    out_dir: Path,
    *,
    min_frames: int,
    progress: bool,
    loader=load_amass_sequence,
) -> tuple[SplitSummary, list[tuple[str, Path, int, list[int]]]]:
    from tqdm.auto import tqdm

    cache_dir = out_dir / "cache" / split
    cache_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_tmp(cache_dir)
    summary = SplitSummary(split=split, listed=len(relpaths))
    entries = []  # (relpath, cache file, frames, stamp)
    seen = set()
    bar = tqdm(
        relpaths,
        desc=f"prepare {split}",
        unit="seq",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    for rel in bar:
        if rel in seen:
            continue
        seen.add(rel)
        src = resolve_amass_path(amass_root, rel)
        try:
            st = src.stat()
        except (FileNotFoundError, NotADirectoryError):
            summary.missing.append(rel)
            continue
        except OSError as err:  # a symlink loop, permission denied on a folder ...
            import errno

            summary.skipped.append((rel, "symbolic link loop" if err.errno == errno.ELOOP
                                    else f"cannot be read now ({type(err).__name__}: {err}); "
                                    "retried next run"))
            continue
        stamp = [int(st.st_size), int(st.st_mtime_ns)]
        name = safe_name(rel)
        cache_file = cache_dir / f"{name}.npz"
        skip_file = cache_dir / f"{name}.skip.json"
        frames = _cached_entry(cache_file, stamp, fingerprint)
        if frames is not None:
            summary.reused += 1
            entries.append((rel, cache_file, frames, stamp))
            continue
        reason = _cached_skip(skip_file, stamp, min_frames)
        transient = False
        if reason is None:
            try:
                seq = loader(src)
                if seq.num_frames < min_frames:
                    raise SkipSequence(
                        src, f"{seq.num_frames} frames at 60 fps (fewer than {min_frames})"
                    )
            except SkipSequence as err:
                reason = err.reason
            except AmassFormatError as err:
                transient = err.transient
                reason = (
                    f"bad file: {err.reason}"
                    if err.key is None
                    else f"bad file: key {err.key!r}: {err.reason}"
                )
                if transient:
                    reason = f"{err.reason} (retried next run)"
            except MemoryError:
                reason = "bad file: too large to load (MemoryError)"
            if reason is not None and not transient:
                fileio.write_json(
                    skip_file,
                    {
                        "reason": reason,
                        "stamp": stamp,
                        "version": PREP_VERSION,
                        "min_frames": min_frames,
                    },
                )
        if reason is not None:
            summary.skipped.append((rel, reason))
            continue
        arrays = prepare_sequence(seq, body_model)
        t = int(arrays["x0"].shape[0])
        extra = {
            "fingerprint": np.asarray(fingerprint),
            "stamp": np.asarray(stamp, dtype=np.int64),
            "version": np.asarray(PREP_VERSION),
            "num_frames": np.asarray(t),
            "source_fps": np.asarray(seq.source_fps),
            "gender": np.asarray(seq.gender),
        }
        write_sequence_cache(cache_file, {**arrays, **extra})
        skip_file.unlink(missing_ok=True)
        summary.prepared += 1
        entries.append((rel, cache_file, t, stamp))
    bar.close()
    summary.num_frames = sum(e[2] for e in entries)
    return summary, entries


def _consolidate(
    out_dir: Path, split: str, entries, fingerprint: str, meta_extra: Mapping[str, Any]
) -> str:
    """Write out_dir/<split>/ from the cached sequences (skipped when already up to date)."""
    final = out_dir / split
    names = [e[0] for e in entries]
    content = digest(
        {
            "names": names,
            "stamps": [e[3] for e in entries],
            "fingerprint": fingerprint,
            "version": PREP_VERSION,
            **meta_extra,
        }
    )
    meta_file = final / "meta.json"
    if meta_file.is_file():
        try:
            if json.loads(meta_file.read_text()).get("content_digest") == content:
                return "up to date"
        except (OSError, ValueError):
            pass
    lengths = np.asarray([e[2] for e in entries], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    total = int(offsets[-1])
    scratch = out_dir / SCRATCH
    tmp = scratch / f"{split}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    mms = {
        f: np.lib.format.open_memmap(
            tmp / f"{f}.npy", mode="w+", dtype=np.float32, shape=(total,) + FIELD_SHAPES[f]
        )
        for f in FIELDS
    }
    for (rel, cache_file, t, _), a in zip(entries, offsets[:-1]):
        with np.load(cache_file, allow_pickle=False) as z:
            for f in FIELDS:
                arr = z[f]
                if arr.shape != (t,) + FIELD_SHAPES[f]:
                    raise ValueError(
                        f"{cache_file}: key {f!r} has shape {arr.shape}, expected "
                        f"{(t,) + FIELD_SHAPES[f]} (delete the cache file)"
                    )
                mms[f][a : a + t] = arr
    for mm in mms.values():
        mm.flush()
    del mms
    np.save(tmp / "offsets.npy", offsets)
    (tmp / "names.json").write_text(json.dumps(names, indent=0) + "\n")
    meta = {
        "format": "bodiff_jax.prepared",
        "version": PREP_VERSION,
        "split": split,
        "num_sequences": len(names),
        "num_frames": total,
        "fps": 60.0,
        "fields": {f: [list(FIELD_SHAPES[f]), "float32"] for f in FIELDS},
        "fingerprint": fingerprint,
        "content_digest": content,
        **meta_extra,
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    for p in tmp.iterdir():  # make the data durable before it becomes visible
        with open(p, "rb") as f:
            os.fsync(f.fileno())
    fileio.replace_dir(tmp, final, aside=scratch)
    return "written"


def prepare_dataset(
    amass_root: str | os.PathLike,
    body_model,
    out_dir: str | os.PathLike,
    *,
    splits: str | os.PathLike | Mapping[str, Sequence[str]] | None = None,
    min_frames: int = MIN_FRAMES,
    progress: bool = True,
    loader=None,
    loader_tag: str = "",
) -> PrepareSummary:
    """Prepare every listed sequence of every split (resumable, atomic) -> summary.

    amass_root: the folder holding ``CMU/``, ``BioMotionLab_NTroje/`` ... (or a synthetic root).
    body_model: a BodyModel, or a path / "default" for ``load_body_model``.
    splits: see :func:`resolve_splits` (default: the root's ``splits/`` lists, else protocol 1).
    loader: path -> AmassSequence at 60 fps, raising SkipSequence / AmassFormatError for files
      to skip (default: :func:`~bodiff_jax.data.amass.load_amass_sequence`; the BVH import
      passes its own). loader_tag: what the loader does (its version and options): part of
      the cache fingerprint, so that a change redoes the cached sequences.
    Raises ValueError when the root is not a folder or none of the listed files exists.
    """
    t0 = time.perf_counter()
    root = Path(amass_root).expanduser()
    out = Path(out_dir).expanduser()
    if not root.is_dir():
        raise UserError(f"{root}: AMASS root is not a folder")
    check_no_overlap(root, out)
    lists = resolve_splits(root, splits)
    for split in lists:
        if not _SPLIT_NAME_RE.match(split) or split == "cache":
            raise UserError(f"split name {split!r}: use letters, digits, '_' and '-' (not "
                            "'cache')")
    present = sum(
        source_stamp(resolve_amass_path(root, r)) is not None
        for rels in lists.values()
        for r in rels
    )
    if present == 0:
        example = next((r for rels in lists.values() for r in rels), "<no files listed>")
        raise ValueError(
            f"{root}: none of the listed files exists (e.g. {root / example}); the AMASS root "
            "must be the folder that holds the subset folders (CMU/, BioMotionLab_NTroje/, "
            "MPI_HDM05/)"
        )
    model, model_desc = _load_body_model(body_model)
    fingerprint = body_model_fingerprint(model) + (f"+{loader_tag}" if loader_tag else "")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    with fileio.exclusive_lock(out / LOCK, f"--out {out} (bodiff prepare)"):
        return _prepare_locked(root, out, lists, model, model_desc, fingerprint,
                               min_frames=min_frames, progress=progress, t0=t0,
                               loader=loader or load_amass_sequence)


def _prepare_locked(root: Path, out: Path, lists, model, model_desc: str, fingerprint: str, *,
                    min_frames: int, progress: bool, t0: float,
                    loader=load_amass_sequence) -> PrepareSummary:
    owner = Ownership(out)
    scratch = owner.claim(SCRATCH)
    for entry in ("cache", "summary.json", *lists):  # refuse before any work
        owner.claim(entry)
    shutil.rmtree(scratch, ignore_errors=True)  # folders of killed runs (the lock is ours)
    for p in out.iterdir():  # temporaries of its own files ('.summary.json.<random>.tmp')
        if p.is_file() and not p.is_symlink() and TMP_RE.match(p.name) and any(
                p.name.startswith(f".{own}.") for own in ("summary.json", MARKER)):
            p.unlink(missing_ok=True)
    summary = PrepareSummary(out_dir=str(out), amass_root=str(root), splits={})
    for split, rels in lists.items():
        s, entries = _prepare_split(
            root, rels, split, model, fingerprint, out, min_frames=min_frames, progress=progress,
            loader=loader)
        if entries:
            s.consolidated = _consolidate(
                out,
                split,
                entries,
                fingerprint,
                {
                    "amass_root": str(root),
                    "body_model": model_desc,
                    "min_frames": min_frames,
                    "listed_digest": listed_digest(root, rels),
                },
            )
        summary.splits[split] = s
    summary.seconds = time.perf_counter() - t0
    fileio.write_json(out / "summary.json", summary.to_json())
    return summary


# ----------------------------------------------------------------------------- synthetic


def default_prepared_dir(root: str | os.PathLike) -> Path:
    """Where the prepared copy of a synthetic root lives: <cache>/prepared/<root name>."""
    root = Path(root)
    return root.parent / "prepared" / root.name


def up_to_date(root: str | os.PathLike, out: str | os.PathLike, body_model, *,
               splits: Mapping[str, Sequence[str]] | None = None,
               min_frames: int = MIN_FRAMES, loader_tag: str = "") -> bool:
    """Whether ``out`` holds every split of ``root`` prepared with this body model, list,
    loader and min_frames (nothing would be redone)."""
    fingerprint = body_model_fingerprint(body_model) + (f"+{loader_tag}" if loader_tag else "")
    return _up_to_date(Path(root), Path(out), fingerprint, min_frames, splits)


def _up_to_date(root: Path, out: Path, fingerprint: str, min_frames: int,
                splits: Mapping[str, Sequence[str]] | None = None) -> bool:
    try:
        lists = resolve_splits(root, splits)
    except ValueError:
        return False
    for split, rels in lists.items():
        meta_file = out / split / "meta.json"
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, ValueError):
            return False
        if (
            meta.get("fingerprint") != fingerprint
            or meta.get("version") != PREP_VERSION
            or meta.get("listed_digest") != listed_digest(root, rels)
            or meta.get("min_frames") != min_frames
        ):
            return False
    return True


def prepare_synthetic_default(
    *, progress: bool = True, out_dir: str | os.PathLike | None = None
) -> Path:
    """The prepared bundled synthetic set (train and test), built on first use -> out dir."""
    try:
        root = Path(synthetic.ensure_default_set(progress=progress))
        out = Path(out_dir) if out_dir is not None else default_prepared_dir(root)
        model = load_body_model("default")
        if _up_to_date(root, out, body_model_fingerprint(model), MIN_FRAMES):
            return out
        prepare_dataset(root, model, out, splits=None, progress=progress)
    except OSError as err:  # a read-only cache without the prepared set
        if err.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise
        where = err.filename or out_dir or "the cache"
        raise UserError(
            f"{where}: cannot write the bundled synthetic set ({err.strerror or err}); set "
            "BODIFF_CACHE to a writable folder, or pass a prepared --data folder") from None
    return out
