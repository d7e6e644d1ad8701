"""No import cycle between the project's modules (pipeline, shapeflow_model, flows, bench, experiments).

Imports are read with `ast`, not run. Every import counts, also one inside a function: a deferred import
is still a dependency, and a circle that works only because one side defers its import is the tangle this
test is about (both circles it was written for, flows.runtime <-> flows.server and shapeflow_model._impl.training
<-> shapeflow_model.distributed, ran through one). Only imports under `if TYPE_CHECKING:` are left out:
they never run. `from package import name` depends on `package.name` when that is a module (a submodule),
else on `package`; relative imports are resolved against the importing module.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "shapeflow_model", "flows", "bench", "experiments")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def _runtime_nodes(tree: ast.AST):
    """Every node of `tree` except those under `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                stack.extend(child.orelse)
            else:
                stack.append(child)


def imported_names(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The dotted names a module imports: modules, or the package a name is taken from."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in _runtime_nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
    return found


def import_graph() -> dict[str, set[str]]:
    """{module: the project modules it imports}."""
    modules = project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for imported in imported_names(name, path, modules):
            while imported and imported not in modules:  # `a.b.c` where c is a name in module a.b
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                targets.add(imported)
        graph[name] = targets
    return graph


def shortest_cycle(graph: dict[str, set[str]], start: str) -> list[str] | None:
    """The shortest import path from `start` back to itself (breadth first), or None."""
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for target in sorted(graph[node]):
                if target == start:
                    return [*paths[node], start]
                if target not in paths:
                    paths[target] = [*paths[node], target]
                    following.append(target)
        frontier = following
    return None


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, stack = set(), [start]
    while stack:
        for target in graph[stack.pop()] - seen:
            seen.add(target)
            stack.append(target)
    return seen


def cycles(graph: dict[str, set[str]]) -> list[tuple[list[str], list[str]]]:
    """Each tangle of modules that import one another (a strongly connected component of more than one
    module): its shortest cycle through its first module, and all its modules."""
    found, placed = [], set()
    for module in sorted(graph):
        if module in placed or module not in (ahead := reachable(graph, module)):
            continue
        tangle = sorted(m for m in ahead if module in reachable(graph, m))
        placed |= set(tangle)
        found.append((shortest_cycle(graph, module), tangle))
    return found


def test_no_import_cycle_between_the_projects_modules():
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(
        f"{' -> '.join(cycle)}  (modules in the tangle: {', '.join(tangle)})" for cycle, tangle in found
    )


def test_the_cycle_finder_sees_a_deferred_import_and_skips_type_checking(tmp_path):
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [(["a", "b", "c", "a"], ["a", "b", "c"])]
    modules = {"pkg": tmp_path / "__init__.py", "pkg.one": tmp_path / "one.py", "pkg.two": tmp_path / "two.py"}
    modules["pkg.one"].write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .two import X\n"
        "def f():\n    from . import two\n    from pkg.two import y\n"
    )
    assert imported_names("pkg.one", modules["pkg.one"], modules) == {"typing", "pkg.two"}
