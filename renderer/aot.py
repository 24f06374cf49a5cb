"""Ahead-of-time compiled kernels: ``python -m renderer.aot {build,record,status}``.

``build`` compiles every kernel signature in ``renderer/kernel_signatures.json`` with
numba.pycc into extension modules under ``renderer/_aot/``, the signatures shared out
between one process per core, each writing a module (nothing to do when the modules for
the current sources exist); it says how far it is at least every 10 s.  ``record``
rewrites the signatures file from the kernels' calls while it renders every seed scene
in every sampling mode (with and without AOVs) under numba's JIT; run it after changing
a kernel's arguments, then ``build``.  ``status`` says which path a render would take.
See renderer/jit.py for how the two paths are chosen and kept identical.

The module is compiled for ``renderer.jit.TARGET_CPUS`` (x86-64-v2 on x86-64, the
generic CPU elsewhere), so a copy of the tree runs on any machine of the architecture
from 2009 on; a CPU without those features is detected at load time and uses the JIT.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Callable

from .jit import AOT_DIR, MODULE_PREFIX, SIGNATURES_FILE, aot_path, build_key, export_name, part_name, part_path, target_cpu
from .signatures import decode, encode, write_recorded

__all__ = ["encode", "decode", "write_recorded", "build", "record"]  # the first three from .signatures

ROOT = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def _compile_hooks(no_nrt: set, compiled: Callable[[Any], None]):
    # numba.pycc compiles every export with the module's flags, NRT on; the functions in `no_nrt` (kernels
    # declared without nrt, renderer/jit.py "Reference counting") are compiled with it off, as the JIT does.
    # `compiled(func)` is called as each export's compilation ends (the progress report).
    import numba.pycc.compiler as pycc_compiler

    compile_extra = pycc_compiler.compile_extra

    def compile_one(typingctx, targetctx, func, args, return_type, flags, *rest, **kw):
        if func in no_nrt:
            flags = flags.copy()
            flags.nrt = False
        result = compile_extra(typingctx, targetctx, func, args, return_type, flags, *rest, **kw)
        compiled(func)
        return result

    pycc_compiler.compile_extra = compile_one
    try:
        yield
    finally:
        pycc_compiler.compile_extra = compile_extra


def _exports() -> list[tuple[str, int, dict]]:
    # Return (kernel name, signature index, signature) for every signature in the signatures file.
    table = json.loads(SIGNATURES_FILE.read_text())["kernels"]
    return [(name, i, entry) for name, entries in table.items() for i, entry in enumerate(entries)]


def usable_cores() -> int:
    """Return how many CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _compile_part(key: str, part: int, parts: int, out_dir: Path) -> None:
    # Compile every `parts`-th export from the `part`-th on into the extension module part_name(key, part)
    # in `out_dir`, printing "compiled <function>" as each one is done (build() reads it).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending-deprecation notice
        from numba.pycc import CC

    cc = CC(part_name(key, part))
    cc.output_dir = str(out_dir)
    cc.verbose = False
    cc.target_cpu = target_cpu()[0]
    no_nrt: set = set()
    for name, i, entry in _exports()[part::parts]:
        module, fn = name.split(":")
        kernel = getattr(importlib.import_module(module), fn)
        sig = decode(entry["ret"])(*[decode(a) for a in entry["args"]])
        cc.export(export_name(module, fn, i), sig)(kernel.dispatcher.py_func)
        if not kernel.options.get("_nrt", True):
            no_nrt.add(kernel.dispatcher.py_func)
    with warnings.catch_warnings(), _compile_hooks(no_nrt, lambda f: print(f"compiled {f.__qualname__}", flush=True)):
        warnings.simplefilter("ignore")
        cc.compile()


def build(force: bool = False, quiet: bool = False, jobs: int | None = None) -> Path:
    """Compile the recorded kernel signatures into the extension modules for the current sources.

    The signatures are shared out between `jobs` processes (default: one per usable core), each compiling
    its share into a module of its own (renderer/jit.py loads them together); unless `quiet`, progress is
    printed at least every 10 s.  Returns the path of the first module; does nothing when it already exists
    (unless `force`).  Modules built for other sources are removed.  Raises on a failed build (no C
    compiler, numba.pycc missing).
    """
    key = build_key()
    out = aot_path(key)
    if out.exists() and not force:
        return out
    t0 = time.perf_counter()
    exports = _exports()
    parts = max(1, min(jobs or usable_cores(), len(exports)))
    say = (lambda text: None) if quiet else (lambda text: print(f"renderer.aot: {text}", flush=True))
    say(f"compiling {len(exports)} kernel signatures ahead of time in {parts} "
        f"process{'es' if parts > 1 else ''} (numba.pycc, then the C compiler)")
    AOT_DIR.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(dir=AOT_DIR) as tmp:
        _run_parts(key, parts, Path(tmp), len(exports), say, t0)
        built = [Path(tmp) / part_path(key, i).name for i in range(parts)]
        for path in built[1:] + built[:1]:  # the first module last: once it exists, all of them do
            os.replace(path, AOT_DIR / path.name)
    keep = {path.name for path in built}
    for old in AOT_DIR.glob(f"{MODULE_PREFIX}*"):
        if old.name not in keep:
            old.unlink(missing_ok=True)
    say(f"compiled {len(exports)} kernel signatures into {out.relative_to(ROOT)}"
        f"{f' and {parts - 1} more module' + ('s' if parts > 2 else '') if parts > 1 else ''} "
        f"in {time.perf_counter() - t0:.0f} s")
    return out


def _run_parts(key: str, parts: int, out_dir: Path, total: int, say: Callable[[str], None], t0: float) -> None:
    # Run _compile_part for every part in its own process; report how far they are at least every 10 s.
    import queue
    import threading

    lines: queue.Queue = queue.Queue()  # (part, a line it printed; None once its output ends)

    def pump(part: int, stream) -> None:
        for line in stream:
            lines.put((part, line))
        lines.put((part, None))

    procs = []
    for part in range(parts):
        proc = subprocess.Popen([sys.executable, "-m", "renderer.aot", "_part", key, str(part), str(parts), str(out_dir)],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(proc)
        threading.Thread(target=pump, args=(part, proc.stdout), daemon=True).start()
    done, running, output = 0, parts, {i: [] for i in range(parts)}
    last = time.monotonic()
    try:
        while running:
            try:
                part, line = lines.get(timeout=1.0)
            except queue.Empty:
                part, line = None, ""
            if part is not None and line is None:
                running -= 1
                if procs[part].wait() != 0:
                    raise RuntimeError(f"process {part + 1} of {parts} failed: " + "".join(output[part][-20:]).strip())
                continue
            if line.startswith("compiled "):
                done += 1
            elif part is not None:
                output[part].append(line)
            now = time.monotonic()
            if (line.startswith("compiled ") and now - last >= 3) or now - last >= 7:  # (7 + the 1 s wait < 10)
                step = ("signatures compiled" if done < total else
                        "signatures compiled; LLVM is optimising and writing the modules")
                say(f"{done} of {total} {step} ({time.perf_counter() - t0:.0f} s)")
                last = now
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


# Scenes and settings `record` renders: every seed scene in every sampling mode, with AOVs.
RECORD_MODES: list[dict[str, Any]] = [
    {"mode": "uniform", "spp": 1, "aovs": False},
    {"mode": "uniform", "spp": 2, "aovs": True},
    {"mode": "uniform", "spp": 4, "aovs": False},  # past BLUE_FILM_MAX_SPP: the plain film sequence
    {"mode": "adaptive", "aovs": False},
    {"mode": "adaptive", "aovs": True},
    {"mode": "progressive", "aovs": False},
    {"mode": "progressive", "aovs": True},
]


def probe_films(width: int = 48):
    """Yield (label, Film) for every seed scene (and each bench scene whose assets exist), rendered
    small in every sampling mode of RECORD_MODES: the calls `record` takes the signatures from."""
    from .assets import AssetError, AssetResolver
    from .cli import load_scene_document, resize_document
    from .render import render
    from .scene import parse_scene

    paths = sorted((ROOT / "scenes").glob("*.json")) + sorted((ROOT / "bench" / "scenes").glob("*.json"))
    docs = [(path.stem, path, resize_document(load_scene_document(str(path)), width)) for path in paths]
    # the seed scenes' meshes are small enough for the brute-force kernels: one probe goes through Embree
    classic = json.loads(json.dumps(next(doc for stem, _, doc in docs if stem == "classic")))
    for obj in classic["objects"]:
        if obj["type"] == "mesh":
            obj["vertices"], obj["triangles"] = _grid_mesh(obj["vertices"], 6)  # 36 > SMALL_MESH
    docs.append(("classic-embree", ROOT / "scenes" / "classic.json", classic))
    for stem, path, base in docs:
        for m in RECORD_MODES:
            doc = json.loads(json.dumps(base))
            sampling = doc.setdefault("sampling", {})
            sampling["mode"] = m["mode"]
            if "spp" in m:
                sampling["spp"] = m["spp"]
            if m["mode"] == "adaptive":
                sampling["max_depth"] = min(int(sampling.get("max_depth", 1)), 1)
            if m["mode"] == "progressive":
                sampling["max_spp"] = 4
            try:
                film = render(parse_scene(doc), AssetResolver(base_dir=path.parent), tile_size=16, aovs=m["aovs"])
            except AssetError:  # a bench scene whose generated meshes are not there
                break
            yield f"{stem} {m['mode']}{' aovs' if m['aovs'] else ''}", film


def _grid_mesh(corners: list, n: int) -> tuple[list, list]:
    # Return (vertices, triangles) of triangle `corners` (3 points) split into n * n smaller triangles.
    a, b, c = (list(map(float, x)) for x in corners)
    index: dict[tuple[int, int], int] = {}
    vertices: list = []
    for i in range(n + 1):
        for j in range(n + 1 - i):
            index[i, j] = len(vertices)
            vertices.append([a[k] + (b[k] - a[k]) * i / n + (c[k] - a[k]) * j / n for k in range(3)])
    triangles = []
    for i in range(n):
        for j in range(n - i):
            triangles.append([index[i, j], index[i + 1, j], index[i, j + 1]])
            if i + j < n - 1:
                triangles.append([index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]])
    return vertices, triangles


def render_probes() -> None:
    """Render the probes of `probe_films` and encode each image as the CLI and the service do."""
    from .imageio import to_srgb8

    for _, film in probe_films():
        to_srgb8(film.rgb)


def record() -> None:
    """Rewrite the signatures file from the kernels' calls while rendering the probes (a subprocess)."""
    SIGNATURES_FILE.unlink(missing_ok=True)
    env = dict(os.environ, TESSERA_KERNEL_RECORD=str(SIGNATURES_FILE))
    subprocess.run([sys.executable, "-c", "from renderer.aot import render_probes; render_probes()"],
                   cwd=ROOT, env=env, check=True)
    table = json.loads(SIGNATURES_FILE.read_text())["kernels"]
    print(f"recorded {sum(len(v) for v in table.values())} signatures of {len(table)} kernels "
          f"into {SIGNATURES_FILE.relative_to(ROOT)}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_part"]:  # one process of `build`: _part KEY PART PARTS OUT_DIR
        _, key, part, parts, out_dir = argv
        _compile_part(key, int(part), int(parts), Path(out_dir))
        return 0
    parser = argparse.ArgumentParser(prog="python -m renderer.aot", description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("build", "record", "status", "clean"))
    parser.add_argument("--force", action="store_true", help="build: rebuild even when up to date")
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="build: compile in N processes (default: one per usable core)")
    args = parser.parse_args(argv)
    if args.command == "build":
        try:
            build(force=args.force, jobs=args.jobs)
        except Exception as exc:  # the JIT renders without the module: say why, in one line
            print(f"renderer.aot: compiled kernels not built ({type(exc).__name__}: {exc}); "
                  "renders use numba's JIT", file=sys.stderr)
            return 1
    elif args.command == "record":
        record()
    elif args.command == "clean":
        shutil.rmtree(AOT_DIR, ignore_errors=True)
    else:
        from .jit import _AOT_STATE, aot_module

        module = aot_module()
        print(f"compiled kernels: {aot_path().name} (CPU: {target_cpu()[0] or 'generic'})" if module is not None
              else f"numba JIT: {_AOT_STATE.get('why')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
