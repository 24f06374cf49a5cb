"""The texture interface: per-hit inputs (:class:`TextureContext`) and :class:`CompiledTexture`.

Re-exported by :mod:`renderer.textures`; kept in its own module so the texture
implementations can import it without a cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

# Rec.709 / sRGB primaries luminance weights (linear RGB).
LUMA = np.array([0.2126, 0.7152, 0.0722])


@dataclass
class TextureContext:
    """Per-hit inputs of a texture lookup, n hits."""

    p: np.ndarray  # (n,3) float64 hit point in OBJECT space (solid textures use this)
    uv: np.ndarray  # (n,2) float64 texture coordinates
    dpdu: np.ndarray  # (n,3) float64 dP/du (object or world space, consistent with dpdv)
    dpdv: np.ndarray  # (n,3) float64
    footprint: np.ndarray  # (n,) float64 width of the pixel footprint in uv units (0 = finest MIP level)
    p_footprint: np.ndarray | None = None  # (n,) float64 footprint width in object-space units, or None
    # The anisotropic footprint (renderer/surface.py), used instead of the widths above when given:
    duv: np.ndarray | None = None  # (n, 2, 2) float64 its two full-width axes in uv: duv[:, i] = (du, dv)
    dp: np.ndarray | None = None  # (n, 2, 3) float64 the same two axes in object space (tangent to the surface)

    @property
    def n(self) -> int:
        return int(np.shape(self.uv)[0]) if self.uv is not None else int(np.shape(self.p)[0])

    @classmethod
    def from_uv(cls, uv, footprint=0.0) -> "TextureContext":
        """A context for uv-only lookups (p = 0, dpdu = x, dpdv = y)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        n = uv.shape[0]
        return cls(
            p=np.zeros((n, 3)),
            uv=uv,
            dpdu=np.tile([1.0, 0.0, 0.0], (n, 1)),
            dpdv=np.tile([0.0, 1.0, 0.0], (n, 1)),
            footprint=np.broadcast_to(np.asarray(footprint, dtype=np.float64), (n,)).copy(),
        )

    @classmethod
    def from_points(cls, p, p_footprint=None) -> "TextureContext":
        """A context for solid lookups at object-space points (uv = 0, dpdu = x, dpdv = y)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        n = p.shape[0]
        fw = None if p_footprint is None else np.broadcast_to(np.asarray(p_footprint, np.float64), (n,)).copy()
        return cls(
            p=p,
            uv=np.zeros((n, 2)),
            dpdu=np.tile([1.0, 0.0, 0.0], (n, 1)),
            dpdv=np.tile([0.0, 1.0, 0.0], (n, 1)),
            footprint=np.zeros(n),
            p_footprint=fw,
        )


@runtime_checkable
class CompiledTexture(Protocol):
    uses_uv: bool  # True if lookups read ctx.uv (image, uv-space checker); False for solid textures

    def color(self, ctx: TextureContext) -> np.ndarray:  # (n,3) float64 linear RGB
        ...

    def value(self, ctx: TextureContext) -> np.ndarray:  # (n,) float64 scalar
        ...

    def height_derivatives(self, ctx: TextureContext) -> tuple[np.ndarray, np.ndarray]:  # (h_u, h_v)
        ...


def ramp(colors, t: np.ndarray) -> np.ndarray:
    """Return the linear ramp colors[0] + t (colors[1] - colors[0]), (n,3) float64, t clipped to [0, 1]."""
    c0 = np.asarray(colors[0], dtype=np.float64)
    c1 = np.asarray(colors[1], dtype=np.float64)
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    return c0[None, :] + t[:, None] * (c1 - c0)[None, :]
