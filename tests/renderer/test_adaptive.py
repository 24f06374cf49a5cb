"""Adaptive supersampling and the heatmap."""

import numpy as np

from renderer import imageio
from renderer.adaptive import (_SLOT_X, _SLOT_Y, SampleGroups, _group_sum, accumulate, accumulate_groups, cell_id,
                               contrast_exceeds, contrast_kernel, split_groups)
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
    f = film(scene_doc(objects=[], background=[0.3, 0.4, 0.5], sampling={"mode": "adaptive", "max_depth": 3}))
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
        sampling={"mode": "adaptive", "max_depth": max_depth, "seed": 3},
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


# --------------------------------------------------------------------------- the compiled bookkeeping

def test_the_contrast_kernel_is_the_numpy_definition():
    rng = np.random.default_rng(5)
    for k in (4, 9):  # adaptive's quadrants, progressive's 3x3 neighbourhood
        values = rng.uniform(0.0, 2.0, (4000, k, 3)) ** 3
        values[rng.random(values.shape) < 0.15] = 0.0
        values[:500] = values[:500, :1]  # flat groups: no contrast at all
        values[500:1500] = values[500:1500, :1] * rng.uniform(0.6, 1.4, (1000, k, 3))  # near the thresholds
        for mode, thr in (("mitchell", [0.4, 0.3, 0.6]), ("mitchell", [0.0, 0.0, 0.0]), ("sum", [0.5, 0, 0])):
            thr = np.array(thr)
            hot = np.empty(len(values), bool)
            contrast_kernel(values, thr, mode == "sum", hot)
            assert np.array_equal(hot, contrast_exceeds(values, thr, mode))
            assert not hot[:500].any() and hot[1500:].all()
            if thr.any():
                assert 0.05 < hot[500:1500].mean() < 0.95


def test_contrast_sees_every_sample_of_the_group():
    # progressive mode asks whether a pixel differs from any of its eight neighbours: the last counts too
    values = np.full((1, 9, 3), 0.5)
    values[0, 8] = 0.0
    hot = np.empty(1, bool)
    contrast_kernel(values, np.array([0.4, 0.3, 0.6]), False, hot)
    assert hot[0] and contrast_exceeds(values, np.array([0.4, 0.3, 0.6]), "mitchell")[0]


def test_group_accumulation_sums_like_bincount():
    rng = np.random.default_rng(6)
    P, m = 300, 2000
    pix = rng.integers(0, P, m)
    values = rng.uniform(-1.0, 3.0, (m, 4, 3))
    take = rng.random(m) < 0.7
    start = rng.uniform(0.0, 1.0, (P, 3))
    expect = start.copy()
    accumulate(expect, pix[take], _group_sum(values[take]) * 0.0625)
    got = start.copy()
    accumulate_groups(got, pix, values, take, 0.0625, np.empty((P, 3)))
    assert np.array_equal(got, expect)


def test_splitting_keeps_each_sample_in_its_sub_cell_and_asks_three_new_ones():
    rng = np.random.default_rng(7)
    m, level = 500, 2
    res = 1 << (level + 1)
    g_pix = rng.integers(0, 50, m)
    g_ix0 = 2 * rng.integers(0, 2, m)  # level-2 groups: cell origins 0 or 2
    g_iy0 = 2 * rng.integers(0, 2, m)
    cells = np.stack([g_ix0[:, None] + _SLOT_X, g_iy0[:, None] + _SLOT_Y], axis=2)  # (m, 4, 2)
    pos = (cells + rng.random((m, 4, 2))) / (1 << level)  # a sample inside each level-2 cell
    values = rng.random((m, 4, 3))
    split = rng.random(m) < 0.4
    s = int(split.sum())
    out = [np.empty(4 * s, np.int64) for _ in range(3)] + [np.full((4 * s, 4, 3), np.nan),
                                                           np.full((4 * s, 4, 2), np.nan)]
    grp, slot = np.empty(12 * s, np.int64), np.empty(12 * s, np.int64)
    split_groups(split, SampleGroups(g_pix, g_ix0, g_iy0, values, pos), float(res), SampleGroups(*out), grp, slot)
    c_pix, c_ix, c_iy, new_vals, new_pos = out
    sp = np.flatnonzero(split)
    assert np.array_equal(c_pix, np.repeat(g_pix[sp], 4))
    assert np.array_equal(c_ix, (g_ix0[sp][:, None] + _SLOT_X).ravel())
    assert np.array_equal(c_iy, (g_iy0[sp][:, None] + _SLOT_Y).ravel())
    # the parent cell's sample sits in the sub-cell that contains it, the other three are to trace
    old_slot = np.isfinite(new_vals[:, :, 0]).argmax(axis=1)
    assert (np.isfinite(new_vals[:, :, 0]).sum(axis=1) == 1).all()
    assert np.array_equal(new_vals[np.arange(4 * s), old_slot], values[sp].reshape(-1, 3))
    assert np.array_equal(new_pos[np.arange(4 * s), old_slot], pos[sp].reshape(-1, 2))
    sub = np.floor(new_pos[np.arange(4 * s), old_slot] * res).astype(np.int64) - 2 * np.stack([c_ix, c_iy], 1)
    assert np.array_equal(sub[:, 1] * 2 + sub[:, 0], old_slot)
    expect = [(r, t) for r in range(4 * s) for t in range(4) if t != old_slot[r]]
    assert list(zip(grp.tolist(), slot.tolist())) == expect
