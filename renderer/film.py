"""The film: tiles assembled into an image, a sample-count image and render statistics."""

from __future__ import annotations

from collections import Counter

import numpy as np

from .tiles import TileResult
from .wavefront import AOV_CHANNELS


class Film:
    """Accumulates TileResults into full-size buffers.

    Attributes
    ----------
    rgb : (h, w, 3) float32 linear radiance
    samples : (h, w) int32 camera rays per pixel
    capped : (h, w) bool pixels whose refinement hit the depth cap
    done : (h, w) bool pixels covered by a finished tile
    stats : Counter of ray counts by kind, summed over tiles
    error : (h, w) float32 per-pixel error estimate (progressive sampling; uniform at 2 spp or more and adaptive
        sampling rendered with AOVs), or None
    aovs : dict of first-hit AOVs (albedo, N (h, w, 3); Z, id (h, w)) when the tiles carry them, or None
    """

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self.rgb = np.zeros((height, width, 3), np.float32)
        self.samples = np.zeros((height, width), np.int32)
        self.capped = np.zeros((height, width), bool)
        self.done = np.zeros((height, width), bool)
        self.stats: Counter = Counter()
        self.error: np.ndarray | None = None
        self.aovs: dict | None = None

    def add(self, result: TileResult) -> None:
        """Place one tile's pixels and add its statistics."""
        t = result.tile
        self.rgb[t.y0:t.y1, t.x0:t.x1] = result.rgb
        self.samples[t.y0:t.y1, t.x0:t.x1] = result.samples
        self.capped[t.y0:t.y1, t.x0:t.x1] = result.capped
        self.done[t.y0:t.y1, t.x0:t.x1] = True
        self.stats.update(result.stats)
        if result.error is not None:
            if self.error is None:
                self.error = np.zeros((self.height, self.width), np.float32)
            self.error[t.y0:t.y1, t.x0:t.x1] = result.error
        if result.aovs:
            if self.aovs is None:
                self.aovs = {k: np.zeros((self.height, self.width) + v.shape[2:], v.dtype) for k, v in result.aovs.items()}
            for k, v in result.aovs.items():
                self.aovs[k][t.y0:t.y1, t.x0:t.x1] = v

    def exr_channels(self) -> dict[str, np.ndarray]:
        """Return the extra EXR channels of this film by name: samples, error, and the AOVs if present."""
        out = {"samples": self.samples.astype(np.float32)}
        if self.error is not None:
            out["error"] = self.error
        for name, chans in AOV_CHANNELS.items():
            if self.aovs and name in self.aovs:
                a = self.aovs[name].astype(np.float32)
                if a.ndim == 2:
                    a = a[..., None]
                for c, cname in enumerate(chans):
                    out[cname] = a[..., c]
        return out


def heatmap_gray(samples: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Return the grey supersampling image (docs/origins.md): uint8 (h, w) = min(255, samples * gain)."""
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
