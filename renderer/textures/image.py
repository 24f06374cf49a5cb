"""Image textures: a MIP pyramid built once, batch lookups over all hits at once.

Conventions
-----------
* **uv (0, 0) is the image's bottom-left corner, u to the right, v up**; (1, 1) is
  the top-right.  (``read_image`` returns row 0 = top; the pyramid stores rows
  flipped so row j covers v in [j/h, (j+1)/h).)
* Texel (i, j) has its centre at ``((i + 0.5)/w, (j + 0.5)/h)``; a lookup there
  returns that texel exactly for nearest, bilinear and trilinear-at-footprint-0.
* ``uv' = uv * scale + offset`` is applied before wrapping; an isotropic footprint
  is multiplied by ``max(|scale|)``, the axes of an anisotropic one by ``scale`` per component.
* Wrap modes: ``repeat`` (period 1), ``clamp`` (edge texels extend), ``mirror``
  (period 2, reflected every other tile; continuous at the edges).
* Filters: ``nearest`` (the texel containing uv'), ``bilinear`` (4 texels),
  ``trilinear`` (MIP level ``log2(footprint * max(w, h) / sqrt(3))`` clamped to
  [0, levels-1], linear blend of bilinear lookups on the two nearest levels, so the
  lookup blurs as much as a box of the footprint's width: see
  ``TRILINEAR_TEXELS_PER_WIDTH``; a footprint of 0, negative, NaN or below sqrt(3)
  texels gives level 0, inf the coarsest level).  ``nearest`` and ``bilinear``
  always read level 0.
* Anisotropic footprints (``ctx.duv``: two axes in uv, see ``renderer/surface.py``), trilinear
  only: ``n = round(major / minor)`` (at most ``MAX_PROBES`` = 8) trilinear probes spread evenly
  along the major axis are averaged, each at the level of ``max(minor, major / n)`` (the share of
  the footprint it covers); a footprint within one level-0 texel takes one probe
  (:func:`aniso_setup`).  An isotropic footprint gives the plain trilinear lookup.
* The pyramid: level k+1 is the 2x2 box average of level k in linear space.  Odd
  sizes halve to ``max(1, size // 2)`` with an exact area-weighted box (each
  output texel averages the input area it covers), so every level has exactly
  the mean of the image; the last level is 1x1.
* ``color``: RGB (grey images are replicated, an alpha channel is ignored).
  ``value``: Rec.709 luminance of the RGB (grey images: the grey value).
* ``height_derivatives``: central differences of the luminance one texel either
  side (``(L(u'+du) - L(u'-du)) / (2 du)``, du = one texel of the MIP level the
  footprint selects, never less than one level-0 texel), times ``scale`` so the
  units are height per unit of the *input* u and v.
* Non-finite texels in float images are replaced by 0 on load.

Pyramids are built lazily and only for what is used: an image used only as a bump
map never builds the RGB pyramid.  Within one scene compile each distinct file is
decoded once (:class:`ImageDecodes`) and textures naming it share one
:class:`ImagePixels` (pixels and pyramids); the distinct images' texels are bounded by
``LIMITS["max_scene_texels"]`` (renderer/scene.py), checked from each file's header
before its pixels are read.
"""

from __future__ import annotations

import hashlib
import math
import os
from typing import Callable, NamedTuple

import numpy as np

from renderer.assets import AssetError, AssetResolver
from renderer.imageio import ImageError, image_size, read_image

from ..jit import njit
from .base import LUMA, TextureContext

FILTERS = {"nearest": 0, "bilinear": 1, "trilinear": 2}
WRAPS = {"repeat": 0, "clamp": 1, "mirror": 2}


# --------------------------------------------------------------------------- pyramid building


def _box_halve_axis(a: np.ndarray, axis: int) -> np.ndarray:
    """Area-average `a` along `axis` down to max(1, n // 2) samples (exact for odd n)."""
    n = a.shape[axis]
    m = max(1, n // 2)
    if n == 2 * m:  # the common case: plain 2-to-1 average
        a0 = np.take(a, np.arange(0, n, 2), axis=axis)
        a1 = np.take(a, np.arange(1, n, 2), axis=axis)
        return (0.5 * (a0.astype(np.float64) + a1)).astype(np.float32)
    a64 = np.moveaxis(a.astype(np.float64), axis, 0)
    c = np.concatenate([np.zeros((1,) + a64.shape[1:]), np.cumsum(a64, axis=0)], axis=0)  # (n+1, ...)
    r = n / m
    edges = np.arange(m + 1) * r  # input coordinate of each output texel's edges

    def integral(x):
        i = np.minimum(np.floor(x).astype(np.int64), n - 1)
        frac = (x - i)[(...,) + (None,) * (a64.ndim - 1)]
        return c[i] + frac * a64[i]

    s = integral(edges)
    out = (s[1:] - s[:-1]) / r
    return np.moveaxis(out, 0, axis).astype(np.float32)


# rows (or columns) of a level halved at a time: the float64 temporaries stay a few MB whatever the image
_BAND = 256  # (even: the rows of a band pair up among themselves)


def _halve_into(src: np.ndarray, dst: np.ndarray) -> None:
    """Write the next MIP level of `src` (h, w, c) float32 into `dst`: the width halved (if > 1), then the height,
    as `_box_halve_axis` halves a whole level, a band of rows (or, for an odd height, of columns) at a time."""
    h, w = src.shape[:2]
    if h == 1 or h % 2 == 0:  # rows pair up within each band (even h), or there is one row
        for r in range(0, h, _BAND):
            band = src[r:r + _BAND]
            if w > 1:
                band = _box_halve_axis(band, 1)
            if h > 1:
                band = _box_halve_axis(band, 0)
                r //= 2
            dst[r:r + band.shape[0]] = band
        return
    # an odd height averages across bands: the width first, into a buffer, then the height a band of columns at once
    tmp = src
    if w > 1:
        tmp = np.empty((h, dst.shape[1], src.shape[2]), np.float32)
        for r in range(0, h, _BAND):
            tmp[r:r + _BAND] = _box_halve_axis(src[r:r + _BAND], 1)
    for c in range(0, dst.shape[1], _BAND):
        dst[:, c:c + _BAND] = _box_halve_axis(tmp[:, c:c + _BAND], 0)


def _pyramid_arrays(h: int, w: int, channels: int, fill: Callable[[np.ndarray], None]) -> dict[str, np.ndarray]:
    """Return the arrays of a pyramid (see MipPyramid.arrays_of) whose level 0, (h, w, channels), `fill` writes.

    Every level is written in place into the one flat array the kernels read: level 0 by `fill` (so the caller
    can drop its image as soon as it is copied), each next level from the one before, a band at a time."""
    sizes = [(h, w)]
    while h > 1 or w > 1:
        w = w // 2 if w > 1 else w
        h = h // 2 if h > 1 else h
        sizes.append((h, w))
    widths = np.array([s[1] for s in sizes], dtype=np.int64)
    heights = np.array([s[0] for s in sizes], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(widths * heights)[:-1]]).astype(np.int64)
    data = np.empty((int((widths * heights).sum()), channels), np.float32)
    levels = [data[o:o + hh * ww].reshape(hh, ww, channels) for o, (hh, ww) in zip(offsets.tolist(), sizes)]
    fill(levels[0])
    for src, dst in zip(levels, levels[1:]):
        _halve_into(src, dst)
    return {"data": data, "offsets": offsets, "widths": widths, "heights": heights}


def build_pyramid(img: np.ndarray) -> list[np.ndarray]:
    """Return the MIP levels of an (h, w, c) float image: level 0 is `img`, the last is 1x1 (views of one array)."""
    return MipPyramid(img).levels


class PackedPyramid(NamedTuple):
    """A MipPyramid's arrays as one kernel argument: data (texels, c) float32, offsets, widths, heights (levels,)
    int64."""

    data: np.ndarray
    offsets: np.ndarray
    widths: np.ndarray
    heights: np.ndarray


class MipPyramid:
    """MIP levels packed into one flat (texels, c) float32 array for the numba kernels.

    `key` is the renderer.compilecache key it was built or loaded under (None: built from an array)."""

    def __init__(self, img: np.ndarray | None, arrays: dict[str, np.ndarray] | None = None, key: str | None = None):
        if arrays is None:
            arrays = self.arrays_of(img)
        self.data, self.offsets = arrays["data"], arrays["offsets"]
        self.widths, self.heights = arrays["widths"], arrays["heights"]
        self.channels = self.data.shape[1]
        self.key = key

    @staticmethod
    def arrays_of(img: np.ndarray) -> dict[str, np.ndarray]:
        """Return the pyramid of an (h, w, c) image as arrays: data (texels, c) float32 every level, row-major,
        one after the other (the texels are held once: the levels are views of it); offsets, widths,
        heights (levels,) int64."""
        img = np.asarray(img, dtype=np.float32)
        if img.ndim == 2:
            img = img[..., None]

        def fill(level0: np.ndarray) -> None:
            level0[...] = img

        return _pyramid_arrays(img.shape[0], img.shape[1], img.shape[2], fill)

    @property
    def packed(self) -> "PackedPyramid":
        """The pyramid's arrays as the lookup kernels take them."""
        return PackedPyramid(self.data, self.offsets, self.widths, self.heights)

    @property
    def levels(self) -> list[np.ndarray]:
        # the (h_k, w_k, c) levels as views of self.data
        return [self.data[o:o + w * h].reshape(h, w, self.channels)
                for o, w, h in zip(self.offsets.tolist(), self.widths.tolist(), self.heights.tolist())]

    @property
    def nlevels(self) -> int:
        return len(self.widths)


# --------------------------------------------------------------------------- numba kernels


@njit(cache=True, inline="always")
def _reduce(u, wrap):
    # bring u into a small range (no int overflow later); NaN/inf -> 0
    if not math.isfinite(u):
        return 0.0
    if wrap == 0:
        return u - np.floor(u)
    if wrap == 2:
        return u - 2.0 * np.floor(0.5 * u)
    return min(max(u, -1.0), 2.0)


@njit(cache=True, inline="always")
def _wrap(i, n, wrap):
    # i comes from a reduced coordinate (see _reduce): repeat i in [-1, n], mirror i in [-1, 2n],
    # clamp i in [-n-1, 2n]; compares instead of integer modulo (which costs ~30 cycles each)
    if wrap == 1:
        return min(max(i, 0), n - 1)
    if wrap == 0:
        if i < 0:
            i += n
        elif i >= n:
            i -= n
        if i < 0 or i >= n:  # only reachable for n == 1 or rounding at the ends
            i = i % n
        return i
    m = i
    if m < 0:
        m += 2 * n
    elif m >= 2 * n:
        m -= 2 * n
    if m < 0 or m >= 2 * n:
        m = m % (2 * n)
    if m >= n:
        m = 2 * n - 1 - m
    return m


@njit(cache=True)
def _nearest_index(u, n, wrap):
    return _wrap(int(np.floor(u * n)), n, wrap)


@njit(cache=True)
def _linear_indices(u, n, wrap):
    x = u * n - 0.5
    fx0 = np.floor(x)
    i0 = int(fx0)
    return _wrap(i0, n, wrap), _wrap(i0 + 1, n, wrap), x - fx0


# The MIP level whose blur matches a box of the footprint's width.  A trilinear lookup at the level
# whose texels are t level-0 texels wide blurs with the variance t^2 / 4 per axis: t^2 / 12 from the
# pyramid's box averaging plus t^2 / 6 from the bilinear tent.  A footprint of full width w stands for
# a w-wide box, variance w^2 / 12.  A pixel averages its samples' lookups over their jittered
# positions, so what it sees is the convolution of the jitter with the lookup's blur, and the
# convolution's width is set by the variances.  Equal variances give t = w / sqrt(3): the level is
# log2(w / sqrt(3)) in texels.  log2(w) would blur 1.7x wider (three times the variance), and gave a
# visibly higher FLIP on the image-textured seed scenes at few samples (bench/HISTORY.md, section kernels,
# "trilinear MIP level").
TRILINEAR_TEXELS_PER_WIDTH = 1.0 / math.sqrt(3.0)


@njit(cache=True)
def _level_of(fp, maxdim, nlevels):
    # continuous MIP level whose trilinear blur matches a box of width fp (uv units); robust to 0,
    # negative, NaN, inf
    f = fp * maxdim * TRILINEAR_TEXELS_PER_WIDTH
    if not (f > 1.0):
        return 0.0
    if f == math.inf:
        return float(nlevels - 1)
    lv = math.log2(f)
    return min(lv, float(nlevels - 1))


class Placement(NamedTuple):
    """How a lookup reads a texture: filt, wrap its FILTERS and WRAPS codes, and (su, sv), (ou, ov) the scale
    and offset of its uv: the lookup at uv reads the pyramid at uv * (su, sv) + (ou, ov)."""

    filt: int
    wrap: int
    su: float
    sv: float
    ou: float
    ov: float


@njit(cache=True)
def lookup_kernel(pyr, uv, fp, place, fscale, out):
    """out[k, :] = filtered lookup at uv[k] * (su, sv) + (ou, ov) with footprint fp[k] * fscale.

    `pyr`: a MipPyramid's arrays (MipPyramid.packed), `place`: a Placement.
    """
    data, offs, ws, hs = pyr
    filt, wrap, su, sv, ou, ov = place
    nc = data.shape[1]
    nl = ws.shape[0]
    maxdim = max(ws[0], hs[0])
    for k in range(uv.shape[0]):
        u = _reduce(uv[k, 0] * su + ou, wrap)
        v = _reduce(uv[k, 1] * sv + ov, wrap)
        for c in range(nc):
            out[k, c] = 0.0
        l0 = 0
        t = 0.0
        nsteps = 1
        if filt == 2:
            lv = _level_of(fp[k] * fscale, maxdim, nl)
            l0 = int(np.floor(lv))
            t = lv - l0
            if l0 >= nl - 1:
                l0 = nl - 1
            elif t > 0.0:
                nsteps = 2
        for s in range(nsteps):
            lev = l0 + s
            wt = 1.0 if nsteps == 1 else (1.0 - t if s == 0 else t)
            w = ws[lev]
            h = hs[lev]
            off = offs[lev]
            if filt == 0:
                base = off + _nearest_index(v, h, wrap) * w + _nearest_index(u, w, wrap)
                for c in range(nc):
                    out[k, c] += wt * data[base, c]
            else:
                i0, i1, tx = _linear_indices(u, w, wrap)
                j0, j1, ty = _linear_indices(v, h, wrap)
                r0 = off + j0 * w
                r1 = off + j1 * w
                w00 = (1.0 - tx) * (1.0 - ty) * wt
                w10 = tx * (1.0 - ty) * wt
                w01 = (1.0 - tx) * ty * wt
                w11 = tx * ty * wt
                for c in range(nc):
                    out[k, c] += (w00 * data[r0 + i0, c] + w10 * data[r0 + i1, c]
                                  + w01 * data[r1 + i0, c] + w11 * data[r1 + i1, c])


MAX_PROBES = 8  # most probes an anisotropic lookup takes along its footprint's major axis


@njit(cache=True)
def aniso_setup(a1u, a1v, a2u, a2v, maxdim):
    """Return (width, probes, du, dv) of an anisotropic trilinear lookup of footprint axes a1, a2 (uv units).

    The footprint is the parallelogram spanned by the full-width axes a1 = (a1u, a1v), a2 = (a2u, a2v);
    its covariance ``S = a1 a1^T + a2 a2^T`` has principal widths ``major >= minor`` (a box of width W
    has the variance W^2 / 12 that a width-W axis contributes).  ``n = round(major / minor)`` probes,
    at most MAX_PROBES, one if the whole footprint is within a texel of level 0 (``maxdim`` texels per
    unit), are spread evenly over the major axis (du, dv), whose full length is `major`; each is a
    trilinear lookup at the level of ``width = max(minor, major / n)``, the share of the footprint
    it covers (for :func:`_level_of`).  NaN axes give width 0 (level 0), infinite ones an infinite
    width (the coarsest level), one probe each.
    """
    suu = a1u * a1u + a2u * a2u
    svv = a1v * a1v + a2v * a2v
    tr = suu + svv
    if tr != tr or not (tr > 0.0):  # NaN or zero: the finest level, one probe
        return 0.0, 1, 0.0, 0.0
    if tr == math.inf:
        return math.inf, 1, 0.0, 0.0
    suv = a1u * a1v + a2u * a2v
    half = 0.5 * tr
    dif = 0.5 * (suu - svv)
    disc = math.sqrt(dif * dif + suv * suv)
    lmax = half + disc
    major = math.sqrt(lmax)
    minor = min(abs(a1u * a2v - a1v * a2u) / major, major)  # det S = area^2 = major^2 minor^2: no cancellation
    if major * maxdim <= 1.0:  # magnified: bilinear on level 0 reconstructs the whole footprint
        return minor, 1, 0.0, 0.0
    n = MAX_PROBES
    if minor * MAX_PROBES > major:
        n = min(max(int(major / minor + 0.5), 1), MAX_PROBES)
    width = max(minor, major / n)
    if n == 1:
        return width, 1, 0.0, 0.0
    if suu >= svv:
        ex, ey = lmax - svv, suv
    else:
        ex, ey = suv, lmax - suu
    le = math.sqrt(ex * ex + ey * ey)
    if le > 0.0 and math.isfinite(le):
        s = major / le
        return width, n, ex * s, ey * s
    return width, n, major, 0.0


@njit(cache=True)
def lookup_aniso_kernel(pyr, uv, duv, place, out):
    """out[k, :] = anisotropic lookup at uv[k] * (su, sv) + (ou, ov) over footprint axes duv[k] (2, 2).

    duv[k, i] = (du, dv) of full-width footprint axis i in input uv units (scaled by (su, sv) here).
    Trilinear: :func:`aniso_setup`'s probes along the major axis, each a trilinear lookup at the level
    of the minor axis, averaged; nearest and bilinear read level 0 at uv, as :func:`lookup_kernel`
    (`pyr`, `place` as there).
    """
    data, offs, ws, hs = pyr
    filt, wrap, su, sv, ou, ov = place
    nc = data.shape[1]
    nl = ws.shape[0]
    maxdim = max(ws[0], hs[0])
    for k in range(uv.shape[0]):
        uc = uv[k, 0] * su + ou
        vc = uv[k, 1] * sv + ov
        for c in range(nc):
            out[k, c] = 0.0
        lvl = 0.0
        n = 1
        mu = mv = 0.0
        if filt == 2:
            fw, n, mu, mv = aniso_setup(duv[k, 0, 0] * su, duv[k, 0, 1] * sv, duv[k, 1, 0] * su, duv[k, 1, 1] * sv,
                                        maxdim)
            lvl = _level_of(fw, maxdim, nl)
        l0 = int(np.floor(lvl))
        t = lvl - l0
        nsteps = 1
        if l0 >= nl - 1:
            l0 = nl - 1
        elif t > 0.0:
            nsteps = 2
        inv_n = 1.0 / n
        for pr in range(n):
            o = (pr + 0.5) * inv_n - 0.5
            u = _reduce(uc + o * mu, wrap)
            v = _reduce(vc + o * mv, wrap)
            for s in range(nsteps):
                lev = l0 + s
                wt = (1.0 if nsteps == 1 else (1.0 - t if s == 0 else t)) * inv_n
                w = ws[lev]
                h = hs[lev]
                off = offs[lev]
                if filt == 0:
                    base = off + _nearest_index(v, h, wrap) * w + _nearest_index(u, w, wrap)
                    for c in range(nc):
                        out[k, c] += wt * data[base, c]
                else:
                    i0, i1, tx = _linear_indices(u, w, wrap)
                    j0, j1, ty = _linear_indices(v, h, wrap)
                    r0 = off + j0 * w
                    r1 = off + j1 * w
                    w00 = (1.0 - tx) * (1.0 - ty) * wt
                    w10 = tx * (1.0 - ty) * wt
                    w01 = (1.0 - tx) * ty * wt
                    w11 = tx * ty * wt
                    for c in range(nc):
                        out[k, c] += (w00 * data[r0 + i0, c] + w10 * data[r0 + i1, c]
                                      + w01 * data[r1 + i0, c] + w11 * data[r1 + i1, c])


@njit(cache=True)
def aniso_widths(duv, su, sv, maxdim, out):
    """out[k] = the MIP-selecting width (:func:`aniso_setup`) of footprint axes duv[k] (2, 2) scaled by (su, sv)."""
    for k in range(duv.shape[0]):
        out[k] = aniso_setup(duv[k, 0, 0] * su, duv[k, 0, 1] * sv, duv[k, 1, 0] * su, duv[k, 1, 1] * sv, maxdim)[0]


def _levels_np(fp: np.ndarray, maxdim: int, nlevels: int) -> np.ndarray:
    """numpy twin of _level_of."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        f = fp * maxdim * TRILINEAR_TEXELS_PER_WIDTH
        ok = f > 1.0
        lv = np.where(ok, np.log2(np.where(ok, f, 1.0)), 0.0)
    return np.minimum(np.where(np.isnan(lv), 0.0, lv), nlevels - 1)


# --------------------------------------------------------------------------- the texture


def _as_uv(uv) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(uv, dtype=np.float64))
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"uv must be (n, 2), got {a.shape}")
    return a


def _as_fp(fp, n: int) -> np.ndarray:
    if fp is None:
        return np.zeros(n)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(fp, dtype=np.float64), (n,)))


def _checked(img: np.ndarray, name: str) -> np.ndarray:
    # the decoded image as (h, w, c) float32 (no copy when it is one), its shape checked
    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1 or not 1 <= img.shape[2] <= 4:
        raise ImageError(f"{name}: expected an (h, w, 1..4) image, got shape {img.shape}")
    return img


def _zero_non_finite(img: np.ndarray) -> None:
    # non-finite texels replaced by 0 in place, a band of rows at a time (no mask of the whole image)
    for r in range(0, img.shape[0], _BAND):
        band = img[r:r + _BAND]
        bad = ~np.isfinite(band)
        if bad.any():
            band[bad] = 0.0


def _flipped(img: np.ndarray, name: str) -> np.ndarray:
    # an (h, w, c) float32 copy of a decoded image with row 0 = bottom (v = 0), non-finite texels 0
    base = np.array(_checked(img, name)[::-1], dtype=np.float32, order="C")
    _zero_non_finite(base)
    return base


def _rgb_into(src: np.ndarray, out: np.ndarray) -> None:
    # the (h, w, 3) RGB of an image (grey replicated, alpha dropped) written into `out`
    out[...] = src[..., :1] if src.shape[2] < 3 else src[..., :3]


def _lum_into(src: np.ndarray, out: np.ndarray) -> None:
    # the (h, w, 1) Rec.709 luminance of an image (a grey image's grey) written into `out`, a band of rows at a time
    if src.shape[2] < 3:
        out[...] = src[..., :1]
        return
    for r in range(0, src.shape[0], _BAND):
        out[r:r + _BAND, :, 0] = (src[r:r + _BAND, :, :3].astype(np.float64) @ LUMA).astype(np.float32)


_KINDS = {"rgb": (3, _rgb_into), "lum": (1, _lum_into)}


class ImagePixels:
    """One decoded image and its MIP pyramids, shared by every texture that names the same file.

    ``base`` : (h, w, c) float32, row 0 = bottom (v = 0), non-finite texels replaced by 0.
    The RGB and luminance pyramids are built on first use and then held here, so textures
    that differ only in filter, wrap, scale or offset hold the texels once.

    Made from a file (`decode` reads it, `content` is its sha256), the pyramids come from
    renderer.compilecache when another compile (or another process, with a cache folder) built
    them before, and then the file is never decoded.  Otherwise the file is decoded for the one
    pyramid asked for, copied into it (flipped) and dropped at once: while it is built the image
    and the pyramid are held, never a flipped copy or a whole level in float64 besides.
    """

    def __init__(self, img: np.ndarray | None, name: str = "image", *, size: tuple[int, int] | None = None,
                 decode: Callable[[], np.ndarray] | None = None, content: str | None = None):
        self.name = name
        self._decode = decode
        self._content = content
        self._base = None if img is None else _flipped(img, name)
        if self._base is not None:
            self.height, self.width = self._base.shape[:2]
        else:
            self.width, self.height = size
        self._rgb: MipPyramid | None = None
        self._lum: MipPyramid | None = None

    @property
    def base(self) -> np.ndarray:
        # the decoded pixels (read from the file on first use when made from one)
        if self._base is None:
            self._base = _flipped(self._decode(), self.name)
        return self._base

    def _arrays(self, kind: str) -> dict[str, np.ndarray]:
        # the pyramid's arrays, level 0 copied from the pixels held (row 0 = bottom) or from the file decoded now
        # (row 0 = top, flipped as it is copied); a decoded image is referenced from `source` only, so it is freed
        # as soon as level 0 holds it
        channels, into = _KINDS[kind]
        if self._base is not None:
            source = [self._base]
        else:
            img = _checked(self._decode(), self.name)
            if not img.flags.writeable:
                img = img.copy()
            _zero_non_finite(img)
            source = [img[::-1]]
            del img

        def fill(level0: np.ndarray) -> None:
            into(source.pop(), level0)

        return _pyramid_arrays(self.height, self.width, channels, fill)

    def _pyramid(self, kind: str) -> MipPyramid:
        if self._content is None:
            return MipPyramid(None, self._arrays(kind))
        from .. import compilecache

        k = compilecache.key("mip", kind, self._content)
        pyr = MipPyramid(None, compilecache.get(k, lambda: self._arrays(kind)), key=k)
        self._base = None  # the pixels are decoded again should the other pyramid be needed: rarely held twice
        return pyr

    @property
    def rgb_pyramid(self) -> MipPyramid:
        # the (h, w, 3) RGB pyramid (grey replicated, alpha dropped), built on first use
        if self._rgb is None:
            self._rgb = self._pyramid("rgb")
        return self._rgb

    @property
    def lum_pyramid(self) -> MipPyramid:
        # the (h, w, 1) luminance pyramid, built on first use
        if self._lum is None:
            self._lum = self._pyramid("lum")
        return self._lum


class ImageTextureData:
    """A compiled image texture (implements CompiledTexture).

    `img` is a linear (h, w, c) float image, or an :class:`ImagePixels` shared with other
    textures (then its pixels and pyramids are not copied).
    """

    uses_uv = True

    def __init__(self, img, filter: str = "trilinear", wrap: str = "repeat",
                 scale=(1.0, 1.0), offset=(0.0, 0.0), name: str = "image"):
        self.pixels = img if isinstance(img, ImagePixels) else ImagePixels(img, name)
        self.name = name
        self.height, self.width = self.pixels.height, self.pixels.width
        self.filter = filter
        self.wrap = wrap
        self._filt = FILTERS[filter]
        self._wrap = WRAPS[wrap]
        self.scale = (float(scale[0]), float(scale[1]))
        self.offset = (float(offset[0]), float(offset[1]))
        self._fscale = max(abs(self.scale[0]), abs(self.scale[1]))

    # pyramids, built on first use and shared through self.pixels
    @property
    def rgb_pyramid(self) -> MipPyramid:
        return self.pixels.rgb_pyramid

    @property
    def _placement(self) -> Placement:  # the lookup kernels' reading of the texture
        return Placement(self._filt, self._wrap, *self.scale, *self.offset)

    @property
    def _rgb(self) -> MipPyramid | None:  # the RGB pyramid if built yet, else None
        return self.pixels._rgb

    @property
    def _lum(self) -> MipPyramid | None:  # the luminance pyramid if built yet, else None
        return self.pixels._lum

    @property
    def lum_pyramid(self) -> MipPyramid:
        return self.pixels.lum_pyramid

    def _run(self, pyr: MipPyramid, uv, fp) -> np.ndarray:
        uv = _as_uv(uv)
        out = np.empty((uv.shape[0], pyr.channels))
        lookup_kernel(pyr.packed, uv, _as_fp(fp, uv.shape[0]), self._placement, self._fscale, out)
        return out

    # raw uv lookups (used by tests and benchmarks)
    def lookup(self, uv, footprint=None) -> np.ndarray:
        """(n, 3) linear RGB at uv (n, 2)."""
        return self._run(self.rgb_pyramid, uv, footprint)

    def lookup_value(self, uv, footprint=None) -> np.ndarray:
        """(n,) luminance at uv (n, 2)."""
        return self._run(self.lum_pyramid, uv, footprint)[:, 0]

    def _run_aniso(self, pyr: MipPyramid, uv, duv) -> np.ndarray:
        uv = _as_uv(uv)
        d = np.ascontiguousarray(np.broadcast_to(np.asarray(duv, dtype=np.float64), (uv.shape[0], 2, 2)))
        out = np.empty((uv.shape[0], pyr.channels))
        lookup_aniso_kernel(pyr.packed, uv, d, self._placement, out)
        return out

    def lookup_aniso(self, uv, duv) -> np.ndarray:
        """(n, 3) linear RGB at uv (n, 2) filtered over the footprint axes duv (n, 2, 2) (input uv units)."""
        return self._run_aniso(self.rgb_pyramid, uv, duv)

    # CompiledTexture: the anisotropic footprint ctx.duv when the context has one, else ctx.footprint
    def color(self, ctx: TextureContext) -> np.ndarray:
        if ctx.duv is not None:
            return self._run_aniso(self.rgb_pyramid, ctx.uv, ctx.duv)
        return self.lookup(ctx.uv, ctx.footprint)

    def value(self, ctx: TextureContext) -> np.ndarray:
        if ctx.duv is not None:
            return self._run_aniso(self.lum_pyramid, ctx.uv, ctx.duv)[:, 0]
        return self.lookup_value(ctx.uv, ctx.footprint)

    def height_derivatives(self, ctx: TextureContext) -> tuple[np.ndarray, np.ndarray]:
        uv = _as_uv(ctx.uv)
        n = uv.shape[0]
        pyr = self.lum_pyramid
        su, sv = self.scale
        up = np.where(np.isfinite(uv[:, 0]), uv[:, 0] * su + self.offset[0], 0.0)
        vp = np.where(np.isfinite(uv[:, 1]), uv[:, 1] * sv + self.offset[1], 0.0)
        if ctx.duv is not None:  # the minor axis's width selects the level (as color does)
            fp = np.empty(n)
            aniso_widths(np.ascontiguousarray(np.broadcast_to(np.asarray(ctx.duv, np.float64), (n, 2, 2))),
                         su, sv, max(self.width, self.height), fp)
        else:
            fp = _as_fp(ctx.footprint, n) * self._fscale
        step = np.ones(n)
        if self._filt == 2:
            step = np.exp2(_levels_np(fp, max(self.width, self.height), pyr.nlevels))
        du = step / self.width
        dv = step / self.height
        pts = np.empty((4 * n, 2))
        pts[:n, 0], pts[n:2 * n, 0], pts[2 * n:, 0] = up + du, up - du, np.concatenate([up, up])
        pts[:2 * n, 1], pts[2 * n:3 * n, 1], pts[3 * n:, 1] = np.concatenate([vp, vp]), vp + dv, vp - dv
        val = np.empty((4 * n, 1))
        lookup_kernel(pyr.packed, pts, np.tile(fp, 4), Placement(self._filt, self._wrap, 1.0, 1.0, 0.0, 0.0), 1.0, val)
        val = val[:, 0]
        hu = (val[:n] - val[n:2 * n]) / (2.0 * du) * su
        hv = (val[2 * n:3 * n] - val[3 * n:]) / (2.0 * dv) * sv
        return hu, hv


def _suffix(model) -> str:
    data = getattr(model, "data", None)
    if data:
        mime = data[5:].split(",", 1)[0].split(";", 1)[0].lower()
        return {"image/png": ".png", "image/jpeg": ".jpg", "image/jpg": ".jpg", "image/x-exr": ".exr",
                "image/exr": ".exr", "image/tiff": ".tif", "image/x-portable-pixmap": ".ppm",
                "image/vnd.radiance": ".hdr", "image/bmp": ".bmp"}.get(mime, "")
    f = getattr(model, "file", None)
    return os.path.splitext(f)[1] if f else ""


class ImageDecodes:
    """The images decoded for one scene compile: each distinct file is decoded once, and the texels of
    all distinct images are bounded by ``LIMITS["max_scene_texels"]`` before any pixels are read.

    Make one per :func:`renderer.compile.compile_scene` call and drop it with the call (it holds the
    decoded pixels; it is not a process-wide cache).  Keyed by the resolved file path: nothing else
    changes what ``read_image`` returns (filter, wrap, scale and offset are applied at lookup).
    """

    def __init__(self, max_texels: int | None = None):
        self.max_texels = max_texels  # None: LIMITS["max_scene_texels"] at the time of each check
        self.images: dict[str, ImagePixels] = {}
        self.texels = 0  # width * height summed over self.images
        self.reads = 0  # files decoded

    def get(self, local, path: str) -> ImagePixels:
        """Return the decoded pixels of the file `local` for the texture at JSON path `path`."""
        key = os.path.realpath(local)
        found = self.images.get(key)
        if found is not None:
            return found
        from renderer.scene import LIMITS

        limit = LIMITS["max_scene_texels"] if self.max_texels is None else self.max_texels
        try:
            w, h, _ = image_size(local)  # the header only: nothing is decoded yet
        except ImageError as exc:
            raise ImageError(f"{path}: {exc}") from None
        except (OSError, RuntimeError, ValueError) as exc:
            raise ImageError(f"{path}: cannot read image ({exc})") from None
        if self.texels + w * h > limit:
            others = f" and the scene's other images hold {self.texels}" if self.texels else ""
            raise AssetError(f"{path}: the image is {w}x{h} = {w * h} texels{others}; this exceeds the limit "
                             f"max_scene_texels={limit}")

        def decode() -> np.ndarray:
            try:
                img = read_image(local)
            except ImageError as exc:
                raise ImageError(f"{path}: {exc}") from None
            except (OSError, RuntimeError, ValueError) as exc:  # OIIO or numpy trouble on a hostile file
                raise ImageError(f"{path}: cannot read image ({exc})") from None
            if img.size == 0:
                raise ImageError(f"{path}: the image is empty")
            self.reads += 1
            return img

        # decoded when a pyramid must be built: pyramids built before (renderer.compilecache) need no pixels
        pixels = ImagePixels(None, path, size=(w, h), decode=decode, content=_content_hash(local))
        self.images[key] = pixels
        self.texels += pixels.width * pixels.height
        return pixels


_hashes: dict[tuple, str] = {}  # (real path, size, mtime) -> sha256 of the file's bytes


def _content_hash(local) -> str:
    """Return the sha256 of a file's bytes (remembered per path, size and modification time)."""
    st = os.stat(local)
    ident = (os.path.realpath(local), st.st_size, st.st_mtime_ns)
    found = _hashes.get(ident)
    if found is None:
        h = hashlib.sha256()
        with open(local, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        found = _hashes[ident] = h.hexdigest()
        if len(_hashes) > 4096:
            _hashes.clear()
    return found


def compile_image(model, resolver: AssetResolver, path: str, decodes: ImageDecodes | None = None) -> ImageTextureData:
    """Load the image an ImageTexture model names and return its compiled texture.

    `decodes` : the compile's :class:`ImageDecodes` (shared decoded pixels and the scene texel budget);
    None decodes this image alone, still within ``LIMITS["max_scene_texels"]``.
    """
    local = resolver.resolve(model, path, _suffix(model))
    pixels = (decodes if decodes is not None else ImageDecodes()).get(local, path)
    return ImageTextureData(pixels, filter=model.filter, wrap=model.wrap, scale=model.scale, offset=model.offset,
                            name=path)


__all__ = ["ImageDecodes", "ImagePixels", "ImageTextureData", "MipPyramid", "build_pyramid", "compile_image",
           "AssetError"]
