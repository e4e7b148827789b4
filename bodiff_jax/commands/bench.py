"""`bodiff bench`: run a benchmark script of benchmarks/ by name.

    bodiff bench --list                  # the benchmarks and what each measures
    bodiff bench sampler --quick         # = python benchmarks/sampler.py --quick
    bodiff bench sampler --help          # that benchmark's own options

Everything after the name goes to the script unchanged. The scripts live in the source
checkout (benchmarks/ beside bodiff_jax/), or in $BODIFF_BENCHMARKS; they print their figures
and the machine they ran on. The exit status is the script's.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path


def benchmarks_dir() -> Path | None:
    env = os.environ.get("BODIFF_BENCHMARKS")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[2] / "benchmarks")
    for c in candidates:
        if c.is_dir():
            return c
    return None


def available(folder: Path) -> dict[str, str]:
    """name -> the first line of the script's docstring (read without importing it)."""
    out = {}
    for path in sorted(folder.glob("*.py")):
        if path.name.startswith("_"):
            continue
        try:
            doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
        except (SyntaxError, OSError, UnicodeDecodeError):
            doc = ""
        out[path.stem] = doc.strip().splitlines()[0] if doc.strip() else ""
    return out


def _usage(folder: Path | None) -> str:
    lines = ["usage: bodiff bench NAME [ARGS ...] | --list", "", __doc__.strip(), ""]
    if folder is None:
        lines.append("No benchmarks/ folder found (it is in the source checkout; or set "
                     "BODIFF_BENCHMARKS).")
    else:
        names = available(folder)
        lines.append(f"benchmarks in {folder}:")
        width = max((len(n) for n in names), default=4)
        lines += [f"  {n:<{width}}  {d}" for n, d in names.items()] or ["  (none)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    folder = benchmarks_dir()
    if not argv or argv[0] in ("-h", "--help", "--list", "help"):
        print(_usage(folder))
        return 0
    name, rest = argv[0], argv[1:]
    if folder is None:
        print("bodiff bench: no benchmarks/ folder found (run from a source checkout or set "
              "BODIFF_BENCHMARKS)", file=sys.stderr)
        return 2
    name = name.removesuffix(".py")
    script = folder / f"{name}.py"
    if not script.is_file():
        names = ", ".join(available(folder)) or "none"
        print(f"bodiff bench: unknown benchmark {name!r} (available: {names})",
              file=sys.stderr)
        return 2
    env = dict(os.environ)
    root = str(folder.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                else "")
    return subprocess.call([sys.executable, str(script), *rest], cwd=root, env=env)


if __name__ == "__main__":
    sys.exit(main())
