"""The bundled real-motion set: what the bundle holds, and its rebuild from a dataset repo."""

from __future__ import annotations

import subprocess

import numpy as np

from bodiff_jax.data import bandai
from tests.bvh_fixtures import fabricate


def test_the_bundle_is_complete_licensed_and_split_by_take():
    path = bandai.bundle_path()
    assert path.stat().st_size < 25_000_000
    assert (path.parent / "LICENSE-BandaiNamco.txt").read_text().startswith(
        "Attribution-NonCommercial 4.0 International")
    z = bandai.read_bundle()
    n = len(z["names"])
    assert z["offsets"][0] == 0 and z["offsets"][-1] == z["pose"].shape[0] == \
        z["trans"].shape[0] and np.all(np.diff(z["offsets"]) > 0)
    assert z["pose"].shape[1:] == (22, 3) and z["pose"].dtype == np.float16
    assert np.all(np.isfinite(z["pose"])) and np.all(np.isfinite(z["trans"]))
    assert len(set(z["names"])) == n  # a take is in one split only
    assert all(len(h) == 64 and int(h, 16) >= 0 for h in z["sha256"])
    assert len(str(z["source_commit"])) == 40
    split, style = z["split"], z["style"]
    held = set(style[split == "heldout"])
    assert held == {"old", "elderly"} and not held & set(style[split != "heldout"])
    assert {"train", "test", "heldout"} == set(split)
    # every content of both datasets is trained on
    assert set(z["content"][split == "train"]) == set(z["content"])
    # the test split mixes contents from its first takes on (the demo evaluates the first 40)
    first = [c for c, s in zip(z["content"], split) if s == "test"][:40]
    assert len(set(first)) >= 8
    # feet on the floor: the trans of a standing person is a pelvis height, not the capture
    # volume's offsets (0.6-1.2 m over every frame)
    assert 0.6 < float(np.median(z["trans"][:, 2])) < 1.2


def _fake_dataset_repo(tmp_path):
    """A git repository laid out like the Bandai Namco one, with five small takes."""
    repo = tmp_path / "repo"
    for ds, takes in ((1, [("walk", "normal", 1), ("bow", "old", 1)]),
                      (2, [("run", "active", 1), ("run", "active", 2), ("walk", "elderly", 1)])):
        folder = repo / f"dataset/Bandai-Namco-Research-Motiondataset-{ds}/data"
        folder.mkdir(parents=True)
        for i, (content, style, take) in enumerate(takes):
            fabricate(folder / f"dataset-{ds}_{content}_{style}_{take:03d}.bvh", rig="bandai",
                      rest="bones_x", positions="absolute", top_root=True, frames=50,
                      seed=10 * ds + i)
    (repo / "dataset/Bandai-Namco-Research-Motiondataset-1/LICENSE").write_text(
        "Attribution-NonCommercial 4.0 International\n")
    git = ["git", "-C", str(repo), "-c", "user.email=t@t", "-c", "user.name=t"]
    subprocess.run(git[:3] + ["init", "-q"], check=True)
    subprocess.run(git + ["add", "-A"], check=True)
    subprocess.run(git + ["commit", "-qm", "data"], check=True)
    return repo


def test_rebuild_from_a_dataset_repository_and_prepare(tmp_path, monkeypatch):
    from bodiff_jax.data import prepare
    from bodiff_jax.data.splits import open_split

    repo = _fake_dataset_repo(tmp_path)
    out = bandai.build(str(repo), tmp_path / "bundle" / bandai.BUNDLE, per_cell=8,
                       say=lambda m: None)
    z = bandai.read_bundle(out)
    assert sorted(z["names"]) == sorted([
        "dataset-1_bow_old_001", "dataset-1_walk_normal_001", "dataset-2_run_active_001",
        "dataset-2_run_active_002", "dataset-2_walk_elderly_001"])
    assert {str(n): str(s) for n, s in zip(z["names"], z["split"])}[
        "dataset-2_walk_elderly_001"] == "heldout"
    assert len(str(z["source_commit"])) == 40
    # the retargeted takes hold their source's motion: 50 frames at 30 fps each
    assert np.all(np.diff(z["offsets"]) == 50)
    assert (out.parent / "LICENSE-BandaiNamco.txt").is_file()
    monkeypatch.setattr(bandai, "bundle_path", lambda: out)
    root = bandai.ensure_real_set(tmp_path / "root", progress=False)
    lists = bandai.real_splits(root)
    assert set(lists) == {"train", "test", "heldout"} or set(lists) == {"train", "heldout"}
    summary = prepare.prepare_dataset(root, "default", tmp_path / "prepared", splits=lists,
                                      progress=False)
    assert summary.num_sequences == 5
    held = open_split(tmp_path / "prepared", "heldout")
    assert len(held) == 2 and held.sequence(0)["x0"].shape == (98, 22, 6)  # 99 frames at 60
