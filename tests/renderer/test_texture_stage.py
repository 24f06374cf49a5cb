"""Textures through the whole pipeline: mapping, MIP filtering at the horizon, bump, stage gating."""

import os
import tempfile

import numpy as np

from renderer import imageio
from renderer.assets import AssetResolver
from renderer.cli import SCENES_DIR
from renderer.render import render
from renderer.scene import parse_scene

from .helpers import film, scene_doc


def _floor(filter_, width=96, height=64):
    doc = scene_doc(
        image={"width": width, "height": height},
        camera={"position": [0, 1.0, 0], "look_at": [0, 0.6, -10], "fov": 40},
        background=[0, 0, 0], ambient=[1, 1, 1], lights=[],
        textures={"fine": {"type": "image", "file": "assets/checker_fine.png", "filter": filter_, "scale": [4, 4]}},
        materials={"floor": {"diffuse": "fine"}},
        sampling={"mode": "uniform", "spp": 1, "jitter": False},
        objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}],
    )
    return render(parse_scene(doc), AssetResolver(base_dir=SCENES_DIR))


def test_receding_checkerboard_converges_to_its_mean_without_moire():
    texels = imageio.read_image(SCENES_DIR / "assets" / "checker_fine.png")[..., :3]
    mean = float(texels.mean())
    f = _floor("trilinear")
    far = f.rgb[33:40, :, 0].astype(np.float64)  # rows just below the horizon: many texels per pixel
    assert abs(far.mean() - mean) < 0.02 * max(mean, 1e-3) + 0.01
    assert far.std() < 0.05  # no moire: the far floor is an even grey
    # nearest-neighbour lookups of the same scene alias: the trilinear filter is what removes it
    g = _floor("nearest")
    assert g.rgb[33:40, :, 0].std() > 3 * far.std()


def test_texture_stage_is_entered_only_by_textured_scenes():
    plain = film(scene_doc())
    assert plain.stats["stage_texture"] == 0 and plain.stats["texture_lookups"] == 0
    doc = scene_doc(textures={"w": {"type": "wood"}}, materials={"white": {"diffuse": "w"}})
    textured = film(doc)
    assert textured.stats["stage_texture"] > 0 and textured.stats["texture_lookups"] > 0


def test_spherical_mapping_puts_the_seam_at_plus_x():
    # u < 0.5 red, u >= 0.5 blue, seen from +z: the sphere's +z point has u = 0.75 -> blue,
    # and seen from -z (u = 0.25) red
    img = np.zeros((8, 16, 3), np.float32)
    img[:, :8] = (1, 0, 0)
    img[:, 8:] = (0, 0, 1)
    with tempfile.TemporaryDirectory() as tmp:
        imageio.write_exr(os.path.join(tmp, "halves.exr"), img)
        for z, expect in ((5.0, 2), (-5.0, 0)):
            doc = scene_doc(camera={"position": [0, 0, z], "look_at": [0, 0, 0], "fov": 10},
                            ambient=[1, 1, 1], lights=[], sampling={"mode": "uniform", "spp": 1, "jitter": False},
                            textures={"h": {"type": "image", "file": "halves.exr", "filter": "nearest"}},
                            materials={"white": {"diffuse": "h"}})
            f = render(parse_scene(doc), AssetResolver(base_dir=tmp))
            centre = f.rgb[12, 16]
            assert int(np.argmax(centre)) == expect, (z, centre)


def test_bump_map_changes_shading_but_not_geometry():
    flat = scene_doc(image={"width": 48, "height": 32},
                     objects=[{"type": "mesh", "vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]],
                               "uvs": [[0, 0], [1, 0], [1, 1], [0, 1]], "triangles": [[0, 1, 2], [0, 2, 3]],
                               "material": "white"}])
    bumped = dict(flat, textures={"tiles": {"type": "image", "file": "assets/bump_tiles.png"}},
                  materials={"white": {"diffuse": [0.8, 0.8, 0.8], "bump": {"texture": "tiles", "scale": 1.0}}})
    a = render(parse_scene(flat), AssetResolver(base_dir=SCENES_DIR))
    b = render(parse_scene(bumped), AssetResolver(base_dir=SCENES_DIR))
    covered = a.rgb[..., 0] > 0
    assert np.array_equal(covered, b.rgb[..., 0] > 0)  # same silhouette
    assert np.abs(a.rgb - b.rgb)[covered].mean() > 0.01  # different shading
    assert b.stats["bump_lookups"] > 0 and np.isfinite(b.rgb).all()
