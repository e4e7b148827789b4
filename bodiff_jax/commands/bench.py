"""`bodiff bench`: run a benchmark script of benchmarks/ by name.

    bodiff bench --list                  # the benchmarks and what each measures
    bodiff bench sampler --quick         # = python benchmarks/sampler.py --quick
    bodiff bench sampler --help          # that benchmark's own options

Everything after the name goes to the script unchanged. The scripts live in the source
checkout (benchmarks/ beside bodiff_jax/, or ./benchmarks), or in $BODIFF_BENCHMARKS; a wheel
install does not carry them (they import the checkout's helpers and write
benchmarks/results/): clone the repository to run them. A benchmark is a script of that folder
with a `if __name__ == "__main__":` block; helper modules are not listed. They print their
figures and the machine they ran on. The exit status is the script's; `bodiff bench` without a
name prints the list and exits with status 2, `--list` exits with 0 (2 when none is found).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

from bodiff_jax.errors import UserError

NOT_FOUND = ("no benchmarks/ folder found: the benchmark scripts are in the source checkout "
             "(git clone the repository and run `bodiff bench` inside it) or in the folder "
             "$BODIFF_BENCHMARKS names")


def benchmarks_dir() -> Path | None:
    env = os.environ.get("BODIFF_BENCHMARKS")
    if env:
        return Path(env) if Path(env).is_dir() else None
    for c in (Path(__file__).resolve().parents[2] / "benchmarks", Path.cwd() / "benchmarks"):
        if c.is_dir() and any(c.glob("*.py")):
            return c
    return None


def _is_script(tree: ast.Module) -> bool:
    """A top-level `if __name__ == "__main__":` block."""
    for node in tree.body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Compare):
            names = [n.id for n in ast.walk(node.test) if isinstance(n, ast.Name)]
            consts = [n.value for n in ast.walk(node.test) if isinstance(n, ast.Constant)]
            if "__name__" in names and "__main__" in consts:
                return True
    return False


def available(folder: Path) -> dict[str, str]:
    """name -> the first line of the script's docstring (read without importing it)."""
    out = {}
    for path in sorted(folder.glob("*.py")):
        if path.name.startswith("_"):
            continue
        try:
            tree = ast.parse(path.read_text(encoding="utf-8"))
        except (SyntaxError, OSError, UnicodeDecodeError):
            continue
        if not _is_script(tree) or path.stem.endswith("_reference"):
            continue  # a helper module (e.g. the PyTorch reference network)
        doc = (ast.get_docstring(tree) or "").strip()
        out[path.stem] = doc.splitlines()[0] if doc else ""
    return out


def _usage(folder: Path | None) -> str:
    lines = ["usage: bodiff bench NAME [ARGS ...] | --list", "", __doc__.strip(), ""]
    if folder is None:
        lines.append(NOT_FOUND + ".")
    else:
        names = available(folder)
        lines.append(f"benchmarks in {folder}:")
        width = max((len(n) for n in names), default=4)
        lines += [f"  {n:<{width}}  {d}" for n, d in names.items()] or ["  (none)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """`bodiff bench`: exit status 0, or 2 with one line on stderr for a user error."""
    from bodiff_jax.commands import _common

    return _common.run_command("bodiff bench", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    folder = benchmarks_dir()
    if not argv:
        print(_usage(folder), file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help", "help"):
        print(_usage(folder))
        return 0
    if argv[0] == "--list":
        print(_usage(folder))
        return 0 if folder is not None and available(folder) else 2
    name, rest = argv[0], argv[1:]
    if folder is None:
        raise UserError(NOT_FOUND)
    name = name.removesuffix(".py")
    names = available(folder)
    if name not in names:
        raise UserError(f"unknown benchmark {name!r} (available: {', '.join(names) or 'none'})")
    script = folder / f"{name}.py"
    env = dict(os.environ)
    root = str(folder.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                else "")
    return subprocess.call([sys.executable, str(script), *rest], cwd=root, env=env)


if __name__ == "__main__":
    sys.exit(main())
