"""The renderer's numba kernels, compiled ahead of time when they can be.

Every kernel in the renderer is declared with this module's `njit` (same options as
numba's).  It returns a `Kernel`, which on its first call picks how to run:

* **ahead of time** (the default): the kernels called from Python were compiled by
  `python -m renderer.aot build` (``scripts/setup.sh`` runs it) into extension modules
  under ``renderer/_aot/`` (one per process that built them), named by a key over the code
  they are compiled from and the recorded signatures (`build_key`).  Loading them imports
  neither numba nor llvmlite, whose import, target initialisation and cache loads would
  otherwise be most of a fresh process's time before its first ray.
* **just in time**: numba's dispatcher, as before (on-disk cache in ``NUMBA_CACHE_DIR``),
  when there is no module for the current key (a kernel's code changed since the build,
  numba.pycc or a C compiler missing), when ``TESSERA_JIT=1``, or for a call whose
  arguments do not match a compiled signature.

The compiled module's functions do not check their arguments' types (a wrong dtype
reads garbage), so each call goes through a guard generated from the recorded
signature (dtype, dimensions, C order and writeability of every array, the type of
every scalar, the class and fields of every named tuple); a call the guard refuses
runs on the JIT dispatcher and is counted in `fallbacks`.  Both paths compile the
same Python source with the same numba typing, and give bit-identical images
(``tests/renderer/test_aot.py``).

JIT dispatchers are made from copies of the kernels' functions whose globals hold
dispatchers where the module holds Kernels, so numba types (and inlines) calls
between kernels as it always did, while Python callers keep calling the Kernel.

Reference counting: kernels are compiled without numba's reference-counted runtime (NRT)
unless they allocate (``njit(nrt=True)``).  Every renderer kernel writes into arrays its
caller allocated, and with NRT on, each call of a helper that takes arrays (inlined or
not) pays an atomic incref and decref per array argument, which numba's pruning pass
does not remove once the helper has branches: in a loop over hits such as
`accel_kernels.embree_hits` they were most of its time (bench/HISTORY.md, section kernels,
"numba without reference counting").  numba's on-disk cache is
keyed by source, not by this flag: clear ``NUMBA_CACHE_DIR`` if it holds entries compiled
before the flag changed (they still give the same images, only slower).

``renderer/kernel_signatures.json`` lists the signatures to compile: ``python -m
renderer.aot record`` writes it from the kernels' calls while it renders the seed
scenes (and anything else run under ``TESSERA_KERNEL_RECORD``).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Callable

from .buildkey import DIGESTS_FILE
from .buildkey import build_key as source_key
from .signatures import named_class

__all__ = ["njit", "Kernel", "build_key", "aot_module", "mode", "fallbacks", "SIGNATURES_FILE", "AOT_DIR"]

log = logging.getLogger(__name__)

PACKAGE_DIR = Path(__file__).resolve().parent
SIGNATURES_FILE = PACKAGE_DIR / "kernel_signatures.json"
AOT_DIR = PACKAGE_DIR / "_aot"
MODULE_PREFIX = "tessera_kernels_"
# The CPU the module is compiled for, by architecture, and the /proc/cpuinfo flags it needs.  On
# x86-64 the v2 level (SSE4.2, 2009 and later): np.floor / np.ceil become one instruction instead
# of a libm call, and the volume march calls them at every sample; v3 (AVX2) and the host CPU gained
# nothing more (bench/HISTORY.md, section kernels, "CPU level").  Elsewhere the generic CPU.
TARGET_CPUS = {"x86_64": ("x86-64-v2", ("cx16", "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3"))}

_KERNELS: list["Kernel"] = []
_SHADOW_GLOBALS: dict[str, dict[str, Any]] = {}
_AOT_STATE: dict[str, Any] = {}
fallbacks: dict[str, int] = {}  # kernel name -> calls the compiled module's guards refused


def export_name(module: str, name: str, index: int) -> str:
    """Return the name of one compiled signature of a kernel in the extension module."""
    return f"{module.replace('.', '_')}__{name}__{index}"


def build_key() -> str:
    """Return the key of the compiled module the current sources need (16 hex digits).

    A SHA-256 over the code (not the comments, docstrings or layout) of the modules the compiled kernels
    are made of, the signatures file, and the Python, numpy, numba and llvmlite versions: see
    renderer/buildkey.py.
    """
    return source_key(PACKAGE_DIR, SIGNATURES_FILE, AOT_DIR / DIGESTS_FILE)


def part_name(key: str, part: int) -> str:
    """Return the name of the `part`-th compiled module for `key` (the build compiles one per core)."""
    return f"{MODULE_PREFIX}{key}" + (f"_{part}" if part else "")


def part_path(key: str, part: int) -> Path:
    """Return where the `part`-th compiled module for `key` lives."""
    return AOT_DIR / (part_name(key, part) + importlib.machinery.EXTENSION_SUFFIXES[0])


def aot_path(key: str | None = None) -> Path:
    """Return where the first compiled module for `key` (default: the current sources) lives; the build
    writes it after the others, so when it exists, they do."""
    return part_path(key or build_key(), 0)


def target_cpu() -> tuple[str, tuple[str, ...]]:
    """Return (LLVM CPU name, required /proc/cpuinfo flags) of the compiled module ("" : generic)."""
    return TARGET_CPUS.get(os.uname().machine if hasattr(os, "uname") else "", ("", ()))


def missing_cpu_features(cpuinfo: str | None = None) -> list[str]:
    """Return the flags the compiled module needs that this CPU's /proc/cpuinfo (or `cpuinfo`) lacks.

    Empty when nothing is needed, or when the flags cannot be read (not Linux); the module is then
    loaded as it is.
    """
    need = target_cpu()[1]
    if not need:
        return []
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read(65536)
        except OSError:
            return []
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            have = set(line.partition(":")[2].split())
            return [flag for flag in need if flag not in have]
    return []


def mode() -> str:
    """Return "aot" when this process runs the compiled module, else "jit"."""
    return "aot" if aot_module() is not None else "jit"


def aot_module():
    """Return the compiled extension module for the current sources, or None (use the JIT)."""
    if "module" in _AOT_STATE:
        return _AOT_STATE["module"]
    module = None
    record = os.environ.get("TESSERA_KERNEL_RECORD")
    if record:  # write the signatures of every kernel called from Python when the process exits
        import atexit

        from .signatures import write_recorded

        atexit.register(write_recorded, Path(record), _KERNELS)
    if os.environ.get("TESSERA_JIT", "") not in ("", "0") or record:
        _AOT_STATE["why"] = "TESSERA_JIT / TESSERA_KERNEL_RECORD is set"
    else:
        key = build_key()
        path = aot_path(key)
        if not path.exists():
            _AOT_STATE["why"] = f"no compiled kernels for these sources ({path.name}; run python -m renderer.aot build)"
        elif missing := missing_cpu_features():  # /proc/cpuinfo is read only when there is a module to load
            _AOT_STATE["why"] = f"this CPU lacks {', '.join(missing)}, which the compiled kernels use"
        else:
            try:
                module = _load_parts(key)
            except Exception as exc:  # a broken build: the JIT still renders correctly
                _AOT_STATE["why"] = f"compiled kernels failed to load: {exc}"
                module = None
    if module is None:
        log.info("renderer kernels: numba JIT (%s)", _AOT_STATE.get("why"))
    _AOT_STATE["module"] = module
    return module


def _load_parts(key: str):
    # Return the compiled modules for `key` as one namespace of their functions (the module itself when the
    # build made only one).
    import types as pytypes

    modules = []
    for part in range(1 << 10):
        path = part_path(key, part)
        if not path.exists():
            break
        spec = importlib.util.spec_from_file_location(part_name(key, part), path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        modules.append(module)
    if len(modules) == 1:
        return modules[0]
    return pytypes.SimpleNamespace(**{name: value for m in modules for name, value in vars(m).items()
                                      if not name.startswith("__")})


def _signatures() -> dict[str, list[dict]]:
    # Return {"module:name": [{"args": [...], "ret": ...}, ...]} from the signatures file.
    if "signatures" not in _AOT_STATE:
        try:
            _AOT_STATE["signatures"] = json.loads(SIGNATURES_FILE.read_text())["kernels"]
        except (OSError, ValueError, KeyError):
            _AOT_STATE["signatures"] = {}
    return _AOT_STATE["signatures"]


# --- argument guards -------------------------------------------------------------------------

def _guard_expr(spec: Any, var: str, env: dict[str, Any], counter: list[int]) -> str:
    # Return a Python expression true when `var` has the type `spec` (the signatures file's encoding).
    if isinstance(spec, str):
        if spec == "bool":
            return f"(type({var}) is bool or type({var}) is _np.bool_)"
        if spec == "int64":
            return f"(type({var}) is int or type({var}) is _np.int64)"
        if spec == "float64":
            return f"(type({var}) is float or type({var}) is _np.float64)"
        return f"type({var}) is _np.{spec}"
    kind = spec[0]
    if kind == "array":
        # A kernel over a scene's tables checks dozens of arrays a call, and a wavefront makes a dozen calls: the
        # checks are written to cost little.  The dtype is compared by identity first (numpy's dtypes of the
        # builtin types are singletons; `.str` builds a string each time), and `flags`, a new object at every
        # access, is read once: `carray` is aligned, writeable and C-contiguous in one test.
        _, dtype, ndim, layout, readonly = spec
        counter[0] += 1
        d = f"_d{counter[0]}"
        env[d] = env["_np"].dtype(dtype)
        parts = [f"type({var}) is _np.ndarray", f"({var}.dtype is {d} or {var}.dtype.str == {dtype!r})",
                 f"{var}.ndim == {ndim}"]
        if layout == "C" and not readonly:
            parts.append(f"{var}.flags.carray")
        else:
            f = f"_f{counter[0]}"
            flags = [f"({f} := {var}.flags).aligned"]
            if layout == "C":
                flags.append(f"{f}.c_contiguous")
            elif layout == "F":
                flags.append(f"{f}.f_contiguous")
            if not readonly:
                flags.append(f"{f}.writeable")
            parts.extend(flags)
        return "(" + " and ".join(parts) + ")"
    if kind in ("tuple", "namedtuple"):
        fields = spec[1] if kind == "tuple" else spec[2]
        counter[0] += 1
        t = f"_t{counter[0]}"
        if kind == "namedtuple":
            env[f"_c{counter[0]}"] = named_class(spec[1])
            head = f"type({var}) is _c{counter[0]}"
        else:
            head = f"type({var}) is tuple and len({var}) == {len(fields)}"
        inner = [_guard_expr(f, f"{t}[{i}]", env, counter) for i, f in enumerate(fields)]
        return f"({head} and (lambda {t}: {' and '.join(inner) or 'True'})({var}))"
    raise ValueError(f"unknown type in the signatures file: {spec!r}")


def make_guard(args: list[Any]) -> Callable[[tuple], bool]:
    """Return a function of a call's argument tuple: True when the arguments match `args` exactly."""
    import numpy as np

    env: dict[str, Any] = {"_np": np}
    counter = [0]
    checks = [_guard_expr(spec, f"a[{i}]", env, counter) for i, spec in enumerate(args)]
    src = f"lambda a: len(a) == {len(args)} and " + (" and ".join(checks) or "True")
    return eval(src, env)  # noqa: S307 - source generated here from the signatures file


# --- kernels -----------------------------------------------------------------------------------

class Kernel:
    """A numba kernel that runs from the compiled module when its arguments match, else JIT.

    Attributes
    ----------
    py_func : the Python function (the numpy-free reference the kernel compiles)
    options : numba.njit's keyword options (``cache``, ``inline``, ``nogil``)
    """

    def __init__(self, py_func: Callable, options: dict[str, Any]):
        self.py_func = py_func
        self.options = options
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__module__ = py_func.__module__
        self.__doc__ = py_func.__doc__
        self.__wrapped__ = py_func
        self._dispatcher = None
        self._compiled: list[tuple[Callable, Callable]] | None = None  # (guard, compiled function)
        self.called = False

    @property
    def key(self) -> str:
        """Return "module:name", the kernel's name in the signatures file."""
        return f"{self.__module__}:{self.__name__}"

    def __repr__(self) -> str:
        return f"<Kernel {self.key}>"

    def _resolve(self) -> list[tuple[Callable, Callable]]:
        # Return the (guard, function) pairs of this kernel's compiled signatures (empty under JIT).
        pairs = []
        module = aot_module()
        if module is not None:
            for i, sig in enumerate(_signatures().get(self.key, [])):
                fn = getattr(module, export_name(self.__module__, self.__name__, i), None)
                if fn is not None:
                    pairs.append((make_guard(sig["args"]), fn))
        self._compiled = pairs
        return pairs

    def __call__(self, *args):
        compiled = self._compiled
        if compiled is None:
            compiled = self._resolve()
        for guard, fn in compiled:
            if guard(args):
                return fn(*args)
        if compiled:
            fallbacks[self.key] = fallbacks.get(self.key, 0) + 1
            if fallbacks[self.key] == 1:
                log.warning("renderer kernel %s: arguments match no compiled signature; using the JIT", self.key)
        self.called = True
        return self.dispatcher(*args)

    @property
    def dispatcher(self):
        """Return the numba JIT dispatcher of this kernel (created, not compiled, on first use)."""
        if self._dispatcher is None:
            self._dispatcher = _make_dispatcher(self)
        return self._dispatcher

    @property
    def signatures(self) -> list:
        """Return the signatures the JIT dispatcher has compiled (or loaded from numba's cache)."""
        return self.dispatcher.signatures


def njit(*args, nrt: bool = False, **options):
    """Declare a renderer kernel: ``@njit``, ``@njit(cache=True, inline="always", nogil=True)``.

    `nrt`: compile with numba's reference-counted runtime, which a kernel needs only to allocate arrays
    (``np.empty`` and the like; numba refuses to compile one without it).  See "Reference counting" above.
    """
    options["_nrt"] = bool(nrt)

    def wrap(func: Callable) -> Kernel:
        kernel = Kernel(func, options)
        _KERNELS.append(kernel)
        return kernel

    if args and callable(args[0]):
        return wrap(args[0])
    return wrap


def _shadow_globals(module_name: str, func_globals: dict[str, Any]) -> dict[str, Any]:
    # Return the globals JIT copies of `module_name`'s kernels run with: its globals, Kernels swapped
    # for their dispatchers (made once per module, when its first kernel is JIT-compiled).
    shadow = _SHADOW_GLOBALS.get(module_name)
    if shadow is None:
        shadow = dict(func_globals)
        _SHADOW_GLOBALS[module_name] = shadow
        for name, value in func_globals.items():
            if isinstance(value, Kernel):
                shadow[name] = value.dispatcher
    return shadow


def _make_dispatcher(kernel: Kernel):
    # Return numba's dispatcher for `kernel`, over a copy of its function with shadow globals.
    import types as pytypes

    import numba

    _register_typeof()
    f = kernel.py_func
    cells = None
    if f.__closure__:  # a kernel defined inside a function: its cells may hold Kernels
        cells = tuple(pytypes.CellType(c.cell_contents.dispatcher if isinstance(c.cell_contents, Kernel)
                                       else c.cell_contents) for c in f.__closure__)
    copy = pytypes.FunctionType(f.__code__, _shadow_globals(f.__module__, f.__globals__), f.__name__,
                                f.__defaults__, cells)
    copy.__qualname__, copy.__module__, copy.__doc__ = f.__qualname__, f.__module__, f.__doc__
    copy.__kwdefaults__ = f.__kwdefaults__
    return numba.njit(**kernel.options)(copy)


def _register_typeof() -> None:
    # Let numba type a Kernel met as a global of code it compiles (e.g. a user's own @numba.njit
    # function calling a renderer kernel) as that kernel's dispatcher.
    if _AOT_STATE.get("typeof_registered"):
        return
    from numba.core import types
    from numba.extending import typeof_impl

    @typeof_impl.register(Kernel)
    def _typeof_kernel(val, c):
        return types.Dispatcher(val.dispatcher)

    _AOT_STATE["typeof_registered"] = True
