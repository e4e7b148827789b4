"""Prepared splits on disk, read back: the layout `bodiff prepare` writes and its reader.

A split folder holds one ``<field>.npy`` per field (all sequences' frames concatenated),
``offsets.npy`` (S + 1,) int64 sequence boundaries, ``names.json`` and ``meta.json`` (with
the layout version). `open_split` memory-maps the arrays read-only.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FIELDS", "FIELD_SHAPES", "PREP_VERSION", "PreparedSplit", "open_split"]

PREP_VERSION = 1
FIELDS = ("x0", "sparse", "positions", "pose_aa", "head_global", "trans")
FIELD_SHAPES = {
    "x0": (22, 6),
    "sparse": (54,),
    "positions": (22, 3),
    "pose_aa": (22, 3),
    "head_global": (4, 4),
    "trans": (3,),
}


class PreparedSplit:
    """A prepared split, arrays memory-mapped read-only.

    x0 (sumT, 22, 6), sparse (sumT, 54), positions (sumT, 22, 3), pose_aa (sumT, 22, 3),
    head_global (sumT, 4, 4), trans (sumT, 3) float32; offsets (S + 1,) int64; names [S].
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        meta_file = self.folder / "meta.json"
        if not meta_file.is_file():
            raise ValueError(
                f"{self.folder}: no prepared split here (meta.json missing); run `bodiff prepare`"
            )
        try:
            self.meta = json.loads(meta_file.read_text())
            self.names: list[str] = json.loads((self.folder / "names.json").read_text())
            self.offsets = np.load(self.folder / "offsets.npy")
            for f in FIELDS:
                setattr(self, f, np.load(self.folder / f"{f}.npy", mmap_mode="r"))
        except (OSError, ValueError) as err:
            raise ValueError(
                f"{self.folder}: damaged prepared split ({err}); run `bodiff prepare` again"
            ) from None
        if self.meta.get("version") != PREP_VERSION:
            raise ValueError(
                f"{self.folder}: prepared with version {self.meta.get('version')}, "
                f"this code reads version {PREP_VERSION}; run `bodiff prepare`"
            )
        total = int(self.offsets[-1])
        for f in FIELDS:
            arr = getattr(self, f)
            if arr.shape != (total,) + FIELD_SHAPES[f]:
                raise ValueError(
                    f"{self.folder / (f + '.npy')}: shape {arr.shape}, expected "
                    f"{(total,) + FIELD_SHAPES[f]}"
                )
        if len(self.names) != len(self.offsets) - 1:
            raise ValueError(
                f"{self.folder}: {len(self.names)} names for {len(self.offsets) - 1} sequences"
            )

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    @property
    def lengths(self) -> np.ndarray:
        """(S,) frames per sequence."""
        return np.diff(self.offsets)

    def sequence(self, i: int) -> dict[str, Any]:
        """Sequence i: dict of (T, ...) array slices (memory-mapped) plus its name."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sequence {i} out of range for {n} sequences")
        i %= n
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        out: dict[str, Any] = {f: getattr(self, f)[a:b] for f in FIELDS}
        out["name"] = self.names[i]
        return out

    def __repr__(self) -> str:
        return (
            f"PreparedSplit({str(self.folder)!r}, {len(self)} sequences, {self.num_frames} frames)"
        )


def open_split(out_dir: str | os.PathLike, split: str) -> PreparedSplit:
    """The prepared split ``out_dir/<split>`` (memory-mapped)."""
    return PreparedSplit(Path(out_dir).expanduser() / split)
