"""Tiles: the unit of work a worker renders, and what it returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Tile:
    """A rectangle of pixels [x0, x1) x [y0, y1); `index` is its position in row-major tile order."""

    index: int
    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0

    def to_dict(self) -> dict:
        """Return the tile as a JSON-able dict."""
        return {"index": self.index, "x0": self.x0, "y0": self.y0, "x1": self.x1, "y1": self.y1}


def split_tiles(width: int, height: int, tile_size: int = 64) -> list[Tile]:
    """Return the tiles covering a width x height image, row-major from the top-left."""
    if tile_size < 1:
        raise ValueError("tile_size must be positive")
    tiles = []
    for y0 in range(0, height, tile_size):
        for x0 in range(0, width, tile_size):
            tiles.append(Tile(len(tiles), x0, y0, min(x0 + tile_size, width), min(y0 + tile_size, height)))
    return tiles


@dataclass
class TileResult:
    """What rendering one tile produces.

    Attributes
    ----------
    tile : Tile
    rgb : (h, w, 3) float32
        Linear RGB radiance, the area-weighted mean of each pixel's samples.
    samples : (h, w) int32
        Camera rays traced per pixel (the supersampling heatmap).
    capped : (h, w) bool
        Pixels where adaptive refinement wanted to go deeper than `sampling.max_depth`.
    stats : dict[str, int]
        Ray counts by kind (camera, shadow, reflection, refraction, glossy, translucent,
        volume_steps, ...) and stage entries (e.g. ``stage_texture``).
    error : (h, w) float32 or None
        The per-pixel error estimate: the expected error of the displayed colour, worst channel
        (renderer/progressive.py).  Progressive tiles always carry it; uniform tiles of 2 spp or more and adaptive
        tiles when rendered with AOVs (their half-buffer estimates, for the denoiser's blend).
    aovs : dict[str, ndarray] or None
        First-hit AOVs when asked for: ``albedo``, ``N`` (h, w, 3); ``Z``, ``id`` (h, w).
    """

    tile: Tile
    rgb: np.ndarray
    samples: np.ndarray
    capped: np.ndarray
    stats: dict[str, int] = field(default_factory=dict)
    error: np.ndarray | None = None
    aovs: dict | None = None
