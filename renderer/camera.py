"""The camera: pinhole or thin lens, generating world-space rays for film positions."""

from __future__ import annotations

import math

import numpy as np

from .sampling import concentric_disk
from .scene import Camera as CameraModel


class Camera:
    """A perspective camera.  Film coordinates are pixels: x right in [0, width), y down in [0, height).

    `fov` is the vertical field of view; `aperture` the lens radius (0 = pinhole);
    `focus_distance` defaults to the distance to `look_at`.
    """

    def __init__(self, model: CameraModel, width: int, height: int):
        self.width, self.height = width, height
        self.position = np.array(model.position, np.float64)
        look = np.array(model.look_at, np.float64)
        up = np.array(model.up, np.float64)
        self.forward = (look - self.position) / np.linalg.norm(look - self.position)
        right = np.cross(self.forward, up)
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, self.forward)
        self.tan_half = math.tan(math.radians(model.fov) * 0.5)
        self.aspect = width / height
        self.aperture = float(model.aperture)
        self.focus_distance = float(model.focus_distance or np.linalg.norm(look - self.position))
        # Angle subtended by one pixel at the image centre (the cone used for texture footprints).
        self.pixel_spread = 2.0 * self.tan_half / height

    def generate(self, px: np.ndarray, py: np.ndarray, lens_u: np.ndarray | None = None,
                 lens_v: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return (origins (n,3), unit directions (n,3)) for film positions (px, py) in pixels."""
        sx = (2.0 * px / self.width - 1.0) * self.tan_half * self.aspect
        sy = (1.0 - 2.0 * py / self.height) * self.tan_half
        d = self.forward + sx[:, None] * self.right + sy[:, None] * self.up
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(self.position, d.shape).copy()
        if self.aperture > 0.0 and lens_u is not None:
            focus = o + d * (self.focus_distance / (d @ self.forward))[:, None]
            lx, ly = concentric_disk(lens_u, lens_v)
            o = o + self.aperture * (lx[:, None] * self.right + ly[:, None] * self.up)
            d = focus - o
            d /= np.linalg.norm(d, axis=1, keepdims=True)
        return o, d
