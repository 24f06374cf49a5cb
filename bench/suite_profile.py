"""Suite `profile`: pyinstrument profile of a real scene, time grouped by where it goes:
traversal, shading, textures/noise, volumes, sampling/spawning, Python overhead."""

from __future__ import annotations

from collections import defaultdict

from bench import common as C

# (module suffix, function or None) -> category; first match wins, checked from the innermost
# renderer frame outwards, so numpy calls count towards the renderer function that made them.
RULES = [
    ("renderer/accel.py", None, "traversal"),
    ("embreex", None, "traversal"),
    ("renderer/textures/noise.py", None, "noise"),
    ("renderer/textures/procedural.py", None, "noise"),
    ("renderer/volumes.py", None, "volumes"),
    ("renderer/textures/", None, "shading: textures + bump"),
    ("renderer/surface.py", None, "shading: textures + bump"),
    ("renderer/integrator.py", "interact", "shading: surface interaction"),
    ("renderer/integrator.py", "evaluate_materials", "shading: materials"),
    ("renderer/integrator.py", "direct_lighting", "shading: direct lighting"),
    ("renderer/integrator.py", "_light_slots", "sampling: light samples"),
    ("renderer/integrator.py", "_lobe", "sampling: lobes + spawning"),
    ("renderer/integrator.py", "_spawn", "sampling: lobes + spawning"),
    ("renderer/integrator.py", "spawn_secondary", "sampling: lobes + spawning"),
    ("renderer/lights.py", None, "sampling: light samples"),
    ("renderer/sampling.py", None, "sampling: RNG + warps"),
    ("renderer/camera.py", None, "sampling: camera rays"),
    ("renderer/adaptive.py", None, "sampling: adaptive/film"),
    ("renderer/integrator.py", "radiance", "Python overhead: wavefront loop (add.at, concat, masks)"),
    ("renderer/integrator.py", None, "Python overhead: wavefront loop (add.at, concat, masks)"),
]


def categorize(stack) -> str:
    for path, func in reversed(stack):
        for suffix, fn, cat in RULES:
            if suffix in path and (fn is None or fn == func):
                return cat
    return "Python overhead: other"


def walk(frame, stack, cats, funcs):
    stack = stack + [(frame.file_path or "", frame.function)]
    own = frame.time - sum(c.time for c in frame.children)
    if own > 0:
        cat = categorize(stack)
        cats[cat] += own
        # the innermost renderer frame (or the frame itself) names the entry
        name = next((f"{p.split('renderer/')[-1]}:{fn}" for p, fn in reversed(stack) if "renderer/" in p),
                    f"{frame.function} ({(frame.file_path or '').split('/')[-1]})")
        funcs[(name, cat)] += own
    for c in frame.children:
        walk(c, stack, cats, funcs)


def profile_scene(sd: C.SceneDoc):
    from pyinstrument import Profiler

    C.render_film(sd)  # warm: compile, kernels
    prof = Profiler(interval=0.0005)
    prof.start()
    film, t = C.render_film(sd)
    prof.stop()
    root = prof.last_session.root_frame()
    cats, funcs = defaultdict(float), defaultdict(float)
    walk(root, [], cats, funcs)
    return film, t, cats, funcs, prof


def run(args) -> str:
    C.warm()
    quick = args.quick
    parts = []
    from bench.scenes import make_meshes

    make_meshes.ensure()
    names = ["demo", "dist1", "diffuse_mesh"] if not quick else ["demo"]
    for name in names:
        if name == "diffuse_mesh":  # the limit-row scene of `core`: where the non-traversal time goes
            sd = C.SceneDoc.load(C.BENCH_SCENES / "diffuse_mesh.json").uniform(4)
        else:
            sd = C.demo_scene(name) or C.SceneDoc.load(C.SCENES / "classic.json")
        sd = sd.scaled(128 if quick else 240)
        film, t, cats, funcs, prof = profile_scene(sd)
        total = sum(cats.values())
        rows = [[c, v, 100 * v / total] for c, v in sorted(cats.items(), key=lambda kv: -kv[1])]
        top = sorted(funcs.items(), key=lambda kv: -kv[1])[:15]
        trows = [[f"`{n}`", c, v, 100 * v / total] for (n, c), v in top]
        html = C.OUT / f"profile_{sd.name}.html"
        html.write_text(prof.output_html())
        parts.append("\n".join([
            f"### `{sd.name}` {film.width}x{film.height}, its own sampling settings ({sd.doc['sampling'].get('mode')}), "
            f"1 process, warm: {t:.2f} s, {film.samples.mean():.1f} spp",
            "", "Time by category (self time of each frame, attributed to the innermost renderer function on its stack):",
            "", C.table(["category", "seconds", "%"], rows), "",
            "Top entries (renderer function incl. the numpy / numba / Embree calls it makes):", "",
            C.table(["function", "category", "seconds", "%"], trows, "llrr"), "",
            f"Full interactive profile: bench/out/{html.name}"]))
    return "\n\n".join(parts)
