"""One process of the `speed` suite: measurements of ONE renderer tree (baseline or current).

    cd TREE && PYTHONPATH=TREE python /path/to/bench/speed_worker.py SPEC.json   ->  one JSON line

Run by file path (not `-m bench.…`) so that `renderer` is imported from TREE while the
measurement code (bench/common.py: SceneDoc, render_film, limit_row, the ray recorder and
replay) comes from the checkout this file belongs to.  It only uses renderer APIs both
revisions have (parse_scene, AssetResolver, get_compiled, render, warm, accel.Accelerator).

SPEC: {"tasks": [{"kind": "time" | "profile" | "limit", "name": str, "doc": {...},
"base_dir": str, "workers": 1, "repeats": 3, "min_time": 2.0, "spp": 4, "save": path}, ...]}.

* time: untimed warm render (compile, Embree build, kernel loading), then timed renders,
  repeated while the best is under `min_time` (at most `repeats`) -> times, ray counts; with
  `save`, the last film's rgb, samples and error (when it has one) go to that .npz file.
* profile: one render with stage accounting (renderer/profiling.py when the tree has it and
  its integrator records stages, else cProfile of the old stage functions, exclusive times),
  plus the time spent in numba kernels and Embree queries (compiled code).
* limit: bench/common.py `limit_row` (render vs replay of its ray batches through bare traversal).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
# What counted as a ray before renderer.stats existed: this worker also runs against such revisions (the
# speed suite's default baseline is one); a revision with renderer.stats counts with its own ray_count.
PRE_STATS_RAY_KINDS = ["camera", "shadow", "reflection", "refraction", "glossy", "translucent"]

# Stage functions of the pre-profiling integrator (stage, module, attribute path, only-when-called-from),
# named like the stages renderer/profiling.py records: volume transmittance of shadow rays counts as
# `shadow`, radiance accumulation inside `radiance` as `film`.  Nested stage calls (textures inside
# materials, shadow queries inside lighting) are subtracted from their caller, so stage times are
# exclusive and add up.
OLD_STAGES = [
    ("camera", "renderer.integrator", "camera_rays", None),
    ("intersect", "renderer.accel", "Accelerator.intersect", None),
    ("shadow", "renderer.accel", "Accelerator.occluded", None),
    ("shadow", "renderer.volumes", "transmittance", None),
    ("volumes", "renderer.volumes", "volume_stage", None),
    ("interact", "renderer.integrator", "interact", None),
    ("materials", "renderer.integrator", "evaluate_materials", None),
    ("textures", "renderer.surface", "apply_textures", None),
    ("lighting", "renderer.integrator", "direct_lighting", None),
    ("spawn", "renderer.integrator", "spawn_secondary", None),
    ("film", "renderer.integrator", "accumulate", "renderer.integrator.radiance"),
]


def load_common():
    """Return this checkout's bench/common.py as a module (not the tree's own `bench` package)."""
    spec = importlib.util.spec_from_file_location("tessera_speed_common", HERE / "common.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def ray_counts(stats: dict) -> tuple[int, int]:
    """Return (camera rays, all traced rays) of a film's statistics, rays as the revision under test counts them."""
    try:
        from renderer.stats import ray_count
    except ImportError:
        return int(stats.get("camera", 0)), int(sum(int(stats.get(k, 0)) for k in PRE_STATS_RAY_KINDS))
    return int(stats.get("camera", 0)), ray_count(stats)


def task_time(C, t: dict) -> dict:
    """Warm, then time renders of t['doc']; returns all times, the best, and ray counts."""
    sd = C.SceneDoc(t["doc"], Path(t["base_dir"]), t["name"])
    workers = int(t.get("workers", 1))
    warm_sd = sd.scaled(32)
    C.render_film(warm_sd, workers=1)  # untimed: loads every kernel this scene uses
    if workers > 1:
        C.render_film(sd, workers=workers)  # untimed: the pool's first spawn also loads caches from disk
    times, film = [], None
    while len(times) < max(1, int(t.get("repeats", 1))):
        film, dt = C.render_film(sd, workers=workers)
        times.append(dt)
        if min(times) >= float(t.get("min_time", 0.0)):
            break
    cam, rays = ray_counts(film.stats)
    if t.get("save"):
        import numpy as np

        np.savez_compressed(t["save"], rgb=film.rgb, samples=film.samples,
                            **({} if film.error is None else {"error": film.error}))
    return {"times": times, "best": min(times), "camera": cam, "rays": rays, "pixels": film.width * film.height,
            "size": [film.width, film.height], "spp_mean": float(film.samples.mean())}


class _EmbreeTimer:
    """Stands in for an Embree scene: forwards everything, times `run` (the ray queries)."""

    def __init__(self, real, acc: dict):
        self._real = real
        self._acc = acc

    def run(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return self._real.run(*a, **k)
        finally:
            self._acc["embree"] += time.perf_counter() - t0
            self._acc["embree_calls"] += 1

    def __getattr__(self, name):
        return getattr(self._real, name)


def instrument_compiled(cs) -> tuple[dict, callable]:
    """Time every Python -> numba kernel call and every Embree query; returns (totals, undo).

    A kernel is a numba dispatcher (older trees) or a renderer.jit.Kernel (compiled ahead of time or
    JIT); numba itself is imported only when something already did.
    """
    kinds: list[type] = []
    try:
        from renderer.jit import Kernel

        kinds.append(Kernel)
    except ImportError:
        pass
    if "numba" in sys.modules or not kinds:
        from numba.core.dispatcher import Dispatcher

        kinds.append(Dispatcher)
    kernel_types = tuple(kinds)

    acc = {"numba": 0.0, "numba_calls": 0, "embree": 0.0, "embree_calls": 0}
    undo = []

    class Timed:
        """Calls the kernel and charges its time; anything else (py_func, signatures) goes to the kernel."""

        def __init__(self, disp):
            self._disp = disp

        def __call__(self, *a, **k):
            t0 = time.perf_counter()
            try:
                return self._disp(*a, **k)
            finally:
                acc["numba"] += time.perf_counter() - t0
                acc["numba_calls"] += 1

        def __getattr__(self, name):
            return getattr(self._disp, name)

    def wrap(disp):
        return Timed(disp)

    wrapped = {}
    for modname, mod in list(sys.modules.items()):
        if mod is None or not (modname == "renderer" or modname.startswith("renderer.")):
            continue
        for k, v in list(vars(mod).items()):
            if isinstance(v, kernel_types):  # module globals: `kernel(...)` from Python
                setattr(mod, k, wrapped.setdefault(id(v), wrap(v)))
                undo.append((mod, k, v))
            elif isinstance(v, type) and v.__module__ == modname:  # class attributes: `_kernel = staticmethod(k)`
                for k2, v2 in list(vars(v).items()):
                    f = v2.__func__ if isinstance(v2, staticmethod) else v2
                    if isinstance(f, kernel_types) and isinstance(v2, staticmethod):
                        setattr(v, k2, staticmethod(wrapped.setdefault(id(f), wrap(f))))
                        undo.append((v, k2, v2))
    real = getattr(cs.accel, "_embree", None)
    if real is not None:
        cs.accel._embree = _EmbreeTimer(real, acc)

    def restore():
        for mod, k, v in undo:
            setattr(mod, k, v)
        if real is not None:
            cs.accel._embree = real

    return acc, restore


def _resolve(modname: str, attr: str):
    obj = importlib.import_module(modname)
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def _code_key(fn) -> tuple | None:
    code = getattr(fn, "__code__", None)
    return None if code is None else (code.co_filename, code.co_firstlineno, code.co_name)


def cprofile_stages(stats: dict) -> dict:
    """Exclusive seconds per stage from pstats data: cumulative time of each old stage function (only
    its calls from the named caller, where one is given) minus the cumulative time of stage functions
    it called directly.  Returns {stage: [seconds, calls, None]}."""
    keys, only = {}, {}
    for stage, modname, attr, caller in OLD_STAGES:
        key = _code_key(_resolve(modname, attr))
        if key is not None:
            keys[key] = stage
            if caller:
                mod, _, name = caller.rpartition(".")
                only[key] = _code_key(_resolve(mod, name))
    out: dict[str, list] = {}
    for key, stage in keys.items():
        if key not in stats:
            continue
        cc, nc, tt, ct, callers = stats[key]
        if key in only:  # e.g. accumulate: its calls from radiance only (not the adaptive sampler's)
            edge = callers.get(only[key])
            if edge is None:
                continue
            nc, ct = edge[1], edge[3]
        rec = out.setdefault(stage, [0.0, 0, None])
        rec[0] += ct
        rec[1] += nc
    for key, stage in keys.items():  # subtract nested stage calls from their direct caller's stage
        if key not in stats:
            continue
        for caller, edge in stats[key][4].items():
            counted = key not in only or only[key] == caller
            if caller in keys and caller != key and counted and keys[caller] in out:
                out[keys[caller]][0] -= edge[3]
    return out


def task_profile(C, t: dict) -> dict:
    """One render with stage accounting and compiled-code timers; see the module docstring."""
    sd = C.SceneDoc(t["doc"], Path(t["base_dir"]), t["name"])
    from renderer.compile import get_compiled

    C.render_film(sd.scaled(32))
    if t.get("warm", True):
        C.render_film(sd)  # warm at full size (every kernel specialisation this render uses)
    cs = get_compiled(sd.parsed(), sd.resolver())
    try:
        prof = importlib.import_module("renderer.profiling")
        prof.enable()  # does this tree's integrator record stages?  (a tiny render tells)
        C.render_film(sd.scaled(32))
        records = bool(prof.snapshot())
        prof.enable(False)
        if not records:
            prof = None
    except ImportError:
        prof = None
    if getattr(cs.accel, "has_triangles", False) and not getattr(cs.accel, "small_mesh", False):
        cs.accel.embree()  # built now, so the timers below wrap the scene this render queries

    def timed_render(stage_accounting: bool) -> tuple:
        """Render with the compiled-code timers (and renderer/profiling.py stages); falls back to a
        render without the timers if a kernel refuses a wrapped argument."""
        acc, restore = instrument_compiled(cs)
        try:
            if stage_accounting:
                prof.enable()
            film, wall = C.render_film(sd)
            stages = {k: list(v) for k, v in prof.snapshot().items()} if stage_accounting else {}
            return film, wall, stages, acc, None
        except Exception as exc:  # noqa: BLE001 - reported in the table, the stage profile still counts
            restore()
            if stage_accounting:
                prof.enable()
            film, wall = C.render_film(sd)
            stages = {k: list(v) for k, v in prof.snapshot().items()} if stage_accounting else {}
            return film, wall, stages, {}, f"{type(exc).__name__}: {exc}"
        finally:
            if stage_accounting:
                prof.enable(False)
            restore()

    if prof is not None:  # stages and compiled-code timers in one pass (both cost ~1 µs per call)
        film, wall, stages, acc, cerr = timed_render(True)
        source, compiled_wall = "renderer/profiling.py", wall
    else:  # cProfile of the old stage functions, then a separate pass for the compiled-code timers
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
        film, wall = C.render_film(sd)
        pr.disable()
        stages = cprofile_stages(pstats.Stats(pr).stats)
        source = "cProfile (old stage functions)"
        _, compiled_wall, _, acc, cerr = timed_render(False)
    cam, rays = ray_counts(film.stats)
    return {"wall": wall, "stages": stages, "source": source, "camera": cam, "rays": rays, "compiled": acc,
            "compiled_wall": compiled_wall, "compiled_error": cerr, "size": [film.width, film.height]}


def task_limit(C, t: dict) -> dict:
    """bench/common.py limit_row of t['doc'] at t['spp'] (render time / bare traversal time)."""
    sd = C.SceneDoc(t["doc"], Path(t["base_dir"]), t["name"])
    C.render_film(sd.scaled(32).uniform(int(t.get("spp", 4))))
    row = C.limit_row(sd, int(t.get("spp", 4)))
    return {k: (float(v) if isinstance(v, float) else v) for k, v in row.items()}


def main() -> None:
    spec = json.loads(Path(sys.argv[1]).read_text())
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    C = load_common()
    import renderer

    C.warm()
    out = {"renderer": str(Path(renderer.__file__).resolve().parent), "tasks": []}
    for t in spec["tasks"]:
        fn = {"time": task_time, "profile": task_profile, "limit": task_limit}[t["kind"]]
        try:
            res = fn(C, t)
        except Exception as exc:  # one failing measurement (e.g. an API the baseline lacks) is reported, not fatal
            res = {"error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc(limit=4)}
        res["kind"] = t["kind"]
        res["label"] = t.get("label", t["kind"])
        out["tasks"].append(res)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
