"""Where a result came from: the package version and, in a source checkout, the git commit
(read from the .git folder's files: no `git` process, nothing when absent).

    provenance()  # {"package": "bodiff-jax", "version": "0.1.0", "git_commit": "0e20ce2...",
                  #  "python": "3.11.9", "jax": "0.10.2"}

`git_commit` is None outside a checkout (a wheel install) or when the .git layout cannot be
read. Uncommitted changes are not detected (that needs git itself).
"""

from __future__ import annotations

import platform
import re
from pathlib import Path

from bodiff_jax import __version__

__all__ = ["git_commit", "provenance"]

_SHA = re.compile(r"^[0-9a-f]{40}([0-9a-f]{24})?$")


def _git_dir(root: Path) -> Path | None:
    dot = root / ".git"
    if dot.is_dir():
        return dot
    if dot.is_file():  # a worktree or submodule: "gitdir: <path>"
        text = dot.read_text(encoding="utf-8", errors="replace").strip()
        if text.startswith("gitdir:"):
            path = Path(text.split(":", 1)[1].strip())
            return path if path.is_absolute() else (root / path).resolve()
    return None


def _read_ref(git_dir: Path, ref: str) -> str | None:
    common = git_dir
    if (git_dir / "commondir").is_file():  # worktrees keep branches in the main .git
        common = (git_dir / (git_dir / "commondir").read_text().strip()).resolve()
    for base in (git_dir, common):
        loose = base / ref
        if loose.is_file():
            sha = loose.read_text().strip()
            return sha if _SHA.match(sha) else None
    packed = common / "packed-refs"
    if packed.is_file():
        for line in packed.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[1] == ref and _SHA.match(parts[0]):
                return parts[0]
    return None


def git_commit(start: str | Path | None = None) -> str | None:
    """The commit checked out in the source tree holding `start` (default: this package),
    or None."""
    try:
        root = Path(start) if start is not None else Path(__file__).resolve().parents[1]
        git_dir = _git_dir(root)
        if git_dir is None or not (git_dir / "HEAD").is_file():
            return None
        head = (git_dir / "HEAD").read_text().strip()
        if head.startswith("ref:"):
            return _read_ref(git_dir, head.split(":", 1)[1].strip())
        return head if _SHA.match(head) else None  # a detached HEAD
    except (OSError, UnicodeDecodeError):
        return None


def provenance() -> dict:
    """The package version, git commit (or None), Python and JAX versions."""
    try:
        import jax

        jax_version = jax.__version__
    except ImportError:  # pragma: no cover - jax is a dependency
        jax_version = None
    return {"package": "bodiff-jax", "version": __version__, "git_commit": git_commit(),
            "python": platform.python_version(), "jax": jax_version}
