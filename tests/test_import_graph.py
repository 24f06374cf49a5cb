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


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules(root: Path = ROOT, packages=(*PACKAGES, "bench")) -> dict[str, Path]:
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            modules[module_name(path, root)] = path
    return modules


def imported_names(path: Path, name: str) -> set[str]:
    """Every absolute dotted name the module at `path` imports, wherever the statement is (module level,
    function, class, `if TYPE_CHECKING`); `from x import y` yields `x.y` (y may be a submodule or a name in
    x, which the caller resolves), relative imports resolved against the module's package."""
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


def import_graph(root: Path = ROOT, packages=(*PACKAGES, "bench")) -> dict[str, set[str]]:
    """Module -> the project's modules it imports: the longest module a name names, and the packages Python
    initialises on the way to it (importing `service.queue.base` runs `service/queue/__init__.py` first),
    except the module's own packages, which are initialised before it is."""
    modules = all_modules(root, packages)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        own = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        if path.name == "__init__.py":
            own.add(name)
        targets = set()
        for imported in imported_names(path, name):
            parts = imported.split(".")
            while parts and ".".join(parts) not in modules:
                parts.pop()
            for i in range(1, len(parts) + 1):
                target = ".".join(parts[:i])
                if target not in own and target != name:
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


def test_the_checker_sees_function_local_relative_and_package_imports(tmp_path):
    """The checker itself: cycles made by a function-local relative import, and by a package `__init__` that
    imports a module which imports the package's submodule, are found; a package importing its own
    submodules is not a cycle."""
    files = {
        "pkg/__init__.py": "",
        "pkg/a.py": "from . import b\n",
        "pkg/b.py": "def f():\n    from .a import thing\n    return thing\n",
        "pkg/sub/__init__.py": "from .leaf import x\n\ndef g():\n    from ..c import y\n",
        "pkg/sub/leaf.py": "from pkg.sub import other\n",
        "pkg/c.py": "import pkg.sub.leaf\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.a"}
    assert graph["pkg.c"] == {"pkg.sub", "pkg.sub.leaf"}  # importing pkg.sub.leaf runs pkg/sub/__init__.py
    assert cycles_within(graph, "pkg") == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.sub"]]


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


def test_no_router_imports_another_router():
    # What two routers share (admitting a job, say) is business logic: it lives in a service module both import.
    graph = import_graph()
    routers = {m for m in graph if m.startswith("service.api.")}
    offending = sorted(f"{m} imports {t}" for m in routers for t in graph[m] & routers)
    assert not offending, "\n".join(offending)
