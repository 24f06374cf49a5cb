"""Procedural textures: checker (uv or object space), noise, turbulence, wood, marble; volume densities.

Solid textures are evaluated at the *texture-space* point::

    q = inverse(transform)(p_object)        # transform = scale, rotate x then y then z (degrees), translate

and then at ``frequency * q`` as each model documents (see :mod:`.noise`):

=============  ======================================================================
noise          value = clip(0.5 (noise(frequency q) + 1), 0, 1)
turbulence     value = min(turbulence(frequency q; octaves, lambda, omega), 1)
wood           value = wood(q; ring_frequency, turbulence, frequency, octaves)  (grain axis = y)
marble         value = marble(q; vein_frequency, turbulence, frequency, octaves)
checker        value = parity(floor(frequency u) + floor(frequency v))   (space "uv")
               value = parity(floor(f qx) + floor(f qy) + floor(f qz))   (space "object")
=============  ======================================================================

``color = colors[0] + value * (colors[1] - colors[0])`` (a linear ramp).

Anti-aliasing: the checker is box-filtered in closed form over the footprint;
noise and turbulence fade octaves past Nyquist to their mean; the wood / marble
sine is box-filtered analytically.  With a zero / absent footprint everything is
point sampled.  The footprint is anisotropic when the context carries its axes
(``ctx.duv`` in uv, ``ctx.dp`` in object space; see ``renderer/surface.py``):

* uv checker: a box per axis, ``W_u = sqrt(du1^2 + du2^2)`` and ``W_v`` likewise
  (:func:`axis_widths`);
* solid textures map the two object-space axes into texture space (``T_i = A dp_i``);
  the object checker box-filters each texture axis over ``sqrt(T1_x^2 + T2_x^2)``
  (etc.) -- a surface that does not move along an axis (a plane y = 0) gets width 0
  there; noise, turbulence, wood and marble use one isotropic width, the
  geometric mean ``sqrt(|T1| |T2|)`` (for perpendicular axes, the square root of the
  footprint's area).

Without axes (``TextureContext.from_uv`` / ``from_points``), the isotropic widths
``ctx.footprint`` (uv) and ``ctx.p_footprint`` (object space, times the transform's
largest inverse stretch) are used.

``height_derivatives`` of solid textures: central differences of ``value`` along
``dpdu`` and ``dpdv`` (``(V(p + d Pu) - V(p - d Pu)) / 2d``) -- the chain rule
dV/du = grad V . dP/du.  dpdu / dpdv must be in the same (object) space as
``ctx.p``.  The step is 1% of the texture's finest feature (in object units).
"""

from __future__ import annotations

import math

import numpy as np

from . import noise as nz
from .base import TextureContext, ramp


# --------------------------------------------------------------------------- transforms


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == 0:
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == 1:
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def forward_matrix(transform) -> tuple[np.ndarray, np.ndarray]:
    """Return (M, t) with world = M @ p + t: scale, then rotate x, y, z (degrees), then translate."""
    if transform is None:
        return np.eye(3), np.zeros(3)
    s = np.diag(np.asarray(transform.scale, dtype=np.float64))
    rx, ry, rz = transform.rotate
    m = _rot(2, rz) @ _rot(1, ry) @ _rot(0, rx) @ s
    return m, np.asarray(transform.translate, dtype=np.float64)


def inverse_matrix(transform) -> tuple[np.ndarray, np.ndarray]:
    """Return (A, b) with texture-space q = A @ p + b, the inverse of :func:`forward_matrix`.

    A njit kernel (the volume marcher) can apply it itself: ``q_i = sum_j A[i, j] p_j + b[i]``.
    """
    m, t = forward_matrix(transform)
    a = np.linalg.inv(m)
    return a, -a @ t


def footprint_scale(transform) -> float:
    """Factor turning an object-space width into a texture-space width (the inverse's largest stretch)."""
    if transform is None:
        return 1.0
    return float(1.0 / min(transform.scale))


# --------------------------------------------------------------------------- filtered checker


def _square_integral(x: np.ndarray) -> np.ndarray:
    # integral from 0 to x of d(t) = floor(t) mod 2
    h = np.floor(x / 2.0)
    return h + np.maximum(x - 2.0 * h - 1.0, 0.0)


def _square_mean(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Mean of d(t) = floor(t) mod 2 over [x - w/2, x + w/2] (w = 0: point sample)."""
    point = np.floor(x) - 2.0 * np.floor(x / 2.0)
    wide = w > 1e-8
    ws = np.where(wide, w, 1.0)
    boxed = (_square_integral(x + 0.5 * ws) - _square_integral(x - 0.5 * ws)) / ws
    return np.clip(np.where(wide, boxed, point), 0.0, 1.0)


def checker_value(coords: np.ndarray, width: np.ndarray | None = None) -> np.ndarray:
    """Box-filtered parity of sum(floor(coords)) for (n, k) coords in the same units as the filter width:
    (n,) one width for every axis, or (n, k) a width per axis (a box aligned with the axes)."""
    c = np.asarray(coords, dtype=np.float64)
    c = np.where(np.isfinite(c), c, 0.0)
    if width is None:
        w = np.zeros((c.shape[0], 1))
    else:
        w = np.asarray(width, dtype=np.float64)
        w = np.where(np.isfinite(w), np.maximum(w, 0.0), 1e30)
        w = w[:, None] if w.ndim == 1 else w
    col = (lambda k: w[:, 0]) if w.shape[1] == 1 else (lambda k: w[:, k])
    out = _square_mean(c[:, 0], col(0))
    for k in range(1, c.shape[1]):
        d = _square_mean(c[:, k], col(k))
        out = out + d - 2.0 * out * d  # E[a xor b] for independent a, b
    return out


def axis_widths(axes: np.ndarray) -> np.ndarray:
    """Return (n, k) per-coordinate widths of footprints with two full-width axes `axes` (n, 2, k).

    The width along coordinate i is ``sqrt(a1_i^2 + a2_i^2)``: the box with the footprint's variance
    along that coordinate (exact for an axis-aligned footprint; 0 where the footprint does not extend).
    """
    a = np.asarray(axes, dtype=np.float64)
    return np.sqrt(a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1])


# --------------------------------------------------------------------------- textures


class _Solid:
    """Shared machinery of solid (object-space) textures."""

    uses_uv = False

    def __init__(self, model):
        self.model = model
        self.colors = model.colors
        self.A, self.b = inverse_matrix(model.transform)
        self._fw_scale = footprint_scale(model.transform)
        m, _ = forward_matrix(model.transform)
        # object-space length of the finest texture-space feature
        self._step = 0.01 * self._feature() * float(np.min(np.linalg.svd(m, compute_uv=False)))

    def _feature(self) -> float:  # finest feature size in texture space
        raise NotImplementedError

    def _eval(self, q: np.ndarray, fw: np.ndarray | None) -> np.ndarray:
        raise NotImplementedError

    def texture_points(self, p) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        return p @ self.A.T + self.b

    def value_at(self, p, p_footprint=None) -> np.ndarray:
        """(n,) value at object-space points p (n, 3)."""
        q = self.texture_points(p)
        fw = None
        if p_footprint is not None:
            fw = np.broadcast_to(np.asarray(p_footprint, dtype=np.float64), (q.shape[0],)) * self._fw_scale
        return np.clip(self._eval(q, fw), 0.0, 1.0)

    def value_axes(self, p, dp) -> np.ndarray:
        """(n,) value at object-space points p (n, 3) filtered over footprints with object-space axes dp (n, 2, 3)."""
        q = self.texture_points(p)
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite axes give non-finite widths: see _widths
            t = np.asarray(dp, dtype=np.float64).reshape(-1, 2, 3) @ self.A.T  # the axes in texture space
            widths = axis_widths(t)
            iso = np.sqrt(np.sqrt(np.einsum("ij,ij->i", t[:, 0], t[:, 0]))
                          * np.sqrt(np.einsum("ij,ij->i", t[:, 1], t[:, 1])))
        return np.clip(self._eval_axes(q, widths, iso), 0.0, 1.0)

    def _eval_axes(self, q: np.ndarray, widths: np.ndarray, iso: np.ndarray) -> np.ndarray:
        # value at texture points q (n, 3) over per-axis widths (n, 3), or the isotropic width iso (n,)
        return self._eval(q, iso)

    def value(self, ctx: TextureContext) -> np.ndarray:
        if ctx.dp is not None:
            return self.value_axes(ctx.p, ctx.dp)
        return self.value_at(ctx.p, ctx.p_footprint)

    def color(self, ctx: TextureContext) -> np.ndarray:
        return ramp(self.colors, self.value(ctx))

    def height_derivatives(self, ctx: TextureContext) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(ctx.p, dtype=np.float64).reshape(-1, 3)
        n = p.shape[0]
        pu = np.where(np.isfinite(ctx.dpdu), ctx.dpdu, 0.0)
        pv = np.where(np.isfinite(ctx.dpdv), ctx.dpdv, 0.0)
        lu = np.linalg.norm(pu, axis=1)
        lv = np.linalg.norm(pv, axis=1)
        du = np.where(lu > 0, self._step / np.where(lu > 0, lu, 1.0), 0.0)
        dv = np.where(lv > 0, self._step / np.where(lv > 0, lv, 1.0), 0.0)
        pts = np.concatenate([p + du[:, None] * pu, p - du[:, None] * pu, p + dv[:, None] * pv, p - dv[:, None] * pv])
        if ctx.dp is not None:
            val = self.value_axes(pts, np.tile(np.asarray(ctx.dp, np.float64).reshape(-1, 2, 3), (4, 1, 1)))
        else:
            fw = None if ctx.p_footprint is None else np.tile(np.asarray(ctx.p_footprint, np.float64).reshape(-1), 4)
            val = self.value_at(pts, fw)
        hu = np.where(du > 0, (val[:n] - val[n:2 * n]) / (2.0 * np.where(du > 0, du, 1.0)), 0.0)
        hv = np.where(dv > 0, (val[2 * n:3 * n] - val[3 * n:]) / (2.0 * np.where(dv > 0, dv, 1.0)), 0.0)
        return hu, hv


class NoiseTextureData(_Solid):
    def __init__(self, model):
        self.perm = nz.make_lattice(model.seed)
        self.frequency = float(model.frequency)
        super().__init__(model)

    def _feature(self) -> float:
        return 1.0 / self.frequency

    def _eval(self, q, fw):
        f = self.frequency
        v = nz.noise(q * f, self.perm, None if fw is None else fw * f)
        return 0.5 * (v + 1.0)


class TurbulenceTextureData(_Solid):
    def __init__(self, model):
        self.perm = nz.make_lattice(model.seed)
        self.frequency = float(model.frequency)
        self.octaves = int(model.octaves)
        self.lam = float(model.lambda_)
        self.omega = float(model.omega)
        super().__init__(model)

    def _feature(self) -> float:
        return 1.0 / (self.frequency * self.lam ** (self.octaves - 1))

    def _eval(self, q, fw):
        f = self.frequency
        return nz.turbulence(q * f, self.perm, self.octaves, self.lam, self.omega, None if fw is None else fw * f)


class _Banded(_Solid):
    """sin() bands perturbed by turbulence: wood rings and marble veins differ in their band field."""

    band_field = ""  # the model field holding the bands' frequency

    def __init__(self, model):
        self.perm = nz.make_lattice(model.seed)
        self.bands = float(getattr(model, self.band_field))
        super().__init__(model)

    def _feature(self) -> float:
        m = self.model
        return min(1.0 / self.bands, 1.0 / (m.frequency * 2.0 ** (m.octaves - 1)))

    def _eval(self, q, fw):
        m = self.model
        return self._kernel(q, self.perm, self.bands, m.turbulence, m.frequency, m.octaves, fw)


class WoodTextureData(_Banded):
    band_field = "ring_frequency"
    _kernel = staticmethod(nz.wood)


class MarbleTextureData(_Banded):
    band_field = "vein_frequency"
    _kernel = staticmethod(nz.marble)


class ObjectCheckerData(_Solid):
    """A 3-D checker of `frequency` cubes per unit in (transformed) object space."""

    def __init__(self, model):
        self.frequency = float(model.frequency)
        super().__init__(model)

    def _feature(self) -> float:
        return 1.0 / self.frequency

    def _eval(self, q, fw):
        f = self.frequency
        return checker_value(q * f, None if fw is None else fw * f)

    def _eval_axes(self, q, widths, iso):
        f = self.frequency
        return checker_value(q * f, widths * f)


class UVCheckerData:
    """A checker of `frequency` squares per unit of u and v; value 0 -> colors[0] at (0, 0)."""

    uses_uv = True

    def __init__(self, model):
        self.model = model
        self.colors = model.colors
        self.frequency = float(model.frequency)

    def value_at_uv(self, uv, footprint=None) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        f = self.frequency
        w = None if footprint is None else np.broadcast_to(np.asarray(footprint, np.float64), (uv.shape[0],)) * f
        return checker_value(uv * f, w)

    def _widths(self, ctx: TextureContext, n: int) -> np.ndarray:
        # (n, 2) filter widths along u and v: per axis from ctx.duv, else ctx.footprint for both
        if ctx.duv is not None:
            return axis_widths(np.broadcast_to(np.asarray(ctx.duv, np.float64), (n, 2, 2)))
        fp = np.zeros(n) if ctx.footprint is None else np.broadcast_to(np.asarray(ctx.footprint, np.float64), (n,))
        return np.stack([fp, fp], axis=1)

    def value(self, ctx: TextureContext) -> np.ndarray:
        if ctx.duv is None:
            return self.value_at_uv(ctx.uv, ctx.footprint)
        uv = np.asarray(ctx.uv, dtype=np.float64).reshape(-1, 2)
        return checker_value(uv * self.frequency, self._widths(ctx, uv.shape[0]) * self.frequency)

    def color(self, ctx: TextureContext) -> np.ndarray:
        return ramp(self.colors, self.value(ctx))

    def height_derivatives(self, ctx: TextureContext) -> tuple[np.ndarray, np.ndarray]:
        # derivative of the checker box-filtered over max(footprint, 4% of a square) per axis: bevelled edges
        uv = np.asarray(ctx.uv, dtype=np.float64).reshape(-1, 2)
        n = uv.shape[0]
        fw = self._widths(ctx, n)
        w = np.maximum(np.where(np.isfinite(fw), fw, 0.0), 0.04 / self.frequency)  # (n, 2)
        du, dv = 0.5 * w[:, 0], 0.5 * w[:, 1]
        ex = np.stack([du, np.zeros(n)], axis=1)
        ey = np.stack([np.zeros(n), dv], axis=1)
        val = checker_value(np.concatenate([uv + ex, uv - ex, uv + ey, uv - ey]) * self.frequency,
                            np.tile(w, (4, 1)) * self.frequency)
        return (val[:n] - val[n:2 * n]) / (2 * du), (val[2 * n:3 * n] - val[3 * n:]) / (2 * dv)


# --------------------------------------------------------------------------- volume densities


class ConstantDensityData:
    """density(p) = value everywhere."""

    def __init__(self, model):
        self.constant = float(model.value)

    def value_at(self, p, p_footprint=None) -> np.ndarray:
        return np.full(np.asarray(p).reshape(-1, 3).shape[0], self.constant)


def compile_density(model):
    """Return an object with ``value_at(p (n,3), p_footprint=None) -> (n,)`` for a Density model.

    Noise / turbulence densities are the same functions as the noise / turbulence
    textures (value in [0, 1]); their ``perm``, ``A``, ``b``, ``frequency`` (and
    ``octaves``, ``lam``, ``omega``) attributes let an njit ray-marcher call
    :func:`renderer.textures.noise.turbulence3` on ``frequency * (A @ p + b)`` itself.
    """
    kind = getattr(model, "type", None)
    if kind == "constant":
        return ConstantDensityData(model)
    if kind == "noise":
        return NoiseTextureData(_WithColors(model))
    if kind == "turbulence":
        return TurbulenceTextureData(_WithColors(model))
    raise TypeError(f"not a density model: {model!r}")


class _WithColors:
    """Adapter giving a density model the `colors` attribute the solid textures expect."""

    colors = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))

    def __init__(self, model):
        self._m = model

    def __getattr__(self, name):
        return getattr(self._m, name)
