"""The import graph of the two packages, read from the source (ast), not from what Python happens to load.

Every import statement counts, the function-local ones too: a function-local import hides a cycle from
the interpreter (the module is complete by the time the function runs) but not from a reader, who has to
understand both modules to change either.  So `renderer/` and `service/` each have no cycle among their
modules, and the renderer, which is a library, never imports the service or the benchmarks.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("renderer", "service")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    modules = {}
    for package in (*PACKAGES, "bench"):
        for path in sorted((ROOT / package).rglob("*.py")):
            modules[module_name(path)] = path
    return modules


def imported_names(path: Path, name: str) -> set[str]:
    """Every absolute dotted name the module at `path` imports, wherever the statement is (module level,
    function, class, `if TYPE_CHECKING`); `from x import y` yields `x.y` (y may be a submodule or a name in
    x, which the caller resolves), relative imports resolved against the module's package.  The parent
    packages Python initialises on the way to a submodule are not counted: every submodule of a package
    would otherwise be in a cycle with an `__init__` that imports it."""
    is_package = path.name == "__init__.py"
    package = name.split(".") if is_package else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                assert len(base) == len(package) - (node.level - 1), f"{name}: relative import above the top"
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            found.update(prefix if alias.name == "*" else f"{prefix}.{alias.name}" for alias in node.names)
    return found


def import_graph() -> dict[str, set[str]]:
    """Module -> the project's modules it imports (a name resolves to the longest module it names)."""
    modules = all_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for imported in imported_names(path, name):
            parts = imported.split(".")
            while parts and ".".join(parts) not in modules:
                parts.pop()
            if parts:
                target = ".".join(parts)
                if target != name:
                    targets.add(target)
        graph[name] = targets
    return graph


def cycles_within(graph: dict[str, set[str]], package: str) -> list[list[str]]:
    """The strongly connected components of more than one module among the modules of `package`
    (Tarjan's algorithm), each as a sorted list; importing a package's own `__init__` from a submodule
    counts like any other edge."""
    nodes = sorted(n for n in graph if n == package or n.startswith(package + "."))
    inside = set(nodes)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph[node] & inside):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in nodes:
        if node not in index:
            visit(node)
    return components


def test_the_checker_sees_function_local_and_relative_imports(tmp_path):
    """The checker itself: a cycle made of a function-local relative import is found."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("from . import b\n")
    (tmp_path / "pkg" / "b.py").write_text("def f():\n    from .a import thing\n    return thing\n")
    graph = {}
    for path in (tmp_path / "pkg").glob("*.py"):
        name = "pkg" if path.stem == "__init__" else f"pkg.{path.stem}"
        graph[name] = {n for n in imported_names(path, name) if n in ("pkg.a", "pkg.b") and n != name}
    assert cycles_within(graph, "pkg") == [["pkg.a", "pkg.b"]]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle_within_the_package(package):
    graph = import_graph()
    cycles = cycles_within(graph, package)
    described = [
        " <-> ".join(members) + "\n    " + "\n    ".join(
            f"{m} imports {', '.join(sorted(graph[m] & set(members)))}" for m in members
        )
        for members in cycles
    ]
    assert not cycles, "import cycles (function-local imports included):\n" + "\n".join(described)


def test_the_renderer_imports_neither_the_service_nor_the_benchmarks():
    graph = import_graph()
    offending = sorted(
        f"{module} imports {target}"
        for module, targets in graph.items()
        if module == "renderer" or module.startswith("renderer.")
        for target in targets
        if target.split(".")[0] in ("service", "bench")
    )
    assert not offending, "\n".join(offending)
