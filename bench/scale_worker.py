"""One measured render in a fresh process (used by the scaling suite):

    python -m bench.scale_worker SPEC.json   ->  prints one JSON line

SPEC: {"scene": {...}, "base_dir": "...", "workers": 1, "tile_size": 64}.  Reports setup time
(parse + compile + Embree build), render time, and peak RSS of this process (holds the film) and
of its largest child (a tile worker) from getrusage.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time


def main() -> None:
    spec = json.loads(open(sys.argv[1]).read())
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from renderer.assets import AssetResolver
    from renderer.compile import get_compiled
    from renderer.render import render, warm
    from renderer.scene import parse_scene
    from renderer.stats import ray_count

    warm()
    # warm the lazy paths (numba cache loads, first-call imports) on a tiny copy, untimed
    tiny = dict(spec["scene"], image={"width": 8, "height": 8})
    render(parse_scene(tiny), AssetResolver(base_dir=spec.get("base_dir")), workers=spec.get("workers", 1))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    scene = parse_scene(spec["scene"])
    res = AssetResolver(base_dir=spec.get("base_dir"))
    cs = get_compiled(scene, res)
    if cs.accel.has_triangles and not getattr(cs.accel, "small_mesh", False) and spec.get("workers", 1) <= 1:  # Embree in a forking parent: fork-server path
        cs.accel.embree()
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    film = render(scene, res, tile_size=spec.get("tile_size", 64), workers=spec.get("workers", 1))
    dt = time.perf_counter() - t0
    print(json.dumps({"setup": setup, "render": dt, "rss_start_kb": rss0,
                      "rss_main_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                      "rss_child_kb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss,
                      "rays": ray_count(film.stats),
                      "pixels": film.width * film.height}))


if __name__ == "__main__":
    main()
