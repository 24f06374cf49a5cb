"""Texture filtering converges to the right image: footprints follow the sample spacing and are
anisotropic at grazing angles (renderer/surface.py, renderer/textures/kernels.py).

The reference of a rendered checker floor is the unfiltered checker point-sampled at 64 x 64
jittered positions in every pixel (the pixel's area average, which a converged render must match).
"""

import numpy as np
import pytest

from renderer.compile import compile_scene
from renderer.render import render
from renderer.scene import parse_scene
from renderer.textures.image import ImageTextureData
from renderer.textures.procedural import checker_value

W, H = 64, 48


def floor_doc(spp=16, frequency=2.0, space="uv", mode="uniform", camera=None, point=(0.0, 0.0, 0.0)):
    """A checker floor (plane y = point.y) under ambient light only: each pixel is the checker's mean over it."""
    cam = camera or {"position": [0, 1.0, 0], "look_at": [0, 0.75, -10], "fov": 40}
    return {"image": {"width": W, "height": H}, "camera": cam, "background": [0, 0, 0], "ambient": [1, 1, 1],
            "lights": [],
            "textures": {"c": {"type": "checker", "frequency": frequency, "space": space,
                               "colors": [[0, 0, 0], [1, 1, 1]]}},
            "materials": {"f": {"diffuse": "c"}},
            "sampling": {"mode": mode, "spp": spp, "seed": 3},
            "objects": [{"type": "plane", "point": list(point), "normal": [0, 1, 0], "material": "f"}]}


def reference(doc, n=64, seed=0):
    """Return (H, W) the unfiltered checker of `doc` averaged over n x n jittered points per pixel,
    and (H,) bool: rows every point of which hits the floor."""
    cs = compile_scene(parse_scene(doc))
    f = doc["textures"]["c"]["frequency"]
    y0 = doc["objects"][0]["point"][1]
    rng = np.random.default_rng(seed)
    g = np.arange(n)
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    out = np.zeros((H, W))
    full = np.zeros(H, bool)
    for row in range(H):
        px = (np.arange(W)[:, None] + (gx[None, :] + rng.random((W, n * n))) / n).ravel()
        py = row + (gy[None, :] + rng.random((W, n * n))) / n
        o, d = cs.camera.generate(px, py.ravel())
        hit = d[:, 1] < -1e-12
        t = np.where(hit, (y0 - o[:, 1]) / np.where(hit, d[:, 1], -1.0), 0.0)
        p = o + t[:, None] * d
        if doc["textures"]["c"]["space"] == "uv":  # the floor's planar axes: u = x, v = -z
            val = checker_value(np.stack([p[:, 0], -p[:, 2]], axis=1) * f)
        else:  # object space: relative to the plane's point
            val = checker_value((p - np.asarray(doc["objects"][0]["point"])) * f)
        out[row] = np.where(hit, val, 0.0).reshape(W, n * n).mean(axis=1)
        full[row] = hit.all()
    return out, full


def rendered(doc):
    """Return the (H, W) float64 red channel of `doc` rendered."""
    return render(parse_scene(doc)).rgb[..., 0].astype(np.float64)


@pytest.fixture(scope="module")
def floor_reference():
    return reference(floor_doc())


def test_receding_checker_converges_to_the_area_average_and_keeps_its_contrast(floor_reference):
    ref, full = floor_reference
    img = rendered(floor_doc(spp=16))
    floor = np.flatnonzero(full)  # rows entirely on the floor
    assert len(floor) > 20
    std_ref = ref[floor].std(axis=1)
    std_img = img[floor].std(axis=1)
    resolvable = std_ref > 0.1
    far = std_ref < 0.02
    assert resolvable.sum() >= 10 and far.sum() >= 2
    # checks that the pixel average still shows are still there (an isotropic footprint stretched by
    # 1 / cos blurs them to grey along the horizon direction too)
    assert (std_img[resolvable] > 0.8 * std_ref[resolvable]).all(), np.round([std_img, std_ref], 3)
    # rows whose pixels cover many checks go to the mean
    rows = np.asarray(floor)[far]
    assert np.abs(img[rows] - 0.5).max() < 0.05 and (std_img[far] < 0.03).all()
    # and pixel by pixel the render is the area average
    assert np.abs(img[floor] - ref[floor]).mean() < 0.018


def test_the_quadrant_sampler_converges_too(floor_reference):
    ref, full = floor_reference
    img = rendered(floor_doc(mode="adaptive"))  # default threshold: quadrants, split where they differ
    floor = np.flatnonzero(full)
    std_ref = ref[floor].std(axis=1)
    resolvable = std_ref > 0.1
    assert (img[floor].std(axis=1)[resolvable] > 0.8 * std_ref[resolvable]).all()
    assert np.abs(img[floor] - ref[floor]).mean() < 0.025


def test_more_samples_shrink_the_footprint_toward_the_supersampled_image():
    # a checker seen from above (3 pixels per square): each sample's filter is its share of the pixel,
    # so at 1 spp a pixel inside a square but next to its edge is blurred by the neighbour square,
    # and more samples sharpen it toward the pixel average
    cam = {"position": [0, 3.0, 0.0], "look_at": [0, 0, -0.001], "fov": 30}
    doc = floor_doc(frequency=6.0, camera=cam)
    ref, _ = reference(doc, n=32)
    pure = (ref < 0.01) | (ref > 0.99)  # pixels inside one square
    assert pure.mean() > 0.2
    errs, contrast = [], []
    for spp in (1, 4, 16, 64):
        doc["sampling"]["spp"] = spp
        img = rendered(doc)
        errs.append(np.abs(img - ref).mean())
        contrast.append(2 * np.abs(img[pure] - 0.5).mean())
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert all(a < b for a, b in zip(contrast, contrast[1:])), contrast
    assert contrast[-1] > 0.97 and errs[-1] < 0.5 * errs[0]


def test_progressive_samples_filter_with_their_prefix_density():
    from renderer.surface import samples_per_pixel
    from renderer.scene import Sampling

    idx = np.arange(40)
    n = samples_per_pixel(Sampling(mode="progressive", max_spp=32), idx)
    assert n[0] == 1 and n[1] == 2 and (n[2:4] == 4).all() and (n[4:8] == 8).all() and (n[32:] == 32).all()
    n = samples_per_pixel(Sampling(mode="progressive", min_spp=4, max_spp=32), idx)  # every pixel takes 4
    assert (n[:4] == 4).all() and (n[4:8] == 8).all() and (n[32:] == 32).all()
    big = np.arange(2000)  # every index up to past the largest max_spp: the smallest power of two above, clamped
    n = samples_per_pixel(Sampling(mode="progressive", min_spp=2, max_spp=1024), big)
    assert n.dtype == np.float64 and n.tolist() == [float(min(1024, max(2, 1 << i.bit_length()))) for i in range(2000)]
    from renderer.adaptive import cell_id

    s = Sampling(mode="adaptive", max_depth=2)
    for level in (1, 2, 3):
        ids = cell_id(level, np.arange(1 << level).repeat(1 << level), np.tile(np.arange(1 << level), 1 << level))
        assert (samples_per_pixel(s, ids) == 4.0 ** level).all()
    assert (samples_per_pixel(Sampling(mode="uniform", spp=9), idx) == 9).all()


def test_object_space_checker_on_the_plane_y0_shows_both_colours():
    # the surface never leaves the cell y in [0, 1): a 3-D box straddling y = 0 would give grey everywhere
    doc = floor_doc(spp=4, frequency=1.0, space="object")
    img = rendered(doc)
    near = img[-12:]  # the rows nearest the camera: checks of many pixels
    assert (near < 0.05).mean() > 0.3 and (near > 0.95).mean() > 0.3
    ref, _ = reference(doc, n=16)
    assert np.abs(img[-12:] - ref[-12:]).mean() < 0.03


def _checks(n=256, size=4):
    # a black / white checkerboard of size x size texel squares
    i = np.arange(n) // size
    return np.repeat(((i[:, None] + i[None, :]) % 2)[..., None], 3, axis=2).astype(np.float32)


def test_anisotropic_lookup_matches_the_supersampled_footprint_better_than_an_isotropic_one():
    tex = ImageTextureData(_checks(), filter="trilinear")
    fine = ImageTextureData(_checks(), filter="bilinear")
    rng = np.random.default_rng(5)
    k = 400
    uv = rng.random((k, 2))
    # slanted footprints: 1.5 texels wide, 6 times as long (a floor receding at 80 degrees from the normal)
    ang = rng.random(k) * np.pi
    e = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    a1 = 6 * 1.5 / 256 * e
    a2 = 1.5 / 256 * np.stack([-e[:, 1], e[:, 0]], axis=1)
    duv = np.stack([a1, a2], axis=1)
    # reference: the level-0 image averaged over the parallelogram uv + s a1 + t a2, s, t in [-1/2, 1/2]
    s = (np.arange(64) + 0.5) / 64 - 0.5
    ss, tt = (a.ravel() for a in np.meshgrid(s, s))
    pts = uv[:, None, :] + ss[None, :, None] * a1[:, None, :] + tt[None, :, None] * a2[:, None, :]
    ref = fine.lookup(pts.reshape(-1, 2)).reshape(k, -1, 3).mean(axis=1)
    aniso = tex.lookup_aniso(uv, duv)
    iso = tex.lookup(uv, np.linalg.norm(a1, axis=1))  # one width: the major axis (what an isotropic filter needs)
    err_aniso = np.abs(aniso - ref).mean()
    err_iso = np.abs(iso - ref).mean()
    assert err_aniso < 0.5 * err_iso, (err_aniso, err_iso)
    assert ref.std() > 0.1 and aniso.std() > 0.6 * ref.std()  # the stripes' contrast survives
    # an isotropic footprint is the plain trilinear lookup
    w = rng.random(k) * 0.05
    iso_duv = np.stack([np.stack([w, 0 * w], 1), np.stack([0 * w, w], 1)], axis=1)
    assert np.allclose(tex.lookup_aniso(uv, iso_duv), tex.lookup(uv, w), atol=1e-12)


@pytest.mark.parametrize("mode", ["progressive", "adaptive", "uniform"])
def test_footprints_do_not_depend_on_tiling_or_batching(mode):
    # each sample's footprint comes from its own index in its pixel, not from what shares its wavefront
    doc = floor_doc(spp=3, mode=mode)
    doc["sampling"].update({"threshold": [0.05, 0.05, 0.05]} if mode != "uniform" else {})
    if mode == "progressive":
        doc["sampling"].update({"max_spp": 16, "target_error": 0.01})
    scene = parse_scene(doc)
    a = render(scene, tile_size=64)
    b = render(scene, tile_size=8, batch_samples=100)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.samples, b.samples)
    assert a.samples.max() > a.samples.min() or mode == "uniform"
