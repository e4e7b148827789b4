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

__all__ = [
    "atomic_path",
    "atomic_write",
    "dir_mode",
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


def replace_dir(tmp: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Move the finished folder ``tmp`` to ``final`` (same file system), replacing what is
    there: the old folder is moved aside first and put back if the move fails, then removed."""
    tmp, final = Path(tmp), Path(final)
    if not final.exists():
        os.replace(tmp, final)
        return final
    trash = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
    os.replace(final, trash / final.name)
    try:
        os.replace(tmp, final)
    except BaseException:
        os.replace(trash / final.name, final)  # the previous folder stays in place
        raise
    finally:
        shutil.rmtree(trash, ignore_errors=True)
    return final
