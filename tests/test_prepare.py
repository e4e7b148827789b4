"""Preparing sequences and datasets: the arrays, resumability, atomicity, the CLI.

Runs on the fabricated AMASS tree of tests/test_amass.py (protocol-1 names, bad files) with a
fake SMPL-H model, and on a tiny synthetic set.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.commands import prepare as prepare_cmd
from bodiff_jax.data import prepare, prepare_store
from bodiff_jax.data import splits as splits_lib
from bodiff_jax.data.amass import load_amass_sequence
from bodiff_jax.geometry.skeleton import SMPL_PARENTS
from tests.fixtures_body_model import make_fake_smplh
from tests.test_amass import GOOD_TEST, GOOD_TRAIN, make_amass_tree, smooth_motion


def sixd(R):
    """First two columns: [R00, R10, R20, R01, R11, R21]."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return make_fake_smplh(tmp_path_factory.mktemp("model") / "model.npz", num_verts=60)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, model_path):
    """(tree, out, summary) of one protocol-1 prepare of the fabricated tree."""
    tree = make_amass_tree(tmp_path_factory.mktemp("amass"))
    out = tmp_path_factory.mktemp("prepared")
    summary = prepare.prepare_dataset(tree, model_path, out, progress=False)
    return tree, out, summary


def numpy_fk(local, offsets, trans):
    """Reference FK: global rotations (T,22,3,3) and positions (T,22,3), a loop over joints."""
    glob = np.zeros_like(local)
    pos = np.zeros(local.shape[:2] + (3,))
    for j, p in enumerate(SMPL_PARENTS):
        if p < 0:
            glob[:, j], pos[:, j] = local[:, j], trans + offsets[j]
        else:
            glob[:, j] = glob[:, p] @ local[:, j]
            pos[:, j] = pos[:, p] + glob[:, p] @ offsets[j]
    return glob, pos


def test_prepare_sequence_arrays(model_path):
    n = 300  # longer than one chunk (256 frames): the chunk seam is covered
    poses, trans = smooth_motion(n, 52, seed=0)
    model = load_body_model(model_path)
    got = prepare.prepare_sequence({"poses": poses, "trans": trans}, model)
    t = n - 1
    shapes = {
        "x0": (t, 22, 6),
        "sparse": (t, 54),
        "positions": (t, 22, 3),
        "head_global": (t, 4, 4),
        "pose_aa": (t, 22, 3),
        "trans": (t, 3),
    }
    assert {k: v.shape for k, v in got.items()} == shapes
    assert all(v.dtype == np.float32 for v in got.values())
    local = Rotation.from_rotvec(poses[:, :66].reshape(-1, 3)).as_matrix().reshape(n, 22, 3, 3)
    offsets = np.asarray(model.rest_offsets(None), np.float64)
    assert np.linalg.norm(offsets[0]) > 0.1  # the fake SMPL-H pelvis is off the origin
    g, pos = numpy_fk(local, offsets, trans)
    # float32 storage of values of order 1: 1e-6
    np.testing.assert_allclose(got["x0"], sixd(local[1:]), atol=1e-6)
    np.testing.assert_allclose(got["pose_aa"], poses[1:, :66].reshape(t, 22, 3), atol=1e-6)
    np.testing.assert_allclose(got["trans"], trans[1:], atol=1e-6)
    np.testing.assert_allclose(got["positions"], pos[1:], atol=1e-6)  # float32 of ~1 m values
    tracked = [15, 20, 21]
    sp = got["sparse"]
    head = got["head_global"]
    np.testing.assert_allclose(sp[:, 0:18], sixd(g[1:, tracked]).reshape(t, 18), atol=1e-6)
    vel = np.swapaxes(g[:-1, tracked], -1, -2) @ g[1:, tracked]  # inv(R_{t-1}) R_t
    np.testing.assert_allclose(sp[:, 18:36], sixd(vel).reshape(t, 18), atol=1e-6)
    np.testing.assert_allclose(sp[:, 36:45], pos[1:, tracked].reshape(t, 9), atol=1e-6)
    # differences of float64 positions, stored in float32: 1e-7 relative to ~1 cm steps
    np.testing.assert_allclose(
        sp[:, 45:54], (pos[1:] - pos[:-1])[:, tracked].reshape(t, 9), atol=1e-7
    )
    np.testing.assert_allclose(head[:, :3, 3], pos[1:, 15], atol=1e-6)
    np.testing.assert_allclose(head[:, :3, :3], g[1:, 15], atol=1e-6)
    np.testing.assert_array_equal(head[:, 3], np.tile([0, 0, 0, 1], (t, 1)))


def test_prepare_sequence_too_short():
    with pytest.raises(ValueError, match="at least 2"):
        prepare.prepare_sequence(
            {"poses": np.zeros((1, 66)), "trans": np.zeros((1, 3))}, load_body_model("default")
        )


def test_protocol1_tree_end_to_end(prepared, model_path):
    tree, out, summary = prepared
    train, test = summary.splits["train"], summary.splits["test"]
    assert (train.prepared, train.reused, test.prepared) == (3, 0, 2)
    skipped = dict(train.skipped)
    assert set(skipped) == {
        "CMU/142/142_09_poses.npz",
        "CMU/142/142_22_poses.npz",
        "CMU/22_23_Rory/shape.npz",
        "BioMotionLab_NTroje/rub098/0023_throwing_hard2_poses.npz",
    }
    assert "NaN" in skipped["CMU/142/142_09_poses.npz"]
    assert "shape.npz" in skipped["CMU/22_23_Rory/shape.npz"]
    assert dict(test.skipped) == {
        "BioMotionLab_NTroje/rub098/0004_motorcycle_poses.npz": "30 frames at 60 fps (fewer than 42)"
    }
    assert len(train.missing) == train.listed - 7
    text = summary.format()
    assert "train: 3 sequences" in text and "skipped CMU/142/142_09_poses.npz" in text
    split = splits_lib.open_split(out, "train")
    assert split.names == GOOD_TRAIN and len(split) == 3
    # HDM05 140 @ 120 -> 70, BMLrub 120 @ 100 -> 72, CMU 90 @ 60; minus frame 0 each
    np.testing.assert_array_equal(split.lengths, [69, 71, 89])
    assert split.num_frames == 229 and split.x0.shape == (229, 22, 6)
    assert isinstance(split.x0, np.memmap)
    model = load_body_model(model_path)
    want = prepare.prepare_sequence(load_amass_sequence(tree / GOOD_TRAIN[1]), model)
    got = split.sequence(1)
    assert got["name"] == GOOD_TRAIN[1]
    for k, v in want.items():
        np.testing.assert_array_equal(got[k], v)
    test_split = splits_lib.open_split(out, "test")
    assert test_split.names == GOOD_TEST and test_split.num_frames == 64 + 50
    meta = json.loads((out / "train" / "meta.json").read_text())
    assert meta["num_frames"] == 229 and meta["body_model"] == str(model_path)
    assert json.loads((out / "summary.json").read_text())["splits"]["train"]["prepared"] == 3


def test_resume_redoes_nothing_and_cleans_tmp(prepared, model_path, monkeypatch):
    tree, out, _ = prepared
    stale = out / "cache" / "train" / ".CMU__142__142_04_poses.npz.4242.tmp"
    stale.write_bytes(b"half a file")
    scratch = out / prepare_store.SCRATCH  # where prepare's own half-written split folders live
    (scratch / "train.tmp-4242").mkdir(parents=True)
    (scratch / "train.tmp-4242" / "x0.npy").write_bytes(b"half")
    foreign = out / ".train.tmp-4242"  # looks like a temporary, but prepare never made it
    foreign.mkdir()
    (foreign / "x0.npy").write_bytes(b"the user's")
    before = {
        p: p.stat().st_mtime_ns for p in (out / "cache").rglob("*") if p.is_file() and p != stale
    }

    def no_loading(path):
        raise AssertionError(f"{path} was read again")

    monkeypatch.setattr(prepare, "load_amass_sequence", no_loading)
    summary = prepare.prepare_dataset(tree, model_path, out, progress=False)
    train = summary.splits["train"]
    assert (train.prepared, train.reused, len(train.skipped)) == (0, 3, 4)
    assert train.consolidated == "up to date" and summary.splits["test"].reused == 2
    assert not stale.exists() and not (scratch / "train.tmp-4242").exists()
    assert (foreign / "x0.npy").read_bytes() == b"the user's"
    after = {p: p.stat().st_mtime_ns for p in (out / "cache").rglob("*") if p.is_file()}
    assert after == before


def test_interrupted_writes_leave_no_partial_output(tmp_path, model_path, monkeypatch):
    tree = make_amass_tree(tmp_path / "amass")
    out = tmp_path / "out"
    splits = {"train": GOOD_TRAIN[:2], "test": GOOD_TEST[:1]}
    prepare.prepare_dataset(tree, model_path, out, splits=splits, progress=False)
    old = splits_lib.open_split(out, "train")
    old_x0 = np.array(old.x0)
    # a source file changes: its sequence and the split arrays are redone ...
    src = tree / GOOD_TRAIN[0]
    os.utime(src, ns=(src.stat().st_atime_ns, src.stat().st_mtime_ns + 10**9))
    real_save = np.save

    def killed(*args, **kwargs):  # ... and the run dies while writing the split arrays
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        prepare.prepare_dataset(tree, model_path, out, splits=splits, progress=False)
    monkeypatch.setattr(np, "save", real_save)
    # the visible split is the previous, complete one; the half-written one is hidden
    np.testing.assert_array_equal(splits_lib.open_split(out, "train").x0, old_x0)
    assert [p.name for p in (out / prepare_store.SCRATCH).iterdir() if p.name.startswith("train.tmp-")]

    real_savez = np.savez

    def dies_midway(file, **arrays):  # a sequence cache killed halfway through writing
        file.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    src2 = tree / GOOD_TRAIN[1]
    os.utime(src2, ns=(src2.stat().st_atime_ns, src2.stat().st_mtime_ns + 10**9))
    monkeypatch.setattr(np, "savez", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        prepare.prepare_dataset(tree, model_path, out, splits=splits, progress=False)
    monkeypatch.setattr(np, "savez", real_savez)
    cache = out / "cache" / "train"
    # the interrupted write removed its temporary (a SIGKILL would leave it for the next run
    # to delete: test_resume_redoes_nothing_and_cleans_tmp)
    assert not any(p.name.endswith(".tmp") for p in cache.iterdir())
    summary = prepare.prepare_dataset(tree, model_path, out, splits=splits, progress=False)
    assert summary.splits["train"].prepared == 1 and summary.splits["train"].reused == 1
    assert not any(p.name.endswith(".tmp") for p in cache.iterdir())
    hidden = {p.name for p in out.iterdir() if p.name.startswith(".")}
    assert hidden <= {prepare_store.MARKER, prepare_store.LOCK, prepare_store.SCRATCH}
    assert not list((out / prepare_store.SCRATCH).iterdir())
    np.testing.assert_array_equal(splits_lib.open_split(out, "train").x0, old_x0)


def test_another_body_model_redoes_the_cache(tmp_path, model_path):
    tree = make_amass_tree(tmp_path / "amass")
    splits = {"train": GOOD_TRAIN[2:], "test": GOOD_TEST[:1]}
    a = prepare.prepare_dataset(tree, model_path, tmp_path / "o", splits=splits, progress=False)
    # the default skeleton differs from the fake SMPL-H one (pelvis rest position)
    b = prepare.prepare_dataset(tree, "default", tmp_path / "o", splits=splits, progress=False)
    assert a.splits["train"].prepared == b.splits["train"].prepared == 1
    c = prepare.prepare_dataset(tree, "default", tmp_path / "o", splits=splits, progress=False)
    assert c.splits["train"].reused == 1


def test_synthetic_set_end_to_end(tmp_path):
    from bodiff_jax.data.synthetic import motion_set as synthetic

    root = synthetic.write_synthetic_set(tmp_path / "synth", num_train=3, num_test=2, seed=0)
    summary = prepare.prepare_dataset(root, "default", tmp_path / "out", progress=False)
    assert summary.splits["train"].listed == 3 and summary.splits["test"].listed == 2
    for split in ("train", "test"):
        s = summary.splits[split]
        assert s.num_sequences + len(s.skipped) == s.listed and not s.missing
    train = splits_lib.open_split(tmp_path / "out", "train")
    assert np.isfinite(train.x0).all() and np.isfinite(train.sparse).all()


def test_prepare_synthetic_default_is_cached(tmp_path, monkeypatch):
    from bodiff_jax.data.synthetic import motion_set as synthetic

    root = synthetic.write_synthetic_set(
        tmp_path / "cache" / "synth", num_train=3, num_test=2, seed=1
    )
    monkeypatch.setattr(synthetic, "ensure_default_set", lambda **kwargs: root)
    out = prepare.prepare_synthetic_default(progress=False)
    assert out == tmp_path / "cache" / "prepared" / "synth"
    assert len(splits_lib.open_split(out, "train")) >= 1

    def no_work(*args, **kwargs):
        raise AssertionError("prepared again")

    monkeypatch.setattr(prepare, "prepare_dataset", no_work)
    assert prepare.prepare_synthetic_default(progress=False) == out


def test_cli_prepares_the_tree(prepared, model_path, tmp_path, capsys):
    tree, _, _ = prepared
    argv = [
        "--amass-root",
        str(tree),
        "--body-model",
        str(model_path),
        "--out",
        str(tmp_path / "o"),
        "--quiet",
    ]
    assert prepare_cmd.main(argv) == 0
    text = capsys.readouterr().out
    assert "train: 3 sequences" in text and "skipped CMU/22_23_Rory/shape.npz" in text
    assert len(splits_lib.open_split(tmp_path / "o", "test")) == 2


def test_cli_synthetic(tmp_path, monkeypatch, capsys):
    from bodiff_jax.data.synthetic import motion_set as synthetic

    root = synthetic.write_synthetic_set(tmp_path / "synth", num_train=3, num_test=2, seed=2)
    monkeypatch.setattr(synthetic, "ensure_default_set", lambda **kwargs: root)
    assert prepare_cmd.main(["--synthetic", "--quiet"]) == 0
    assert "train: " in capsys.readouterr().out
    assert len(splits_lib.open_split(tmp_path / "prepared" / "synth", "test")) >= 1
    assert prepare_cmd.main(["--synthetic", "--amass-root", str(root)]) == 2


@pytest.mark.parametrize(
    "argv,message",
    [
        ([], "--amass-root"),
        (
            ["--amass-root", "{tmp}/nowhere", "--body-model", "default", "--out", "{tmp}/o"],
            "not a folder",
        ),
        (
            ["--amass-root", "{tmp}/root", "--body-model", "default", "--out", "{tmp}/o"],
            "none of the listed files",
        ),
        (["--amass-root", "{tree}", "--out", "{tmp}/o"], "--body-model"),
        (["--amass-root", "{tree}", "--body-model", "{tmp}/no.npz", "--out", "{tmp}/o"], "no.npz"),
        (
            [
                "--amass-root",
                "{tree}",
                "--body-model",
                "default",
                "--out",
                "{tmp}/o",
                "--splits",
                "{tmp}",
            ],
            "train_split.txt",
        ),
    ],
)
def test_cli_user_errors(prepared, tmp_path, capsys, argv, message):
    tree = prepared[0]
    (tmp_path / "root").mkdir()
    argv = [a.format(tmp=tmp_path, tree=tree) for a in argv]
    assert prepare_cmd.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_open_split_errors(tmp_path):
    with pytest.raises(ValueError, match="run `bodiff prepare`"):
        splits_lib.open_split(tmp_path, "train")
