"""Adaptive supersampling and the heatmap."""

import numpy as np

from renderer import imageio
from renderer.adaptive import cell_id
from renderer.film import heatmap_gray

from .helpers import film, scene_doc


def test_cell_ids_are_unique_across_levels():
    ids = []
    for level in range(1, 5):
        iy, ix = np.mgrid[0:2**level, 0:2**level]
        ids.append(cell_id(level, ix.ravel(), iy.ravel()))
    ids = np.concatenate(ids)
    assert len(np.unique(ids)) == len(ids)


def test_constant_image_takes_exactly_the_base_samples():
    f = film(scene_doc(objects=[], background=[0.3, 0.4, 0.5], sampling={"max_depth": 3}))
    assert (f.samples == 4).all()
    assert f.stats["camera"] == 4 * f.samples.size
    np.testing.assert_allclose(f.rgb, np.broadcast_to([0.3, 0.4, 0.5], f.rgb.shape), rtol=1e-6)


def _edge_scene(max_depth=2):
    # An emissive box covering x < 0.1 of the view: a vertical edge through column 16 (0.44 px into it).
    return scene_doc(
        image={"width": 32, "height": 16},
        camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 40},
        materials={"lamp": {"diffuse": 0, "emissive": [1, 1, 1]}},
        lights=[],
        objects=[{"type": "box", "min": [-50, -50, -1], "max": [0.1, 50, 0], "material": "lamp"}],
        sampling={"max_depth": max_depth, "seed": 3},
    )


def test_vertical_edge_refines_only_pixels_on_the_edge():
    f = film(_edge_scene())
    refined_cols = np.nonzero((f.samples > 4).any(axis=0))[0]
    assert refined_cols.tolist() == [16]
    # a pixel is refined when its four jittered samples straddle the edge (all but ~1.4% of them)
    assert (f.samples[:, 16] > 4).mean() >= 0.8


def test_each_split_adds_exactly_three_rays_and_stats_agree():
    f = film(_edge_scene(max_depth=3))
    assert ((f.samples - 4) % 3 == 0).all()
    assert f.stats["camera"] == int(f.samples.sum())
    assert f.stats["splits"] * 3 == int(f.samples.sum()) - 4 * f.samples.size
    assert f.samples.max() <= 4 ** 4


def test_edge_pixel_value_is_area_weighted_coverage():
    f = film(_edge_scene(max_depth=4))
    # the edge column is covered 0.44 of its width; area-weighted leaves estimate it without bias
    col = f.rgb[:, 16, 0]
    assert np.median(np.abs(col - 0.44)) < 1 / 16
    assert abs(col.mean() - 0.44) < 0.04
    assert (f.rgb[:, :16, 0] == 1.0).all() and (f.rgb[:, 17:, 0] == 0.0).all()


def test_heatmap_png_equals_the_counts(tmp_path):
    f = film(_edge_scene())
    gain = 255 / 64
    path = tmp_path / "heat.png"
    imageio.write_gray8(path, heatmap_gray(f.samples, gain))
    back = imageio.read_image(path)  # 8-bit is read as sRGB; undo that to get the stored bytes
    stored = np.round(imageio.linear_to_srgb(back[..., 0]) * 255).astype(int)
    np.testing.assert_array_equal(stored, np.clip(np.round(f.samples * gain), 0, 255).astype(int))


def test_exr_keeps_exact_counts(tmp_path):
    f = film(_edge_scene())
    imageio.write_exr(tmp_path / "x.exr", f.rgb, f.samples)
    pixels, names = imageio.read_exr_channels(tmp_path / "x.exr")
    assert names == ["R", "G", "B", "samples"]
    np.testing.assert_array_equal(pixels[..., 3].astype(int), f.samples)
