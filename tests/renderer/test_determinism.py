"""The same scene gives bit-identical images whatever the tile size, tile order or process count."""

import numpy as np
import pytest

from renderer.compile import compile_scene
from renderer.render import render, render_tile
from renderer.scene import parse_scene
from renderer.tiles import split_tiles

from .helpers import scene_doc

DOC = scene_doc(
    image={"width": 48, "height": 32},
    camera={"position": [0, 1, 5], "look_at": [0, 0.5, 0], "fov": 45, "aperture": 0.05, "focus_distance": 5},
    materials={
        "white": {"diffuse": [0.7, 0.7, 0.7], "specular": [0.3, 0.3, 0.3], "shininess": 30},
        "gloss": {"diffuse": [0.1, 0.1, 0.2], "reflect": 0.7, "glossy": {"exponent": 40, "samples": 3}},
        "glass": {"diffuse": 0, "transmit": 0.9, "reflect": 0.1},
    },
    lights=[{"type": "area", "shape": {"type": "sphere", "center": [3, 4, 3], "radius": 0.7}, "samples": 4}],
    objects=[
        {"type": "sphere", "center": [-0.8, 0.6, 0], "radius": 0.6, "material": "gloss"},
        {"type": "sphere", "center": [0.8, 0.6, 0.3], "radius": 0.6, "material": "glass"},
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "white"},
        {"type": "mesh", "vertices": [[-2, 0, -1], [2, 0, -1], [0, 2, -1.5]], "triangles": [[0, 1, 2]], "material": "white"},
    ],
)


@pytest.fixture(scope="module")
def reference():
    return render(parse_scene(DOC), tile_size=64)


@pytest.mark.parametrize("tile_size", [7, 16, 33])
def test_tile_size_does_not_change_a_bit(reference, tile_size):
    f = render(parse_scene(DOC), tile_size=tile_size)
    assert np.array_equal(f.rgb, reference.rgb)
    assert np.array_equal(f.samples, reference.samples)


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


def test_two_processes_match_one(reference, monkeypatch):
    import renderer.render as R

    monkeypatch.setattr(R, "IN_PROCESS_PIXELS", 0)  # use the pool even for this small image
    f = render(parse_scene(DOC), tile_size=16, workers=2)
    assert np.array_equal(f.rgb, reference.rgb)
    assert np.array_equal(f.samples, reference.samples)


def test_seed_changes_the_noise_but_not_the_mean(reference):
    doc = dict(DOC, sampling={"seed": 99})
    f = render(parse_scene(doc))
    assert not np.array_equal(f.rgb, reference.rgb)
    assert abs(float(f.rgb.mean()) - float(reference.rgb.mean())) < 0.02 * float(reference.rgb.mean()) + 1e-3
