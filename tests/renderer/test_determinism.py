"""The same scene gives bit-identical images whatever the tile size, batch size, tile order or worker count."""

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from renderer.compile import compile_scene
from renderer.render import render, render_tile, render_tiles
from renderer.scene import parse_scene
from renderer.stats import RAY_KINDS
from renderer.tiles import split_tiles

from .helpers import scene_doc, subdivided_triangle

ROOT = Path(__file__).resolve().parents[2]



DOC = scene_doc(  # the quadrant scheme: tiles render independently, each pixel's camera rays its own
    image={"width": 48, "height": 32},
    sampling={"mode": "adaptive"},
    camera={"position": [0, 1, 5], "look_at": [0, 0.5, 0], "fov": 45, "aperture": 0.05, "focus_distance": 5},
    textures={"check": {"type": "checker", "frequency": 3}},
    materials={
        "white": {"diffuse": "check", "specular": [0.3, 0.3, 0.3], "shininess": 30},
        "gloss": {"diffuse": [0.1, 0.1, 0.2], "reflect": 0.7, "glossy": {"exponent": 40, "samples": 3}},
        "glass": {"diffuse": 0, "transmit": 0.9, "reflect": 0.1},
    },
    lights=[{"type": "area", "shape": {"type": "sphere", "center": [3, 4, 3], "radius": 0.7}, "samples": 4}],
    objects=[
        {"type": "sphere", "center": [-0.8, 0.6, 0], "radius": 0.6, "material": "gloss"},
        {"type": "sphere", "center": [0.8, 0.6, 0.3], "radius": 0.6, "material": "glass"},
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "white"},
        {"type": "mesh", **subdivided_triangle([-2, 0, -1], [2, 0, -1], [0, 2, -1.5], 5), "material": "white"},
    ],
)
# Uniform sampling with more samples than one wavefront holds for a large batch (sums over sample chunks).
UNIFORM = dict(DOC, sampling={"mode": "uniform", "spp": 6, "seed": 3})


@pytest.fixture(scope="module")
def reference():
    return render(parse_scene(DOC), tile_size=64)


@pytest.fixture(scope="module")
def uniform_reference():
    return render(parse_scene(UNIFORM), tile_size=64)


def same(a, b):
    return np.array_equal(a.rgb, b.rgb) and np.array_equal(a.samples, b.samples) and np.array_equal(a.capped, b.capped)


@pytest.mark.parametrize("tile_size", [7, 16, 33])
def test_tile_size_does_not_change_a_bit(reference, tile_size):
    assert same(render(parse_scene(DOC), tile_size=tile_size), reference)


@pytest.mark.parametrize("batch_samples", [1, 700, 5000, 10**9])
def test_batch_size_does_not_change_a_bit(reference, batch_samples):
    # 1: every tile is its own wavefront; 10**9: the whole image is one wavefront
    assert same(render(parse_scene(DOC), tile_size=8, batch_samples=batch_samples), reference)


@pytest.mark.parametrize("tile_size,batch_samples", [(5, 1), (16, 4608), (48, 10**9)])
def test_uniform_sampling_is_independent_of_tiles_and_batches(uniform_reference, tile_size, batch_samples, monkeypatch):
    # With wavefronts of at most 3000 rays a 25-pixel batch traces a pixel's 6 samples in one chunk, a
    # 768-pixel batch (three 16x16 tiles) in chunks of 3 + 3 and the whole image one sample at a time.
    import renderer.adaptive as adaptive

    monkeypatch.setattr(adaptive, "SAMPLE_WAVEFRONT", 3000)
    f = render(parse_scene(UNIFORM), tile_size=tile_size, batch_samples=batch_samples)
    assert same(f, uniform_reference)


def test_tile_order_does_not_change_a_bit(reference):
    cs = compile_scene(parse_scene(DOC))
    tiles = split_tiles(cs.width, cs.height, 16)
    rng = np.random.default_rng(1)
    img = np.zeros_like(reference.rgb)
    for i in rng.permutation(len(tiles)):
        r = render_tile(cs, tiles[i])
        t = r.tile
        img[t.y0:t.y1, t.x0:t.x1] = r.rgb
    assert np.array_equal(img, reference.rgb)


def test_render_tiles_matches_render_tile_and_its_stats_add_up():
    cs = compile_scene(parse_scene(DOC))
    tiles = split_tiles(cs.width, cs.height, 8)
    order = np.random.default_rng(2).permutation(len(tiles))[:9]
    batch = [tiles[i] for i in order]
    together = render_tiles(cs, batch)
    alone = [render_tile(cs, t) for t in batch]
    assert [r.tile for r in together] == batch
    for a, b in zip(together, alone):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.samples, b.samples)
        assert a.stats["camera"] == int(a.samples.sum())  # camera rays are apportioned exactly
        assert a.stats["pixels"] == a.tile.width * a.tile.height
    # counts that are sums over samples add up to the same totals, batched or not
    sum_together = sum((Counter(r.stats) for r in together), Counter())
    sum_alone = sum((Counter(r.stats) for r in alone), Counter())
    for k in RAY_KINDS + ("splits", "pixels", "texture_lookups"):
        assert sum_together[k] == sum_alone[k], k
    assert sum_together["shadow"] > 0 and sum_together["glossy"] > 0
    # one wavefront loop for the batch, one per tile alone
    assert sum_together["wavefronts"] < sum_alone["wavefronts"]


def test_two_workers_match_one_from_a_fork_server(reference, uniform_reference):
    # This test process has started Embree (the references have a mesh): workers come from a fork server.
    from renderer.accel import embree_started

    assert embree_started()
    assert same(render(parse_scene(DOC), tile_size=16, workers=2), reference)
    assert same(render(parse_scene(UNIFORM), tile_size=7, workers=3, batch_samples=2000), uniform_reference)


def test_forked_workers_match_one(reference, tmp_path):
    # A fresh process that never started Embree forks its workers after compiling the scene.
    code = (
        "import json, sys, numpy as np\n"
        "from renderer.scene import parse_scene\n"
        "from renderer.render import render\n"
        "from renderer.accel import embree_started\n"
        f"f = render(parse_scene(json.loads({json.dumps(json.dumps(DOC))})), tile_size=8, workers=2, batch_samples=500)\n"
        "assert not embree_started(), 'the parent built an Embree scene'\n"
        f"np.save({str(tmp_path / 'rgb.npy')!r}, f.rgb)\n"
        f"np.save({str(tmp_path / 'samples.npy')!r}, f.samples)\n"
        "print(f.stats['embree_builds'])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.split()[-1]) == 2  # each worker built its own Embree scene
    assert np.array_equal(np.load(tmp_path / "rgb.npy"), reference.rgb)
    assert np.array_equal(np.load(tmp_path / "samples.npy"), reference.samples)


def test_seed_changes_the_noise_but_not_the_mean(reference):
    doc = dict(DOC, sampling={"mode": "adaptive", "seed": 99})
    f = render(parse_scene(doc))
    assert not np.array_equal(f.rgb, reference.rgb)
    assert abs(float(f.rgb.mean()) - float(reference.rgb.mean())) < 0.02 * float(reference.rgb.mean()) + 1e-3
