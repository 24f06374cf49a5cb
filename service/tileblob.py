"""The stored form of one finished tile: a small header plus raw little-endian arrays.

Layout (all little-endian)::

    0   4  magic b"TTR1"
    4  28  7 x uint32: index, x0, y0, x1, y1, max_samples (heatmap scale), stats_json_len
    32  S  stats JSON (utf-8)
    ..     rgb     float32 (h, w, 3) linear radiance, row-major, top row first
    ..     samples int32   (h, w) camera rays per pixel
    ..     capped  uint8   (h, w) 1 where adaptive refinement hit its depth cap
"""

from __future__ import annotations

import json
import struct

import numpy as np

from renderer.tiles import Tile, TileResult

MAGIC = b"TTR1"
_HEAD = struct.Struct("<4s7I")


def pack(result: TileResult, max_samples: int = 0) -> bytes:
    t = result.tile
    stats = json.dumps({k: int(v) for k, v in (result.stats or {}).items()}, separators=(",", ":")).encode()
    rgb = np.ascontiguousarray(result.rgb, dtype="<f4")
    samples = np.ascontiguousarray(result.samples, dtype="<i4")
    capped = np.ascontiguousarray(result.capped, dtype=np.uint8)
    h, w = t.height, t.width
    if rgb.shape != (h, w, 3) or samples.shape != (h, w) or capped.shape != (h, w):
        raise ValueError(f"tile {t.index}: result arrays do not match the tile size {w}x{h}")
    head = _HEAD.pack(MAGIC, t.index, t.x0, t.y0, t.x1, t.y1, int(max_samples), len(stats))
    return b"".join((head, stats, rgb.tobytes(), samples.tobytes(), capped.tobytes()))


def unpack(blob: bytes) -> tuple[TileResult, int]:
    """Return (TileResult, max_samples) for a packed tile."""
    magic, index, x0, y0, x1, y1, max_samples, slen = _HEAD.unpack_from(blob, 0)
    if magic != MAGIC:
        raise ValueError("not a tile result blob")
    tile = Tile(index, x0, y0, x1, y1)
    h, w = tile.height, tile.width
    off = _HEAD.size
    stats = json.loads(blob[off:off + slen] or b"{}")
    off += slen
    rgb = np.frombuffer(blob, "<f4", h * w * 3, off).reshape(h, w, 3).astype(np.float32)
    off += h * w * 12
    samples = np.frombuffer(blob, "<i4", h * w, off).reshape(h, w).astype(np.int32)
    off += h * w * 4
    capped = np.frombuffer(blob, np.uint8, h * w, off).reshape(h, w).astype(bool)
    return TileResult(tile, rgb, samples, capped, stats), max_samples
