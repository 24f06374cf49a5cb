"""Functions a maintainer can read whole: none in renderer/ or service/ takes more than MAX_PARAMS parameters or
runs over MAX_LINES lines, and no compiled kernel signature has more than MAX_PARAMS arguments (the kernels take the
wavefront's records and the scene's tables as NamedTuples, see renderer/wavefront.py and docs/kernels.md; a queue
backend takes a new job as a NewJob and builds a tile event as a TileEvent, service/queue/base.py).

LONG_FUNCTIONS lists what is still over a limit; it only shrinks: an entry that has come within the limits fails
the test until it is removed, so a function split once stays split.

The browser front end's own modules (web/js/*.js) keep to MAX_LINES too, every function in them, with no allow list.
"""

from __future__ import annotations

import ast
import json
import re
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


# The browser front end's own JavaScript (web/js; web/vendor holds swagger-ui's bundle, not ours, and is not
# scanned) keeps to the same line limit. There is no JS parser here, so a small scanner blanks comments, strings,
# template-literal text and regex literals, then matches the braces that are left. Where it cannot follow the code
# (a string, regex or brace left open) it raises rather than passing.
JS_DIR = ROOT / "web" / "js"
JS_REGEX_BEFORE = set("(,=:[!&|?{};+-*%<>~^")  # a "/" after one of these starts a regex literal, not a division
JS_REGEX_AFTER_WORDS = {"return", "typeof", "case", "do", "else", "in", "of", "new", "delete", "void", "throw"}
JS_NOT_METHODS = {"if", "for", "while", "switch", "catch", "with", "function", "await", "return"}


def js_code_only(source: str) -> str:
    """Return `source` with comments, string and template text and regex literals blanked to spaces (line breaks
    kept), so the braces left are the code's own; a template literal's ${...} stays code, its `${` and `}` blanked."""
    out, n, i = list(source), len(source), 0
    templates: list[int] = []  # for each ${...} open: the code braces opened inside it since

    def blank(a: int, b: int) -> None:
        for k in range(a, min(b, n)):
            if out[k] != "\n":
                out[k] = " "

    def template_text(i: int) -> int:
        """Blank template text from `i` to its closing backquote or a `${`; return where code resumes."""
        start = i
        while i < n:
            if source[i] == "\\":
                i += 2
            elif source[i] == "`":
                blank(start, i + 1)
                return i + 1
            elif source.startswith("${", i):
                blank(start, i + 2)
                templates.append(0)
                return i + 2
            else:
                i += 1
        raise ValueError("unterminated template literal")

    def regex_may_start(i: int) -> bool:
        j = i - 1
        while j >= 0 and out[j].isspace():
            j -= 1
        if j < 0 or out[j] in JS_REGEX_BEFORE:
            return True
        k = j
        while k >= 0 and (out[k].isalnum() or out[k] in "_$"):
            k -= 1
        return "".join(out[k + 1:j + 1]) in JS_REGEX_AFTER_WORDS

    while i < n:
        ch = source[i]
        if source.startswith("//", i):
            end = source.find("\n", i)
            end = n if end < 0 else end
            blank(i, end)
            i = end
        elif source.startswith("/*", i):
            end = source.find("*/", i + 2)
            if end < 0:
                raise ValueError("unterminated comment")
            blank(i, end + 2)
            i = end + 2
        elif ch in "'\"":
            j = i + 1
            while j < n and source[j] != ch:
                if source[j] == "\n":
                    raise ValueError(f"unterminated string at offset {i}")
                j += 2 if source[j] == "\\" else 1
            blank(i, j + 1)
            i = j + 1
        elif ch == "`":
            out[i] = " "
            i = template_text(i + 1)
        elif ch == "/" and regex_may_start(i):
            j, in_class = i + 1, False
            while j < n and (in_class or source[j] != "/"):
                if source[j] == "\n":
                    raise ValueError(f"unterminated regex literal at offset {i}")
                if source[j] == "\\":
                    j += 1
                elif source[j] == "[":
                    in_class = True
                elif source[j] == "]":
                    in_class = False
                j += 1
            j += 1
            while j < n and source[j].isalpha():  # flags
                j += 1
            blank(i, j)
            i = j
        elif templates and ch == "{":
            templates[-1] += 1
            i += 1
        elif templates and ch == "}":
            if templates[-1]:
                templates[-1] -= 1
                i += 1
            else:  # the end of a ${...}: back to the template's text
                templates.pop()
                out[i] = " "
                i = template_text(i + 1)
        else:
            i += 1
    if templates:
        raise ValueError("unterminated ${ in a template literal")
    return "".join(out)


def js_open_paren(code: str, close: int) -> int:
    """Return the offset of the "(" that matches the ")" at code[close]."""
    depth = 0
    for k in range(close, -1, -1):
        depth += {")": 1, "(": -1}.get(code[k], 0)
        if depth == 0:
            return k
    raise ValueError(f"unbalanced ) on line {code.count(chr(10), 0, close) + 1}")


def js_function_at(code: str, brace: int) -> tuple[str, int] | None:
    """Return (name, offset its header starts at) of the function whose body opens at code[brace] ("{"), named
    "<anonymous>" if nothing names it, or None if that brace opens no function body (a block, an object, a class).
    `code` is js_code_only's text."""
    end = len(code[:brace].rstrip())
    if code.endswith("=>", 0, end):  # an arrow: `name = (...) => {`, `name: async x => {`, a callback's `(...) => {`
        end = len(code[:end - 2].rstrip())
        if code[end - 1] == ")":
            start = js_open_paren(code, end - 1)
        else:
            start = re.search(r"[\w$]+$", code[:end]).start()
        tail_from = max(0, start - 200)
        m = re.search(r"([\w$]+)\s*[:=]\s*(?:async\s*)?$", code[tail_from:start])
        return (m.group(1), tail_from + m.start(1)) if m else ("<anonymous>", start)
    if not code.endswith(")", 0, end):
        return None
    start = js_open_paren(code, end - 1)
    tail_from = max(0, start - 200)
    tail = code[tail_from:start]
    m = re.search(r"\bfunction\b\s*\*?\s*([\w$]*)\s*$", tail)
    if m:  # a declaration or a function expression
        return m.group(1) or "<anonymous>", tail_from + m.start()
    m = re.search(r"([\w$]+)\s*$", tail)  # a class or object method, `name(...) {`, but not `if (...) {`
    return (m.group(1), tail_from + m.start(1)) if m and m.group(1) not in JS_NOT_METHODS else None


def js_functions(source: str) -> list[tuple[str, int, int]]:
    """Return (name, first line, last line) of every function in `source` with a braced body: declarations,
    function expressions, methods and arrows (named after what they are assigned to); an arrow whose body is one
    expression is not counted. A function runs from the line its header starts on to the line of its closing brace."""
    code = js_code_only(source)

    def line(offset: int) -> int:
        return code.count("\n", 0, offset) + 1

    found, opened = [], []  # opened: (offset of a "{", what js_function_at said of it)
    for i, ch in enumerate(code):
        if ch == "{":
            opened.append((i, js_function_at(code, i)))
        elif ch == "}":
            if not opened:
                raise ValueError(f"unbalanced }} on line {line(i)}")
            _, fn = opened.pop()
            if fn is not None:
                found.append((fn[0], line(fn[1]), line(i)))
    if opened:
        raise ValueError(f"unbalanced {{ on line {line(opened[-1][0])}")
    return found


def js_files() -> list[Path]:
    """The front end's own modules (web/js/*.js; vendored code lives in web/vendor)."""
    return sorted(JS_DIR.glob("*.js"))


def js_over_limits(source: str, label: str) -> dict[str, int]:
    """Return {"label:function": lines} of the functions in `source` over MAX_LINES (a name used twice in a file
    gets its first line appended)."""
    found = {}
    for name, first, last in js_functions(source):
        if last - first + 1 > MAX_LINES:
            key = f"{label}:{name}"
            found[key if key not in found else f"{key}@{first}"] = last - first + 1
    return found


def test_no_web_js_function_runs_over_120_lines():
    found = {}
    for path in js_files():
        found.update(js_over_limits(path.read_text(encoding="utf-8"), path.relative_to(ROOT).as_posix()))
    assert not found, f"JavaScript functions over {MAX_LINES} lines (lines); split them into named steps: {found}"


def test_the_web_js_scan_sees_the_front_end():
    # a moved folder would otherwise pass vacuously, and a scan that lost its way would find no functions
    files = js_files()
    assert JS_DIR / "job.js" in files and not [p for p in files if "vendor" in p.parts]
    names = {name for name, _, _ in js_functions((JS_DIR / "job.js").read_text(encoding="utf-8"))}
    assert {"mountJob", "loadJob", "initialView"} <= names


def test_the_js_check_catches_what_it_is_for():
    body = "  x += 1;\n"
    tricky = ('  const a = "}", b = \'{\', c = `${x} } ${ {k: 1}.k } {`; // }\n'
              "  /* { */ const r = /[{\"'`]/g, d = a / 2 / 3;\n")
    long = "function g(x) {\n" + tricky + body * 116 + "  return x;\n}\n"
    fine = "export const h = async (a, b = {}) => {\n" + tricky + body * 115 + "  return a;\n};\n"
    method = "class K {\n  m(x) {\n    if (x) {\n" + body * 117 + "    }\n  }\n}\n"
    assert js_over_limits(long, "m") == {"m:g": 121}
    assert js_over_limits(fine, "m") == {}
    assert js_over_limits(method, "m") == {"m:m": 121} and [f[0] for f in js_functions(method)] == ["m"]
    assert [f[0] for f in js_functions(fine + "f(() => {\n});\n")] == ["h", "<anonymous>"]
