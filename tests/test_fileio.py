"""bodiff_jax.io.fileio: atomic writers (mode, no leftovers, old content kept on failure)."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bodiff_jax.io import fileio


@pytest.fixture
def umask_027():
    """A umask other than the common 022, so that a mode taken from it cannot pass by luck."""
    old = os.umask(0o027)
    try:
        yield 0o027
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_modes_follow_the_umask(umask_027):
    assert fileio.file_mode() == 0o640
    assert fileio.dir_mode() == 0o750


@pytest.mark.parametrize("writer", ["bytes", "text", "json", "npz", "path"])
def test_a_write_has_the_umask_mode_and_leaves_no_temporary(tmp_path, umask_027, writer):
    target = tmp_path / "sub" / f"out.{writer}"  # a missing parent folder is created
    if writer == "bytes":
        fileio.write_bytes(target, b"\x00\x01")
    elif writer == "text":
        fileio.write_text(target, "héllo\n")
    elif writer == "json":
        fileio.write_json(target, {"a": 1})
    elif writer == "npz":
        fileio.write_npz(target, {"a": np.arange(3)})
    else:
        with fileio.atomic_path(target, suffix=".png") as tmp:
            assert tmp.parent == target.parent and tmp.name.endswith(".png")
            tmp.write_bytes(b"png")
    assert target.is_file()
    assert _mode(target) == 0o640  # mkstemp alone would give 0600
    assert sorted(p.name for p in target.parent.iterdir()) == [target.name]


def test_write_text_is_utf8(tmp_path):
    path = fileio.write_text(tmp_path / "t.txt", "héllo")
    assert path == tmp_path / "t.txt"
    assert path.read_bytes() == "héllo".encode()


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_a_failing_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, error):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old content")

    def write(f):
        f.write(b"half of the new cont")
        raise error("died while writing")

    with pytest.raises(error, match="died while writing"):
        fileio.atomic_write(target, write)
    assert target.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]


def test_a_failing_atomic_path_keeps_the_old_file(tmp_path):
    target = tmp_path / "fig.png"
    target.write_bytes(b"old")
    with pytest.raises(ValueError), fileio.atomic_path(target) as tmp:
        tmp.write_bytes(b"new")
        raise ValueError("the writer failed")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["fig.png"]


def test_a_failed_first_write_creates_nothing(tmp_path):
    def write(f):
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write(tmp_path / "new.bin", write)
    assert list(tmp_path.iterdir()) == []


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Options:
    steps: int = 5
    where: Path = Path("/tmp/x")
    weights: tuple = (1.0, 2.0)


def test_write_json_makes_numpy_paths_and_dataclasses_plain(tmp_path):
    obj = {
        "f32": np.float32(0.5),
        "i64": np.int64(7),
        "flag": np.bool_(True),
        "array": np.arange(6, dtype=np.int32).reshape(2, 3),
        "path": Path("runs") / "a",
        "options": _Options(),
        "nested": [{"x": np.float64(1.25)}, (np.int8(3),)],
        3: "int key",
    }
    path = fileio.write_json(tmp_path / "r.json", obj)
    back = json.loads(path.read_text())
    assert back == {
        "f32": 0.5,
        "i64": 7,
        "flag": True,
        "array": [[0, 1, 2], [3, 4, 5]],
        "path": "runs/a",
        "options": {"steps": 5, "where": "/tmp/x", "weights": [1.0, 2.0]},
        "nested": [{"x": 1.25}, [3]],
        "3": "int key",
    }
    assert type(back["i64"]) is int and type(back["flag"]) is bool
    assert path.read_text().endswith("\n")


@pytest.mark.parametrize("compressed", [False, True])
def test_write_npz_round_trips(tmp_path, compressed):
    rng = np.random.default_rng(0)
    arrays = {
        "x": rng.standard_normal((4, 22, 6)).astype(np.float32),
        "offsets": np.array([0, 3, 7], np.int64),
        "name": np.asarray("CMU/01"),
        "listed": [1.5, 2.5],  # not an array: written as np.asarray of it
    }
    path = fileio.write_npz(tmp_path / "a.npz", arrays, compressed=compressed)
    assert path == tmp_path / "a.npz"
    with np.load(path, allow_pickle=False) as z:
        assert sorted(z.files) == sorted(arrays)
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], np.asarray(v))  # exact: a lossless format
            assert z[k].dtype == np.asarray(v).dtype
    with zipfile.ZipFile(path) as zf:
        kinds = {info.compress_type for info in zf.infolist()}
    assert kinds == {zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED}


def test_replace_dir_swaps_a_folder_and_leaves_nothing_aside(tmp_path):
    final, tmp = tmp_path / "set", tmp_path / "set.tmp"
    tmp.mkdir()
    (tmp / "a").write_text("first")
    fileio.replace_dir(tmp, final)  # no previous folder
    assert (final / "a").read_text() == "first" and not tmp.exists()
    tmp.mkdir()
    (tmp / "b").write_text("second")
    fileio.replace_dir(tmp, final)
    assert sorted(p.name for p in final.iterdir()) == ["b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]  # old copy removed


def test_replace_dir_puts_the_old_folder_back_when_the_move_fails(tmp_path):
    final = tmp_path / "set"
    final.mkdir()
    (final / "a").write_text("old")
    with pytest.raises(FileNotFoundError):
        fileio.replace_dir(tmp_path / "missing", final)
    assert (final / "a").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]
