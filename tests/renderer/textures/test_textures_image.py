"""Image textures: texel-exact lookups, wrap modes, MIP pyramid, sRGB, errors."""

import base64

import numpy as np
import pytest

from renderer.assets import AssetError, AssetResolver
from renderer.imageio import ImageError, linear_to_srgb, read_image, srgb_to_linear, write_png
from renderer.scene import ImageTexture
from renderer.textures import TextureContext, compile_texture
from renderer.textures.image import ImageTextureData, build_pyramid

RNG = np.random.default_rng(20240501)
IMG = RNG.random((6, 5, 3)).astype(np.float32)  # h=6, w=5, row 0 = top


def centres(w, h):
    """uv of every texel centre, and the (row, col) of the image that texel is (v up: row = h-1-j)."""
    j, i = np.mgrid[0:h, 0:w]
    uv = np.stack([(i.ravel() + 0.5) / w, (j.ravel() + 0.5) / h], axis=1)
    return uv, (h - 1 - j.ravel()), i.ravel()


@pytest.mark.parametrize("filt", ["nearest", "bilinear", "trilinear"])
@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
def test_texel_centres_are_exact(filt, wrap):
    tex = ImageTextureData(IMG, filter=filt, wrap=wrap)
    uv, rows, cols = centres(5, 6)
    assert np.abs(tex.lookup(uv, 0.0) - IMG[rows, cols]).max() < 1e-6


def test_uv_origin_is_bottom_left():
    tex = ImageTextureData(IMG, filter="nearest")
    assert np.allclose(tex.lookup([[0.01, 0.01]]), IMG[-1, 0])  # bottom-left texel
    assert np.allclose(tex.lookup([[0.99, 0.99]]), IMG[0, -1])  # top-right texel


def test_nearest_picks_the_containing_texel():
    tex = ImageTextureData(IMG, filter="nearest")
    # anywhere inside texel (i=2, j=1) returns it
    uv = np.array([[2.01 / 5, 1.01 / 6], [2.99 / 5, 1.99 / 6], [2.5 / 5, 1.5 / 6]])
    assert np.allclose(tex.lookup(uv), IMG[6 - 1 - 1, 2])


def test_bilinear_midpoint_averages_neighbours():
    tex = ImageTextureData(IMG, filter="bilinear", wrap="clamp")
    # halfway between texel centres (1, 2) and (2, 2) horizontally, and the 4-texel centre point
    uv = np.array([[2.0 / 5, 2.5 / 6], [2.0 / 5, 3.0 / 6]])
    out = tex.lookup(uv)
    r = 6 - 1 - 2
    assert np.allclose(out[0], 0.5 * (IMG[r, 1] + IMG[r, 2]), atol=1e-6)
    assert np.allclose(out[1], 0.25 * (IMG[r, 1] + IMG[r, 2] + IMG[r - 1, 1] + IMG[r - 1, 2]), atol=1e-6)


def test_repeat_wrap_is_periodic():
    tex = ImageTextureData(IMG, filter="bilinear", wrap="repeat")
    uv = RNG.random((500, 2))
    for shift in ([1, 0], [0, -3], [-7, 12]):
        assert np.allclose(tex.lookup(uv + shift), tex.lookup(uv), atol=1e-5)
    # across the seam, bilinear blends the last and first columns
    out = tex.lookup([[0.0, 0.5 / 6]])
    assert np.allclose(out, 0.5 * (IMG[-1, 0] + IMG[-1, -1]), atol=1e-6)


def test_clamp_wrap_extends_edges():
    tex = ImageTextureData(IMG, filter="bilinear", wrap="clamp")
    assert np.allclose(tex.lookup([[-3.0, -5.0]]), IMG[-1, 0], atol=1e-6)
    assert np.allclose(tex.lookup([[4.0, 9.0]]), IMG[0, -1], atol=1e-6)
    assert np.allclose(tex.lookup([[1.7, 0.5 / 6]]), IMG[-1, -1], atol=1e-6)


def test_mirror_wrap_reflects():
    tex = ImageTextureData(IMG, filter="nearest", wrap="mirror")
    uv = RNG.random((300, 2)) * 0.999
    mirrored = np.stack([2.0 - uv[:, 0], uv[:, 1]], axis=1)  # u in (1, 2) maps back to 2 - u
    assert np.allclose(tex.lookup(mirrored), tex.lookup(uv))
    assert np.allclose(tex.lookup(-uv), tex.lookup(uv))
    assert np.allclose(tex.lookup(uv + 2.0), tex.lookup(uv))
    # bilinear mirror is continuous at the edge: u = 0 gives the edge texel, not a blend with the far side
    bil = ImageTextureData(IMG, filter="bilinear", wrap="mirror")
    assert np.allclose(bil.lookup([[0.0, 0.5 / 6]]), IMG[-1, 0], atol=1e-6)


def test_scale_and_offset():
    tex = ImageTextureData(IMG, filter="nearest", scale=(2.0, 3.0), offset=(0.25, 0.1))
    ref = ImageTextureData(IMG, filter="nearest")
    uv = RNG.random((200, 2))
    assert np.allclose(tex.lookup(uv), ref.lookup(uv * [2.0, 3.0] + [0.25, 0.1]))


@pytest.mark.parametrize("filt", ["nearest", "bilinear", "trilinear"])
def test_one_by_one_texture(filt):
    px = np.array([[[0.2, 0.4, 0.6]]], dtype=np.float32)
    for wrap in ("repeat", "clamp", "mirror"):
        tex = ImageTextureData(px, filter=filt, wrap=wrap)
        uv = RNG.uniform(-3, 3, (50, 2))
        out = tex.lookup(uv, RNG.uniform(0, 10, 50))
        assert np.allclose(out, [0.2, 0.4, 0.6], atol=1e-6)
        hu, hv = tex.height_derivatives(TextureContext.from_uv(uv))
        assert np.abs(hu).max() < 1e-5 and np.abs(hv).max() < 1e-5


def test_grey_image_colour_and_value():
    g = RNG.random((4, 4, 1)).astype(np.float32)
    tex = ImageTextureData(g, filter="nearest")
    uv, rows, cols = centres(4, 4)
    assert np.allclose(tex.lookup(uv), np.repeat(g[rows, cols], 3, axis=1), atol=1e-7)
    assert np.allclose(tex.lookup_value(uv), g[rows, cols, 0], atol=1e-7)


def test_value_is_rec709_luminance():
    tex = ImageTextureData(IMG, filter="nearest")
    uv, rows, cols = centres(5, 6)
    lum = IMG[rows, cols] @ np.array([0.2126, 0.7152, 0.0722])
    assert np.allclose(tex.value(TextureContext.from_uv(uv)), lum, atol=1e-6)


def test_pyramid_sizes_and_means_for_odd_sizes():
    img = RNG.random((7, 13, 3)).astype(np.float32)
    levels = build_pyramid(img)
    assert [lv.shape[:2] for lv in levels] == [(7, 13), (3, 6), (1, 3), (1, 1)]
    for lv in levels:
        assert np.allclose(lv.mean(axis=(0, 1)), img.mean(axis=(0, 1)), atol=1e-5)
    even = build_pyramid(np.arange(16, dtype=np.float32).reshape(4, 4, 1))
    assert np.allclose(even[1][..., 0], [[2.5, 4.5], [10.5, 12.5]])


def checkerboard(n, cells):
    j, i = np.mgrid[0:n, 0:n]
    c = ((i * cells // n + j * cells // n) % 2).astype(np.float32)
    return np.repeat(c[..., None], 3, axis=2)


def test_trilinear_large_footprint_converges_to_the_mean():
    img = checkerboard(256, 128)  # 2-texel squares: mean 0.5
    tex = ImageTextureData(img, filter="trilinear")
    uv = RNG.random((5000, 2))
    for fp in (0.25, 1.0, 100.0, np.inf):
        out = tex.lookup(uv, np.full(5000, fp))
        assert np.abs(out - 0.5).max() < 0.01, fp
    sharp = tex.lookup(uv, np.zeros(5000))
    assert sharp.std() > 0.3  # footprint 0 keeps the detail
    # bilinear ignores the footprint (aliases); trilinear at one screen pixel per 16 texels is smooth
    mid = tex.lookup(uv, np.full(5000, 16 / 256))
    assert np.abs(mid.mean() - 0.5) < 0.01 and mid.std() < 0.02


@pytest.mark.parametrize("width_texels", [2.0, 2.83, 4.0, 5.66, 8.0, 16.0, 32.0])
def test_trilinear_blurs_like_a_box_of_the_footprint_width(width_texels):
    # A pixel averages its samples' lookups over their jittered positions, so what a lookup adds to the
    # pixel's blur is the variance of the texel weights it reads.  Lookups are linear in the image and
    # reproduce linear images exactly (box-averaged levels, bilinear blends), so the lookup of the image
    # (x - c)^2 at x0, minus (x0 - c)^2, is that variance.  Averaged over lookup positions it must be the
    # variance of a box as wide as the footprint, w^2 / 12, not the 3x of the level log2(w).
    n, c = 256, 128.0
    x = np.arange(n) + 0.5
    img = np.repeat(np.tile(((x - c) ** 2)[None, :], (4, 1))[..., None], 3, axis=2).astype(np.float32)
    tex = ImageTextureData(img, filter="trilinear", wrap="clamp")
    x0 = c - 32 + 64 * (np.arange(512) + 0.5) / 512  # spans whole texels of every level used
    uv = np.stack([x0 / n, np.full(x0.shape, 0.5)], axis=1)
    variance = tex.lookup(uv, np.full(len(x0), width_texels / n))[:, 0] - (x0 - c) ** 2
    assert variance.min() > -1e-3
    ratio = variance.mean() / (width_texels ** 2 / 12)
    # integer levels match; between two levels their linear blend adds up to 25%
    assert 0.9 < ratio < 1.3, ratio


def test_trilinear_level_selection_is_robust():
    tex = ImageTextureData(checkerboard(64, 8), filter="trilinear")
    uv = RNG.random((8, 2))
    fps = np.array([0.0, 1e-30, 1e30, np.inf, -1.0, np.nan, 1e-300, 5e-324])
    out = tex.lookup(uv, fps)
    assert np.all(np.isfinite(out))
    assert np.allclose(out[[2, 3]], 0.5, atol=1e-6)  # huge -> the 1x1 level
    assert np.allclose(out[[0, 1, 4, 5, 6, 7]], ImageTextureData(checkerboard(64, 8), "bilinear").lookup(uv[[0, 1, 4, 5, 6, 7]]))
    hu, hv = tex.height_derivatives(TextureContext(p=np.zeros((8, 3)), uv=uv, dpdu=np.zeros((8, 3)),
                                                   dpdv=np.zeros((8, 3)), footprint=fps))
    assert np.all(np.isfinite(hu)) and np.all(np.isfinite(hv))


def test_non_finite_uv_does_not_crash():
    tex = ImageTextureData(IMG, filter="trilinear")
    out = tex.lookup([[np.nan, 0.5], [np.inf, -np.inf], [1e300, -1e300]], [0.0, 0.0, 0.0])
    assert np.all(np.isfinite(out))


def test_height_derivatives_of_a_ramp():
    # luminance rising linearly in u by 1 over the width: h_u = 1, h_v = 0 (interior, bilinear)
    w, h = 32, 16
    ramp = np.tile(((np.arange(w) + 0.5) / w)[None, :, None], (h, 1, 3)).astype(np.float32)
    for filt in ("nearest", "bilinear", "trilinear"):
        tex = ImageTextureData(ramp, filter=filt, wrap="clamp")
        uv = np.stack([RNG.uniform(0.1, 0.9, 100), RNG.uniform(0, 1, 100)], axis=1)
        hu, hv = tex.height_derivatives(TextureContext.from_uv(uv))
        assert np.allclose(hu, 1.0, atol=1e-4) and np.allclose(hv, 0.0, atol=1e-6)
    # uv scale: u' = 3u -> three times the slope per unit of input u
    tex = ImageTextureData(ramp, filter="bilinear", wrap="clamp", scale=(3.0, 1.0))
    hu, _ = tex.height_derivatives(TextureContext.from_uv(np.array([[0.15, 0.5]])))
    assert hu[0] == pytest.approx(3.0, rel=1e-4)
    # v up: brightness growing towards the top row gives h_v > 0
    vramp = np.transpose(ramp, (1, 0, 2))[::-1].copy()  # (w, h): row 0 (top) brightest
    tex = ImageTextureData(vramp, filter="bilinear", wrap="clamp")
    _, hv = tex.height_derivatives(TextureContext.from_uv(np.array([[0.5, 0.5]])))
    assert hv[0] == pytest.approx(1.0, rel=1e-4)


def test_nearest_height_derivative_is_a_central_difference_of_neighbours():
    g = RNG.random((8, 8, 1)).astype(np.float32)
    tex = ImageTextureData(g, filter="nearest", wrap="repeat")
    # texel (i=3, j=4) (j from the bottom) -> image row 8-1-4 = 3
    uv = np.array([[3.5 / 8, 4.5 / 8]])
    hu, hv = tex.height_derivatives(TextureContext.from_uv(uv))
    assert hu[0] == pytest.approx((g[3, 4, 0] - g[3, 2, 0]) / (2 / 8), rel=1e-5)
    assert hv[0] == pytest.approx((g[2, 3, 0] - g[4, 3, 0]) / (2 / 8), rel=1e-5)


# --------------------------------------------------------------------------- compile_texture with files


def test_srgb_png_round_trip(tmp_path):
    lin = RNG.random((8, 10, 3)).astype(np.float32)
    write_png(tmp_path / "tex.png", lin)
    model = ImageTexture(type="image", file="tex.png", filter="nearest")
    tex = compile_texture(model, AssetResolver(base_dir=tmp_path), "textures.t")
    uv, rows, cols = centres(10, 8)
    got = tex.color(TextureContext.from_uv(uv))
    expect = srgb_to_linear(np.round(linear_to_srgb(lin) * 255) / 255)[rows, cols]
    assert np.abs(got - expect).max() < 1e-5
    assert np.abs(got - lin[rows, cols]).max() < 0.01  # within 8-bit sRGB quantisation
    assert not np.allclose(got, np.round(linear_to_srgb(lin) * 255)[rows, cols] / 255, atol=0.01)  # was linearised


def test_data_uri_source(tmp_path):
    write_png(tmp_path / "a.png", np.full((2, 2, 3), 0.5, np.float32))
    uri = "data:image/png;base64," + base64.b64encode((tmp_path / "a.png").read_bytes()).decode()
    model = ImageTexture(type="image", data=uri)
    tex = compile_texture(model, AssetResolver(cache_dir=tmp_path / "cache"), "textures.d")
    assert np.allclose(tex.color(TextureContext.from_uv([[0.3, 0.3]])), read_image(tmp_path / "a.png")[0, 0, :3])


def test_errors_name_the_json_path(tmp_path):
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    res = AssetResolver(base_dir=tmp_path)
    with pytest.raises(ImageError, match=r"textures\.junk"):
        compile_texture(ImageTexture(type="image", file="junk.png"), res, "textures.junk")
    with pytest.raises(AssetError, match=r"textures\.gone"):
        compile_texture(ImageTexture(type="image", file="missing.png"), res, "textures.gone")
    with pytest.raises(AssetError, match=r"textures\.svc"):
        compile_texture(ImageTexture(type="image", file="junk.png"), AssetResolver(), "textures.svc")


# --------------------------------------------------------------------------- decode once, texel budget


def _four_names_doc(filters=("nearest", "bilinear", "trilinear", "nearest")):
    textures = {f"t{k}": {"type": "image", "file": "grey.png", "filter": f, "scale": [k + 1, 1]}
                for k, f in enumerate(filters)}
    materials = {f"m{k}": {"diffuse": f"t{k}"} for k in range(len(filters))}
    objects = [{"type": "sphere", "center": [2.0 * k, 0, 0], "radius": 0.5, "material": f"m{k}"}
               for k in range(len(filters))]
    return {"image": {"width": 8, "height": 8}, "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 40},
            "lights": [], "textures": textures, "materials": materials, "objects": objects}


def _counting_reader(monkeypatch):
    import renderer.textures.image as image_mod

    calls = []
    real = image_mod.read_image

    def counted(path):
        calls.append(str(path))
        return real(path)

    monkeypatch.setattr(image_mod, "read_image", counted)
    return calls


def test_four_texture_names_on_one_file_decode_it_once_and_share_the_pixels(tmp_path, monkeypatch):
    from renderer.compile import compile_scene
    from renderer.scene import parse_scene

    write_png(tmp_path / "grey.png", RNG.random((16, 12, 1)).astype(np.float32))
    calls = _counting_reader(monkeypatch)
    cs = compile_scene(parse_scene(_four_names_doc()), AssetResolver(base_dir=tmp_path))
    texs = [cs.textures[cs.texture_names.index(f"t{k}")] for k in range(4)]
    assert all(t.pixels is texs[0].pixels for t in texs)
    assert all(t.rgb_pyramid is texs[0].rgb_pyramid for t in texs)  # pyramid built once, too
    assert len(calls) == 1  # the file decoded once, when its pyramid was first needed
    # each keeps its own lookup options
    assert [t.filter for t in texs] == ["nearest", "bilinear", "trilinear", "nearest"]
    assert [t.scale for t in texs] == [(1.0, 1.0), (2.0, 1.0), (3.0, 1.0), (4.0, 1.0)]
    # and looks up the same texels as a texture decoded on its own
    alone = compile_texture(ImageTexture(type="image", file="grey.png", filter="nearest", scale=(4, 1)),
                            AssetResolver(base_dir=tmp_path), "textures.alone")
    uv = RNG.random((50, 2))
    assert np.array_equal(texs[3].lookup(uv), alone.lookup(uv))
    # a texture of the same file elsewhere, and a second compile, take the pyramid built for the first:
    # nothing is decoded again (renderer/compilecache.py keeps pyramids by the file's content)
    again = compile_scene(parse_scene(_four_names_doc()), AssetResolver(base_dir=tmp_path))
    assert np.array_equal(again.textures[3].lookup(uv), texs[3].lookup(uv))
    assert len(calls) == 1


def test_the_texture_kernel_table_packs_a_shared_image_once(tmp_path):
    from renderer.compile import compile_scene
    from renderer.scene import parse_scene
    from renderer.textures.kernels import build_table

    write_png(tmp_path / "grey.png", RNG.random((16, 12, 1)).astype(np.float32))
    cs = compile_scene(parse_scene(_four_names_doc()), AssetResolver(base_dir=tmp_path))
    one = cs.textures[0].rgb_pyramid.data.shape[0]
    table = build_table(cs.textures, set(range(len(cs.textures))), set())
    assert table.texels.shape[0] == one  # four names, one packed pyramid


def test_different_files_are_decoded_separately(tmp_path, monkeypatch):
    from renderer.textures.image import ImageDecodes

    write_png(tmp_path / "a.png", np.full((4, 4, 3), 0.2, np.float32))
    write_png(tmp_path / "b.png", np.full((4, 4, 3), 0.7, np.float32))
    calls = _counting_reader(monkeypatch)
    res, dec = AssetResolver(base_dir=tmp_path), ImageDecodes()
    a = compile_texture(ImageTexture(type="image", file="a.png"), res, "textures.a", dec)
    b = compile_texture(ImageTexture(type="image", file="b.png"), res, "textures.b", dec)
    a2 = compile_texture(ImageTexture(type="image", file="./a.png", wrap="clamp"), res, "textures.a2", dec)
    assert dec.texels == 32  # from the files' headers
    assert a2.pixels is a.pixels and b.pixels is not a.pixels
    assert not np.allclose(a.lookup([[0.5, 0.5]]), b.lookup([[0.5, 0.5]]))
    a2.lookup([[0.5, 0.5]])
    assert len(calls) == 2  # each file decoded once, when its pyramid was first needed


def test_scene_texel_budget_is_checked_from_the_header_before_decoding(tmp_path, monkeypatch):
    from renderer.compile import compile_scene
    from renderer.scene import LIMITS, parse_scene

    write_png(tmp_path / "grey.png", np.full((16, 12, 1), 0.5, np.float32))  # 192 texels
    write_png(tmp_path / "big.png", np.full((10, 10, 1), 0.5, np.float32))  # 100 texels
    calls = _counting_reader(monkeypatch)
    doc = _four_names_doc()
    # four names on one 192-texel file count once: fits in 200
    monkeypatch.setitem(LIMITS, "max_scene_texels", 200)
    cs = compile_scene(parse_scene(doc), AssetResolver(base_dir=tmp_path))
    assert calls == []  # nothing decoded until a pyramid is needed
    cs.textures[0].rgb_pyramid
    assert len(calls) == 1
    # a second, distinct file takes the scene over 200: rejected by its header, its pixels never read
    doc["textures"]["t3"]["file"] = "big.png"
    calls.clear()
    with pytest.raises(AssetError, match=r"^textures\.t3: the image is 10x10 = 100 texels.*192.*"
                                         r"exceeds the limit max_scene_texels=200"):
        compile_scene(parse_scene(doc), AssetResolver(base_dir=tmp_path))
    assert all(not c.endswith("big.png") for c in calls)
    # one image alone beyond the limit: nothing is decoded at all
    monkeypatch.setitem(LIMITS, "max_scene_texels", 191)
    calls.clear()
    with pytest.raises(AssetError, match=r"textures\.t0: the image is 12x16 = 192 texels; this exceeds the limit "
                                         r"max_scene_texels=191"):
        compile_scene(parse_scene(_four_names_doc()), AssetResolver(base_dir=tmp_path))
    assert calls == []
    with pytest.raises(AssetError, match=r"textures\.solo: .*max_scene_texels=191"):
        compile_texture(ImageTexture(type="image", file="grey.png"), AssetResolver(base_dir=tmp_path), "textures.solo")



def test_pyramid_holds_its_texels_once():
    from renderer.textures.image import MipPyramid

    img = RNG.random((7, 5, 3)).astype(np.float32)
    pyr = MipPyramid(img)
    want = build_pyramid(img)
    assert pyr.nlevels == len(want)
    for lv, w in zip(pyr.levels, want):
        assert np.shares_memory(lv, pyr.data) and np.array_equal(lv, w)
    assert pyr.data.shape[0] == sum(w.shape[0] * w.shape[1] for w in want)


def _whole_level_pyramid(img):
    # the reference: every level halved whole, the width then the height, as the pyramid's texels are defined
    from renderer.textures.image import _box_halve_axis

    level = np.ascontiguousarray(img, dtype=np.float32)
    levels = [level]
    while level.shape[0] > 1 or level.shape[1] > 1:
        if level.shape[1] > 1:
            level = _box_halve_axis(level, 1)
        if level.shape[0] > 1:
            level = _box_halve_axis(level, 0)
        levels.append(level)
    return levels


@pytest.mark.parametrize("shape", [(9, 1, 3), (1, 9, 1), (12, 10, 3), (13, 17, 4), (30, 7, 1), (8, 21, 3)])
def test_a_pyramid_built_in_bands_has_the_texels_of_whole_level_halving(monkeypatch, shape):
    from renderer.textures import image

    monkeypatch.setattr(image, "_BAND", 4)  # several bands per level, odd heights and widths across them
    img = RNG.random(shape).astype(np.float32)
    got = build_pyramid(img)
    want = _whole_level_pyramid(img)
    assert len(got) == len(want) and all(np.array_equal(g, w) for g, w in zip(got, want))


def test_a_decoded_image_builds_its_pyramid_holding_little_more_than_image_and_pyramid(tmp_path):
    import tracemalloc

    from renderer import compilecache
    from renderer.imageio import write_gray8
    from renderer.textures.image import ImageDecodes

    codes = RNG.integers(0, 256, (768, 1024, 3), dtype=np.uint8)
    write_gray8(tmp_path / "t.png", codes)
    pixels = ImageDecodes().get(tmp_path / "t.png", "textures.t")
    compilecache.clear()
    tracemalloc.start()
    try:
        pyr = pixels.rgb_pyramid
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    decoded = codes.size * 4  # float32
    # the decoded image and the pyramid, level 0 copied from it flipped (a flipped copy, a concatenated copy of the
    # levels and whole levels in float64 besides took 1.5 times the two)
    assert peak < 1.15 * (decoded + pyr.data.nbytes), (peak, decoded, pyr.data.nbytes)
    # and its texels are the image's: row 0 of level 0 is the image's bottom row, decoded from sRGB
    level0 = pyr.levels[0]
    assert np.array_equal(level0, read_image(tmp_path / "t.png")[::-1])
    assert np.array_equal(pyr.data, MipPyramid_of(read_image(tmp_path / "t.png")[::-1]).data)


def MipPyramid_of(img):
    from renderer.textures.image import MipPyramid

    return MipPyramid(np.ascontiguousarray(img))
