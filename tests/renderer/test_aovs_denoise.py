"""First-hit AOVs in the EXR, and denoising with Open Image Denoise guided by them."""

import subprocess
import sys

import numpy as np
import pytest

from renderer import imageio
from renderer.denoise import (EDGE, FLOOR, IMAGE, available, blend, blend_weight, denoise, denoise_film,
                              denoiser_floor, film_error, guide_floor, prefilter, steadied)
from renderer.render import render
from renderer.scene import parse_scene

from .helpers import compiled, scene_doc

SOFT = {  # a soft shadow and a red sphere on a grey floor: noisy at a few samples, smooth when converged
    "image": {"width": 64, "height": 48},
    "camera": {"position": [0, 1.5, 5], "look_at": [0, 0.5, 0], "fov": 45},
    "ambient": [0.05, 0.05, 0.05],
    "materials": {"floor": {"diffuse": [0.7, 0.7, 0.7]}, "red": {"diffuse": [0.8, 0.1, 0.1]}},
    "lights": [{"type": "area", "shape": {"type": "sphere", "center": [1, 3, 1], "radius": 1.0},
                "color": [1, 1, 1], "samples": 1}],
    "objects": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                {"type": "sphere", "center": [0, 0.6, 0], "radius": 0.6, "material": "red"}],
}


def _film(spp, seed=1, **kw):
    return render(parse_scene(scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": spp, "seed": seed}})), **kw)


def test_aovs_hold_the_first_hit_albedo_normal_depth_and_object():
    film = _film(4, aovs=True)
    a = film.aovs
    assert a["albedo"].shape == (48, 64, 3) and a["Z"].shape == (48, 64)
    centre = (24, 32)  # the red sphere
    np.testing.assert_allclose(a["albedo"][centre], [0.8, 0.1, 0.1], atol=1e-6)
    assert a["id"][centre] == 1 and a["id"][47, 0] == 0 and a["id"][0, 0] == -1  # sphere, floor, sky
    assert np.isinf(a["Z"][0, 0]) and 3.5 < a["Z"][centre] < 5.0
    n = a["N"][47, 0]
    assert n[1] > 0.99  # the floor's normal is +y
    assert np.allclose(a["N"][0, 0], 0)  # nothing hit
    # AOVs never change the beauty image
    assert np.array_equal(film.rgb, _film(4).rgb)


def test_cli_writes_aov_channels_named_as_exr_users_expect(tmp_path):
    path = tmp_path / "s.json"
    import json

    path.write_text(json.dumps(scene_doc(**{**SOFT, "sampling": {"mode": "progressive", "max_spp": 8}})))
    out = tmp_path / "o.exr"
    r = subprocess.run([sys.executable, "-m", "renderer.cli", "render", str(path), "-o", str(out), "--aovs", "-q",
                        "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    px, names = imageio.read_exr_channels(out)
    for ch in ("R", "G", "B", "samples", "error", "albedo.R", "albedo.G", "albedo.B", "N.X", "N.Y", "N.Z", "Z", "id"):
        assert ch in names, names
    assert px[..., names.index("samples")].max() > 1


def test_adaptive_and_empty_scenes_have_aovs_too():
    adaptive = {"mode": "adaptive", "max_depth": 2, "threshold": [0.05, 0.05, 0.05]}
    doc = scene_doc(**{**SOFT, "sampling": adaptive})
    film = render(parse_scene(doc), aovs=True)
    a = film.aovs
    assert film.samples.max() > 4  # refined somewhere
    np.testing.assert_allclose(a["albedo"][24, 32], [0.8, 0.1, 0.1], atol=1e-6)
    assert a["id"][24, 32] == 1 and a["id"][0, 0] == -1 and a["N"][47, 0][1] > 0.99
    # a pixel on the sphere's silhouette mixes the sphere's and the floor's/sky's albedo over its quadrants
    edge = a["albedo"][(a["id"] == 1) & (a["albedo"][..., 1] > 0.15)]
    assert len(edge) > 0
    assert np.array_equal(film.rgb, render(parse_scene(doc)).rgb)  # AOVs never change the beauty image
    empty = render(parse_scene(scene_doc(image={"width": 8, "height": 4}, background=[2.0, 0.5, 0.25], objects=[],
                                         sampling=adaptive)), aovs=True)
    np.testing.assert_array_equal(empty.aovs["albedo"][2, 3], [1.0, 0.5, 0.25])
    assert (empty.aovs["id"] == -1).all() and np.isinf(empty.aovs["Z"]).all()


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_denoising_a_noisy_render_lowers_its_error_against_the_converged_image():
    ref = _film(256, seed=7).rgb
    noisy = _film(2, aovs=True)
    raw_err = np.sqrt(np.mean((noisy.rgb - ref) ** 2))
    dn = denoise(noisy.rgb, noisy.aovs["albedo"], noisy.aovs["N"])
    assert dn.shape == ref.shape and dn.dtype == np.float32 and np.isfinite(dn).all()
    assert np.sqrt(np.mean((dn - ref) ** 2)) < 0.6 * raw_err
    assert np.array_equal(noisy.rgb, _film(2).rgb)  # the raw image is untouched


def test_the_blend_leaves_a_converged_image_raw_and_takes_the_denoiser_where_noise_is_far_above_its_floor():
    rng = np.random.default_rng(5)
    raw = rng.random((6, 8, 3)).astype(np.float32)
    den = rng.random((6, 8, 3)).astype(np.float32)
    assert np.abs(blend(raw, den, np.zeros((6, 8))) - raw).max() <= 1e-6
    assert np.abs(blend(raw, den, np.full((6, 8), 1e3 * FLOOR)) - den).max() <= 1e-5
    err = np.linspace(0.0, 10 * FLOOR, 48).reshape(6, 8)
    w = blend_weight(err)
    assert (np.diff(w.reshape(-1)) > 0).all() and w[0, 0] == 0.0 and w.max() < 1.0
    assert blend_weight(np.full((1, 1), FLOOR))[0, 0] == pytest.approx(0.5)  # at its floor, half each
    mid = blend(raw, den, err)
    lo, hi = np.minimum(raw, den), np.maximum(raw, den)
    assert ((mid >= lo - 1e-6) & (mid <= hi + 1e-6)).all()


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_a_progressive_film_is_denoised_only_where_its_estimate_says_it_is_noisy():
    doc = scene_doc(**{**SOFT, "sampling": {"mode": "progressive", "target_error": 0.01, "max_spp": 16, "seed": 3}})
    film = render(parse_scene(doc), aovs=True)
    assert film.error is not None
    plain = denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
    out = denoise_film(film)
    w = blend_weight(film_error(film), denoiser_floor(film.aovs["albedo"], film.aovs["N"], plain))[..., None]
    assert np.allclose(out, film.rgb + w * (plain - film.rgb), atol=1e-5)
    converged = film.error <= 1e-9
    if converged.any():
        assert np.abs(out[converged] - film.rgb[converged]).max() <= 1e-6
    # a uniform film at 2 spp or more carries the same estimate, so it is blended the same way
    uni = _film(2, aovs=True)
    plain = denoise(uni.rgb, uni.aovs["albedo"], uni.aovs["N"])
    floor = denoiser_floor(uni.aovs["albedo"], uni.aovs["N"], plain)
    assert uni.error is not None and np.allclose(denoise_film(uni), blend(uni.rgb, plain, film_error(uni), floor),
                                                 atol=1e-6)


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_cli_denoise_keeps_the_raw_image_beside_the_denoised_one(tmp_path):
    import json

    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": 2}})))
    r = subprocess.run([sys.executable, "-m", "renderer.cli", "render", str(path), "-o", str(tmp_path / "d.png"),
                        "--denoise", "--exr", str(tmp_path / "d.exr"), "-q", "--workers", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    raw, den = imageio.read_image(tmp_path / "d.raw.png"), imageio.read_image(tmp_path / "d.png")
    assert raw.shape == den.shape and np.abs(raw - den).max() > 0.02
    px, names = imageio.read_exr_channels(tmp_path / "d.exr")
    assert {"raw.R", "raw.G", "raw.B", "albedo.R", "N.Z"} <= set(names)


def test_a_scenes_image_denoise_is_a_strict_boolean_off_by_default():
    from renderer.scene import SceneError

    assert parse_scene(scene_doc()).image.denoise is False
    assert parse_scene(scene_doc(image={"width": 8, "height": 8, "denoise": True})).image.denoise is True
    for bad in ("true", 1, None):
        with pytest.raises(SceneError) as err:
            parse_scene(scene_doc(image={"width": 8, "height": 8, "denoise": bad}))
        assert [p.split(":")[0] for p in err.value.problems] == ["image.denoise"], err.value.problems


def test_a_denoised_and_a_raw_scene_share_their_compiled_arrays_but_not_their_cache_entry():
    from renderer.compile import cache_key, get_compiled

    raw = parse_scene(scene_doc(image={"width": 9, "height": 7}))
    den = parse_scene(scene_doc(image={"width": 9, "height": 7, "denoise": True}))
    a, b = get_compiled(raw), get_compiled(den)
    assert cache_key(raw) != cache_key(den) and b.scene.image.denoise and not a.scene.image.denoise
    assert b.accel is a.accel and b.materials is a.materials


def _cli_render(tmp_path, doc, *flags):
    import json

    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    for f in tmp_path.glob("d*.png"):
        f.unlink()
    return subprocess.run([sys.executable, "-m", "renderer.cli", "render", str(path), "-o", str(tmp_path / "d.png"),
                           "-q", "--workers", "1", *flags], capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_cli_denoises_a_scene_that_asks_and_the_flag_overrides_it(tmp_path):
    asks = scene_doc(**{**SOFT, "image": {**SOFT["image"], "denoise": True},
                        "sampling": {"mode": "uniform", "spp": 2}})
    r = _cli_render(tmp_path, asks)
    assert r.returncode == 0, r.stderr
    raw, den = imageio.read_image(tmp_path / "d.raw.png"), imageio.read_image(tmp_path / "d.png")
    assert np.abs(raw - den).max() > 0.02  # denoised, the raw render beside it, as with --denoise
    plain = _cli_render(tmp_path, scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": 2}}))
    assert plain.returncode == 0, plain.stderr
    assert np.array_equal(imageio.read_image(tmp_path / "d.png"), raw)  # the same render, not denoised
    r = _cli_render(tmp_path, asks, "--no-denoise")
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "d.raw.png").exists() and np.array_equal(imageio.read_image(tmp_path / "d.png"), raw)


def test_a_scene_asking_for_denoising_without_open_image_denoise_is_an_error_naming_the_field(monkeypatch):
    from renderer import cli, denoise as dn

    monkeypatch.setattr(dn, "available", lambda: False)
    asks = parse_scene(scene_doc(image={"width": 8, "height": 8, "denoise": True}))
    with pytest.raises(cli.CliError, match=r"^image\.denoise: .*pyoidn.*--no-denoise"):
        cli.scene_denoise(None, asks)
    assert cli.scene_denoise(False, asks) is False  # --no-denoise: rendered raw, nothing to miss
    assert cli.scene_denoise(None, parse_scene(scene_doc())) is False


def test_the_demo_renders_the_classic_images_raw_whatever_the_example_asks():
    from renderer.cli import demo_document

    doc = demo_document("translucency", scene_doc(image={"width": 8, "height": 8, "denoise": True}))
    scene = parse_scene(doc)
    assert scene.image.denoise is False and scene.sampling.mode == "adaptive" and scene.sampling.max_depth == 2


def _mirror_film(mirror: dict, **kw):
    return render(parse_scene(_mirror_doc(mirror, **kw)), aovs=True)


def _mirror_doc(mirror: dict, **kw):
    # the camera looks at a plane that is all it sees; behind the camera a red wall, which the plane shows
    return scene_doc(image={"width": 16, "height": 12}, camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 30},
                     materials={"mirror": mirror, "red": {"diffuse": [0.8, 0.1, 0.1]}},
                     lights=[{"type": "point", "position": [0, 0, 8]}],
                     objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "mirror"},
                              {"type": "plane", "point": [0, 0, 10], "normal": [0, 0, -1], "material": "red"}],
                     **{"sampling": {"mode": "uniform", "spp": 2, "seed": 1}, **kw})


def test_the_albedo_feature_of_a_mirror_is_the_albedo_of_what_it_shows():
    a = _mirror_film({"diffuse": 0, "reflect": 1}).aovs
    np.testing.assert_allclose(a["albedo"], np.broadcast_to([0.8, 0.1, 0.1], a["albedo"].shape), atol=1e-12)
    # its normal is the wall's (facing the reflected ray), its depth and id the mirror's own
    np.testing.assert_allclose(a["N"], np.broadcast_to([0, 0, -1], a["N"].shape), atol=1e-12)
    assert (a["id"] == 0).all() and np.allclose(a["Z"][6, 8], 5.0, atol=0.1)
    # weighted by the coefficients: a grey diffuse part of its own plus half of what it reflects
    a = _mirror_film({"diffuse": 0.2, "reflect": 0.5}).aovs
    np.testing.assert_allclose(a["albedo"], np.broadcast_to([0.6, 0.25, 0.25], a["albedo"].shape), atol=1e-12)
    # a glossy lobe is the surface's own albedo (its rays are not followed)
    a = _mirror_film({"diffuse": 0.2, "reflect": 0.5, "glossy": {"exponent": 50, "samples": 2}}).aovs
    np.testing.assert_allclose(a["albedo"], 0.7, atol=1e-12)
    np.testing.assert_allclose(a["N"], np.broadcast_to([0, 0, 1], a["N"].shape), atol=1e-12)


def test_a_translucent_lobe_keeps_its_own_albedo_and_normal_so_no_lobe_noise_reaches_the_guides():
    # the plane transmits through a lobe towards what is behind it (the background) and reflects the red wall
    # ideally: the lobe's weight stays with the hit's albedo, the ideal reflection passes on, whatever the samples
    mat = {"diffuse": 0.1, "transmit": 0.6, "reflect": 0.2, "ior": 1.3, "translucent": {"exponent": 50, "samples": 3}}
    for seed in (1, 2):
        a = _mirror_film(mat, background=[0.2, 0.4, 0.6], sampling={"mode": "uniform", "spp": 2, "seed": seed}).aovs
        np.testing.assert_allclose(a["albedo"], np.broadcast_to(0.7 + 0.2 * np.array([0.8, 0.1, 0.1]),
                                                                a["albedo"].shape), atol=1e-12)
        own = 0.7 / (0.7 + 0.2)  # the plane's normal share: its own albedo's part of the tree's
        np.testing.assert_allclose(a["N"], np.broadcast_to([0, 0, own - (1 - own)], a["N"].shape), atol=1e-12)


def test_the_albedo_feature_of_glass_blends_what_it_transmits_and_reflects():
    # a glass sphere in front of a green wall, the red wall behind the camera: its centre pixel transmits the green
    # wall (through two surfaces) and reflects the red one
    doc = scene_doc(image={"width": 15, "height": 15}, camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 20},
                    materials={"glass": {"diffuse": 0, "transmit": 0.8, "reflect": 0.2, "ior": 1.5},
                               "green": {"diffuse": [0.1, 0.7, 0.1]}, "red": {"diffuse": [0.8, 0.1, 0.1]}},
                    lights=[{"type": "point", "position": [0, 3, 8]}],
                    objects=[{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "glass"},
                             {"type": "plane", "point": [0, 0, -5], "normal": [0, 0, 1], "material": "green"},
                             {"type": "plane", "point": [0, 0, 10], "normal": [0, 0, -1], "material": "red"}],
                    sampling={"mode": "uniform", "spp": 1, "seed": 1, "jitter": False}, max_depth=8)
    a = render(parse_scene(doc), aovs=True).aovs
    green, red = np.array([0.1, 0.7, 0.1]), np.array([0.8, 0.1, 0.1])
    # in: 0.8 transmitted (then out again 0.8 of it, the inner reflection's 0.2 bouncing on), 0.2 reflected
    want_lo = 0.8 * 0.8 * green + 0.2 * red
    got = a["albedo"][7, 7]
    assert np.all(got >= want_lo - 1e-9) and np.all(got <= want_lo + 0.2 * 0.8 * 1.0 + 1e-9), got


def _noisy_guides(seed=4):
    # two flat albedo regions and two normal directions, split along a vertical edge, with seeded noise on both
    rng = np.random.default_rng(seed)
    albedo = np.zeros((48, 64, 3), np.float32)
    albedo[:, :32], albedo[:, 32:] = [0.8, 0.1, 0.1], [0.2, 0.6, 0.3]
    normal = np.zeros_like(albedo)
    normal[:, :32], normal[:, 32:] = [0, 0, 1], [0, 1, 0]
    return (albedo, normal, np.clip(albedo + rng.normal(0, 0.1, albedo.shape), 0, 1).astype(np.float32),
            np.clip(normal + rng.normal(0, 0.2, normal.shape), -1, 1).astype(np.float32))


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_prefiltered_guides_are_closer_to_the_clean_ones_than_the_noisy_guides_and_keep_their_edge():
    albedo, normal, noisy_a, noisy_n = _noisy_guides()
    clean_a, clean_n = prefilter(noisy_a, noisy_n)
    assert clean_a.shape == albedo.shape and clean_a.dtype == np.float32 and clean_n.dtype == np.float32
    assert np.abs(clean_a - albedo).mean() < 0.4 * np.abs(noisy_a - albedo).mean()
    assert np.abs(clean_n - normal).mean() < 0.4 * np.abs(noisy_n - normal).mean()
    assert clean_a.min() >= 0 and clean_a.max() <= 1 and np.abs(clean_n).max() <= 1
    # smoother within a region, not blurred across the edge: the columns beside it keep their own colours
    assert np.abs(np.diff(clean_a[:, 4:28], axis=1)).mean() < 0.3 * np.abs(np.diff(noisy_a[:, 4:28], axis=1)).mean()
    np.testing.assert_allclose(clean_a[:, 30].mean(axis=0), [0.8, 0.1, 0.1], atol=0.05)
    np.testing.assert_allclose(clean_a[:, 33].mean(axis=0), [0.2, 0.6, 0.3], atol=0.05)
    assert prefilter(noisy_a)[1] is None  # an albedo alone is prefiltered alone
    # the noisy inputs are not modified
    assert np.array_equal(noisy_a, _noisy_guides()[2]) and np.array_equal(noisy_n, _noisy_guides()[3])


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_prefiltered_denoising_is_deterministic_and_differs_from_denoising_with_the_noisy_guides():
    noisy = _film(2, aovs=True)
    a, n = noisy.aovs["albedo"], noisy.aovs["N"]
    first = denoise(noisy.rgb, a, n, prefiltered=True)
    assert np.array_equal(first, denoise(noisy.rgb, a, n, prefiltered=True))
    assert all(np.array_equal(x, y) for x, y in zip(prefilter(a, n), prefilter(a, n)))
    assert np.abs(first - denoise(noisy.rgb, a, n, prefiltered=False)).max() > 1e-4
    ref = _film(256, seed=7).rgb  # and it still denoises
    assert np.sqrt(np.mean((first - ref) ** 2)) < 0.6 * np.sqrt(np.mean((noisy.rgb - ref) ** 2))


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_prefiltered_denoising_leaves_a_converged_progressive_image_raw_through_the_blend(monkeypatch):
    import renderer.denoise as DN

    doc = scene_doc(**{**SOFT, "sampling": {"mode": "progressive", "target_error": 0.01, "max_spp": 16, "seed": 3}})
    film = render(parse_scene(doc), aovs=True)
    out = denoise_film(film, prefiltered=True)
    pre = denoise(film.rgb, film.aovs["albedo"], film.aovs["N"], prefiltered=True)
    assert np.allclose(out, blend(film.rgb, pre, film_error(film),
                                  denoiser_floor(film.aovs["albedo"], film.aovs["N"], pre)), atol=1e-6)
    # PREFILTER decides for denoise_film (the CLI's and the service's path) when it is not told
    for flag in (True, False):
        monkeypatch.setattr(DN, "PREFILTER", flag)
        assert np.array_equal(denoise_film(film), denoise_film(film, prefiltered=flag))
    film.error = np.zeros_like(film.error)  # every pixel converged: the image stays raw
    assert np.abs(denoise_film(film, prefiltered=True) - film.rgb).max() <= 1e-6


def _progressive_film(spp, seed=1, **kw):
    # every pixel takes exactly `spp` samples: min_spp = max_spp, so the estimate is the half-buffer one throughout
    sampling = {"mode": "progressive", "min_spp": spp, "max_spp": spp, "seed": seed}
    return render(parse_scene(scene_doc(**{**SOFT, "sampling": sampling})), **kw)


@pytest.mark.parametrize("spp", [2, 4, 8])
def test_a_uniform_film_with_aovs_estimates_its_error_as_progressive_sampling_does(spp):
    uni = _film(spp, seed=3, aovs=True)
    prog = _progressive_film(spp, seed=3, aovs=True)
    assert (prog.samples == spp).all() and uni.error is not None and uni.error.shape == (48, 64)
    # the same samples, and the same estimate of them: the half-buffer of the pixel's first samples, at HALF_SCALE
    # (the stored progressive sums are rounded to 32 bits, hence the tolerance)
    np.testing.assert_allclose(uni.rgb, prog.rgb, atol=1e-6)
    np.testing.assert_allclose(uni.error, prog.error, atol=1e-6)
    noisy = uni.error > 1e-3
    assert 0.2 < noisy.mean() < 1.0  # the soft shadow and the lit floor are noisy, the black sky is not


def test_the_uniform_error_estimate_is_calibrated_against_a_converged_render():
    from renderer.progressive import display_srgb

    ref = display_srgb(_film(256, seed=7).rgb.astype(np.float64))
    for spp in (4, 16):
        film = _film(spp, seed=3, aovs=True)
        actual = np.abs(display_srgb(film.rgb.astype(np.float64)) - ref).max(axis=2)
        counted = film.error >= 1e-3
        ratio = np.median(actual[counted] / film.error[counted])
        assert 0.5 < ratio < 2.0, (spp, ratio)  # bench `calibration` holds the seed scenes to [0.67, 1.5]


def test_a_plain_uniform_render_keeps_no_estimate_and_the_same_image():
    plain, with_aovs = _film(4, seed=3), _film(4, seed=3, aovs=True)
    assert plain.error is None and plain.aovs is None and with_aovs.error is not None
    assert np.array_equal(plain.rgb, with_aovs.rgb)
    assert _film(1, aovs=True).error is None  # one sample a pixel: no half-buffer to compare with


def test_the_uniform_error_estimate_is_deterministic_and_independent_of_tiling_and_workers():
    a = _film(4, seed=3, aovs=True, tile_size=64)
    for kw in ({"tile_size": 64}, {"tile_size": 16}, {"tile_size": 16, "workers": 2}):
        b = _film(4, seed=3, aovs=True, **kw)
        assert np.array_equal(a.error, b.error) and np.array_equal(a.rgb, b.rgb), kw


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
@pytest.mark.parametrize("make", [lambda: _film(4, seed=3, aovs=True), lambda: _adaptive_film(0, aovs=True)],
                         ids=["uniform", "adaptive"])
def test_denoising_leaves_a_converged_pixel_raw_and_denoises_the_noisy_ones(make):
    film = make()
    out = denoise_film(film)
    assert np.array_equal(out, denoise_film(film))  # deterministic
    converged = film.error == 0.0  # every sample of the pixel agreed (the sky)
    assert converged.sum() > 100
    assert np.abs(out[converged] - film.rgb[converged]).max() <= 1e-6
    plain = denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
    assert np.abs(plain[converged] - film.rgb[converged]).max() > 1e-2  # the denoiser alone moves them (edge bleed)
    # where the (steadied) estimate is well above the denoiser's floor there, the pixel is mostly the denoiser's
    noisy = film_error(film) > 1.5 * denoiser_floor(film.aovs["albedo"], film.aovs["N"], plain)  # weight > 0.69
    assert noisy.sum() >= 3
    moved = np.abs(out[noisy] - film.rgb[noisy]).max(axis=1)
    assert np.min(moved / np.maximum(np.abs(plain[noisy] - film.rgb[noisy]).max(axis=1), 1e-9)) > 0.65


def test_the_denoisers_floor_is_floor_on_flat_guides_and_higher_across_an_edge():
    albedo = np.full((6, 8, 3), 0.5)
    albedo[:, 4:] = [0.9, 0.2, 0.1]  # an albedo edge between columns 3 and 4
    normal = np.zeros((6, 8, 3))
    normal[..., 2] = 1.0
    normal[:3, :, :] = [0.0, 1.0, 0.0]  # a crease between rows 2 and 3
    f = guide_floor(albedo, normal)
    flat = np.ones((6, 8), bool)
    flat[:, 3:5] = False
    flat[2:4, :] = False
    np.testing.assert_allclose(f[flat], FLOOR)
    assert (f[:, 3:5] > 2 * FLOOR).all() and (f[2:4, :] > FLOOR * 1.5).all()
    assert guide_floor(albedo, normal, edge=0.0).max() == pytest.approx(FLOOR)  # the edge term alone raises it
    assert EDGE > 0 and np.array_equal(f, guide_floor(albedo, normal))
    # through the blend: the same estimated error takes less of the denoiser on the edge than on a flat surface
    w = blend_weight(np.full((6, 8), FLOOR), f)
    assert w[0, 0] == pytest.approx(0.5) and w[0, 3] < 0.25


def test_the_denoisers_floor_rises_with_detail_in_the_denoised_image_that_the_guides_do_not_show():
    albedo = np.full((8, 10, 3), 0.5)
    normal = np.zeros((8, 10, 3))
    normal[..., 2] = 1.0
    image = np.full((8, 10, 3), 0.2)
    # flat guides and a flat image: the floor is FLOOR, as the guides' alone
    f = denoiser_floor(albedo, normal, image)
    np.testing.assert_allclose(f, FLOOR)
    np.testing.assert_allclose(f, guide_floor(albedo, normal))
    image[:, 5:] = 0.6  # a shadow's edge between columns 4 and 5 that the guides do not show
    f = denoiser_floor(albedo, normal, image)
    assert IMAGE > 0 and (f[:, 4:6] > 5 * FLOOR).all()  # at the edge
    assert (f[:, 3] > FLOOR).all() and (f[:, 3] < f[:, 4]).all()  # steadied: a pixel beside it rises less
    np.testing.assert_allclose(f[:, :3], FLOOR)  # two pixels away it is flat again
    np.testing.assert_allclose(f[:, 7:], FLOOR)
    np.testing.assert_allclose(denoiser_floor(albedo, normal, image, image=0.0), FLOOR)  # the image term alone
    # without guides (a film rendered without AOVs) the image term still applies, on FLOOR
    np.testing.assert_allclose(denoiser_floor(None, None, image), f)
    # through the blend: the same estimated error takes less of the denoiser at the image's edge
    w = blend_weight(np.full((8, 10), FLOOR), f)
    assert w[0, 0] == pytest.approx(0.5) and w[0, 4] < 0.05


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_denoising_a_converged_film_leaves_it_unchanged_at_the_low_flat_floor():
    # every pixel's estimate 0: whatever the floor, the blend keeps the raw image (to 1e-6), uniform and progressive
    for film in (_film(4, seed=3, aovs=True), _progressive_film(4, aovs=True)):
        film.error = np.zeros_like(film.error)
        assert np.abs(denoise_film(film) - film.rgb).max() <= 1e-6


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_a_one_sample_film_is_blended_by_its_neighbourhood_estimate():
    from renderer.progressive import image_one_sample_errors

    film = _film(1, seed=3, aovs=True)
    assert film.error is None
    err = image_one_sample_errors(film.rgb, film.aovs["albedo"])
    assert err.shape == (48, 64) and (err >= 0).all() and (err[film.aovs["id"] == -1] == 0).all()  # the black sky
    assert (err > FLOOR).mean() > 0.05  # one sample of a soft shadow is noisy
    plain = denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
    out = denoise_film(film)
    assert np.allclose(out, blend(film.rgb, plain, err, denoiser_floor(film.aovs["albedo"], film.aovs["N"], plain)),
                       atol=1e-6)
    assert np.array_equal(out, denoise_film(film))
    # it is an estimate of the error: larger where the one-sample image is further from a converged one
    ref = _film(256, seed=7).rgb
    from renderer.progressive import display_srgb

    actual = np.abs(display_srgb(film.rgb.astype(np.float64)) - display_srgb(ref.astype(np.float64))).max(axis=2)
    hit = film.aovs["id"] >= 0
    hi = hit & (err > np.quantile(err[hit], 0.75))
    lo = hit & (err < np.quantile(err[hit], 0.25))
    assert actual[hi].mean() > 2 * actual[lo].mean()


def test_the_steadied_estimate_is_its_neighbourhoods_and_leaves_a_converged_pixel_at_zero():
    e = np.full((5, 6), 0.01)
    e[2, 2] = 0.1  # one pixel whose estimate is high: its neighbours' rise, their noise is likely alike
    e[0, 5] = 0.0  # a pixel whose samples all agreed
    s = steadied(e)
    assert s[0, 5] == 0.0 and s[4, 0] == pytest.approx(0.01)  # converged stays 0; far from the high one, unchanged
    assert s[1, 1] == pytest.approx(np.sqrt((8 * 0.01 ** 2 + 0.1 ** 2) / 9))
    assert s[2, 2] < 0.1 and (s[1:4, 1:4] > 0.03).all()
    assert (steadied(np.zeros((3, 4))) == 0).all()


# --------------------------------------------------------------------------- adaptive films

def _adaptive_film(depth=2, seed=3, threshold=(0.1, 0.1, 0.1), **kw):
    sampling = {"mode": "adaptive", "max_depth": depth, "threshold": list(threshold), "seed": seed}
    return render(parse_scene(scene_doc(**{**SOFT, "sampling": sampling})), **kw)


@pytest.mark.parametrize("depth", [0, 2])
def test_the_adaptive_error_estimate_is_calibrated_against_a_converged_render(depth):
    from renderer.progressive import display_srgb

    ref = display_srgb(_film(256, seed=7).rgb.astype(np.float64))
    film = _adaptive_film(depth, aovs=True)
    assert film.error is not None and film.error.shape == (48, 64) and film.error.dtype == np.float32
    actual = np.abs(display_srgb(film.rgb.astype(np.float64)) - ref).max(axis=2)
    counted = film.error >= 1e-3
    assert counted.mean() > 0.2  # the soft shadow and the lit floor
    ratio = np.median(actual[counted] / film.error[counted])
    assert 0.5 < ratio < 2.0, ratio  # bench `calibration` holds the seed scenes to [0.67, 1.5]
    # and it tells noisy pixels from quiet ones: the pixels whose estimate (steadied, as the blend takes it) is in
    # the top quarter have errors well above those in the bottom quarter
    e = steadied(film.error)
    top, low = counted & (e >= np.percentile(e[counted], 75)), counted & (e <= np.percentile(e[counted], 25))
    assert np.median(actual[top]) > 1.6 * np.median(actual[low])
    # where the samples of a pixel all agree (the black sky: a mean of 0 is all its samples 0) the estimate is 0
    black = (film.rgb == 0).all(axis=2)
    assert black.sum() > 100 and (film.error[black] == 0).all()


def test_the_adaptive_estimate_changes_neither_pixels_nor_samples_and_is_independent_of_tiling():
    plain = _adaptive_film()
    assert plain.error is None  # kept only when AOVs are asked for, as a uniform film's
    a = _adaptive_film(aovs=True, tile_size=64)
    assert np.array_equal(a.rgb, plain.rgb) and np.array_equal(a.samples, plain.samples)
    assert np.array_equal(a.capped, plain.capped) and a.samples.max() > 4  # refined somewhere
    for kw in ({"tile_size": 64}, {"tile_size": 16}, {"tile_size": 7, "workers": 2}):
        b = _adaptive_film(aovs=True, **kw)
        assert np.array_equal(a.error, b.error) and np.array_equal(a.rgb, b.rgb), kw


def test_the_adaptive_estimate_is_the_diagonal_half_buffer_of_each_leaf_group():
    from collections import Counter

    from renderer.adaptive import _SLOT_X, _SLOT_Y, _jitter, _keys, _trace, cell_id, sample_adaptive
    from renderer.progressive import QUAD_SCALE, display_srgb, quadrant_errors

    # one level (max_depth 0): each pixel is one group of its four quadrant samples, in slot order
    # (0, 0) (1, 0) (0, 1) (1, 1); the half-buffer is the mean of the diagonal pair (slots 0 and 3)
    doc = scene_doc(**{**SOFT, "image": {"width": 16, "height": 12},
                       "sampling": {"mode": "adaptive", "max_depth": 0, "seed": 3}})
    cs = compiled(doc)
    ys, xs = np.mgrid[0:12, 0:16]
    xs, ys = xs.reshape(-1).astype(np.int64), ys.reshape(-1).astype(np.int64)
    half = np.zeros((len(xs), 3))
    rgb, n, _, _ = sample_adaptive(cs, xs, ys, aov={}, half=half)
    assert (n == 4).all()
    pix = np.repeat(np.arange(len(xs)), 4)
    ix, iy = np.tile(_SLOT_X, len(xs)), np.tile(_SLOT_Y, len(xs))
    sid = cell_id(1, ix, iy)
    keys = _keys(cs, xs[pix], ys[pix], sid)
    jx, jy = _jitter(cs, keys)
    v = _trace(cs, xs[pix], ys[pix], np.stack([(ix + jx) / 2, (iy + jy) / 2], 1), sid, Counter(), None, keys)
    v = v.reshape(-1, 4, 3)
    np.testing.assert_allclose(rgb, v.mean(axis=1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(half, (v[:, 0] + v[:, 3]) / 2, rtol=1e-12, atol=1e-15)
    want = QUAD_SCALE * np.abs(display_srgb(rgb) - display_srgb(half)).max(axis=1)
    np.testing.assert_allclose(quadrant_errors(rgb, half), want, rtol=1e-6)


def test_the_blend_leaves_a_converged_adaptive_image_as_it_is():
    # a plane square to the camera under a directional light: every sample of every pixel sees the same radiance
    doc = scene_doc(image={"width": 32, "height": 24}, camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 30},
                    ambient=[0.1, 0.1, 0.1], materials={"m": {"diffuse": [0.6, 0.5, 0.3]}},
                    lights=[{"type": "directional", "direction": [0, 0, -1], "color": [1, 1, 1]}],
                    objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "m"}],
                    sampling={"mode": "adaptive", "max_depth": 2, "seed": 1})
    film = render(parse_scene(doc), aovs=True)
    assert film.error is not None and (film.error == 0).all() and (film.samples == 4).all()
    # a scene with nothing to trace is its background (never traced): its estimate is 0 too
    empty = render(parse_scene({**doc, "objects": [], "background": [0.2, 0.3, 0.4]}), aovs=True)
    assert empty.error is not None and (empty.error == 0).all()
    if available():
        for f in (film, empty):
            assert np.abs(denoise_film(f) - f.rgb).max() <= 1e-6


def _seed_crop(name: str, box: tuple[int, int, int, int], sampling: dict | None = None, aovs: bool = True):
    # the film of rectangle `box` (x0, y0, x1, y1) of seed scene `name` at its full size, as a film of its own;
    # sampling None: the classic adaptive settings `tessera demo` renders it with
    import json
    from pathlib import Path

    from renderer.assets import AssetResolver
    from renderer.cli import demo_document
    from renderer.compile import get_compiled
    from renderer.film import Film
    from renderer.render import render_tiles
    from renderer.tiles import Tile

    scenes = Path(__file__).resolve().parents[2] / "scenes"
    doc = json.loads((scenes / f"{name}.json").read_text())
    doc = demo_document(name, doc) if sampling is None else {**doc, "sampling": {**doc["sampling"], **sampling}}
    cs = get_compiled(parse_scene(doc), AssetResolver(base_dir=scenes))
    x0, y0, x1, y1 = box
    result = render_tiles(cs, [Tile(0, x0, y0, x1, y1)], aovs=aovs)[0]
    result.tile = Tile(0, 0, 0, x1 - x0, y1 - y0)
    film = Film(x1 - x0, y1 - y0)
    film.add(result)
    return film


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
@pytest.mark.parametrize("name, box, depth", [("dist1", (200, 150, 296, 222), None), ("translucency", (232, 176, 296, 224), 0)])
def test_a_denoised_adaptive_render_of_a_seed_scene_is_no_worse_than_raw(name, box, depth):
    flip = pytest.importorskip("flip_evaluator")
    from renderer.progressive import display_srgb

    def flip_of(img, ref):
        srgb = [np.ascontiguousarray(display_srgb(np.asarray(x, np.float64)), np.float32) for x in (ref, img)]
        return flip.evaluate(*srgb, "LDR", applyMagma=False)[1]

    ref = _seed_crop(name, box, {"mode": "uniform", "spp": 128, "seed": 1_000_003}, aovs=False).rgb
    film = _seed_crop(name, box, None if depth is None else {"mode": "adaptive", "max_depth": depth})
    raw, out = flip_of(film.rgb, ref), flip_of(denoise_film(film), ref)
    assert out <= 1.01 * raw, (out, raw)
    if depth is None:  # dist1's wood at its classic settings: the denoiser alone blurs it, the blend does not
        assert flip_of(denoise(film.rgb, film.aovs["albedo"], film.aovs["N"]), ref) > 1.2 * raw
    else:  # translucency at four samples a pixel: the frosted pane is noisy and its image smooth, so the blend
        # takes most of the denoiser's there (0.95x raw at the flat floor the image term replaced; 0.76x with it)
        assert out < 0.85 * raw, (out, raw)
