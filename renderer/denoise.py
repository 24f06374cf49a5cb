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
denoise more and passed that bound on some scenes).

Prefiltering (:func:`prefilter`): Open Image Denoise's recommendation for final frames is to denoise the
albedo and normal images first, each by an RT filter of its own (the albedo as that filter's albedo input
and its output, the normal likewise), and then to denoise the colour with ``cleanAux`` set, so that the
colour filter trusts the guides' detail instead of treating their noise as signal.  :func:`denoise` does so
when ``PREFILTER`` is set or when asked.  It is not set: measured side by side (``python -m bench blend``, the
same renders denoised both ways), prefiltering lowers the final image's relMSE on the seed scenes but raises
its FLIP, the measure the blend's floor and the project's targets are in; through the blend the two differ
little, and clean guides do not move the floor.
"""

from __future__ import annotations

import os
import threading

import numpy as np

FLOOR = 0.048  # the denoiser's own error, in the units of the per-pixel estimate (display sRGB): see above
PREFILTER = False  # whether final frames' guides are prefiltered for cleanAux: measured, off (module docstring)


class DenoiseUnavailable(RuntimeError):
    """Denoising was asked for but Open Image Denoise (`pyoidn`) cannot be imported here."""


def available() -> bool:
    """Return whether Open Image Denoise can be used in this process."""
    try:
        import pyoidn  # noqa: F401
    except Exception:
        return False
    return True


def _pyoidn():
    try:
        import pyoidn
    except Exception as exc:  # pragma: no cover - depends on the installation
        raise DenoiseUnavailable(f"denoise: Open Image Denoise is not installed (pip install pyoidn): {exc}") from None
    return pyoidn


def _guides(albedo, normal):
    # the guides as Open Image Denoise takes them: contiguous float32, albedo in [0, 1], normal in [-1, 1]
    # (a normal is used only with an albedo)
    alb = None if albedo is None else np.ascontiguousarray(
        np.clip(np.nan_to_num(albedo, nan=0.0), 0.0, 1.0), np.float32)
    nrm = None if (normal is None or alb is None) else np.ascontiguousarray(
        np.clip(np.nan_to_num(normal, nan=0.0), -1.0, 1.0), np.float32)
    return alb, nrm


_device_lock = threading.Lock()
_device: tuple[int, object] | None = None  # (pid, committed pyoidn.Device) for the prefilter passes


def _prefilter_device(pyoidn):
    # one device a process, made again in a forked child (a device's threads do not survive a fork)
    global _device
    if _device is None or _device[0] != os.getpid():
        dev = pyoidn.Device()
        dev.commit()
        err = dev.get_error()
        if err:
            raise RuntimeError(f"denoise: Open Image Denoise device: {err}")
        _device = (os.getpid(), dev)
    return _device[1]


def _filter_aux(pyoidn, name: str, image: np.ndarray) -> np.ndarray:
    # one RT filter whose only input is the auxiliary image `name` ("albedo" or "normal"): it denoises that image
    out = np.empty_like(image)
    with _device_lock:
        dev = _prefilter_device(pyoidn)
        flt = pyoidn.Filter(dev, pyoidn.OIDN_FILTER_TYPE_RT)
        try:
            flt.set_image(name, image, pyoidn.OIDN_FORMAT_FLOAT3)
            flt.set_image(pyoidn.OIDN_IMAGE_OUTPUT, out, pyoidn.OIDN_FORMAT_FLOAT3)
            flt.set_quality(pyoidn.OIDN_QUALITY_HIGH)
            flt.commit()
            flt.execute()
            err = dev.get_error()
        finally:
            flt.release()
    if err:
        raise RuntimeError(f"denoise: Open Image Denoise could not prefilter the {name} image: {err}")
    return out


def prefilter(albedo: np.ndarray, normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Return the (albedo, normal) guides denoised for ``cleanAux`` (each (h, w, 3) float32; normal None if not given).

    Each is denoised by an RT filter of its own, as Open Image Denoise documents for final frames; the albedo
    comes back in [0, 1] and the normal in [-1, 1] (not renormalised: the denoiser takes it as it is).
    """
    pyoidn = _pyoidn()
    alb, nrm = _guides(albedo, normal)
    alb = np.clip(_filter_aux(pyoidn, "albedo", alb), 0.0, 1.0)
    if nrm is not None:
        nrm = np.clip(_filter_aux(pyoidn, "normal", nrm), -1.0, 1.0)
    return alb, nrm


def denoise(rgb: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None,
            prefiltered: bool | None = None) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of linear radiance `rgb` (h, w, 3).

    Parameters
    ----------
    rgb : (h, w, 3) float linear HDR radiance (negative or non-finite values are treated as 0)
    albedo : (h, w, 3) float in [0, 1], or None
    normal : (h, w, 3) float unit-or-zero world-space normals, or None (used only with an albedo)
    prefiltered : whether to denoise the guides first and the colour with ``cleanAux`` (:func:`prefilter`);
        None takes ``PREFILTER``
    """
    pyoidn = _pyoidn()
    color = np.ascontiguousarray(np.nan_to_num(np.maximum(rgb, 0.0), nan=0.0, posinf=0.0), np.float32)
    if prefiltered is None:
        prefiltered = PREFILTER
    if prefiltered and albedo is not None:
        alb, nrm = prefilter(albedo, normal)
        return pyoidn.denoise(color, alb, nrm, hdr=True, clean_aux=True, quality="high")
    alb, nrm = _guides(albedo, normal)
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


def denoise_film(film, prefiltered: bool | None = None) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of a whole renderer.film.Film: guided by its albedo and N when
    it has them (prefiltered as :func:`denoise` says), and blended with the raw image by its per-pixel error
    estimate when it has one (module docstring)."""
    aovs = film.aovs or {}
    if "albedo" in aovs and "N" in aovs:
        out = denoise(film.rgb, aovs["albedo"], aovs["N"], prefiltered=prefiltered)
    else:
        out = denoise(film.rgb)
    if film.error is not None:
        out = blend(film.rgb, out, film.error)
    return out
