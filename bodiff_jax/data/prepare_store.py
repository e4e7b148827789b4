"""The output folder of `bodiff prepare` (see `bodiff_jax.data.prepare` for its layout): file
names of cached sequences, the ownership marker (what prepare wrote and may therefore replace),
atomic cache files, and the stamps and digests that decide whether a cached sequence is still
valid (source file size and mtime, the body model's fingerprint, the preprocessing version).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.data.amass import resolve_amass_path
from bodiff_jax.data.splits import PREP_VERSION
from bodiff_jax.errors import UserError

TMP_RE = re.compile(r"^\..*\.tmp$")
MARKER = ".bodiff-prepare.json"
LOCK = ".bodiff-prepare.lock"
SCRATCH = ".bodiff-prepare.tmp"
_MARKER_FORMAT = "bodiff_jax.prepare-out"


def safe_name(relpath: str) -> str:
    """'CMU/142/142_19_poses.npz' -> 'CMU__142__142_19_poses-<10 hex>': a flat, portable
    file name, unique by construction (the suffix is a hash of the exact relative path, so
    'x y_poses.npz' and 'x_y_poses.npz', 'a+b' and 'a_b', 'A/B' and 'A__B' never share one)."""
    stem = relpath.removesuffix(".npz")
    readable = re.sub(r"[^A-Za-z0-9._-]", "_", stem.strip("/").replace("/", "__"))[:120]
    tag = hashlib.sha256(relpath.encode("utf-8", "surrogateescape")).hexdigest()[:10]
    return f"{readable}-{tag}"


def write_sequence_cache(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Atomic against a killed process (no fsync: a cache file damaged by a power cut fails
    to load and is simply redone, and fsync per sequence costs more than preparing it)."""
    with fileio.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def remove_stale_tmp(folder: Path) -> int:
    """Delete the temporary files ('.<name>.*.tmp') of killed runs in one of prepare's own
    cache folders (never called on a folder the marker does not list)."""
    removed = 0
    if not folder.is_dir():
        return 0
    for p in folder.iterdir():
        if TMP_RE.match(p.name) and p.is_file() and not p.is_symlink():
            p.unlink(missing_ok=True)
            removed += 1
    return removed


# ----------------------------------------------------------------------------- ownership


def _is_legacy_summary(path: Path) -> bool:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(d, dict) and {"out_dir", "amass_root", "splits"} <= set(d)


def _is_own_split(folder: Path) -> bool:
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and meta.get("format") == "bodiff_jax.prepared"


class Ownership:
    """The marker file of an output folder: the entries (top-level names) prepare wrote and
    may therefore replace or delete. Anything else in the folder is never touched."""

    def __init__(self, out: Path):
        self.out = out
        self.path = out / MARKER
        self.owned: set[str] = set()
        if self.path.exists():
            try:
                d = json.loads(self.path.read_text())
                if d.get("format") != _MARKER_FORMAT:
                    raise ValueError(f"format {d.get('format')!r}")
                self.owned = {str(x) for x in d["owned"]}
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
                raise UserError(
                    f"{self.path}: unreadable ownership marker ({err}); delete it only if "
                    f"everything in {out} may be replaced") from None
        # entries listed but gone (a run killed between claiming and writing) are dropped
        self.owned = {e for e in self.owned if (out / e).exists() or (out / e).is_symlink()}
        self._legacy = not self.path.exists() and _is_legacy_summary(out / "summary.json")

    def claim(self, entry: str) -> Path:
        """out/entry, now listed as prepare's own; raises UserError when it exists and is not."""
        target = self.out / entry
        if entry in self.owned:
            if target.is_symlink():
                raise UserError(f"{target}: is a symbolic link; prepare writes only real "
                                "folders it created (remove the link or choose another --out)")
            return target
        if target.exists() or target.is_symlink():
            legacy = self._legacy and not target.is_symlink() and (
                (entry == "cache" and target.is_dir())
                or (entry == "summary.json" and target.is_file())
                or (target.is_dir() and _is_own_split(target)))
            if not legacy:
                raise UserError(
                    f"{target} exists and was not written by bodiff prepare (not listed in "
                    f"{self.path}): refusing to replace it; choose an empty or new --out")
        self.owned.add(entry)
        fileio.write_json(self.path, {"format": _MARKER_FORMAT, "version": 1,
                                      "owned": sorted(self.owned)})
        return target


def check_no_overlap(root: Path, out: Path) -> None:
    r, o = root.resolve(), out.resolve()
    if o == r:
        raise UserError(f"--out {out} is the AMASS root itself: choose a folder outside it")
    if r in o.parents:
        raise UserError(f"--out {out} lies inside the AMASS root {root}: choose a folder "
                        "outside it")
    if o in r.parents:
        raise UserError(f"--out {out} contains the AMASS root {root}: choose a folder that "
                        "does not hold the source files")


def source_stamp(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return [int(st.st_size), int(st.st_mtime_ns)]


def digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def listed_digest(root: Path, relpaths: Sequence[str]) -> str:
    """A hash of the listed files and their (size, mtime): changes when any source does."""
    return digest([[r, source_stamp(resolve_amass_path(root, r))] for r in relpaths])


def body_model_fingerprint(body_model) -> str:
    """A short hash of what the preprocessing uses from a body model (rest offsets, rest
    joints): cached sequences of another model are redone."""
    import jax

    with jax.enable_x64(True):
        offsets = np.asarray(body_model.rest_offsets(None), np.float64)  # (22, 3)
        if hasattr(body_model, "rest_joints"):  # (Jm, 3): the body joints at zero pose
            rest = np.asarray(body_model.rest_joints(None), np.float64)[:22]
        else:
            rest = np.asarray(body_model.joints(np.zeros((1, 22, 3)), np.zeros((1, 3))))
    h = hashlib.sha256()
    for a in (offsets, rest):
        h.update(np.round(a, 7).astype(np.float64).tobytes())
    return f"{h.hexdigest()[:16]}-v{PREP_VERSION}"
