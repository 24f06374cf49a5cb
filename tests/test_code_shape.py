"""Functions a maintainer can read whole: none in renderer/ or service/ takes more than MAX_PARAMS parameters or
runs over MAX_LINES lines, and no compiled kernel signature has more than MAX_PARAMS arguments (the kernels take the
wavefront's records and the scene's tables as NamedTuples, see renderer/wavefront.py and docs/kernels.md; a queue
backend takes a new job as a NewJob and builds a tile event as a TileEvent, service/queue/base.py).

LONG_FUNCTIONS lists what is still over a limit; it only shrinks: an entry that has come within the limits fails
the test until it is removed, so a function split once stays split.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_PARAMS = 12
MAX_LINES = 120
TREES = ("renderer", "service")
SKIP_DIRS = {"__pycache__", "_aot"}

# "path:function" -> why it is still over a limit (neither tree holds generated code)
LONG_FUNCTIONS: dict[str, str] = {}


def shape(node: ast.FunctionDef | ast.AsyncFunctionDef) -> tuple[int, int]:
    """Return (parameters, lines) of a function definition: every parameter kind counts, the lines run from
    the `def` to its last statement (decorators not counted)."""
    a = node.args
    params = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + (a.vararg is not None) + (a.kwarg is not None)
    return params, node.end_lineno - node.lineno + 1


def over_limits(source: str, label: str) -> dict[str, tuple[int, int]]:
    """Return {"label:function": (parameters, lines)} of the functions in `source` over either limit."""
    found = {}
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            params, lines = shape(node)
            if params > MAX_PARAMS or lines > MAX_LINES:
                found[f"{label}:{node.name}"] = (params, lines)
    return found


def tree_files() -> list[Path]:
    """Every Python file the limits apply to (generated and cache directories left out)."""
    return [path for top in TREES for path in sorted((ROOT / top).rglob("*.py"))
            if not SKIP_DIRS & set(path.relative_to(ROOT).parts)]


def tree_offenders() -> dict[str, tuple[int, int]]:
    found = {}
    for path in tree_files():
        found.update(over_limits(path.read_text(encoding="utf-8"), path.relative_to(ROOT).as_posix()))
    return found


def test_no_function_takes_more_than_12_parameters_or_runs_over_120_lines():
    found = tree_offenders()
    new = {k: v for k, v in found.items() if k not in LONG_FUNCTIONS}
    assert not new, ("over the limits (parameters, lines); group arguments into a NamedTuple record and split long "
                     f"functions into named steps: {new}")


def test_the_allow_list_only_shrinks():
    found = tree_offenders()
    done = sorted(k for k in LONG_FUNCTIONS if k not in found)
    assert not done, f"within the limits now: remove {done} from LONG_FUNCTIONS"


def test_no_compiled_kernel_signature_has_more_than_12_arguments():
    table = json.loads((ROOT / "renderer" / "kernel_signatures.json").read_text())["kernels"]
    wide = sorted({name for name, entries in table.items() for e in entries if len(e["args"]) > MAX_PARAMS})
    assert table and not wide, f"kernels compiled with more than {MAX_PARAMS} arguments: {wide}"


def test_both_trees_are_checked():
    # a tree renamed or emptied would otherwise pass vacuously
    files = {path.relative_to(ROOT).parts[0] for path in tree_files()}
    assert files == set(TREES)
    assert ROOT / "service" / "queue" / "base.py" in tree_files()


def test_the_check_catches_what_it_is_for():
    wide = "def f(" + ", ".join(f"a{i}" for i in range(13)) + "):\n    return a0\n"
    long = "def g(x):\n" + "    x += 1\n" * 119 + "    return x\n"
    fine = "def h(" + ", ".join(f"a{i}" for i in range(11)) + ", *rest):\n" + "    pass\n" * 119
    assert over_limits(wide, "m") == {"m:f": (13, 2)}
    assert over_limits(long, "m") == {"m:g": (1, 121)}
    assert over_limits(fine, "m") == {}
