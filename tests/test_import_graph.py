"""The import graph of bodiff_jax/, built from the source with `ast` (nothing is imported):
no import circle, and no function-local import of a project module outside the command
layer (`cli.py`, `commands/`) unless it is marked as deferring a heavy optional dependency.

docs/ARCHITECTURE.md describes the layers this keeps apart.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "bodiff_jax"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE
# The command layer imports its subcommands and their libraries lazily (fast `bodiff --help`).
LAZY_OK = ("bodiff_jax.cli", "bodiff_jax.commands")
DEFER_MARK = "defer"  # a comment on the import line or the line above: "# defer: <why>"
# Modules whose function-local imports are let be for now (none).
LEFT_FOR_LATER: tuple[str, ...] = ()


def module_names(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the package."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(module: str, path: Path, modules: dict[str, Path]):
    """[(target module, line, inside a function)] of the project imports in `path`
    (imports under `if TYPE_CHECKING:` do not run and are left out)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []

    def target(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    def visit(node, in_function: bool):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                continue
            local = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                      ast.Lambda))
            names: list[str] = []
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    parts = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    base = ".".join(parts + ([base] if base else []))
                # `from a.b import c`: the module a.b.c when there is one, else a.b
                names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
                         for alias in child.names]
            for name in names:
                if name == PACKAGE or name.startswith(PACKAGE + "."):
                    dest = target(name)
                    if dest and dest != module:
                        found.append((dest, child.lineno, in_function))
            visit(child, local)

    visit(ast.parse(path.read_text(), str(path)), False)
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module -> the project modules it imports, at module level or in a function."""
    modules = module_names(root)
    return {m: {dest for dest, _, _ in imports_of(m, p, modules)} for m, p in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return sorted(out)


def test_the_package_has_no_import_circle():
    found = cycles(import_graph())
    assert not found, "import circles (each a set of modules that import each other):\n" + (
        "\n".join(" <-> ".join(c) for c in found))


def test_no_function_local_project_imports_outside_the_command_layer():
    modules = module_names()
    bad = []
    for module, path in modules.items():
        if module.startswith(LAZY_OK) or module in LEFT_FOR_LATER:
            continue
        lines = path.read_text().splitlines()
        for dest, line, in_function in imports_of(module, path, modules):
            context = " ".join(lines[max(line - 2, 0): line]).lower()
            if in_function and DEFER_MARK not in context:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line} imports {dest}")
    assert not bad, "function-local imports of project modules:\n" + "\n".join(bad)


def test_the_checker_sees_a_circle_and_a_local_import(tmp_path):
    """The graph test can fail: a two-module circle through a function-local import."""
    pkg = tmp_path / PACKAGE
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from bodiff_jax.sub import b\n")
    (pkg / "a.py").write_text("from bodiff_jax.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from bodiff_jax import a\n    return a\n")
    (pkg / "c.py").write_text("from . import a\nif TYPE_CHECKING:\n    from bodiff_jax import c\n")
    graph = import_graph(pkg)
    assert graph["bodiff_jax.a"] == {"bodiff_jax.sub.b"}
    assert graph["bodiff_jax.sub.b"] == {"bodiff_jax.a"}
    assert graph["bodiff_jax.c"] == {"bodiff_jax.a"}  # relative import; TYPE_CHECKING skipped
    assert cycles(graph) == [["bodiff_jax.a", "bodiff_jax.sub.b"]]
    modules = module_names(pkg)
    assert imports_of("bodiff_jax.sub.b", modules["bodiff_jax.sub.b"], modules) == [
        ("bodiff_jax.a", 2, True)]


# The layers of docs/ARCHITECTURE.md: each module's group, and the groups each may import
# (within a group anything, the circle test keeping it acyclic). A folder names the group of
# its modules; a module named on its own (the longest prefix wins) overrides its folder's.
GROUPS: dict[str, tuple[str, ...]] = {
    "core": (
        "bodiff_jax", "bodiff_jax.errors", "bodiff_jax.machine", "bodiff_jax.provenance",
        "bodiff_jax.geometry", "bodiff_jax.io.fileio", "bodiff_jax.training.distributed",
        "bodiff_jax.inference.tracker_fit", "bodiff_jax.inference.smoothing",
        "bodiff_jax.evaluation.metrics", "bodiff_jax.evaluation.published"),
    "io": ("bodiff_jax.data", "bodiff_jax.vr", "bodiff_jax.io", "bodiff_jax.evaluation.fid"),
    "models": ("bodiff_jax.models",),
    "diffusion": ("bodiff_jax.diffusion",),
    "config": ("bodiff_jax.config", "bodiff_jax.configs"),
    "pipeline": ("bodiff_jax.inference", "bodiff_jax.training.losses",
                 "bodiff_jax.training.checkpoint", "bodiff_jax.evaluation.eval_report",
                 "bodiff_jax.io.convert"),
    "apps": ("bodiff_jax.training", "bodiff_jax.evaluation", "bodiff_jax.runs"),
    "commands": ("bodiff_jax.cli", "bodiff_jax.__main__", "bodiff_jax.commands"),
}
MAY_IMPORT: dict[str, set[str]] = {
    "core": set(),
    "io": {"core"},
    "models": {"core"},
    "diffusion": {"core"},
    "config": {"core", "models", "diffusion"},
    "pipeline": {"core", "io", "models", "diffusion", "config"},
    "apps": {"core", "io", "models", "diffusion", "config", "pipeline"},
    "commands": {"core", "io", "models", "diffusion", "config", "pipeline", "apps"},
}


# One io module the config layer may import besides: the one that defines a config dataclass
# of the data section (DataConfig.augment is a data.augment.AugmentConfig); it imports core only.
CONFIG_MAY_IMPORT_IO = ("bodiff_jax.data.augment",)


def group_of(module: str) -> str:
    """The group whose longest prefix names `module`."""
    best, found = -1, None
    for group, prefixes in GROUPS.items():
        for prefix in prefixes:
            hit = module == prefix or (prefix != PACKAGE and module.startswith(prefix + "."))
            if hit and len(prefix) > best:
                best, found = len(prefix), group
    assert found is not None, f"{module} belongs to no layer of docs/ARCHITECTURE.md"
    return found


def test_every_import_goes_to_its_own_or_a_lower_layer():
    bad = []
    for module, deps in import_graph().items():
        group = group_of(module)
        bad += [f"{module} ({group}) imports {dep} ({group_of(dep)})" for dep in sorted(deps)
                if group_of(dep) != group and group_of(dep) not in MAY_IMPORT[group]
                and not (group == "config" and dep in CONFIG_MAY_IMPORT_IO)]
    assert not bad, "imports against the layers of docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_the_library_never_imports_the_experiment_scripts():
    bad = []
    for module, path in module_names().items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{module}:{node.lineno} imports {n}" for n in names
                    if n == "experiments" or n.startswith("experiments.")]
    assert not bad, bad
