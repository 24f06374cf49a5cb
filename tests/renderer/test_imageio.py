"""8-bit sRGB (renderer/imageio.py): the table-driven encoder gives the bytes of the formula, and 8-bit images
are decoded by table to the floats of converting each texel and taking the power."""

import numpy as np

import OpenImageIO as oiio
import pytest

from renderer.imageio import linear_to_srgb, read_image, srgb8_reference, srgb_to_linear, to_srgb8


def test_the_encoder_matches_the_formula_on_a_sweep_of_every_float32_bit_pattern_in_0_1():
    # every 61st float32 in [0, 1] (17 million values, every exponent and bucket), plus the neighbours
    # of each of the 255 thresholds where the code steps, where a wrong table entry would show first
    bits = np.arange(0, np.float32(1.0).view(np.uint32) + 1, 61, dtype=np.uint32)
    values = bits.view(np.float32)
    assert np.array_equal(to_srgb8(values), srgb8_reference(values))
    codes = srgb8_reference(values)
    steps = values[1:][np.diff(codes.astype(int)) > 0]
    near = np.concatenate([np.nextafter(steps, np.float32(-1)), steps, np.nextafter(steps, np.float32(2))])
    near = np.concatenate([near, np.nextafter(near, np.float32(-1)), np.nextafter(near, np.float32(2))])
    assert np.array_equal(to_srgb8(near), srgb8_reference(near))
    assert len(np.unique(to_srgb8(values))) == 256  # every code is reached


def test_the_encoder_clamps_like_the_formula_and_keeps_shape():
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-45, -1.0, 2.0, 1.0, 0.0031308, 0.5], np.float32)
    assert to_srgb8(special).tolist() == [0, 255, 0, 0, 0, 0, 0, 255, 255, 10, 188]
    assert np.array_equal(to_srgb8(special), srgb8_reference(special))
    rgb = np.random.default_rng(3).uniform(-0.2, 1.3, (37, 53, 3))  # float64, out of range on both sides
    view = rgb[:, ::2]  # not contiguous
    out = to_srgb8(view)
    assert out.dtype == np.uint8 and out.shape == view.shape
    assert np.array_equal(out, np.round(linear_to_srgb(view) * 255).astype(np.uint8))


def test_the_encoder_takes_read_only_input_from_many_threads_at_once():
    # the service encodes tiles decoded from blobs (read-only) in a thread pool: the first calls race
    # to build the tables, and none may fail or fall back to the JIT
    from concurrent.futures import ThreadPoolExecutor

    from renderer import imageio, jit

    imageio._SRGB8_TABLES = None
    rgb = np.random.default_rng(5).random((16, 16, 3)).astype(np.float32)
    frozen = np.frombuffer(rgb.tobytes(), np.float32).reshape(rgb.shape)
    assert not frozen.flags.writeable
    before = dict(jit.fallbacks)
    with ThreadPoolExecutor(8) as pool:
        outs = list(pool.map(lambda _: to_srgb8(frozen), range(32)))
    assert all(np.array_equal(o, srgb8_reference(rgb)) for o in outs)
    assert jit.fallbacks.get("renderer.imageio:srgb8_kernel", 0) == before.get("renderer.imageio:srgb8_kernel", 0)


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_8_bit_images_decode_to_the_floats_of_the_formula(tmp_path, channels):
    # every byte value in every channel: colour through srgb_to_linear of OpenImageIO's own float
    # conversion (the definition), alpha linear
    codes = np.stack([np.roll(np.arange(256, dtype=np.uint8), 37 * c) for c in range(channels)], axis=-1)
    codes = np.ascontiguousarray(np.tile(codes.reshape(16, 16, channels), (2, 3, 1)))
    path = str(tmp_path / "codes.png")
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(codes.shape[1], codes.shape[0], channels, oiio.UINT8))
    out.write_image(codes)
    out.close()
    inp = oiio.ImageInput.open(path)
    as_float = np.asarray(inp.read_image(0, 0, 0, channels, oiio.FLOAT), np.float32).reshape(codes.shape)
    inp.close()
    expect = as_float.copy()
    colour = min(channels, 3)
    expect[..., :colour] = srgb_to_linear(as_float[..., :colour])
    got = read_image(path)
    assert got.dtype == np.float32 and got.shape == codes.shape
    assert np.array_equal(got, expect)
    if channels == 4:
        assert np.array_equal(got[..., 3], as_float[..., 3])  # alpha is not sRGB-decoded
