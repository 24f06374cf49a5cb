"""Whole-image rendering: batches of tiles as wavefronts, worker processes, what a render imports."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from renderer.compile import compile_scene
from renderer.errors import RenderAborted
from renderer.render import apportion, plan_batches, render, render_tiles
from renderer.scene import parse_scene
from renderer.tiles import split_tiles

from .helpers import scene_doc, subdivided_triangle

ROOT = Path(__file__).resolve().parents[2]
MESH = scene_doc(  # the quadrant scheme: camera rays are the pixels' samples (no first-pass apron)
    image={"width": 40, "height": 30},
    sampling={"mode": "adaptive"},
    objects=[{"type": "mesh", **subdivided_triangle([-2, -1, 0], [2, -1, 0], [0, 2, 0], 5), "material": "white"}],
)


def run_python(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout


@pytest.mark.parametrize("total,weights", [(10, [1, 1, 1]), (7, [5, 0, 2, 9]), (0, [3, 4]), (123457, [17, 1, 1, 600]),
                                           (5, [0, 0])])
def test_apportion_is_exact_and_proportional(total, weights):
    shares = apportion(total, weights)
    assert sum(shares) == total and all(s >= 0 for s in shares)
    w = weights if any(weights) else [1] * len(weights)
    for s, x in zip(shares, w):
        assert abs(s - total * x / sum(w)) < 1  # never more than one unit from the exact share


def test_apportion_gives_proportional_counts_exactly():
    assert apportion(30, [1, 2, 3]) == [5, 10, 15]
    assert apportion(2, [1, 1, 1]) == [1, 1, 0]  # ties go to the first tiles


@pytest.mark.parametrize("spp,tile,workers,target", [(1, 16, 1, 4096), (1, 16, 2, 10**9), (4, 8, 3, 5000), (None, 7, 1, 900)])
def test_batches_cover_every_tile_once_at_about_the_target_size(spp, tile, workers, target):
    sampling = {"mode": "uniform", "spp": spp} if spp else {"mode": "adaptive"}
    cs = compile_scene(parse_scene(scene_doc(image={"width": 100, "height": 60}, sampling=sampling)))
    tiles = split_tiles(cs.width, cs.height, tile)
    batches = plan_batches(cs, tiles, workers, target)
    flat = sorted(t.index for b in batches for t in b)
    assert flat == [t.index for t in tiles]
    assert len(batches) >= min(workers, len(tiles))
    per_pixel = spp or 4
    sizes = [sum(t.width * t.height for t in b) * per_pixel for b in batches]
    if len(batches) > workers:  # sized by the target, not by the worker count
        biggest_tile = tile * tile * per_pixel
        assert all(abs(s - target) <= target / 2 + biggest_tile for s in sizes)


def test_default_batches_are_large_wavefronts():
    cs = compile_scene(parse_scene(scene_doc(image={"width": 512, "height": 512}, sampling={"mode": "uniform", "spp": 1})))
    batches = plan_batches(cs, split_tiles(512, 512, 16), 2)
    assert len(batches) == 16  # 262,144 camera rays in wavefronts of 16,384, not 1,024 tiles of 256
    assert all(sum(t.width * t.height for t in b) == 16384 for b in batches)


def test_render_tiles_aborts_and_accepts_no_tiles():
    cs = compile_scene(parse_scene(scene_doc()))
    assert render_tiles(cs, []) == []
    with pytest.raises(RenderAborted):
        render_tiles(cs, split_tiles(cs.width, cs.height, 8), should_abort=lambda: True)


def test_small_images_use_every_worker():
    # No size threshold: two workers render a 40x30 image, each with its own Embree scene (20 batches, so
    # neither worker can take them all before the other starts).
    f = render(parse_scene(MESH), tile_size=8, workers=2, batch_samples=200)
    assert f.stats["embree_builds"] == 2
    assert f.stats["camera"] == int(f.samples.sum()) and f.done.all()


def test_forking_parent_never_builds_embree_and_workers_do():
    out = run_python(
        "import json, sys\n"
        "from renderer.scene import parse_scene\n"
        "from renderer.render import render\n"
        "from renderer.accel import embree_started\n"
        f"f = render(parse_scene(json.loads({json.dumps(json.dumps(MESH))})), tile_size=8, workers=2, batch_samples=200)\n"
        "from renderer.jit import mode\n"
        "print(embree_started(), f.stats['embree_builds'], mode(), 'renderer.lights' in sys.modules)\n"
    )
    started, builds, kernels, lights_loaded = out.split()
    # the parent left Embree to the two workers; it loaded the lighting stage before forking only when
    # its kernels run on numba's JIT (compiled ones cost a worker nothing to load)
    assert (started, builds) == ("False", "2")
    assert lights_loaded == str(kernels == "jit")


def test_a_background_only_scene_imports_no_kernel():
    doc = scene_doc(image={"width": 64, "height": 48}, objects=[], background=[0.2, 0.3, 0.4])
    out = run_python(
        "import json, sys\n"
        "from renderer.scene import parse_scene\n"
        "from renderer.render import render\n"
        f"f = render(parse_scene(json.loads({json.dumps(json.dumps(doc))})), tile_size=16, workers=2)\n"
        "print(sorted(m for m in ('numba', 'renderer.integrator', 'embreex', 'OpenImageIO') if m in sys.modules))\n"
        "print(f.rgb.reshape(-1, 3).min(axis=0).tolist(), f.rgb.reshape(-1, 3).max(axis=0).tolist())\n"
        "print(f.stats['camera'], int(f.samples.sum()))\n"
    )
    modules, lo_hi, counts = out.strip().splitlines()
    assert modules == "[]"
    bg = np.float32([0.2, 0.3, 0.4]).tolist()
    assert lo_hi == f"{bg} {bg}"
    assert counts.split()[0] == counts.split()[1] == str(64 * 48)  # progressive (the default): one sample a pixel


def test_analytic_scenes_do_not_import_embree():
    out = run_python(
        "import json, sys\n"
        "from renderer.scene import parse_scene\n"
        "from renderer.render import render\n"
        f"render(parse_scene(json.loads({json.dumps(json.dumps(scene_doc()))})), workers=1)\n"
        "from renderer.jit import mode\n"
        "print(mode(), 'numba' in sys.modules, 'embreex' in sys.modules)\n"
    )
    kernels, numba_imported, embree_imported = out.split()
    assert embree_imported == "False"
    # numba is imported only when the kernels run on its JIT (no compiled module, see renderer/jit.py)
    assert numba_imported == str(kernels == "jit")


@pytest.mark.parametrize("sampling", [{"mode": "adaptive", "max_depth": 3}, {"mode": "uniform", "spp": 5}])
def test_a_background_only_image_is_what_sampling_every_pixel_gives(sampling, monkeypatch):
    import renderer.adaptive as adaptive
    import renderer.tilerender as T

    sc = parse_scene(scene_doc(image={"width": 37, "height": 21}, objects=[], background=[0.1, 0.7, 0.3],
                               sampling=sampling))
    copied = render(sc, tile_size=8)
    sampler = (lambda *a, **k: adaptive.sample_uniform(*a, **k)[:4]) if sampling["mode"] == "uniform" else adaptive.sample_adaptive
    monkeypatch.setattr(T, "sample_background", sampler)  # sample every pixel instead of copying one
    sampled = render(sc, tile_size=8)
    assert np.array_equal(copied.rgb, sampled.rgb) and np.array_equal(copied.samples, sampled.samples)
    assert copied.stats["camera"] == sampled.stats["camera"] == int(sampled.samples.sum())
