"""Denoising finished images with Intel Open Image Denoise (the `pyoidn` package), guided by albedo and normals.

The denoiser sees the whole assembled image at once (never tiles: its filter needs the
neighbourhood across tile borders).  Colour is linear HDR radiance; the guides are the
first-hit albedo and shading normal (the ``albedo`` and ``N`` AOVs, see
:func:`renderer.integrator.radiance`), averaged over each pixel's samples.  The raw
image is never modified: callers keep it beside the denoised one.

Open Image Denoise has an error floor of its own (it blurs texture and edges a little even in a
converged image), so denoising an image whose noise is already below that floor makes it worse.
:func:`denoise_film` therefore blends per pixel: ``raw + w (denoised - raw)`` with ``w = e^2 / (e^2 + f^2)``,
``e`` the pixel's estimated display error and ``f`` the denoiser's floor there.  A converged pixel (e = 0)
stays raw; a noisy one takes the denoiser's.  The estimate (:func:`film_error`) is the film's own where it
has one: progressive films, and uniform films of 2 spp or more rendered with AOVs (a denoised render is),
both the half-buffer estimate (renderer/progressive.py), and adaptive films rendered with AOVs, whose estimate is
the quadrant scheme's diagonal half-buffer (renderer.progressive.quadrant_errors: each leaf group's mean against that
of its diagonal pair), in the same units; every one steadied over each pixel's neighbours
(:func:`steadied`: at a few samples one pixel's estimate is itself noisy).  A uniform film of one sample a pixel has no
within-pixel variance; there it is the one-sample estimate progressive sampling's first pass makes, from
the pixel's spread about its neighbours (renderer.progressive.image_one_sample_errors).  The floor
(:func:`denoiser_floor`) is FLOOR where the albedo and normal guides and the denoised image are all flat, and higher
where they change within a pixel's neighbours (``EDGE`` times the guides' local contrast, :func:`guide_floor`, and
``IMAGE`` times the denoised image's, steadied over the neighbours): the denoiser's own error is the blur of what
is sharp, which is where the guides have edges and where the image has detail the guides do not show (a shadow's
edge, a reflection, what a glass shows), so a noisy pixel there keeps more of its raw value than one on a flat
surface.  The denoised image is the measure of that detail because it holds little of the noise that would hide
it in the raw image.  A single floor for all flat guides had to be high (0.056) to spare the detail the guides do
not show, and kept most of the noise on surfaces whose image is smooth, such as frosted glass and glossy lobes;
with the image term the flat floor can be low.  FLOOR, EDGE and IMAGE are measured (``python -m bench blend``, its
section of bench/RESULTS.md, which blends every film at the previous floor beside the current one): values at which
no seed scene's uniform (1-16 spp), progressive or adaptive render came out of the blend with a FLIP more than 1%
above its raw image's.  Smaller floors and image terms denoise more and come nearer that bound (most of all on
classic at 1-4 spp and progressive, whose fine checker the denoiser blurs); steadying the estimate raised the
translucency scene's gain at 2-4 spp.  How much a blend can gain is bounded by the denoiser's image: on the
translucency scene at 1-4 spp, taking the denoiser's pixels only on the frosted sphere and pane at the best single
weight comes no lower than 0.87-0.92x the raw FLIP (bench/HISTORY.md, "The image term in the denoiser's floor").

Prefiltering (:func:`prefilter`): Open Image Denoise's recommendation for final frames is to denoise the
albedo and normal images first, each by an RT filter of its own (the albedo as that filter's albedo input
and its output, the normal likewise), and then to denoise the colour with ``cleanAux`` set, so that the
colour filter trusts the guides' detail instead of treating their noise as signal.  :func:`denoise` does so
when ``PREFILTER`` is set or when asked.  It is not set: through the blend, prefiltered guides give a
slightly lower FLIP on most seed-scene images (``python -m bench blend``, the same renders denoised both
ways), but the two extra filters cost several times the colour filter itself on every final frame
(bench/HISTORY.md, "Prefiltering the guides"), a price out of proportion to that gain on renders that take
about as long as the denoiser.

Quality (``QUALITY``): Open Image Denoise's "fast" filter takes about half the time of "high" on a 640x480 frame,
and through the blend no seed-scene image came out worse than 1.005x raw with it either, but it gave up most of
the blend's gain on dist1 and object (bench/HISTORY.md, "The translucency example denoised"): "high" it is.
"""

from __future__ import annotations

import os
import threading

import numpy as np

FLOOR = 0.007  # the denoiser's own error where guides and image are flat, in the per-pixel estimate's units (display sRGB): above
EDGE = 1.0  # how much the guides' local contrast raises the floor (guide_floor): measured, see above
IMAGE = 1.0  # how much the denoised image's own local contrast raises the floor (denoiser_floor): measured, see above
PREFILTER = False  # whether final frames' guides are prefiltered for cleanAux: measured, off (module docstring)
QUALITY = "high"  # Open Image Denoise's filter quality for the colour: "high", "balanced" or "fast" (module docstring)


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
        return pyoidn.denoise(color, alb, nrm, hdr=True, clean_aux=True, quality=QUALITY)
    alb, nrm = _guides(albedo, normal)
    return pyoidn.denoise(color, alb, nrm, hdr=True, quality=QUALITY)


def guide_floor(albedo: np.ndarray, normal: np.ndarray, floor: float = FLOOR, edge: float = EDGE) -> np.ndarray:
    """Return (h, w) float64: the guides' part of the denoiser's floor, ``sqrt(floor^2 + edge^2 (g_a^2 + g_n^2 / 4))``.

    g_a is the largest difference, worst channel, between the pixel's displayed (sRGB) albedo feature and its eight
    neighbours', g_n the largest length of the difference of their normal features (albedo (h, w, 3) in [0, 1],
    normal (h, w, 3)).  Where the guides are flat the floor is `floor`; across an albedo or a geometric edge, where
    the denoiser blurs what is sharp, it is higher (module docstring).
    """
    from .progressive import display_srgb

    ga = local_contrast(display_srgb(np.nan_to_num(np.asarray(albedo, np.float64), nan=0.0)))
    gn = local_contrast(np.nan_to_num(np.asarray(normal, np.float64), nan=0.0), norm=True)
    return np.sqrt(floor * floor + edge * edge * (ga * ga + 0.25 * gn * gn))


def local_contrast(a: np.ndarray, norm: bool = False) -> np.ndarray:
    """Return (h, w) float64: the largest difference between each pixel of `a` (h, w, c) and its eight neighbours
    (clamped at the border), worst channel, or with `norm` the largest length of the difference vector."""
    a = np.asarray(a, np.float64)
    if not norm:  # per channel the largest difference is to the neighbourhood's max or min: separable 3x3 filters
        hi, lo = _extreme3(a, np.maximum), _extreme3(a, np.minimum)
        return np.maximum(hi - a, a - lo).max(axis=2)
    out = np.zeros(a.shape[:2])
    for nb in _neighbourhood(a):
        d = nb - a
        out = np.maximum(out, np.einsum("ijk,ijk->ij", d, d))
    return np.sqrt(out)


def _extreme3(a: np.ndarray, op) -> np.ndarray:
    # the 3x3 neighbourhood's maximum (op np.maximum) or minimum (np.minimum) of `a` (h, w, ...), clamped at the
    # border: one pass along x, one along y
    p = np.pad(a, ((0, 0), (1, 1)) + ((0, 0),) * (a.ndim - 2), mode="edge")
    row = op(op(p[:, :-2], p[:, 1:-1]), p[:, 2:])
    p = np.pad(row, ((1, 1), (0, 0)) + ((0, 0),) * (a.ndim - 2), mode="edge")
    return op(op(p[:-2], p[1:-1]), p[2:])


def denoiser_floor(albedo: np.ndarray | None, normal: np.ndarray | None, denoised: np.ndarray, floor: float = FLOOR,
                   edge: float = EDGE, image: float = IMAGE) -> np.ndarray:
    """Return (h, w) float64: the denoiser's floor at each pixel, ``sqrt(g^2 + image^2 c^2)``.

    g is :func:`guide_floor` of the albedo and normal guides (`floor` where there are none), c the local contrast
    (:func:`local_contrast`, worst channel) of the displayed (sRGB) `denoised` image (h, w, 3) linear: the denoiser
    blurs what is sharp in the image as well as in the guides (a shadow's edge, a reflection), and its own output
    shows that detail with little of the noise that would hide it in the raw image.  Where both are flat, the floor
    is `floor` (module docstring).
    """
    from .progressive import display_srgb

    g2 = np.square(guide_floor(albedo, normal, floor, edge)) if albedo is not None and normal is not None else \
        floor * floor
    c2 = np.square(local_contrast(display_srgb(np.nan_to_num(np.asarray(denoised, np.float64), nan=0.0))))
    acc = np.zeros(c2.shape)
    for nb in _neighbourhood(c2):  # its mean over the 3x3 neighbourhood: the floor rises a pixel either side of an
        acc += nb                  # edge the denoiser may have moved, and one pixel's contrast is noisy
    return np.sqrt(g2 + image * image * acc / 9.0)


def _neighbourhood(a: np.ndarray):
    # the nine views of `a` (h, w, ...) shifted by -1, 0, 1 pixels in y and in x, clamped at the border: each
    # pixel's 3x3 neighbourhood, in rows
    h, w = a.shape[:2]
    p = np.pad(a, ((1, 1), (1, 1)) + ((0, 0),) * (a.ndim - 2), mode="edge")
    return (p[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3))


def blend_weight(error: np.ndarray, floor=FLOOR) -> np.ndarray:
    """Return (h, w) float64 in [0, 1): how much of the denoised pixel to take, from its estimated error (h, w) and
    the denoiser's floor (a number, or (h, w) per pixel: :func:`denoiser_floor`)."""
    e2 = np.square(np.nan_to_num(np.asarray(error, np.float64), nan=0.0, posinf=1.0))
    return e2 / (e2 + np.square(np.asarray(floor, np.float64)))


def blend(raw: np.ndarray, denoised: np.ndarray, error: np.ndarray, floor=FLOOR) -> np.ndarray:
    """Return (h, w, 3) float32: `raw` moved towards `denoised` (both (h, w, 3) linear) by :func:`blend_weight`."""
    raw = np.asarray(raw, np.float64)
    w = blend_weight(error, floor)[..., None]
    return (raw + w * (np.asarray(denoised, np.float64) - raw)).astype(np.float32)


def steadied(error: np.ndarray) -> np.ndarray:
    """Return (h, w) float64: the root of the mean of the squared estimates `error` (h, w) over each pixel's 3x3
    neighbourhood (clamped at the border), and 0 where the pixel's own estimate is 0.

    A half-buffer estimate is one difference of two means, so at a few samples it is itself noisy: a noisy pixel
    whose estimate came out low by chance would keep its raw noise beside denoised neighbours.  The neighbourhood's
    mean is a steadier measure of the noise there; a pixel whose samples all agreed (estimate 0) stays raw.
    """
    e = np.nan_to_num(np.asarray(error, np.float64), nan=0.0, posinf=1.0)
    acc = np.zeros(e.shape)
    for shifted in _neighbourhood(e * e):
        acc += shifted
    return np.where(e > 0.0, np.sqrt(acc / 9.0), 0.0)


def film_error(film) -> np.ndarray | None:
    """Return (h, w) the film's per-pixel error estimate for the blend: its own (progressive; uniform at 2 spp or
    more, and adaptive, with AOVs) :func:`steadied`, else, for a film of one sample a pixel with an albedo feature,
    the one-sample estimate from each pixel's neighbours (renderer.progressive.image_one_sample_errors, already a
    neighbourhood's measure); None for the rest (films rendered without AOVs, which have no guides either)."""
    if film.error is not None:
        return steadied(film.error)
    aovs = film.aovs or {}
    if "albedo" in aovs and film.samples.size and (film.samples == 1).all():
        from .progressive import image_one_sample_errors

        return image_one_sample_errors(film.rgb, aovs["albedo"])
    return None


def denoise_film(film, prefiltered: bool | None = None) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of a whole renderer.film.Film: guided by its albedo and N when
    it has them (prefiltered as :func:`denoise` says), and blended with the raw image by its per-pixel error
    estimate (:func:`film_error`) against the denoiser's floor (:func:`denoiser_floor`, of its guides when it has
    them and of the denoised image) when it has one (module docstring)."""
    aovs = film.aovs or {}
    guided = "albedo" in aovs and "N" in aovs
    if guided:
        out = denoise(film.rgb, aovs["albedo"], aovs["N"], prefiltered=prefiltered)
    else:
        out = denoise(film.rgb)
    error = film_error(film)
    if error is not None:
        floor = denoiser_floor(aovs["albedo"], aovs["N"], out) if guided else denoiser_floor(None, None, out)
        out = blend(film.rgb, out, error, floor)
    return out
