"""Atomic file output: every file the project writes appears whole or not at all.

Each writer puts the data in a temporary file in the destination's folder, gives it the mode a
plain ``open(path, "w")`` would (``mkstemp`` makes 0600), then ``os.replace``s it over the
destination. A crash, a ``KeyboardInterrupt`` or an exception inside ``write`` leaves the
previous file untouched and removes the temporary one.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from bodiff_jax.errors import UserError

__all__ = [
    "ArrayFileError",
    "LockHeld",
    "atomic_path",
    "atomic_write",
    "check_array_file",
    "dir_mode",
    "exclusive_lock",
    "file_mode",
    "replace_dir",
    "write_bytes",
    "write_json",
    "write_npz",
    "write_text",
]


def _umask() -> int:
    mask = os.umask(0)  # the only way to read it is to set it
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a newly created regular file gets under the current umask (e.g. 0o644)."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """The mode a new folder gets under the current umask (e.g. 0o755; ``mkdtemp`` makes 0700)."""
    return 0o777 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    For writers that insist on a file name (matplotlib, PIL, ``np.savez``). ``suffix`` is kept
    at the end of the temporary name so format-by-extension writers pick the right format.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{suffix}")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a binary file object; the result lands at ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    return path


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """``data`` written atomically to ``path`` (parents created) -> the path."""
    return atomic_write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """UTF-8 text written atomically -> the path."""
    return write_bytes(path, text.encode("utf-8"))


def _jsonable(obj: Any) -> Any:
    import dataclasses

    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    return obj


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 1) -> Path:
    """JSON (numpy scalars/arrays, paths and dataclasses made plain), written atomically."""
    return write_text(path, json.dumps(_jsonable(obj), indent=indent) + "\n")


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], *,
              compressed: bool = False) -> Path:
    """``np.savez`` (or ``savez_compressed``) of ``arrays``, written atomically."""
    save = np.savez_compressed if compressed else np.savez
    return atomic_write(path, lambda f: save(f, **{k: np.asarray(v) for k, v in arrays.items()}))


def replace_dir(tmp: str | os.PathLike, final: str | os.PathLike, *,
                aside: str | os.PathLike | None = None) -> Path:
    """Move the finished folder ``tmp`` to ``final`` (same file system), replacing what is
    there: the old folder is moved aside first and put back if the move fails, then removed.
    aside: the folder (same file system) that holds the old folder meanwhile (default:
    ``final``'s parent), e.g. a scratch folder its owner can clean after a kill."""
    tmp, final = Path(tmp), Path(final)
    if not final.exists():
        os.replace(tmp, final)
        return final
    parent = Path(aside) if aside is not None else final.parent
    parent.mkdir(parents=True, exist_ok=True)
    trash = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=parent))
    os.replace(final, trash / final.name)
    try:
        os.replace(tmp, final)
    except BaseException:
        os.replace(trash / final.name, final)  # the previous folder stays in place
        raise
    finally:
        shutil.rmtree(trash, ignore_errors=True)
    return final


# ----------------------------------------------------------------------------- locks


class LockHeld(UserError):
    """Another live process holds the lock (its pid in ``pid``, None if unknown)."""

    def __init__(self, path: Path, pid: int | None, what: str):
        self.path, self.pid = path, pid
        holder = f"process {pid}" if pid is not None else "another process"
        super().__init__(f"{what} is in use by {holder} (lock {path}); wait for it to finish "
                         "or stop it")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _read_lock_pid(path: Path) -> int | None:
    try:
        return int(json.loads(path.read_text()).get("pid"))
    except (OSError, ValueError, TypeError, AttributeError):
        return None


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike, what: str = "this folder") -> Iterator[Path]:
    """Hold an exclusive lock on ``path`` (created; holds our pid) for the ``with`` block.

    Raises LockHeld naming the holder's pid when a live process holds it. The lock is an
    ``fcntl.flock`` on the file, released by the kernel when its holder dies (SIGKILL
    included), so a stale lock file of a dead process is simply taken over. Where ``flock`` is
    unavailable (not POSIX) the pid in the file decides: a live pid refuses, a dead one is
    taken over."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        fcntl = None
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise LockHeld(path, _read_lock_pid(path), what) from None
        else:  # pragma: no cover
            pid = _read_lock_pid(path)
            if pid is not None and pid != os.getpid() and _pid_alive(pid):
                raise LockHeld(path, pid, what)
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps({"pid": os.getpid()}) + "\n").encode())
        try:
            yield path
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # a released lock names no holder
    finally:
        os.close(fd)  # releases the flock


# ----------------------------------------------------------------------------- array headers


class ArrayFileError(UserError):
    """An .npy / .npz whose header does not fit the file (or holds pickled objects)."""

    def __init__(self, path, reason: str, key: str | None = None):
        self.path, self.reason, self.key = str(path), reason, key
        where = f" (key {key!r})" if key is not None else ""
        super().__init__(f"{self.path}{where}: {reason}")


# A deflated member cannot expand by more than about 1032:1.
_MAX_DEFLATE_RATIO = 1100


def _check_npy_stream(f: IO[bytes], available: int, path, key: str | None) -> None:
    """Reads the .npy header at f's position; raises ArrayFileError when the array it
    describes needs more than ``available`` bytes, or holds Python objects."""
    fmt = np.lib.format
    start = f.tell()
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, _fortran, dtype = fmt.read_array_header_1_0(f, max_header_size=10000)
        elif version == (2, 0):
            shape, _fortran, dtype = fmt.read_array_header_2_0(f, max_header_size=10000)
        else:  # 3.0 (UTF-8 field names): numpy's own reader has no public name for it
            from numpy.lib import _format_impl

            shape, _fortran, dtype = _format_impl._read_array_header(
                f, version, max_header_size=10000)
    except (ValueError, EOFError, OSError) as err:
        raise ArrayFileError(path, f"not a readable .npy header ({err})", key) from None
    header = f.tell() - start
    if dtype.hasobject:
        raise ArrayFileError(path, f"holds Python objects (dtype {dtype}, shape {shape}): "
                             "pickled data is never loaded", key)
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    have = max(available - header, 0)
    if need > have:
        raise ArrayFileError(path, f"header claims shape {tuple(shape)} {dtype} ({need:,} "
                             f"bytes) but the file holds {have:,} bytes of data (damaged or "
                             "crafted header)", key)


def check_array_file(path: str | os.PathLike) -> None:
    """Checks an .npy or .npz file's array headers against its size before anything is
    allocated: raises ArrayFileError naming the file, the key and the claimed shape when an
    array would need more bytes than the file holds, or holds pickled objects. Files that are
    neither (no .npy magic, not a zip) are left to the caller's loader."""
    import zipfile

    path = Path(path)
    with open(path, "rb") as f:
        magic = f.read(6)
        f.seek(0)
        if magic == b"\x93NUMPY":
            _check_npy_stream(f, os.fstat(f.fileno()).st_size, path, None)
            return
    if not zipfile.is_zipfile(path):
        return
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                key = info.filename[:-4]
                if (info.compress_type != zipfile.ZIP_STORED
                        and info.file_size > _MAX_DEFLATE_RATIO * max(info.compress_size, 1)):
                    raise ArrayFileError(path, f"member claims {info.file_size:,} bytes from "
                                         f"{info.compress_size:,} compressed (damaged or "
                                         "crafted)", key)
                if info.compress_type == zipfile.ZIP_STORED and info.file_size > info.compress_size:
                    raise ArrayFileError(path, f"member claims {info.file_size:,} bytes, "
                                         f"stores {info.compress_size:,}", key)
                with zf.open(info) as m:
                    _check_npy_stream(m, info.file_size, path, key)
    except (zipfile.BadZipFile, EOFError) as err:
        raise ArrayFileError(path, f"not a readable .npz ({type(err).__name__}: {err})") from None
    except (RuntimeError, NotImplementedError) as err:  # encrypted / unsupported members
        raise ArrayFileError(path, f"not a readable .npz ({err})") from None
