"""The image outputs of a finished film, one definition for `tessera render` and the service.

What each output holds:

* the beauty image: the denoised image of a denoised render, else the render as traced;
* the raw image (a denoised render only): the render as traced, in a file named by :func:`raw_path`
  (``out.png`` -> ``out.raw.png``, the service's ``image.exr`` -> ``image.raw.exr``);
* EXR channels: R, G, B of the beauty image, then ``samples``, ``error`` (progressive sampling), the
  AOVs the film carries, and on a denoised render the raw image as ``raw.R/G/B`` (:func:`exr_channels`);
* heatmaps of the camera rays per pixel: "palette" (log scale blue to yellow, capped pixels red) or "gray"
  (the classic supersampling image, rays * gain clamped to 255, gain 255 / max rays by default), and the exact
  counts as an EXR (:func:`heatmap_exr`).

The service encodes these arrays itself (a band of rows at a time, service/results.py); the CLI writes them with
:func:`write_outputs`.  Neither imports the other: this module is the renderer's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .film import Film, heatmap_gray, heatmap_palette

RAW_MARK = ".raw"  # between a denoised output's name and its extension: where the raw render goes


def raw_path(path: str | Path) -> str:
    """Return where the raw render of the denoised output `path` goes: ``<name>.raw<ext>`` beside it."""
    p = Path(path)
    return str(p.with_suffix(RAW_MARK + p.suffix))


def raw_source(path: str | Path) -> str | None:
    """Return the output whose raw render `path` is (the inverse of :func:`raw_path`), or None if it is none's."""
    p = Path(path)
    stem = Path(p.stem)
    if stem.suffix != RAW_MARK or not stem.stem:
        return None
    return str(p.with_name(stem.stem + p.suffix))


def denoise(film: Film) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of a whole film (renderer.denoise.denoise_film: guided by its
    albedo and N when it has them, blended with the raw image by its error estimate when it has one)."""
    from .denoise import denoise_film

    return denoise_film(film)


def beauty(film: Film, denoised: np.ndarray | None = None) -> np.ndarray:
    """Return the (h, w, 3) linear image an output shows: `denoised` when given, else the film's own."""
    return film.rgb if denoised is None else denoised


def exr_channels(film: Film, denoised: np.ndarray | None = None, aovs: bool = True) -> dict[str, np.ndarray]:
    """Return the EXR channels besides R, G, B by name, in order: samples, error, and with `aovs` the film's AOVs and
    (given `denoised`) the raw render as raw.R/G/B."""
    channels = film.exr_channels()
    if not aovs:
        from .wavefront import AOV_CHANNELS

        names = {c for chans in AOV_CHANNELS.values() for c in chans}
        return {k: v for k, v in channels.items() if k not in names}
    if denoised is not None:
        channels.update({"raw.R": film.rgb[..., 0], "raw.G": film.rgb[..., 1], "raw.B": film.rgb[..., 2]})
    return channels


def heatmap_image(film: Film, max_samples: int, style: str = "palette", gain: float | None = None,
                  rows: slice = slice(None)) -> np.ndarray:
    """Return the heatmap of the film's `rows` as uint8: "palette" (h, w, 3) scaled to `max_samples`, or "gray"
    (h, w), rays * `gain` (default 255 / max_samples) clamped to 255."""
    if style == "palette":
        return heatmap_palette(film.samples[rows], film.capped[rows], max_samples)
    if style == "gray":
        return heatmap_gray(film.samples[rows], gain if gain is not None else 255.0 / max(max_samples, 1))
    raise ValueError(f"unknown heatmap style {style!r} (palette or gray)")


def heatmap_exr(film: Film) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Return (RGB, channels) of the exact heatmap EXR: the rays per pixel as float in R, G, B and 'samples'."""
    s = film.samples.astype(np.float32)
    return np.repeat(s[..., None], 3, axis=2), {"samples": s}


def write_outputs(film: Film, max_samples: int, out: str | None, heatmap: str | None, exr: str | None,
                  palette: str | None = None, heatmap_gain: float | None = None,
                  heatmap_style: str = "palette", denoised: np.ndarray | None = None) -> list[str]:
    """Write the requested files (format by extension) and return their paths.

    `heatmap` is written in `heatmap_style` (:func:`heatmap_image`), or exact as a .exr; `palette` is a palette
    heatmap besides.  With a `denoised` image, `out` and `exr` get it, an 8-bit `out` has the raw render beside it
    at :func:`raw_path`, and EXRs carry it as raw.R/G/B.
    """
    from . import imageio

    written = []
    channels = exr_channels(film, denoised)
    image = beauty(film, denoised)
    if out:
        if Path(out).suffix.lower() == ".exr":
            imageio.write_exr(out, image, channels=channels)
        else:
            imageio.write_png(out, image)
            if denoised is not None:
                imageio.write_png(raw_path(out), film.rgb)
                written.append(raw_path(out))
        written.append(out)
    if exr:
        imageio.write_exr(exr, image, channels=channels)
        written.append(exr)
    if heatmap:
        ext = Path(heatmap).suffix.lower()
        if ext == ".exr":
            rgb, extra = heatmap_exr(film)
            imageio.write_exr(heatmap, rgb, channels=extra)
        else:
            gray = heatmap_image(film, max_samples, heatmap_style, heatmap_gain)
            if gray.ndim == 2 and ext == ".ppm":  # P6 like the other demo images, not a P5 graymap
                gray = np.repeat(gray[..., None], 3, axis=2)
            imageio.write_gray8(heatmap, gray)
        written.append(heatmap)
    if palette:
        imageio.write_gray8(palette, heatmap_image(film, max_samples, "palette"))
        written.append(palette)
    return written
