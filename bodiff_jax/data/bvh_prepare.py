"""A folder of BVH takes -> the prepared layout of AMASS (``bodiff prepare --bvh-root DIR``).

Each ``.bvh`` under the root (searched recursively) is read and placed by
:func:`bodiff_jax.data.bvh.load_bvh`, retargeted onto SMPL by
:func:`bodiff_jax.data.retarget.retarget`, resampled to 60 fps as AMASS sequences are, and
prepared by :func:`bodiff_jax.data.prepare.prepare_dataset` (the same caches, resumable and
atomic, the same split folders), so ``bodiff train`` and ``bodiff evaluate`` take it unchanged.
A file that cannot be read or placed is reported with its reason and skipped; the others are
kept.

Splits: ``<root>/splits/{train,test}_split.txt`` (paths relative to the root, one a line) when
present; otherwise one take in ten (by a hash of its path, so adding a file moves no other)
is a test take.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from bodiff_jax.data import bvh, bvh_rigs, prepare, retarget
from bodiff_jax.data.amass import TARGET_FPS, AmassFormatError, AmassSequence, read_split_file

TEST_ONE_IN = 10


def load_bvh_sequence(path: str | os.PathLike, *, scale: float | None = None, up: str = "auto",
                      joint_map: Mapping[str, str] | None = None) -> AmassSequence:
    """One BVH take as an AMASS sequence at 60 fps (poses (N, 66), trans (N, 3)): the file's
    joint motion resampled to 60 fps, then retargeted; an unreadable or unplaceable file
    raises AmassFormatError naming it and the reason."""
    try:
        scene = bvh.load_bvh(path, scale=scale, up=up, joint_map=joint_map,
                             target_fps=TARGET_FPS)
        motion = retarget.retarget(scene)
    except bvh.BvhError as err:
        raise AmassFormatError(path, err.reason) from None
    except bvh_rigs.JointMapError as err:
        raise AmassFormatError(path, str(err).removeprefix(f"{path}: ")) from None
    n = motion.pose_aa.shape[0]
    return AmassSequence(poses=motion.pose_aa.reshape(n, 66), trans=motion.trans,
                         betas=np.zeros(16), gender="neutral", source_fps=scene.source_fps,
                         source_frames=scene.source_frames, path=str(path))


def bvh_split_lists(root: str | os.PathLike) -> dict[str, list[str]]:
    """Split -> BVH paths relative to root (see the module docstring)."""
    root = Path(root)
    own = root / "splits"
    if (own / "train_split.txt").is_file() and (own / "test_split.txt").is_file():
        return {s: read_split_file(own / f"{s}_split.txt") for s in ("train", "test")}
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if p.suffix.lower() == ".bvh" and p.is_file())
    if not files:
        raise ValueError(f"{root}: no .bvh files (searched recursively)")

    def is_test(rel: str) -> bool:
        return int(hashlib.sha256(rel.encode()).hexdigest(), 16) % TEST_ONE_IN == 0

    test = [f for f in files if is_test(f)]
    if not test:  # a folder of a few takes: still one to test on
        test = files[-1:]
    train = [f for f in files if f not in test] or list(test)
    return {"train": train, "test": test}


def prepare_bvh_dataset(bvh_root: str | os.PathLike, out_dir: str | os.PathLike, *,
                        body_model="default", scale: float | None = None, up: str = "auto",
                        joint_map: Mapping[str, str] | None = None, progress: bool = True,
                        min_frames: int | None = None):
    """Prepare every BVH take under ``bvh_root`` into ``out_dir`` -> the PrepareSummary."""
    def loader(path):
        return load_bvh_sequence(path, scale=scale, up=up, joint_map=joint_map)

    tag = "bvh-" + hashlib.sha256(json.dumps(
        {"retarget": retarget.VERSION, "scale": scale, "up": up,
         "joint_map": dict(joint_map or {})}, sort_keys=True).encode()).hexdigest()[:12]
    kwargs = {} if min_frames is None else {"min_frames": min_frames}
    return prepare.prepare_dataset(bvh_root, body_model, out_dir,
                                   splits=bvh_split_lists(bvh_root), progress=progress,
                                   loader=loader, loader_tag=tag, **kwargs)
