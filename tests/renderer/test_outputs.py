"""renderer/outputs.py: what `tessera render` writes, and the one rule for naming a raw render."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from renderer import imageio, outputs
from renderer.film import Film
from renderer.tiles import Tile, TileResult


def _film(aovs: bool = False) -> Film:
    rng = np.random.default_rng(5)
    tile = Tile(0, 0, 0, 6, 4)
    extra = {"albedo": rng.random((4, 6, 3)).astype(np.float32), "N": rng.random((4, 6, 3)).astype(np.float32),
             "Z": rng.random((4, 6)).astype(np.float32), "id": np.zeros((4, 6), np.float32)} if aovs else None
    film = Film(6, 4)
    film.add(TileResult(tile, rng.random((4, 6, 3), dtype=np.float32), rng.integers(1, 9, (4, 6)).astype(np.int32),
                        rng.random((4, 6)) < 0.3, {"camera": 24}, aovs=extra))
    return film


@pytest.mark.parametrize("path, raw", [("out.png", "out.raw.png"), ("renders/a.b.ppm", "renders/a.b.raw.ppm"),
                                       ("image.exr", "image.raw.exr")])
def test_a_raw_render_is_named_name_raw_ext_and_maps_back(path, raw):
    assert outputs.raw_path(path) == raw
    assert outputs.raw_source(raw) == path
    assert outputs.raw_source(path) is None and outputs.raw_source(".raw.png") is None


def test_a_denoised_output_has_the_raw_render_beside_it_and_in_its_exr(tmp_path):
    film = _film(aovs=True)
    denoised = np.full_like(film.rgb, 0.5)
    out, exr = str(tmp_path / "d.png"), str(tmp_path / "d.exr")
    written = outputs.write_outputs(film, 8, out, None, exr, denoised=denoised)
    assert written == [str(tmp_path / "d.raw.png"), out, exr]
    assert np.array_equal(imageio.read_image(out), imageio.read_image(tmp_path / "d.raw.png")) is False
    np.testing.assert_allclose(imageio.read_image(out), 0.5, atol=0.01)
    px, names = imageio.read_exr_channels(exr)
    ch = {n: px[..., i] for i, n in enumerate(names)}
    np.testing.assert_array_equal(ch["R"], denoised[..., 0])
    np.testing.assert_array_equal(ch["raw.G"], film.rgb[..., 1])
    np.testing.assert_array_equal(ch["samples"], film.samples)
    assert {"albedo.R", "N.Z", "Z", "id"} <= set(names)
    # without a denoised image nothing raw is written or carried
    plain = outputs.write_outputs(film, 8, str(tmp_path / "p.png"), None, str(tmp_path / "p.exr"))
    assert plain == [str(tmp_path / "p.png"), str(tmp_path / "p.exr")] and not (tmp_path / "p.raw.png").exists()
    assert not {"raw.R", "raw.G", "raw.B"} & set(imageio.read_exr_channels(tmp_path / "p.exr")[1])


def test_heatmaps_palette_gray_and_exact(tmp_path):
    film = _film()
    files = outputs.write_outputs(film, 8, None, str(tmp_path / "g.ppm"), None, str(tmp_path / "p.png"),
                                  heatmap_style="gray")
    assert files == [str(tmp_path / "g.ppm"), str(tmp_path / "p.png")]
    gray = np.clip(np.round(film.samples * 255.0 / 8), 0, 255)
    assert np.array_equal(outputs.heatmap_image(film, 8, "gray"), gray.astype(np.uint8))
    back = np.asarray(Image.open(tmp_path / "g.ppm"))  # a P6 PPM: the grey level in R, G and B
    assert Image.open(tmp_path / "g.ppm").mode == "RGB"
    assert np.array_equal(back[..., 0], gray) and np.array_equal(back[..., 2], gray)
    palette = outputs.heatmap_image(film, 8, "palette")
    assert palette.shape == (4, 6, 3) and (palette[film.capped] == (230, 30, 40)).all()
    assert np.array_equal(outputs.heatmap_image(film, 8, "gray", gain=1.0), film.samples.astype(np.uint8))
    outputs.write_outputs(film, 8, None, str(tmp_path / "h.exr"), None)
    px, names = imageio.read_exr_channels(tmp_path / "h.exr")
    assert np.array_equal(px[..., names.index("samples")], film.samples) and np.array_equal(px[..., 0], film.samples)
    with pytest.raises(ValueError, match="heatmap style"):
        outputs.heatmap_image(film, 8, "rainbow")
