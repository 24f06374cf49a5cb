"""Decoding served images in tests."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from renderer.imageio import read_exr_channels


def decode8(data: bytes, suffix: str) -> np.ndarray:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"x{suffix}"
        p.write_bytes(data)
        inp = oiio.ImageInput.open(str(p))
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, oiio.UINT8)
        inp.close()
        return np.asarray(px, np.uint8).reshape(spec.height, spec.width, spec.nchannels)


def decode_exr(data: bytes) -> tuple[np.ndarray, list[str]]:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.exr"
        p.write_bytes(data)
        return read_exr_channels(p)
