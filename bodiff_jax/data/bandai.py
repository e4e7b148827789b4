"""The bundled real-motion set: Bandai Namco Research motion datasets 1 and 2, on SMPL.

Professional optical motion capture of one studio (Bandai Namco Research Inc., CC BY-NC 4.0,
see ``real/LICENSE-BandaiNamco.txt``): dataset 1 has 175 takes in 17 contents (walking in four
directions, running, dashing, bowing, waving, guiding, calling, kicking, punching, slashing,
dancing) and 15 styles; dataset 2 has 2,902 takes in 10 contents (walking, turning while
walking, running, waving and raising one or both hands) and 7 styles, all at 30 fps.

The bundle (``real/bandai_smpl.npz``, under 25 MB) holds every take of dataset 1 and a
stratified share of dataset 2 (the same number of takes from each content x style cell),
retargeted onto the SMPL body by :mod:`bodiff_jax.data.retarget` and stored at the source's
30 fps: ``pose`` (N, 22, 3) float16 axis-angle (0.05 degree steps), ``trans`` (N, 3) float32
metres, ``offsets`` (S + 1,) take boundaries, and per take its ``names``, ``dataset``,
``content``, ``style``, ``split`` and the ``sha256`` of the source BVH; ``source_commit`` is
the dataset repository's commit. Splits, by take: ``heldout`` = every take of the elderly
style (dataset 2 "elderly", dataset 1 "old"), never trained on; ``test`` = one take in eight of
each remaining content x style cell; ``train`` = the rest.

Rebuild it from a clone (or a bare mirror) of the dataset repository::

    python -m bodiff_jax.data.bandai build --git-dir PATH/TO/Bandai-Namco-Research-Motiondataset

:func:`ensure_real_set` expands the bundle into an AMASS-layout folder in the cache (one .npz a
take, the split lists in ``splits/``) on first use; :func:`prepare_real_default` prepares it
like any AMASS root.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from importlib import resources
from pathlib import Path

import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.data import bvh, prepare, retarget
from bodiff_jax.data.amass import read_split_file
from bodiff_jax.data.synthetic.motion_set import default_synthetic_root
from bodiff_jax.geometry.skeleton import JOINT_NAMES

BUNDLE = "bandai_smpl.npz"
SET_VERSION = 1
HELDOUT_STYLES = {1: "old", 2: "elderly"}
TEST_EVERY = 8
MAX_BYTES = 24_500_000
_REPO_DIRS = {1: "dataset/Bandai-Namco-Research-Motiondataset-1/data",
              2: "dataset/Bandai-Namco-Research-Motiondataset-2/data"}


def bundle_path() -> Path:
    """The path of the bundled real-motion set inside the installed package."""
    return Path(str(resources.files("bodiff_jax.data") / "real" / BUNDLE))


# ----------------------------------------------------------------------------- building


def _git(git_dir: str, *args: str, data: bytes | None = None) -> bytes:
    return subprocess.run(["git", f"--git-dir={git_dir}", *args], input=data, check=True,
                          capture_output=True).stdout


def _git_dir(path: str) -> str:
    p = Path(path)
    return str(p / ".git") if (p / ".git").exists() else str(p)


def _takes(git_dir: str) -> list[dict]:
    names = _git(git_dir, "ls-tree", "-r", "--name-only", "HEAD").decode().split("\n")
    out = []
    for rel in names:
        for ds, folder in _REPO_DIRS.items():
            if rel.startswith(folder + "/") and rel.endswith(".bvh"):
                stem = rel.rsplit("/", 1)[1][: -len(".bvh")]
                _, content, style, take = stem.split("_")
                out.append({"path": rel, "name": stem, "dataset": ds, "content": content,
                            "style": style, "take": int(take)})
    return sorted(out, key=lambda t: t["name"])


def select_takes(takes: list[dict], per_cell: int) -> list[dict]:
    """Every dataset-1 take and the first ``per_cell`` takes of each dataset-2 content x style
    cell; the split of each (see the module docstring)."""
    cells: dict[tuple, list[dict]] = defaultdict(list)
    for t in takes:
        cells[(t["dataset"], t["content"], t["style"])].append(t)
    chosen = []
    for (ds, _, style), members in sorted(cells.items()):
        members = sorted(members, key=lambda t: t["take"])
        if ds == 2:
            members = members[:per_cell]
        for i, t in enumerate(members):
            if style == HELDOUT_STYLES[ds]:
                split = "heldout"
            elif ds == 1:  # one or two takes a cell: one take in eight of the content, by name
                split = "test" if int(hashlib.sha256(t["name"].encode()).hexdigest(), 16) % \
                    TEST_EVERY == 0 else "train"
            else:
                split = "test" if i % TEST_EVERY == TEST_EVERY - 1 else "train"
            chosen.append({**t, "split": split})
    return chosen


def build(git_dir: str, out: str | os.PathLike | None = None, *, per_cell: int | None = None,
          max_bytes: int = MAX_BYTES, say=print) -> Path:
    """Retarget the dataset's takes and write the bundle (atomic). per_cell: dataset-2 takes a
    content x style cell (None: as many as fit ``max_bytes``)."""
    git_dir = _git_dir(git_dir)
    commit = _git(git_dir, "rev-parse", "HEAD").decode().strip()
    takes = _takes(git_dir)
    if not takes:
        raise ValueError(f"{git_dir}: no dataset BVH files under {list(_REPO_DIRS.values())}")
    say(f"{len(takes)} takes at commit {commit}")
    licence = _git(git_dir, "show", f"HEAD:{_REPO_DIRS[1].rsplit('/', 1)[0]}/LICENSE")
    motions: dict[str, tuple] = {}
    t0 = time.time()
    n_cell = 41 if per_cell is None else per_cell  # dataset 2 has at most ~41 takes a cell
    absent = []
    for i, t in enumerate(select_takes(takes, n_cell)):
        try:
            text = _git(git_dir, "show", f"HEAD:{t['path']}")
        except subprocess.CalledProcessError:  # a partial mirror lists blobs it does not hold
            absent.append(t["name"])
            continue
        scene = bvh.load_bvh(t["path"], text=text.decode("utf-8", "replace"))
        m = retarget.retarget(scene)
        motions[t["name"]] = (m, hashlib.sha256(text).hexdigest(), scene)
        if i % 200 == 0:
            say(f"  {i} takes retargeted ({time.time() - t0:.0f} s)")
    if absent:
        say(f"{len(absent)} takes absent from {git_dir}, left out: {', '.join(absent)}")
    takes = [t for t in takes if t["name"] in motions]
    frames = sum(m.pose_aa.shape[0] for m, _, _ in motions.values())
    if per_cell is None:
        per_cell = n_cell
        while per_cell > 1:
            chosen = select_takes(takes, per_cell)
            est = sum(motions[t["name"]][0].pose_aa.shape[0] for t in chosen) * 126
            if est <= max_bytes:
                break
            per_cell -= 1
    chosen = select_takes(takes, per_cell)
    say(f"{len(chosen)} takes chosen ({per_cell} a dataset-2 cell) of {len(motions)} "
        f"retargeted ({frames} frames)")
    order = _interleave(chosen)
    pose = np.concatenate([motions[t["name"]][0].pose_aa for t in order]).astype(np.float16)
    trans = np.concatenate([motions[t["name"]][0].trans for t in order]).astype(np.float32)
    lengths = [motions[t["name"]][0].pose_aa.shape[0] for t in order]
    err = np.stack([motions[t["name"]][0].error_cm for t in order])
    err_scaled = np.stack([motions[t["name"]][0].error_scaled_cm for t in order])
    arrays = {
        "pose": pose, "trans": trans,
        "offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        "names": np.asarray([t["name"] for t in order]),
        "dataset": np.asarray([t["dataset"] for t in order], np.int8),
        "content": np.asarray([t["content"] for t in order]),
        "style": np.asarray([t["style"] for t in order]),
        "split": np.asarray([t["split"] for t in order]),
        "sha256": np.asarray([motions[t["name"]][1] for t in order]),
        "retarget_error_cm": err.astype(np.float32),
        "retarget_error_scaled_cm": err_scaled.astype(np.float32),
        "fps": np.asarray(30.0), "source_commit": np.asarray(commit),
        "absent": np.asarray(sorted(absent), dtype=str),
        "version": np.asarray(SET_VERSION), "retarget_version": np.asarray(retarget.VERSION),
    }
    target = Path(out) if out is not None else bundle_path()
    target.parent.mkdir(parents=True, exist_ok=True)
    fileio.write_npz(target, arrays, compressed=True)
    fileio.write_bytes(target.parent / "LICENSE-BandaiNamco.txt", licence)
    size = target.stat().st_size
    by_split = {s: sum(1 for t in order if t["split"] == s) for s in ("train", "test", "heldout")}
    say(f"wrote {target}: {size / 1e6:.1f} MB, {len(order)} takes {by_split}, "
        f"{pose.shape[0]} frames = {pose.shape[0] / 30 / 3600:.2f} h at 30 fps")
    for what, e in (("as they are", err), ("source scaled to SMPL's size", err_scaled)):
        say(f"retarget error by SMPL joint, cm, pelvis-centred, {what}: " + ", ".join(
            f"{n} {v:.1f}" for n, v in zip(JOINT_NAMES, np.nanmean(e, axis=0))))
    return target


def _interleave(chosen: list[dict]) -> list[dict]:
    """Takes ordered so that every prefix mixes the contents and styles (round robin over the
    content x style cells), within each split."""
    cells: dict[tuple, list[dict]] = defaultdict(list)
    for t in chosen:
        cells[(t["content"], t["style"])].append(t)
    out, round_ = [], 0
    while len(out) < len(chosen):
        for key in sorted(cells):
            if round_ < len(cells[key]):
                out.append(cells[key][round_])
        round_ += 1
    return out


# ----------------------------------------------------------------------------- using it


def read_bundle(path: str | os.PathLike | None = None) -> dict[str, np.ndarray]:
    """The bundled set's arrays by name (FileNotFoundError with the rebuild command when
    it is missing)."""
    path = Path(path) if path is not None else bundle_path()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the bundled real-motion set is missing (rebuild it: "
                                "python -m bodiff_jax.data.bandai build --git-dir DIR)")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def default_real_root() -> Path:
    """The cache folder the bundled real set is unpacked and prepared into."""
    return default_synthetic_root().parent / f"real_bandai_v{SET_VERSION}"


def ensure_real_set(root: str | os.PathLike | None = None, *, progress: bool = True) -> Path:
    """The bundle expanded into an AMASS-layout root (cached; redone when the bundle changes):
    ``<split>/<take>.npz`` (poses (N, 66), trans, mocap_framerate 30, gender neutral) and
    ``splits/{train,test,heldout}_split.txt``."""
    src = bundle_path()
    root = Path(root) if root is not None else default_real_root()
    stamp = {"bundle_size": src.stat().st_size if src.is_file() else None,
             "bundle_mtime_ns": src.stat().st_mtime_ns if src.is_file() else None,
             "version": SET_VERSION}
    manifest = root / "manifest.json"
    try:
        if json.loads(manifest.read_text()) == stamp:
            return root
    except (OSError, ValueError):
        pass
    data = read_bundle(src)
    if progress:
        print(f"expanding the bundled real-motion set into {root}", file=sys.stderr)
    lists: dict[str, list[str]] = defaultdict(list)
    offsets = data["offsets"]
    for i, name in enumerate(data["names"]):
        a, b = int(offsets[i]), int(offsets[i + 1])
        split = str(data["split"][i])
        rel = f"{split}/{name}.npz"
        pose = data["pose"][a:b].astype(np.float64).reshape(b - a, 66)
        fileio.write_npz(root / rel, {
            "poses": pose, "trans": data["trans"][a:b].astype(np.float64),
            "betas": np.zeros(16), "gender": np.asarray("neutral"),
            "mocap_framerate": np.asarray(float(data["fps"]))})
        lists[split].append(rel)
    for split, rels in lists.items():
        fileio.write_text(root / "splits" / f"{split}_split.txt", "\n".join(rels) + "\n")
    fileio.write_json(manifest, stamp)
    return root


def real_splits(root: Path) -> dict[str, list[str]]:
    """Split name -> the sequence names listed under root/splits (train, test, heldout)."""
    return {s: read_split_file(root / "splits" / f"{s}_split.txt")
            for s in ("train", "test", "heldout") if (root / "splits" / f"{s}_split.txt").is_file()}


def prepare_real_default(*, progress: bool = True, out_dir: str | os.PathLike | None = None
                         ) -> Path:
    """The prepared bundled real set (train, test, heldout), built on first use -> out dir."""
    root = ensure_real_set(progress=progress)
    out = Path(out_dir) if out_dir is not None else prepare.default_prepared_dir(root)
    model = load_body_model("default")
    if prepare.up_to_date(root, out, model, splits=real_splits(root)):
        return out
    prepare.prepare_dataset(root, model, out, splits=real_splits(root), progress=progress)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bodiff_jax.data.bandai",
                                description="Rebuild the bundled real-motion set.")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="retarget the dataset and write the bundle")
    b.add_argument("--git-dir", required=True, help="the dataset repository (clone or mirror)")
    b.add_argument("--out", default=None, help=f"default: the package's real/{BUNDLE}")
    b.add_argument("--per-cell", type=int, default=None,
                   help="dataset-2 takes a content x style cell (default: as many as fit)")
    args = p.parse_args(argv)
    build(args.git_dir, args.out, per_cell=args.per_cell)
    return 0


if __name__ == "__main__":
    sys.exit(main())
