"""Denoising finished images with Intel Open Image Denoise (the `pyoidn` package), guided by albedo and normals.

The denoiser sees the whole assembled image at once (never tiles: its filter needs the
neighbourhood across tile borders).  Colour is linear HDR radiance; the guides are the
first-hit albedo and shading normal (the ``albedo`` and ``N`` AOVs, see
:func:`renderer.integrator.radiance`), averaged over each pixel's samples.  The raw
image is never modified: callers keep it beside the denoised one.
"""

from __future__ import annotations

import numpy as np


class DenoiseUnavailable(RuntimeError):
    """Denoising was asked for but Open Image Denoise (`pyoidn`) cannot be imported here."""


def available() -> bool:
    """Return whether Open Image Denoise can be used in this process."""
    try:
        import pyoidn  # noqa: F401
    except Exception:
        return False
    return True


def denoise(rgb: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of linear radiance `rgb` (h, w, 3).

    Parameters
    ----------
    rgb : (h, w, 3) float linear HDR radiance (negative or non-finite values are treated as 0)
    albedo : (h, w, 3) float in [0, 1], or None
    normal : (h, w, 3) float unit-or-zero world-space normals, or None (used only with an albedo)
    """
    try:
        import pyoidn
    except Exception as exc:  # pragma: no cover - depends on the installation
        raise DenoiseUnavailable(f"denoise: Open Image Denoise is not installed (pip install pyoidn): {exc}") from None
    color = np.ascontiguousarray(np.nan_to_num(np.maximum(rgb, 0.0), nan=0.0, posinf=0.0), np.float32)
    alb = None if albedo is None else np.ascontiguousarray(np.clip(albedo, 0.0, 1.0), np.float32)
    nrm = None if (normal is None or alb is None) else np.ascontiguousarray(np.clip(normal, -1.0, 1.0), np.float32)
    return pyoidn.denoise(color, alb, nrm, hdr=True, quality="high")
