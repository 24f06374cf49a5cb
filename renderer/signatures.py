"""The signatures file (``renderer/kernel_signatures.json``): its JSON encoding of numba types, and the
merge of the signatures a process's kernels were called with into it (``TESSERA_KERNEL_RECORD``).

Both the kernels (`renderer.jit`, which records and guards calls) and the build (`renderer.aot`, which
compiles what was recorded) read this encoding; it lives apart from either so neither imports the other.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any, Iterable

__all__ = ["encode", "decode", "named_class", "write_recorded"]


def named_class(name: str) -> type:
    """Return the class named "module:qualname" in the signatures file (a kernel table's NamedTuple)."""
    module, qualname = name.split(":")
    cls: Any = importlib.import_module(module)
    for part in qualname.split("."):
        cls = getattr(cls, part)
    return cls


def encode(t) -> Any:
    """Return the signatures file's JSON encoding of the numba type `t`."""
    from numba.core import types
    from numba.np import numpy_support

    if isinstance(t, types.Array):
        return ["array", numpy_support.as_dtype(t.dtype).str, t.ndim, t.layout, not t.mutable]
    if isinstance(t, (types.NamedTuple, types.NamedUniTuple)):
        return ["namedtuple", f"{t.instance_class.__module__}:{t.instance_class.__qualname__}",
                [encode(x) for x in t.types]]
    if isinstance(t, types.BaseTuple):
        return ["tuple", [encode(x) for x in t.types]]
    if isinstance(t, types.Boolean):
        return "bool"
    if isinstance(t, (types.Integer, types.Float)):
        return str(t)
    if t == types.none:
        return "none"
    raise TypeError(f"a kernel signature holds a type the compiled module cannot take: {t}")


def decode(spec: Any):
    """Return the numba type of a signatures-file encoding (the inverse of `encode`)."""
    from numba.core import types
    from numba.np import numpy_support
    import numpy as np

    if isinstance(spec, str):
        return types.none if spec == "none" else (types.boolean if spec == "bool" else getattr(types, spec))
    kind = spec[0]
    if kind == "array":
        _, dtype, ndim, layout, readonly = spec
        return types.Array(numpy_support.from_dtype(np.dtype(dtype)), ndim, layout, readonly=readonly)
    if kind == "namedtuple":
        return types.BaseTuple.from_types([decode(x) for x in spec[2]], named_class(spec[1]))
    if kind == "tuple":
        return types.BaseTuple.from_types([decode(x) for x in spec[1]])
    raise ValueError(f"unknown type in the signatures file: {spec!r}")


def write_recorded(path: Path, kernels: Iterable[Any]) -> None:
    """Merge the signatures of every kernel (a `renderer.jit.Kernel`) called from Python in this process into `path`."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        data = {"kernels": {}}
    table: dict[str, list] = data.setdefault("kernels", {})
    for kernel in kernels:
        if not kernel.called or kernel._dispatcher is None:
            continue
        entries = table.setdefault(kernel.key, [])
        for args, overload in kernel._dispatcher.overloads.items():
            entry = {"args": [encode(a) for a in args], "ret": encode(overload.signature.return_type)}
            if entry not in entries:
                entries.append(entry)
    note = "kernel signatures compiled ahead of time (renderer/aot.py); python -m renderer.aot record rewrites it"
    lines = [f'{{"note": {json.dumps(note)},', ' "kernels": {']
    items = sorted(table.items())
    for i, (name, entries) in enumerate(items):
        body = ",\n".join(f"   {json.dumps(e, separators=(',', ':'))}" for e in entries)
        lines.append(f"  {json.dumps(name)}: [\n{body}\n  ]{',' if i < len(items) - 1 else ''}")
    lines.append(" }\n}\n")
    path.write_text("\n".join(lines))
