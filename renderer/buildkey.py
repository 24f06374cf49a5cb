"""The key of the compiled kernel modules (renderer/aot.py): what the compiled code depends on, and nothing else.

The key (16 hex digits, part of the modules' file names) is a SHA-256 over

* the Python (major.minor), numpy, numba and llvmlite versions;
* the signatures file (``kernel_signatures.json``: which kernels, with which argument types);
* the *code* of the modules the compiled kernels come from: the modules the signatures file names, the
  build's own modules (`BUILD_MODULES`: the kernels' options, the compile flags, the target CPU), and every
  renderer module those import at module level, transitively (a kernel's globals, the helpers and
  kernels it calls and the constants numba freezes into it all come from there).  Each module counts as
  its syntax tree with docstrings dropped, so comments, docstrings, blank lines and formatting do not
  change the key; any change to code or to those imports does.

A module outside that set (``cli``, ``render``, ``workers``, ``surface`` ...) is Python that calls the
kernels and is never compiled into them: editing it keeps the compiled modules, as does editing a
comment anywhere, where hashing the bytes of every file dropped every render to the JIT on either.

Parsing the sources costs too much to do at every process start, so each file's digest is remembered
by its path and the SHA-256 of its bytes in ``_aot/source_digests.json``: a process start reads and
hashes the bytes of the files in the set, and parses only those that changed since (and remembers
them, when it can write there).  Importing this module costs the standard library only.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

__all__ = ["BUILD_MODULES", "DIGESTS_FILE", "build_key", "code_digest", "key_modules"]

BUILD_MODULES = ("jit", "aot", "signatures", "buildkey")  # (relative to the package)
DIGESTS_FILE = "source_digests.json"  # in the folder of the compiled modules


def code_digest(source: bytes, name: str, is_package: bool = False) -> tuple[str, list[str]]:
    """Return (SHA-256 of the code of module `name`'s `source` without docstrings, comments and formatting,
    the absolute names it imports at module level, outside functions and classes, relative ones resolved)."""
    import ast

    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                node.body = node.body[1:] or [ast.Pass()]
    package = name.split(".") if is_package else name.split(".")[:-1]
    imports: list[str] = []

    def module_level(body) -> None:
        for node in body:
            if isinstance(node, ast.Import):
                imports.extend(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - (node.level - 1)] + ([node.module] if node.module else [])
                    prefix = ".".join(base)
                else:
                    prefix = node.module or ""
                imports.extend(prefix if alias.name == "*" else f"{prefix}.{alias.name}" for alias in node.names)
            elif isinstance(node, (ast.If, ast.Try, ast.With)):  # conditional imports run at import time too
                for block in ("body", "orelse", "finalbody"):
                    module_level(getattr(node, block, []))
                for handler in getattr(node, "handlers", []):
                    module_level(handler.body)

    module_level(tree.body)
    # ast.dump leaves out line and column numbers: moving code or editing a comment above it changes nothing
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest(), sorted(set(imports))


def _module_path(package_dir: Path, name: str) -> Path | None:
    # Return the file of module `name` ("<package>.a.b") under package_dir, or None if there is none.
    parts = name.split(".")[1:]
    base = package_dir.joinpath(*parts)
    for path in ((base.with_suffix(".py"),) if parts else ()) + (base / "__init__.py",):
        if path.is_file():
            return path
    return None


def _resolve(package_dir: Path, imports: list[str]) -> list[str]:
    # Return the package's modules that importing `imports` runs: for "<package>.x.name" the module x (when
    # `name` is not a module itself), and the packages initialised on the way to it.
    root = package_dir.name
    deps: set[str] = set()
    for imported in imports:
        if imported == root or imported.startswith(root + "."):
            parts = imported.split(".")
            while len(parts) > 1 and _module_path(package_dir, ".".join(parts)) is None:
                parts.pop()
            deps.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return sorted(deps)


def _load_digests(path: Path) -> dict[str, dict]:
    try:
        data = json.loads(path.read_text())
        return data["files"] if data.get("python") == list(sys.version_info[:2]) else {}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _save_digests(path: Path, files: dict[str, dict]) -> None:
    # Best effort, atomically: a read-only tree just parses again next time.
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"python": list(sys.version_info[:2]), "files": files}, sort_keys=True, indent=0))
        os.replace(tmp, path)
    except OSError:
        pass


def key_modules(package_dir: Path, signatures_file: Path, digests_file: Path | None = None) -> dict[str, str]:
    """Return {module name: code digest} of every module the compiled kernels depend on (see the module
    docstring), reading `digests_file` for the digests of unchanged files and updating it."""
    root = package_dir.name
    try:
        kernels = json.loads(signatures_file.read_text())["kernels"]
    except (OSError, ValueError, KeyError):
        kernels = {}
    todo = sorted({k.split(":")[0] for k in kernels} | {f"{root}.{m}" for m in BUILD_MODULES})
    known = _load_digests(digests_file) if digests_file is not None else {}
    files: dict[str, dict] = {}
    changed = False
    out: dict[str, str] = {}
    while todo:
        name = todo.pop()
        if name in out:
            continue
        path = _module_path(package_dir, name)
        if path is None:
            out[name] = "missing"
            continue
        source = path.read_bytes()
        raw = hashlib.sha256(source).hexdigest()
        rel = path.relative_to(package_dir).as_posix()
        entry = known.get(rel)
        if not isinstance(entry, dict) or entry.get("sha256") != raw or not {"code", "deps"} <= entry.keys():
            digest, imports = code_digest(source, name, path.name == "__init__.py")
            entry = {"sha256": raw, "code": digest, "deps": _resolve(package_dir, imports)}
            changed = True
        files[rel] = entry
        out[name] = entry["code"]
        todo.extend(entry["deps"])
    if digests_file is not None and (changed or set(files) != set(known)):
        _save_digests(digests_file, files)
    return out


def _installed_version(dist: str) -> str:
    # The version of the installed distribution `dist`, from its .dist-info folder's name next to the package:
    # importlib.metadata would give the same, but importing and asking it costs a process start far more.
    import importlib.util

    spec = importlib.util.find_spec(dist)  # finds, does not import
    if spec is None:
        return "none"
    if spec.origin:
        site = Path(spec.origin).parent.parent
        try:
            found = sorted(e for e in os.listdir(site) if e.startswith(dist + "-") and e.endswith(".dist-info"))
        except OSError:
            found = []
        if len(found) == 1:
            return found[0][len(dist) + 1:-len(".dist-info")]
    from importlib import metadata  # an unusual install (several or no .dist-info folders there)

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def _versions() -> list[str]:
    import numpy

    return [f"python {sys.version_info[0]}.{sys.version_info[1]}", f"numpy {numpy.__version__}",
            *(f"{dist} {_installed_version(dist)}" for dist in ("numba", "llvmlite"))]


def build_key(package_dir: Path, signatures_file: Path, digests_file: Path | None = None) -> str:
    """Return the key (16 hex digits) of the compiled modules the sources under `package_dir` need."""
    h = hashlib.sha256()
    h.update("\n".join(_versions()).encode() + b"\n")
    try:
        h.update(signatures_file.read_bytes())
    except OSError:
        h.update(b"no signatures")
    for name, digest in sorted(key_modules(package_dir, signatures_file, digests_file).items()):
        h.update(f"{name} {digest}\n".encode())
    return h.hexdigest()[:16]
