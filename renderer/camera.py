"""The camera: pinhole or thin lens, generating world-space rays for film positions."""

from __future__ import annotations

import math

import numpy as np

from .jit import njit
from .sampling import concentric_disk
from .scene import Camera as CameraModel


@njit(cache=True, nogil=True)
def pinhole_rays(px, py, width, height, tan_half, aspect, forward, right, up, position, o, d):
    """Fill origins o (n, 3) and unit directions d (n, 3) of pinhole rays through film positions (px, py) (n,).

    The film plane is one unit along `forward`.  The thin lens of `Camera.generate` starts from these rays.
    """
    for i in range(px.shape[0]):
        sx = (2.0 * px[i] / width - 1.0) * tan_half * aspect
        sy = (1.0 - 2.0 * py[i] / height) * tan_half
        dx = forward[0] + sx * right[0] + sy * up[0]
        dy = forward[1] + sx * right[1] + sy * up[1]
        dz = forward[2] + sx * right[2] + sy * up[2]
        n = np.sqrt(dx * dx + dy * dy + dz * dz)
        d[i, 0], d[i, 1], d[i, 2] = dx / n, dy / n, dz / n
        o[i, 0], o[i, 1], o[i, 2] = position[0], position[1], position[2]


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
        n = len(px)
        o, d = np.empty((n, 3)), np.empty((n, 3))
        pinhole_rays(np.ascontiguousarray(px, np.float64), np.ascontiguousarray(py, np.float64),
                     float(self.width), float(self.height), self.tan_half, self.aspect,
                     self.forward, self.right, self.up, self.position, o, d)
        if not (self.aperture > 0.0 and lens_u is not None):
            return o, d
        # thin lens: the pinhole ray fixes the point in focus; the origin moves over the lens disk
        focus = o + d * (self.focus_distance / (d @ self.forward))[:, None]
        lx, ly = concentric_disk(lens_u, lens_v)
        o = o + self.aperture * (lx[:, None] * self.right + ly[:, None] * self.up)
        d = focus - o
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return o, d
