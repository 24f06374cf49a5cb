"""Denoising finished images with Intel Open Image Denoise (the `pyoidn` package), guided by albedo and normals.

The denoiser sees the whole assembled image at once (never tiles: its filter needs the
neighbourhood across tile borders).  Colour is linear HDR radiance; the guides are the
first-hit albedo and shading normal (the ``albedo`` and ``N`` AOVs, see
:func:`renderer.integrator.radiance`), averaged over each pixel's samples.  The raw
image is never modified: callers keep it beside the denoised one.

Open Image Denoise has an error floor of its own (it blurs texture and edges a little even in a
converged image), so denoising an image whose noise is already below that floor makes it worse.
Where the film carries a per-pixel error estimate (progressive sampling), :func:`denoise_film` therefore
blends per pixel: ``raw + w (denoised - raw)`` with ``w = e^2 / (e^2 + FLOOR^2)``, ``e`` the pixel's
estimated display error.  A converged pixel (e = 0) stays raw; a noisy one takes the denoiser's.  FLOOR
is measured (``python -m bench blend``, its section of bench/RESULTS.md): a floor at which no seed scene's
progressive render came out of the blend with a FLIP more than 1% above its raw image's (smaller floors
denoise more and passed that bound on some scenes).  Prefiltering the guides for Open Image Denoise's
``cleanAux`` is not done.
"""

from __future__ import annotations

import numpy as np

FLOOR = 0.048  # the denoiser's own error, in the units of the per-pixel estimate (display sRGB): see above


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


def blend_weight(error: np.ndarray, floor: float = FLOOR) -> np.ndarray:
    """Return (h, w) float64 in [0, 1): how much of the denoised pixel to take, from its estimated error (h, w)."""
    e2 = np.square(np.nan_to_num(np.asarray(error, np.float64), nan=0.0, posinf=1.0))
    return e2 / (e2 + floor * floor)


def blend(raw: np.ndarray, denoised: np.ndarray, error: np.ndarray, floor: float = FLOOR) -> np.ndarray:
    """Return (h, w, 3) float32: `raw` moved towards `denoised` (both (h, w, 3) linear) by :func:`blend_weight`."""
    raw = np.asarray(raw, np.float64)
    w = blend_weight(error, floor)[..., None]
    return (raw + w * (np.asarray(denoised, np.float64) - raw)).astype(np.float32)


def denoise_film(film) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of a whole renderer.film.Film: guided by its albedo and N when
    it has them, and blended with the raw image by its per-pixel error estimate when it has one (module docstring)."""
    aovs = film.aovs or {}
    if "albedo" in aovs and "N" in aovs:
        out = denoise(film.rgb, aovs["albedo"], aovs["N"])
    else:
        out = denoise(film.rgb)
    if film.error is not None:
        out = blend(film.rgb, out, film.error)
    return out

