"""Image I/O through OpenImageIO: textures in, renders and heatmaps out.

Conventions: buffers are (h, w, c) with row 0 at the top.  Integer-format
files (8/16-bit PNG, JPEG, PPM, TIFF) are sRGB-encoded and are linearised on
read unless the file says it is linear; float files (EXR, HDR, float TIFF) are
linear.  PNG and PPM are written as 8-bit sRGB; EXR as linear float32.
OpenImageIO is imported on the first read or write, not with this module.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .jit import njit


def _oiio():
    # Return the OpenImageIO module, imported on first use rather than with this module, so a process that
    # reads and writes no image file does not pay its import (a start-up layer in bench/RESULTS.md, section startup).
    import OpenImageIO

    return OpenImageIO


class ImageError(ValueError):
    """An image could not be read or written; the message names the file."""


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """Return linear values for sRGB-encoded values in [0, 1]."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


# 8-bit codes as floats, as OpenImageIO converts them (code times float32(1 / 255)), and through
# srgb_to_linear: read_image's tables for 8-bit images, the same floats as converting and then taking
# the power per texel, several times faster
_BYTE_TO_UNIT = np.arange(256, dtype=np.float32) * np.float32(1.0 / 255.0)
_SRGB_BYTE_TO_LINEAR = srgb_to_linear(_BYTE_TO_UNIT)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Return sRGB-encoded values in [0, 1] for linear values (clamped to [0, 1] first)."""
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


def srgb8_reference(rgb: np.ndarray) -> np.ndarray:
    """Return round(255 * linear_to_srgb(rgb)) as uint8: the definition :func:`to_srgb8` computes faster."""
    c = np.fmin(np.fmax(np.asarray(rgb, dtype=np.float32), np.float32(0.0)), np.float32(1.0))  # NaN -> 0
    return np.round(linear_to_srgb(c) * 255.0).astype(np.uint8)


# to_srgb8 by table: the code is a non-decreasing function of the float32 value, so it is fixed by the
# 255 smallest float32 values at which it reaches 1..255 (found by bisection on the bit patterns of
# srgb8_reference); a table over the top 16 bits of the float (sign, exponent and 7 mantissa bits; 16256
# buckets up to 1.0, built once on first use) gives the code at each bucket's start, and a comparison with
# the next threshold finishes it (no bucket holds two thresholds; per_bucket says how many to check).
_BUCKET_SHIFT = 16
_SRGB8_TABLES: tuple[np.ndarray, np.ndarray, int] | None = None  # built on first use (threads may race: same result)


def _srgb8_tables() -> tuple[np.ndarray, np.ndarray, int]:
    # returns (code at each bucket's first value (uint8), thresholds (257,) float32 with +inf after 255,
    # most thresholds inside one bucket)
    global _SRGB8_TABLES
    if _SRGB8_TABLES is None:
        target = np.arange(1, 256)
        lo = np.zeros(255, np.int64)
        hi = np.full(255, np.float32(1.0).view(np.uint32), np.int64)
        while np.any(lo < hi):  # smallest bit pattern whose code reaches the target (bits order floats >= 0)
            mid = (lo + hi) // 2
            reach = srgb8_reference(mid.astype(np.uint32).view(np.float32)) >= target
            hi = np.where(reach, mid, hi)
            lo = np.where(reach, lo, mid + 1)
        first = np.concatenate([[0], lo]).astype(np.uint32)  # first[k]: smallest bits with code >= k
        starts = np.arange((int(first[-1]) >> _BUCKET_SHIFT) + 2, dtype=np.uint32) << _BUCKET_SHIFT
        bucket = (np.searchsorted(first, starts, side="right") - 1).astype(np.uint8)
        per_bucket = int(np.bincount(first[1:] >> _BUCKET_SHIFT).max())
        thresholds = np.concatenate([first.view(np.float32), [np.inf]]).astype(np.float32)
        _SRGB8_TABLES = (bucket, thresholds, per_bucket)
    return _SRGB8_TABLES


@njit(cache=True, nogil=True)
def srgb8_kernel(x, bits, bucket, thresholds, per_bucket, out):
    """Write the sRGB code of every value of x (n,) float32 to out (n,) uint8; `bits` is x viewed as uint32.

    NaN and values <= 0 give 0, values >= 1 give 255 (as :func:`srgb8_reference` clamps them).
    """
    top = np.int64(bucket.shape[0] - 1)
    for i in range(x.shape[0]):
        v = x[i]
        if v > 0.0:
            if v < 1.0:
                b = np.int64(bits[i] >> np.uint32(_BUCKET_SHIFT))
                if b > top:
                    b = top
                code = np.int64(bucket[b])
                for _ in range(per_bucket):
                    if v >= thresholds[code + 1]:
                        code += 1
                out[i] = code
            else:
                out[i] = 255
        else:
            out[i] = 0


def to_srgb8(rgb: np.ndarray) -> np.ndarray:
    """Return a uint8 sRGB image (h, w, c) for a linear float image (NaN and values below 0 give 0).

    The same bytes as :func:`srgb8_reference` in one compiled pass, with no power per value.
    """
    bucket, thresholds, per_bucket = _srgb8_tables()
    x = np.ascontiguousarray(rgb, dtype=np.float32)
    flat = x.reshape(-1)
    if not flat.flags.writeable:  # e.g. a tile decoded from a blob: the compiled signature takes writable arrays
        flat = flat.copy()
    out = np.empty(flat.shape[0], np.uint8)
    srgb8_kernel(flat, flat.view(np.uint32), bucket, thresholds, per_bucket, out)
    return out.reshape(x.shape)


def _open_image(path: str):
    # Return an open OpenImageIO ImageInput for `path` (the caller closes it); raise ImageError if unreadable.
    oiio = _oiio()
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise ImageError(f"cannot read image {os.path.basename(path)}: {oiio.geterror() or 'unknown format'}")
    return inp


def image_size(path: str | os.PathLike) -> tuple[int, int, int]:
    """Return (width, height, channels) of the image at `path` from its header, without decoding pixels."""
    inp = _open_image(str(path))
    try:
        spec = inp.spec()
        return int(spec.width), int(spec.height), int(spec.nchannels)
    finally:
        inp.close()


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Return the image at `path` as linear float32 (h, w, c), c in 1..4."""
    oiio = _oiio()
    path = str(path)
    inp = _open_image(path)
    try:
        spec = inp.spec()
        if spec.width * spec.height > 8192 * 8192:
            raise ImageError(f"image {os.path.basename(path)} is larger than 8192x8192")
        is_float = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
        space = spec.get_string_attribute("oiio:ColorSpace", "").lower()
        bytes8 = spec.format.basetype == oiio.UINT8 and "linear" not in space
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.UINT8 if bytes8 else oiio.FLOAT)
        if pixels is None:
            raise ImageError(f"cannot decode image {os.path.basename(path)}: {inp.geterror()}")
    finally:
        inp.close()
    shape = (spec.height, spec.width, spec.nchannels)
    if bytes8:  # 8-bit sRGB: a table lookup per byte, the values srgb_to_linear gives (alpha stays linear)
        codes = np.asarray(pixels, dtype=np.uint8).reshape(shape)
        img = _SRGB_BYTE_TO_LINEAR[codes]
        if shape[2] > 3:
            img[..., 3:] = _BYTE_TO_UNIT[codes[..., 3:]]
        return img
    img = np.asarray(pixels, dtype=np.float32).reshape(shape)
    if not is_float and "linear" not in space:
        colour = min(img.shape[2], 3)
        img[..., :colour] = srgb_to_linear(img[..., :colour])
    return img


def _write(path: str, pixels: np.ndarray, fmt, extra_channels: list[str] | None = None) -> None:
    oiio = _oiio()
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.attribute("DateTime", "")  # no timestamp: the same image gives the same bytes
    if path.lower().endswith(".png"):
        # zlib level 1: a render encodes in well under half the time of the default level 6, for a slightly
        # larger file (bench/HISTORY.md, section kernels, "PNG writing")
        spec.attribute("png:compressionLevel", 1)
    if extra_channels:
        spec.channelnames = tuple(extra_channels)
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise ImageError(f"cannot write {os.path.basename(path)}: {oiio.geterror()}")
    try:
        if not out.open(path, spec):
            raise ImageError(f"cannot write {os.path.basename(path)}: {out.geterror()}")
        # uint8 buffers are written as-is (a float buffer to PPM would be stored upside down).
        if not out.write_image(np.ascontiguousarray(pixels)):
            raise ImageError(f"cannot write {os.path.basename(path)}: {out.geterror()}")
    finally:
        out.close()


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write a linear float (h, w, 3) image as 8-bit sRGB PNG (or PPM by the file's extension)."""
    oiio = _oiio()
    _write(str(path), to_srgb8(rgb), oiio.UINT8)


def write_gray8(path: str | os.PathLike, gray: np.ndarray) -> None:
    """Write a uint8 (h, w) or (h, w, 3) image unchanged (PNG or PPM by extension)."""
    oiio = _oiio()
    g = np.asarray(gray, dtype=np.uint8)
    if g.ndim == 2:
        g = g[..., None]
    _write(str(path), g, oiio.UINT8)


def write_exr(path: str | os.PathLike, rgb: np.ndarray, samples: np.ndarray | None = None,
              channels: dict | None = None) -> None:
    """Write linear float32 RGB as OpenEXR; `samples` (h, w) adds an exact per-pixel 'samples' channel and
    `channels` more (h, w) channels by name (e.g. ``error``, ``albedo.R``, ``N.X``, ``Z``, ``id``)."""
    oiio = _oiio()
    planes = [np.asarray(rgb, dtype=np.float32)]
    names = ["R", "G", "B"]
    extra = dict(channels or {})
    if samples is not None:
        extra = {"samples": samples, **{k: v for k, v in extra.items() if k != "samples"}}
    for name, plane in extra.items():
        planes.append(np.asarray(plane, dtype=np.float32)[..., None])
        names.append(name)
    img = np.concatenate(planes, axis=2) if len(planes) > 1 else planes[0]
    _write(str(path), img, oiio.FLOAT, names)


def read_exr_channels(path: str | os.PathLike) -> tuple[np.ndarray, list[str]]:
    """Return (pixels (h, w, c) float32, channel names) of an EXR file, unmodified."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageError(f"cannot read {os.path.basename(str(path))}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        names = list(spec.channelnames)
    finally:
        inp.close()
    return np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels), names


def encode(kind: str, pixels: np.ndarray, samples: np.ndarray | None = None) -> bytes:
    """Return the bytes of an encoded image: kind 'png'/'ppm' (linear float in) or 'exr'; 'gray.png' takes uint8."""
    import tempfile

    suffix = ".png" if kind in ("png", "gray.png") else f".{kind}"
    with tempfile.TemporaryDirectory(prefix="tessera-img-") as tmp:
        path = Path(tmp) / f"image{suffix}"
        if kind == "exr":
            write_exr(path, pixels, samples)
        elif kind == "gray.png":
            write_gray8(path, pixels)
        elif kind in ("png", "ppm"):
            write_png(path, pixels)
        else:
            raise ImageError(f"unknown image kind {kind!r}")
        return path.read_bytes()
