"""Reliability of `bodiff prepare`: it deletes only what it wrote, cache names never
collide, a crafted or unreadable file is one skip (not a fatal error, not a permanent skip when
the cause is transient), two runs on one --out exclude each other, and messages say what is
wrong with a path."""

from __future__ import annotations

import io
import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bodiff_jax.io import fileio
from bodiff_jax.commands import prepare as prepare_cmd
from bodiff_jax.data import prepare, prepare_store
from bodiff_jax.data import splits as splits_lib
from bodiff_jax.data.amass import AmassFormatError, load_amass_sequence
from bodiff_jax.errors import UserError
from tests.test_amass import amass_file


def _tree(root: Path, names: list[str], frames: int = 50) -> dict[str, list[str]]:
    for i, rel in enumerate(names):
        amass_file(root / rel, frames, 60, seed=i + 1)
    return {"train": list(names), "test": []}


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# ----------------------------------------------------------------------------- finding 1


def test_out_equal_to_the_amass_root_is_refused_and_nothing_is_deleted(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["train/a_poses.npz", "test/b_poses.npz"])
    before = _snapshot(root)
    with pytest.raises(UserError, match="AMASS root itself"):
        prepare.prepare_dataset(root, "default", root, splits=splits, progress=False)
    with pytest.raises(UserError, match="inside the AMASS root"):
        prepare.prepare_dataset(root, "default", root / "train" / "p", splits=splits,
                                progress=False)
    with pytest.raises(UserError, match="contains the AMASS root"):
        prepare.prepare_dataset(root, "default", tmp_path, splits=splits, progress=False)
    assert _snapshot(root) == before


def test_entries_prepare_did_not_write_are_never_replaced(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/a_poses.npz"])
    out = tmp_path / "out"
    (out / "train").mkdir(parents=True)
    (out / "train" / "mine.npz").write_bytes(b"the user's file")
    with pytest.raises(UserError, match="not written by bodiff prepare"):
        prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert (out / "train" / "mine.npz").read_bytes() == b"the user's file"
    # look-alike temporaries of another program survive a successful run
    (out / "train" / "mine.npz").unlink()
    (out / "train").rmdir()
    (out / ".notes.tmp").write_text("keep")
    (out / ".train.old-abc").mkdir()
    (out / ".train.old-abc" / "x").write_text("keep")
    (out / ".test.tmp-1").mkdir()
    prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert (out / ".notes.tmp").read_text() == "keep"
    assert (out / ".train.old-abc" / "x").read_text() == "keep"
    assert (out / ".test.tmp-1").is_dir()
    owned = json.loads((out / prepare_store.MARKER).read_text())["owned"]
    assert "train" in owned and ".notes.tmp" not in owned
    # its own output it replaces freely (a changed source: the split is rewritten)
    src = root / "CMU/a_poses.npz"
    os.utime(src, ns=(src.stat().st_atime_ns, src.stat().st_mtime_ns + 10**9))
    s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert s.splits["train"].consolidated == "written"


def test_cli_refuses_the_root_as_out_with_rc_2(tmp_path, capsys):
    root = tmp_path / "amass"
    _tree(root, ["train/a_poses.npz"])
    (root / "splits").mkdir()
    (root / "splits" / "train_split.txt").write_text("train/a_poses.npz\n")
    (root / "splits" / "test_split.txt").write_text("")
    before = _snapshot(root)
    rc = prepare_cmd.main(["--amass-root", str(root), "--body-model", "default",
                           "--out", str(root), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "AMASS root" in err and "Traceback" not in err
    assert _snapshot(root) == before


# ----------------------------------------------------------------------------- finding 2


@pytest.mark.parametrize("a, b", [("CMU/x y_poses.npz", "CMU/x_y_poses.npz"),
                                  ("CMU/a+b_poses.npz", "CMU/a_b_poses.npz"),
                                  ("A/B_poses.npz", "A__B_poses.npz")])
def test_cache_names_are_unique(a, b):
    assert prepare_store.safe_name(a) != prepare_store.safe_name(b)
    assert prepare_store.safe_name(a).startswith(prepare_store.safe_name(a).rsplit("-", 1)[0])


def test_colliding_readable_names_keep_both_sequences(tmp_path):
    root = tmp_path / "amass"
    names = ["CMU/x y_poses.npz", "CMU/x_y_poses.npz"]
    splits = _tree(root, names)  # equal lengths, different motion
    out = tmp_path / "out"
    s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert s.splits["train"].prepared == 2
    split = splits_lib.open_split(out, "train")
    a, b = split.sequence(0), split.sequence(1)
    assert (a["name"], b["name"]) == tuple(names)
    assert not np.array_equal(a["x0"], b["x0"])
    for i, rel in enumerate(names):
        want = prepare.prepare_sequence(load_amass_sequence(root / rel),
                                        prepare._load_body_model("default")[0])
        np.testing.assert_array_equal(split.sequence(i)["x0"], want["x0"])


# ----------------------------------------------------------------------------- finding 5


def _crafted_header(shape=(10**12, 156)) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\0" * 64


def test_crafted_npy_header_is_refused_before_allocation(tmp_path):
    f = tmp_path / "sparse.npy"
    f.write_bytes(_crafted_header((10**12, 54)))
    with pytest.raises(fileio.ArrayFileError, match=r"sparse\.npy.*\(1000000000000, 54\)"):
        fileio.check_array_file(f)
    z = tmp_path / "seq_poses.npz"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("poses.npy", _crafted_header())
        zf.writestr("trans.npy", _crafted_header((10, 3)))
    with pytest.raises(AmassFormatError, match=r"seq_poses\.npz.*poses.*1000000000000"):
        load_amass_sequence(z)


def test_crafted_file_is_skipped_by_prepare_on_every_run(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/good_poses.npz"])
    with zipfile.ZipFile(root / "CMU/bomb_poses.npz", "w") as zf:
        zf.writestr("poses.npy", _crafted_header())
    splits["train"].append("CMU/bomb_poses.npz")
    out = tmp_path / "out"
    for _ in range(2):
        s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
        assert s.splits["train"].num_sequences == 1
        (rel, reason), = s.splits["train"].skipped
        assert rel == "CMU/bomb_poses.npz" and "1000000000000" in reason


# ----------------------------------------------------------------------------- finding 6


def test_a_transient_read_error_is_not_remembered_as_a_skip(tmp_path, monkeypatch):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/a_poses.npz", "CMU/b_poses.npz"])
    out = tmp_path / "out"
    real_check = fileio.check_array_file

    def denied(path):
        if Path(path).name == "b_poses.npz":
            raise PermissionError(13, "Permission denied", str(path))
        return real_check(path)

    monkeypatch.setattr(fileio, "check_array_file", denied)
    s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    (rel, reason), = s.splits["train"].skipped
    assert rel == "CMU/b_poses.npz" and "PermissionError" in reason and "next run" in reason
    monkeypatch.setattr(fileio, "check_array_file", real_check)
    s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert s.splits["train"].skipped == [] and s.splits["train"].prepared == 1


# ----------------------------------------------------------------------------- finding 11


def test_a_second_run_on_one_out_is_refused_naming_the_holder(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/a_poses.npz"])
    out = tmp_path / "out"
    out.mkdir()
    with fileio.exclusive_lock(out / prepare_store.LOCK), pytest.raises(
            UserError, match=f"process {os.getpid()}"):
        prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert not (out / "train").exists()
    # a lock file left by a dead process is taken over
    (out / prepare_store.LOCK).write_text(json.dumps({"pid": 2**22 + 12345}))
    s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert s.splits["train"].prepared == 1


# ----------------------------------------------------------------------------- finding 14


def test_messages_say_what_is_wrong_with_a_path(tmp_path):
    folder = tmp_path / "dir_poses.npz"
    folder.mkdir()
    with pytest.raises(AmassFormatError, match="is a folder"):
        load_amass_sequence(folder)
    loop = tmp_path / "loop_poses.npz"
    loop.symlink_to(loop)
    with pytest.raises(AmassFormatError, match="symbolic link loop"):
        load_amass_sequence(loop)
    pickled = tmp_path / "pickled_poses.npz"
    np.savez(pickled, poses=np.array([{"a": 1}], dtype=object), trans=np.zeros((1, 3)))
    with pytest.raises(AmassFormatError, match=r"pickled_poses\.npz.*poses.*objects"):
        load_amass_sequence(pickled)


def test_prepare_reports_a_symlink_loop_as_such_not_as_missing(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/a_poses.npz"])
    (root / "CMU/loop_poses.npz").symlink_to(root / "CMU/loop_poses.npz")
    splits["train"].append("CMU/loop_poses.npz")
    s = prepare.prepare_dataset(root, "default", tmp_path / "out", splits=splits, progress=False)
    assert s.splits["train"].missing == []
    assert s.splits["train"].skipped == [("CMU/loop_poses.npz", "symbolic link loop")]


def test_sample_input_with_a_crafted_header_names_file_and_shape(tmp_path):
    from bodiff_jax.commands.sample import read_input

    f = tmp_path / "sparse.npy"
    f.write_bytes(_crafted_header((10**12, 54)))
    with pytest.raises(ValueError, match=r"sparse\.npy.*\(1000000000000, 54\)"):
        read_input(f, None)
    z = tmp_path / "sparse.npz"
    np.savez(z, sparse=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"sparse\.npz.*'sparse'.*objects"):
        read_input(z, None)


def test_temporaries_of_its_own_files_are_cleaned_others_kept(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/a_poses.npz"])
    out = tmp_path / "out"
    prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    own = out / ".summary.json.k1ll3d.tmp"  # what a kill inside fileio.write_json leaves
    own.write_text("{")
    other = out / ".notes.txt.abc.tmp"
    other.write_text("keep")
    prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert not own.exists() and other.read_text() == "keep"


def test_output_of_an_earlier_version_without_marker_is_adopted(tmp_path):
    root = tmp_path / "amass"
    splits = _tree(root, ["CMU/a_poses.npz"])
    out = tmp_path / "out"
    prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    (out / prepare_store.MARKER).unlink()  # as an earlier version left it: its summary.json, meta.json
    (out / prepare_store.LOCK).unlink()
    shutil.rmtree(out / prepare_store.SCRATCH)
    src = root / "CMU/a_poses.npz"
    os.utime(src, ns=(src.stat().st_atime_ns, src.stat().st_mtime_ns + 10**9))
    s = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert s.splits["train"].consolidated == "written"
    assert "train" in json.loads((out / prepare_store.MARKER).read_text())["owned"]
