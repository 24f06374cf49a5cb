"""The film: tiles assembled into an image, a sample-count image and render statistics."""

from __future__ import annotations

from collections import Counter

import numpy as np

from .tiles import TileResult


class Film:
    """Accumulates TileResults into full-size buffers.

    Attributes
    ----------
    rgb : (h, w, 3) float32 linear radiance
    samples : (h, w) int32 camera rays per pixel
    capped : (h, w) bool pixels whose refinement hit the depth cap
    done : (h, w) bool pixels covered by a finished tile
    stats : Counter of ray counts by kind, summed over tiles
    """

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self.rgb = np.zeros((height, width, 3), np.float32)
        self.samples = np.zeros((height, width), np.int32)
        self.capped = np.zeros((height, width), bool)
        self.done = np.zeros((height, width), bool)
        self.stats: Counter = Counter()

    def add(self, result: TileResult) -> None:
        """Place one tile's pixels and add its statistics."""
        t = result.tile
        self.rgb[t.y0:t.y1, t.x0:t.x1] = result.rgb
        self.samples[t.y0:t.y1, t.x0:t.x1] = result.samples
        self.capped[t.y0:t.y1, t.x0:t.x1] = result.capped
        self.done[t.y0:t.y1, t.x0:t.x1] = True
        self.stats.update(result.stats)


def heatmap_gray(samples: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Return the seed's supersampling image: uint8 (h, w) = min(255, samples * gain)."""
    return np.clip(np.round(np.asarray(samples, np.float64) * gain), 0, 255).astype(np.uint8)


def heatmap_palette(samples: np.ndarray, capped: np.ndarray, max_samples: int) -> np.ndarray:
    """Return an (h, w, 3) uint8 false-colour heatmap: blue->yellow by log count, capped pixels red."""
    s = np.asarray(samples, np.float64)
    top = max(float(max_samples), 1.0)
    x = np.clip(np.log2(np.maximum(s, 1.0)) / max(np.log2(top), 1e-9), 0.0, 1.0)
    rgb = np.empty(s.shape + (3,), np.float64)
    rgb[..., 0] = 40 + 215 * x
    rgb[..., 1] = 40 + 190 * x
    rgb[..., 2] = 120 * (1 - x) + 30
    rgb[np.asarray(capped, bool)] = (230, 30, 40)
    rgb[s == 0] = (0, 0, 0)
    return np.round(rgb).astype(np.uint8)
