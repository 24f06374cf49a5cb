"""The stored form of one finished tile: a small header plus raw little-endian arrays.

Version 1 (magic ``TTR1``; written when a tile has nothing beyond the basics, so such blobs are the
same bytes as before version 2 existed)::

    0   4  magic b"TTR1"
    4  28  7 x uint32: index, x0, y0, x1, y1, 0, stats_json_len
    32  S  stats JSON (utf-8)
    ..     rgb     float32 (h, w, 3) linear radiance, row-major, top row first
    ..     samples int32   (h, w) camera rays per pixel
    ..     capped  uint8   (h, w) 1 where adaptive refinement hit its depth cap

Version 2 (magic ``TTR2``) adds a uint32 ``flags`` word after the seven header words (so the stats
JSON starts at byte 36) and, after ``capped``, the optional sections the flags announce, in this order::

    flags & 1  error   float32 (h, w) the per-pixel error estimate (progressive tiles; uniform and adaptive
                       tiles rendered with AOVs)
    flags & 2  albedo  float32 (h, w, 3), N float32 (h, w, 3), Z float32 (h, w), id int32 (h, w):
               the first-hit AOVs (renderer.wavefront.AOV_CHANNELS)

Both versions are read by :func:`unpack`.  The sixth header word is 0: the heatmap scale is the job's
(``JobRecord.max_samples``), stored once with it; blobs written before that carry it there
(:func:`legacy_max_samples`, what a job stored then is drawn with).
"""

from __future__ import annotations

import json
import struct

import numpy as np

from renderer.tiles import Tile, TileResult

MAGIC = b"TTR1"
MAGIC2 = b"TTR2"
_HEAD = struct.Struct("<4s7I")
_HEAD2 = struct.Struct("<4s8I")
HAS_ERROR, HAS_AOVS = 1, 2
# the AOV sections of a version-2 blob: name, dtype, channels (0: an (h, w) plane)
AOV_LAYOUT = (("albedo", "<f4", 3), ("N", "<f4", 3), ("Z", "<f4", 0), ("id", "<i4", 0))


def pack(result: TileResult) -> bytes:
    """Return the stored bytes of one tile result (version 1 unless it carries an error estimate or AOVs)."""
    t = result.tile
    stats = json.dumps({k: int(v) for k, v in (result.stats or {}).items()}, separators=(",", ":")).encode()
    rgb = np.ascontiguousarray(result.rgb, dtype="<f4")
    samples = np.ascontiguousarray(result.samples, dtype="<i4")
    capped = np.ascontiguousarray(result.capped, dtype=np.uint8)
    h, w = t.height, t.width
    if rgb.shape != (h, w, 3) or samples.shape != (h, w) or capped.shape != (h, w):
        raise ValueError(f"tile {t.index}: result arrays do not match the tile size {w}x{h}")
    extra, flags = [], 0
    if result.error is not None:
        err = np.ascontiguousarray(result.error, dtype="<f4")
        if err.shape != (h, w):
            raise ValueError(f"tile {t.index}: the error estimate does not match the tile size {w}x{h}")
        extra.append(err.tobytes())
        flags |= HAS_ERROR
    if result.aovs:
        for name, dtype, c in AOV_LAYOUT:
            shape = (h, w, c) if c else (h, w)
            a = np.ascontiguousarray(result.aovs[name], dtype=dtype)
            if a.shape != shape:
                raise ValueError(f"tile {t.index}: AOV {name} has shape {a.shape}, not {shape}")
            extra.append(a.tobytes())
        flags |= HAS_AOVS
    if flags:
        head = _HEAD2.pack(MAGIC2, t.index, t.x0, t.y0, t.x1, t.y1, 0, len(stats), flags)
    else:
        head = _HEAD.pack(MAGIC, t.index, t.x0, t.y0, t.x1, t.y1, 0, len(stats))
    return b"".join((head, stats, rgb.tobytes(), samples.tobytes(), capped.tobytes(), *extra))


def legacy_max_samples(blob: bytes) -> int:
    """Return the heatmap scale a blob written before jobs kept it carries (0 in the blobs written now)."""
    return _HEAD.unpack_from(blob, 0)[6] if bytes(blob[:4]) in (MAGIC, MAGIC2) else 0


def unpack(blob: bytes) -> TileResult:
    """Return the TileResult of a packed tile of either version.

    The result's ``error`` is (h, w) float32 or None; its ``aovs`` None or a dict of ``albedo``, ``N``
    (h, w, 3) float32, ``Z`` (h, w) float32 and ``id`` (h, w) int32."""
    magic = bytes(blob[:4])
    if magic == MAGIC:
        _, index, x0, y0, x1, y1, _, slen = _HEAD.unpack_from(blob, 0)
        flags, off = 0, _HEAD.size
    elif magic == MAGIC2:
        _, index, x0, y0, x1, y1, _, slen, flags = _HEAD2.unpack_from(blob, 0)
        off = _HEAD2.size
    else:
        raise ValueError("not a tile result blob")
    tile = Tile(index, x0, y0, x1, y1)
    h, w = tile.height, tile.width
    stats = json.loads(blob[off:off + slen] or b"{}")
    off += slen
    rgb = np.frombuffer(blob, "<f4", h * w * 3, off).reshape(h, w, 3).astype(np.float32)
    off += h * w * 12
    samples = np.frombuffer(blob, "<i4", h * w, off).reshape(h, w).astype(np.int32)
    off += h * w * 4
    capped = np.frombuffer(blob, np.uint8, h * w, off).reshape(h, w).astype(bool)
    off += h * w
    error = aovs = None
    if flags & HAS_ERROR:
        error = np.frombuffer(blob, "<f4", h * w, off).reshape(h, w).astype(np.float32)
        off += h * w * 4
    if flags & HAS_AOVS:
        aovs = {}
        for name, dtype, c in AOV_LAYOUT:
            n = h * w * max(c, 1)
            a = np.frombuffer(blob, dtype, n, off)
            aovs[name] = a.reshape((h, w, c) if c else (h, w)).astype(np.dtype(dtype).newbyteorder("="))
            off += n * 4
    return TileResult(tile, rgb, samples, capped, stats, error=error, aovs=aovs)
