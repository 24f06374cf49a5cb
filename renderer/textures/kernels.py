"""The texture stage as one compiled loop: a scene's textures packed into a table, then per hit the
mapping, the footprint, every textured colour field and the bumped shading normal.

:func:`build_table` packs compiled textures (the classes of :mod:`.image` and
:mod:`.procedural`) into flat arrays (:class:`TextureTable`): a kind code, an
int and a float parameter row per texture, the noise lattices, and the MIP
pyramids of all image textures concatenated into one texel array (levels
addressed by a global level index, as :func:`renderer.textures.image.lookup_kernel`
addresses one pyramid; luminance pyramids for bump maps store the luminance in
channel 0).  :func:`texture_stage_kernel` then makes one pass over the hits.  It
computes the same quantities as the numpy implementation it replaces, which
stays as the tests' oracle:

* the texture context (``renderer.reference.texture_stage.texture_context``): object-space
  point, uv per mapping (:mod:`.mapping`, Mogenet triangle derivatives of
  :func:`.bump.triangle_derivatives`, plane axes, box faces), dP/du, dP/dv and the
  footprint's two tangent-plane axes in uv and object space (:func:`footprint_axes1`,
  :func:`uv_axes1`);
* colours: ``CompiledTexture.color`` of every kind (image nearest / bilinear /
  anisotropic trilinear with repeat / clamp / mirror wrapping, checkers box-filtered
  per axis, noise, turbulence, wood, marble);
* bump: ``CompiledTexture.height_derivatives``, :func:`.bump.blinn_normal`
  (``project=True``) and :func:`.bump.bound_shading_normal` (``cos_min=0.01``).

The results agree with the numpy path to rounding (numpy's and LLVM's
transcendental functions may differ in the last bit).

The stage loop is a sequence of named inline steps (the context, the bump set-up, the lookups, the
bumped normal) that pass the records and tables on: the kernels compile without numba's
reference-counted runtime (renderer/jit.py, "Reference counting"), so handing an array to a helper
costs nothing once inlined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from renderer.wavefront import BOX, PLANE, SPHERE, TRIANGLE

from ..jit import njit
from .image import ImageTextureData, _level_of, _linear_indices, _nearest_index, _reduce, aniso_setup
from .noise import marble3, noise3, turbulence3_aa, wood3
from .procedural import (
    MarbleTextureData,
    NoiseTextureData,
    ObjectCheckerData,
    TurbulenceTextureData,
    UVCheckerData,
    WoodTextureData,
)

# texture kind codes
K_IMAGE, K_UV_CHECKER, K_OBJECT_CHECKER, K_NOISE, K_TURBULENCE, K_WOOD, K_MARBLE = range(7)
# mapping codes (renderer.compile.MAPPING_CODES)
M_UV, M_SPHERICAL, M_PLANAR, M_CYLINDRICAL = 0, 1, 2, 3

# int parameter columns
I_KIND, I_OCTAVES, I_FILTER, I_WRAP, I_RGB0, I_RGBN, I_LUM0, I_LUMN, I_WIDTH, I_HEIGHT = range(10)
N_INT = 10
# float parameter columns: colours, texture-space transform q = A p + b, then scalars
F_C0, F_C1, F_A, F_B = 0, 3, 6, 15
(F_FWSCALE, F_STEP, F_FREQ, F_LAM, F_OMEGA, F_BANDS, F_AMOUNT,
 F_SU, F_SV, F_OU, F_OV, F_FSCALE) = range(18, 30)
N_FLOAT = 30

# columns of the per-hit context array (ctx_mode 1 writes it, 2 reads it): p, uv, dP/du, dP/dv, the
# isotropic widths (uv, object space), the footprint's two axes in uv (du1, dv1, du2, dv2) and in object space
C_P, C_UV, C_DPDU, C_DPDV, C_FP, C_PFW, C_DUV, C_DP = 0, 3, 5, 8, 11, 12, 13, 17
N_CTX = 23
COS_MIN = 1e-3  # the footprint's stretch 1 / |cos theta| is at most 1 / COS_MIN
CTX_COMPUTE, CTX_RECORD, CTX_GIVEN = 0, 1, 2

TWO_PI = 2.0 * math.pi


@dataclass
class TextureTable:
    """A scene's textures as flat arrays for :func:`texture_stage_kernel`, t textures.

    ints : (t, N_INT) int64 kind code and integer parameters (columns ``I_*``)
    floats : (t, N_FLOAT) float64 colours, transform and scalar parameters (columns ``F_*``)
    perms : (t, 512) uint8 noise lattices (zeros for textures without one)
    texels : (n, 3) float32 every MIP level of every pyramid (RGB, or luminance in channel 0)
    lev_off, lev_w, lev_h : (levels,) int64 first texel, width and height of each level
    """

    ints: np.ndarray
    floats: np.ndarray
    perms: np.ndarray
    texels: np.ndarray
    lev_off: np.ndarray
    lev_w: np.ndarray
    lev_h: np.ndarray

    def arrays(self) -> tuple:
        """Return the table as the tuple the kernel takes."""
        return self.ints, self.floats, self.perms, self.texels, self.lev_off, self.lev_w, self.lev_h


class _Pyramids:
    """Concatenates MIP pyramids into one (texels, 3) array; `add` returns (first level, level count).

    The RGB pyramids' own ``data`` are then rebound to views of the packed array (same values), so the
    texels are held once.  When every pyramid came from renderer.compilecache (it has a `key`), so does
    the packed array: a recompile of the scene, or another process of the host, maps it instead of
    building it.
    """

    def __init__(self):
        self.pyramids: list = []  # in packing order
        self.off: list[np.ndarray] = []
        self.w: list[np.ndarray] = []
        self.h: list[np.ndarray] = []
        self.texels = 0
        self.levels = 0
        self.shared: list = []  # (RGB pyramid, first texel): rebound to views of the packed array
        self.seen: dict[int, tuple[int, int]] = {}  # id(pyramid) -> its (first level, count): packed once

    def add(self, pyr) -> tuple[int, int]:
        got = self.seen.get(id(pyr))  # several texture names on one image share its pyramid (alive while packing)
        if got is not None:
            return got
        first = self.levels
        if pyr.data.shape[1] != 1:
            self.shared.append((pyr, self.texels))
        self.pyramids.append(pyr)
        self.off.append(pyr.offsets + self.texels)
        self.w.append(pyr.widths)
        self.h.append(pyr.heights)
        self.texels += pyr.data.shape[0]
        self.levels += pyr.nlevels
        self.seen[id(pyr)] = (first, pyr.nlevels)
        return first, pyr.nlevels

    def _pack(self) -> dict[str, np.ndarray]:
        # every pyramid's texels one after the other; a luminance pyramid's in channel 0
        parts = [p.data if p.data.shape[1] != 1 else np.concatenate([p.data, np.zeros((p.data.shape[0], 2),
                                                                                      np.float32)], axis=1)
                 for p in self.pyramids]
        return {"texels": np.ascontiguousarray(np.concatenate(parts), dtype=np.float32)}

    def arrays(self):
        if not self.pyramids:
            return np.zeros((1, 3), np.float32), np.zeros(1, np.int64), np.ones(1, np.int64), np.ones(1, np.int64)
        keys = [getattr(p, "key", None) for p in self.pyramids]
        if all(keys):
            from .. import compilecache

            texels = compilecache.get(compilecache.key("packed", *keys), self._pack)["texels"]
        else:
            texels = self._pack()["texels"]
        for pyr, start in self.shared:  # one copy of the texels, not two
            pyr.data = texels[start:start + pyr.data.shape[0]]
        return (texels, np.concatenate(self.off).astype(np.int64), np.concatenate(self.w).astype(np.int64),
                np.concatenate(self.h).astype(np.int64))


def _solid_floats(row: np.ndarray, tex) -> None:
    row[F_A:F_A + 9] = np.asarray(tex.A, np.float64).reshape(9)
    row[F_B:F_B + 3] = tex.b
    row[F_FWSCALE] = tex._fw_scale
    row[F_STEP] = tex._step


def build_table(textures, color_used, bump_used) -> TextureTable | None:
    """Return the TextureTable of `textures` (a CompiledScene's list), or None if one is of an unknown class.

    `color_used` / `bump_used` : sets of texture indices looked up as a colour / as a bump map;
    only those image textures build (and pack) their RGB / luminance pyramids.
    """
    t = max(len(textures), 1)
    ints = np.zeros((t, N_INT), np.int64)
    floats = np.zeros((t, N_FLOAT), np.float64)
    perms = np.zeros((t, 512), np.uint8)
    pyr = _Pyramids()
    for i, tex in enumerate(textures):
        ir, fr = ints[i], floats[i]
        if hasattr(tex, "colors"):
            fr[F_C0:F_C0 + 3] = tex.colors[0]
            fr[F_C1:F_C1 + 3] = tex.colors[1]
        if isinstance(tex, ImageTextureData):
            ir[I_KIND] = K_IMAGE
            ir[I_FILTER], ir[I_WRAP] = tex._filt, tex._wrap
            ir[I_WIDTH], ir[I_HEIGHT] = tex.width, tex.height
            if i in color_used:
                ir[I_RGB0], ir[I_RGBN] = pyr.add(tex.rgb_pyramid)
            if i in bump_used:
                ir[I_LUM0], ir[I_LUMN] = pyr.add(tex.lum_pyramid)
            fr[F_SU], fr[F_SV] = tex.scale
            fr[F_OU], fr[F_OV] = tex.offset
            fr[F_FSCALE] = tex._fscale
        elif isinstance(tex, UVCheckerData):
            ir[I_KIND] = K_UV_CHECKER
            fr[F_FREQ] = tex.frequency
        elif isinstance(tex, ObjectCheckerData):
            ir[I_KIND] = K_OBJECT_CHECKER
            fr[F_FREQ] = tex.frequency
            _solid_floats(fr, tex)
        elif isinstance(tex, NoiseTextureData):
            ir[I_KIND] = K_NOISE
            fr[F_FREQ] = tex.frequency
            perms[i] = tex.perm
            _solid_floats(fr, tex)
        elif isinstance(tex, TurbulenceTextureData):
            ir[I_KIND] = K_TURBULENCE
            ir[I_OCTAVES] = tex.octaves
            fr[F_FREQ], fr[F_LAM], fr[F_OMEGA] = tex.frequency, tex.lam, tex.omega
            perms[i] = tex.perm
            _solid_floats(fr, tex)
        elif isinstance(tex, (WoodTextureData, MarbleTextureData)):
            ir[I_KIND] = K_WOOD if isinstance(tex, WoodTextureData) else K_MARBLE
            ir[I_OCTAVES] = int(tex.model.octaves)
            fr[F_BANDS] = tex.bands
            fr[F_AMOUNT] = float(tex.model.turbulence)
            fr[F_FREQ] = float(tex.model.frequency)
            perms[i] = tex.perm
            _solid_floats(fr, tex)
        else:
            return None
    return TextureTable(ints, floats, perms, *pyr.arrays())


# --------------------------------------------------------------------------- scalar pieces


@njit(cache=True, inline="always")
def _fin(x):
    return x if math.isfinite(x) else 0.0


@njit(cache=True, inline="always")
def _normalize(x, y, z, fx, fy, fz):
    # (unit vector or the fallback, ok) as bump._normalize
    ln = math.sqrt(x * x + y * y + z * z)
    if ln > 1e-300 and math.isfinite(ln):
        return x / ln, y / ln, z / ln, True
    return fx, fy, fz, False


@njit(cache=True, inline="always")
def _azimuth_u(x, z):
    phi = math.atan2(-z, x)
    u = (phi + TWO_PI if phi < 0.0 else phi) / TWO_PI
    return 0.0 if u >= 1.0 else u


@njit(cache=True)
def spherical1(x, y, z):
    """Spherical (u, v, dpdu xyz, dpdv xyz) of one point; see :func:`renderer.textures.mapping.spherical`."""
    x, y, z = _fin(x), _fin(y), _fin(z)
    r = math.sqrt(x * x + y * y + z * z)
    rho = math.sqrt(x * x + z * z)
    rs = r if r > 0.0 else 1.0
    cos_t = min(max(y / rs, -1.0), 1.0)
    theta = math.acos(cos_t)
    u = _azimuth_u(x, z)
    v = 1.0 - theta / math.pi if r > 0.0 else 0.5
    if rho <= 1e-300:
        dx, dy, dz = -r * cos_t, 0.0, 0.0
    else:
        dx, dy, dz = -x * y / rho, rho, -z * y / rho
    return (u, v, TWO_PI * z, TWO_PI * 0.0, TWO_PI * -x,
            math.pi * dx, math.pi * dy, math.pi * dz)


@njit(cache=True)
def cylindrical1(x, y, z):
    """Cylindrical (u, v, dpdu xyz, dpdv xyz) of one point; see :func:`renderer.textures.mapping.cylindrical`."""
    x, y, z = _fin(x), _fin(y), _fin(z)
    return _azimuth_u(x, z), y, TWO_PI * z, TWO_PI * 0.0, TWO_PI * -x, 0.0, 1.0, 0.0


@njit(cache=True)
def triangle_derivatives1(p0, p1, p2, uv0, uv1, uv2):
    """Mogenet's (dpdu xyz, dpdv xyz) of one triangle, corners p0, p1, p2 (x, y, z) with uvs uv0, uv1, uv2 (u, v);
    see :func:`renderer.textures.bump.triangle_derivatives`."""
    p0x, p0y, p0z, p1x, p1y, p1z = _fin(p0[0]), _fin(p0[1]), _fin(p0[2]), _fin(p1[0]), _fin(p1[1]), _fin(p1[2])
    p2x, p2y, p2z = _fin(p2[0]), _fin(p2[1]), _fin(p2[2])
    u0, v0, u1, v1, u2, v2 = _fin(uv0[0]), _fin(uv0[1]), _fin(uv1[0]), _fin(uv1[1]), _fin(uv2[0]), _fin(uv2[1])
    e1x, e1y, e1z = p1x - p0x, p1y - p0y, p1z - p0z
    e2x, e2y, e2z = p2x - p0x, p2y - p0y, p2z - p0z
    du1, dv1 = u1 - u0, v1 - v0
    du2, dv2 = u2 - u0, v2 - v0
    det = du1 * dv2 - dv1 * du2
    scale = (du1 * du1 + dv1 * dv1) + (du2 * du2 + dv2 * dv2)
    ok = math.isfinite(det) and abs(det) > 1e-10 * scale and scale > 0
    inv = 1.0 / det if ok else 0.0
    ux = (dv2 * e1x - dv1 * e2x) * inv
    uy = (dv2 * e1y - dv1 * e2y) * inv
    uz = (dv2 * e1z - dv1 * e2z) * inv
    vx = (-du2 * e1x + du1 * e2x) * inv
    vy = (-du2 * e1y + du1 * e2y) * inv
    vz = (-du2 * e1z + du1 * e2z) * inv
    if ok and math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz) and math.isfinite(vx) \
            and math.isfinite(vy) and math.isfinite(vz):
        return ux, uy, uz, vx, vy, vz
    nx, ny, nz, _ = _normalize(e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x, 0.0, 0.0, 1.0)
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@njit(cache=True, inline="always")
def _square_integral(x):
    h = np.floor(x / 2.0)
    return h + max(x - 2.0 * h - 1.0, 0.0)


@njit(cache=True, inline="always")
def _square_mean(x, w):
    # mean of floor(t) mod 2 over [x - w/2, x + w/2]; as procedural._square_mean
    if w > 1e-8:
        m = (_square_integral(x + 0.5 * w) - _square_integral(x - 0.5 * w)) / w
    else:
        m = np.floor(x) - 2.0 * np.floor(x / 2.0)
    return min(max(m, 0.0), 1.0)


@njit(cache=True, inline="always")
def _width(w):
    return max(w, 0.0) if math.isfinite(w) else 1e30


@njit(cache=True)
def checker2(x, y, wx, wy):
    """Box-filtered checker parity of (x, y) over widths (wx, wy); as procedural.checker_value for 2 coords."""
    a = _square_mean(_fin(x), _width(wx))
    d = _square_mean(_fin(y), _width(wy))
    return a + d - 2.0 * a * d


@njit(cache=True)
def checker3(x, y, z, wx, wy, wz):
    """Box-filtered checker parity of (x, y, z) over widths (wx, wy, wz); as procedural.checker_value."""
    a = _square_mean(_fin(x), _width(wx))
    d = _square_mean(_fin(y), _width(wy))
    a = a + d - 2.0 * a * d
    d = _square_mean(_fin(z), _width(wz))
    return a + d - 2.0 * a * d


@njit(cache=True, inline="always")
def checker_spread(val, a0, a1, a2, b0, b1, b2):
    """Return sqrt(E[Y^2] - E[Y]^2) / E[Y] of a checker's luminance Y over a footprint that covers the share
    `val` of squares of colour b (and 1 - val of colour a): the footprint holds two values only, so
    E[Y^2] - E[Y]^2 = val (1 - val) (Y_b - Y_a)^2."""
    ya = 0.2126 * a0 + 0.7152 * a1 + 0.0722 * a2
    yb = 0.2126 * b0 + 0.7152 * b1 + 0.0722 * b2
    t = min(max(val, 0.0), 1.0)
    mean = ya + t * (yb - ya)
    return math.sqrt(t * (1.0 - t)) * abs(yb - ya) / max(mean, 1e-3)


@njit(cache=True)
def footprint_axes1(dx, dy, dz, nx, ny, nz, w):
    """Return the world-space full-width axes (a1 xyz, a2 xyz) of a footprint of width w on a surface.

    d : unit ray direction; n : unit normal; w : the ray cone's width at the hit.  a1 lies along the
    ray's direction projected on the tangent plane with length w / max(|cos theta|, COS_MIN); a2 is
    n x a1 with length w.  A ray along the normal takes the tangent t of Duff et al.'s frame of n.
    """
    dn = dx * nx + dy * ny + dz * nz
    c = max(abs(dn), COS_MIN)
    tx, ty, tz = dx - dn * nx, dy - dn * ny, dz - dn * nz
    lt = math.sqrt(tx * tx + ty * ty + tz * tz)
    if lt > 1e-6:
        il = 1.0 / lt
        tx, ty, tz = tx * il, ty * il, tz * il
    else:
        sign = 1.0 if nz >= 0.0 else -1.0
        a = -1.0 / (sign + nz)
        tx, ty, tz = 1.0 + sign * nx * nx * a, sign * nx * ny * a, -sign * nx
    m = w / c
    return (m * tx, m * ty, m * tz,
            w * (ny * tz - nz * ty), w * (nz * tx - nx * tz), w * (nx * ty - ny * tx))


@njit(cache=True)
def uv_axes1(a1x, a1y, a1z, a2x, a2y, a2z, ux, uy, uz, vx, vy, vz):
    """Return (du1, dv1, du2, dv2): the tangent vectors a1, a2 in uv (a = du dP/du + dv dP/dv, least squares).

    Where dP/du and dP/dv are (nearly) parallel or zero, the isotropic fallback of width |a_i| over the
    geometric mean of |dP/du| and |dP/dv| along u for a1 and along v for a2.
    """
    guu = ux * ux + uy * uy + uz * uz
    gvv = vx * vx + vy * vy + vz * vz
    guv = ux * vx + uy * vy + uz * vz
    det = guu * gvv - guv * guv
    if det > 1e-12 * (guu * gvv) and math.isfinite(det):
        r1u = a1x * ux + a1y * uy + a1z * uz
        r1v = a1x * vx + a1y * vy + a1z * vz
        r2u = a2x * ux + a2y * uy + a2z * uz
        r2v = a2x * vx + a2y * vy + a2z * vz
        inv = 1.0 / det
        return ((gvv * r1u - guv * r1v) * inv, (guu * r1v - guv * r1u) * inv,
                (gvv * r2u - guv * r2v) * inv, (guu * r2v - guv * r2u) * inv)
    s = math.sqrt(max(math.sqrt(guu) * math.sqrt(gvv), 1e-300))
    return (math.sqrt(a1x * a1x + a1y * a1y + a1z * a1z) / s, 0.0,
            0.0, math.sqrt(a2x * a2x + a2y * a2y + a2z * a2z) / s)


@njit(cache=True)
def solid_value1(floats, perms, ti, code, octaves, p, x1, x2):
    """Value in [0, 1] of solid texture ti (kind `code`) at object point p, footprint axes x1, x2 (object space;
    each an (x, y, z) tuple).

    As ``_Solid.value_axes`` of :mod:`.procedural`: q = A p + b and the axes t_i = A x_i in texture space;
    the checker is box-filtered per texture axis, the others over the width sqrt(|t1| |t2|).
    """
    px, py, pz = p
    x1x, x1y, x1z = x1
    x2x, x2y, x2z = x2
    a0, a1, a2 = floats[ti, F_A + 0], floats[ti, F_A + 1], floats[ti, F_A + 2]
    a3, a4, a5 = floats[ti, F_A + 3], floats[ti, F_A + 4], floats[ti, F_A + 5]
    a6, a7, a8 = floats[ti, F_A + 6], floats[ti, F_A + 7], floats[ti, F_A + 8]
    qx = px * a0 + py * a1 + pz * a2 + floats[ti, F_B + 0]
    qy = px * a3 + py * a4 + pz * a5 + floats[ti, F_B + 1]
    qz = px * a6 + py * a7 + pz * a8 + floats[ti, F_B + 2]
    t1x, t1y, t1z = x1x * a0 + x1y * a1 + x1z * a2, x1x * a3 + x1y * a4 + x1z * a5, x1x * a6 + x1y * a7 + x1z * a8
    t2x, t2y, t2z = x2x * a0 + x2y * a1 + x2z * a2, x2x * a3 + x2y * a4 + x2z * a5, x2x * a6 + x2y * a7 + x2z * a8
    f = floats[ti, F_FREQ]
    if code == K_OBJECT_CHECKER:
        val = checker3(qx * f, qy * f, qz * f, math.sqrt(t1x * t1x + t2x * t2x) * f,
                       math.sqrt(t1y * t1y + t2y * t2y) * f, math.sqrt(t1z * t1z + t2z * t2z) * f)
        return min(max(val, 0.0), 1.0)
    fw = math.sqrt(math.sqrt(t1x * t1x + t1y * t1y + t1z * t1z) * math.sqrt(t2x * t2x + t2y * t2y + t2z * t2z))
    if code == K_NOISE:
        t = _width(fw * f)
        k = 1.0
        if t > 0.25:
            k = max(0.0, 2.0 - 4.0 * t)
        val = 0.5 * ((k * noise3(qx * f, qy * f, qz * f, perms[ti]) if k > 0.0 else 0.0) + 1.0)
    elif code == K_TURBULENCE:
        val = turbulence3_aa(qx * f, qy * f, qz * f, perms[ti], octaves, floats[ti, F_LAM], floats[ti, F_OMEGA],
                             _width(fw * f))
    elif code == K_WOOD:
        val = wood3(qx, qy, qz, perms[ti], floats[ti, F_BANDS], floats[ti, F_AMOUNT], f, octaves, _width(fw))
    else:  # K_MARBLE
        val = marble3(qx, qy, qz, perms[ti], floats[ti, F_BANDS], floats[ti, F_AMOUNT], f, octaves, _width(fw))
    return min(max(val, 0.0), 1.0)



@njit(cache=True)
def blinn1(nx, ny, nz, ux, uy, uz, vx, vy, vz, h_u, h_v, scale):
    """Blinn's bumped unit normal of one hit, ``project=True``; see :func:`renderer.textures.bump.blinn_normal`."""
    nx, ny, nz = _fin(nx), _fin(ny), _fin(nz)
    ux, uy, uz, vx, vy, vz = _fin(ux), _fin(uy), _fin(uz), _fin(vx), _fin(vy), _fin(vz)
    s = min(max(_fin(scale), -1e3), 1e3)
    hu = min(max(_fin(h_u), -1e100), 1e100) * s
    hv = min(max(_fin(h_v), -1e100), 1e100) * s
    tx, ty, tz, n_ok = _normalize(nx, ny, nz, 0.0, 0.0, 1.0)
    if n_ok:
        d = ux * tx + uy * ty + uz * tz
        ux, uy, uz = ux - d * tx, uy - d * ty, uz - d * tz
        d = vx * tx + vy * ty + vz * tz
        vx, vy, vz = vx - d * tx, vy - d * ty, vz - d * tz
    bx, by, bz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    ln = math.sqrt(bx * bx + by * by + bz * bz)
    n_good = ln > 1e-300 and math.isfinite(ln)
    side = -1.0 if (n_ok and bx * tx + by * ty + bz * tz < 0.0) else 1.0
    lns = ln if n_good else 1.0
    # N x Pv and N x Pu
    cvx, cvy, cvz = by * vz - bz * vy, bz * vx - bx * vz, bx * vy - by * vx
    cux, cuy, cuz = by * uz - bz * uy, bz * ux - bx * uz, bx * uy - by * ux
    dx = (hu * cvx - hv * cux) / lns
    dy = (hu * cvy - hv * cuy) / lns
    dz = (hu * cvz - hv * cuz) / lns
    ox, oy, oz, ok = _normalize(bx / lns + side * dx / lns, by / lns + side * dy / lns, bz / lns + side * dz / lns,
                                0.0, 0.0, 1.0)
    if n_ok and ox * tx + oy * ty + oz * tz < 0.0:
        ox, oy, oz = -ox, -oy, -oz
    if n_good and ok:
        return ox, oy, oz
    if n_ok:
        fx, fy, fz, _ = _normalize(tx, ty, tz, 0.0, 0.0, 1.0)
    else:
        fx, fy, fz, _ = _normalize(bx, by, bz, 0.0, 0.0, 1.0)
    return fx, fy, fz


@njit(cache=True)
def bound1(sx, sy, sz, gx, gy, gz, wx, wy, wz, cos_min):
    """The bounded shading normal of one hit; see :func:`renderer.textures.bump.bound_shading_normal`."""
    sx, sy, sz = _fin(sx), _fin(sy), _fin(sz)
    gx, gy, gz, _ = _normalize(_fin(gx), _fin(gy), _fin(gz), 0.0, 0.0, 1.0)
    wx, wy, wz, _ = _normalize(_fin(wx), _fin(wy), _fin(wz), gx, gy, gz)
    if gx * wx + gy * wy + gz * wz < 0.0:
        gx, gy, gz = -gx, -gy, -gz
    sx, sy, sz, _ = _normalize(sx, sy, sz, gx, gy, gz)
    if sx * gx + sy * gy + sz * gz < 0.0:
        sx, sy, sz = -sx, -sy, -sz
    d = 2.0 * (wx * sx + wy * sy + wz * sz)
    rx, ry, rz = d * sx - wx, d * sy - wy, d * sz - wz
    rg = rx * gx + ry * gy + rz * gz
    if not (rg < cos_min):
        return sx, sy, sz
    wg = wx * gx + wy * gy + wz * gz
    tx, ty, tz, t_ok = _normalize(rx - rg * gx, ry - rg * gy, rz - rg * gz, 0.0, 0.0, 0.0)
    if not t_ok:
        tx, ty, tz, _ = _normalize(-(wx - wg * gx), -(wy - wg * gy), -(wz - wg * gz), 0.0, 0.0, 0.0)
    c = min(max(cos_min, 0.0), 1.0)
    sq = math.sqrt(1.0 - c * c)
    hx, hy, hz, _ = _normalize(wx + (tx * sq + c * gx), wy + (ty * sq + c * gy), wz + (tz * sq + c * gz),
                               gx, gy, gz)
    return hx, hy, hz


# --------------------------------------------------------------------------- the stage


@njit(cache=True, inline="always")
def _given_context(ctx, r):
    # The context of hit r as a caller gave it (CTX_GIVEN): see _hit_context for the layout.
    return (ctx[r, 0], ctx[r, 1], ctx[r, 2], ctx[r, 3], ctx[r, 4], ctx[r, 5], ctx[r, 6], ctx[r, 7],
            ctx[r, 8], ctx[r, 9], ctx[r, 10], ctx[r, C_DUV], ctx[r, C_DUV + 1], ctx[r, C_DUV + 2],
            ctx[r, C_DUV + 3], ctx[r, C_DP], ctx[r, C_DP + 1], ctx[r, C_DP + 2], ctx[r, C_DP + 3],
            ctx[r, C_DP + 4], ctx[r, C_DP + 5], ctx[r, C_PFW])


@njit(cache=True, inline="always")
def _box_uv(sf, r, q, box_min, box_max):
    # Return (u, v, dP/du xyz, dP/dv xyz) of hit r on box q, planar: each face is the unit square across its extent.
    ng, p = sf.ng, sf.p
    ux = uy = uz = vx = vy = vz = 0.0
    a0, a1, a2 = abs(ng[r, 0]), abs(ng[r, 1]), abs(ng[r, 2])
    axis = 0  # the first largest |ng| component (numpy.argmax)
    if a1 > a0:
        axis = 2 if a2 > a1 else 1
    elif a2 > a0:
        axis = 2
    au = (axis + 1) % 3
    av = (axis + 2) % 3
    size_u = box_max[q, au] - box_min[q, au]
    size_v = box_max[q, av] - box_min[q, av]
    u = (p[r, au] - box_min[q, au]) / size_u
    v = (p[r, av] - box_min[q, av]) / size_v
    if au == 0:
        ux = size_u
    elif au == 1:
        uy = size_u
    else:
        uz = size_u
    if av == 0:
        vx = size_v
    elif av == 1:
        vy = size_v
    else:
        vz = size_v
    return u, v, ux, uy, uz, vx, vy, vz


@njit(cache=True, inline="always")
def _mapping(geo, sf, r, mp, px, py, pz):
    # Return (u, v, dP/du xyz, dP/dv xyz, world_derivs) of hit r under mapping code mp at the object-space point
    # p; world_derivs: dP/du, dP/dv are in world space (mesh uvs), else in object space.
    obj_map, w2o, plane_u, plane_v, box_min, box_max, tris, verts, vuvs, has_uv = geo
    kr_ = sf.kind[r]
    q = sf.prim[r]
    u = 0.0
    v = 0.0
    ux = uy = uz = vx = vy = vz = 0.0
    planar_xy = False
    world_derivs = False
    if mp == M_UV:
        if kr_ == TRIANGLE:
            if has_uv[q]:
                world_derivs = True
                i0, i1, i2 = tris[q, 0], tris[q, 1], tris[q, 2]
                b1, b2 = sf.u[r], sf.v[r]
                b0 = 1.0 - b1 - b2
                u = vuvs[i0, 0] * b0 + vuvs[i1, 0] * b1 + vuvs[i2, 0] * b2
                v = vuvs[i0, 1] * b0 + vuvs[i1, 1] * b1 + vuvs[i2, 1] * b2
                ux, uy, uz, vx, vy, vz = triangle_derivatives1(
                    (verts[i0, 0], verts[i0, 1], verts[i0, 2]), (verts[i1, 0], verts[i1, 1], verts[i1, 2]),
                    (verts[i2, 0], verts[i2, 1], verts[i2, 2]), (vuvs[i0, 0], vuvs[i0, 1]), (vuvs[i1, 0], vuvs[i1, 1]),
                    (vuvs[i2, 0], vuvs[i2, 1]))
            else:  # a uv mapping on a mesh without uvs falls back to planar object (x, y)
                planar_xy = True
    elif mp == M_SPHERICAL:
        u, v, ux, uy, uz, vx, vy, vz = spherical1(px, py, pz)
    elif mp == M_CYLINDRICAL:
        u, v, ux, uy, uz, vx, vy, vz = cylindrical1(px, py, pz)
    elif mp == M_PLANAR:
        if kr_ == PLANE:
            ux, uy, uz = plane_u[q, 0], plane_u[q, 1], plane_u[q, 2]
            vx, vy, vz = plane_v[q, 0], plane_v[q, 1], plane_v[q, 2]
            u = px * ux + py * uy + pz * uz
            v = px * vx + py * vy + pz * vz
        elif kr_ == BOX:
            u, v, ux, uy, uz, vx, vy, vz = _box_uv(sf, r, q, box_min, box_max)
        elif kr_ == TRIANGLE or kr_ == SPHERE:
            planar_xy = True
    if planar_xy:
        u, v = _fin(px), _fin(py)
        ux, vy = 1.0, 1.0
    return u, v, ux, uy, uz, vx, vy, vz, world_derivs


@njit(cache=True, inline="always")
def _hit_context(sf, r, rays, j, geo, spread_r):
    # The texture context of hit r (ray j): (object-space point xyz, u, v, dP/du xyz, dP/dv xyz, the footprint's
    # two axes in uv du1, dv1, du2, dv2 and in object space x1 xyz, x2 xyz, the isotropic object-space width).
    w2o = geo[1]
    o = sf.obj[r]
    wx, wy, wz = sf.p[r, 0], sf.p[r, 1], sf.p[r, 2]
    px = w2o[o, 0, 0] * wx + w2o[o, 0, 1] * wy + w2o[o, 0, 2] * wz + w2o[o, 0, 3]
    py = w2o[o, 1, 0] * wx + w2o[o, 1, 1] * wy + w2o[o, 1, 2] * wz + w2o[o, 1, 3]
    pz = w2o[o, 2, 0] * wx + w2o[o, 2, 1] * wy + w2o[o, 2, 2] * wz + w2o[o, 2, 3]
    u, v, ux, uy, uz, vx, vy, vz, world_derivs = _mapping(geo, sf, r, geo[0][o], px, py, pz)
    # footprint: the ray cone's width at the path length, as two axes on the tangent plane
    ro, rd, ng = rays.o, rays.d, sf.ng
    ex, ey, ez = wx - ro[j, 0], wy - ro[j, 1], wz - ro[j, 2]
    dist = rays.dist[j] + math.sqrt(ex * ex + ey * ey + ez * ez)
    pfw = spread_r * dist
    g1x, g1y, g1z, g2x, g2y, g2z = footprint_axes1(rd[j, 0], rd[j, 1], rd[j, 2], ng[r, 0], ng[r, 1], ng[r, 2], pfw)
    x1x = w2o[o, 0, 0] * g1x + w2o[o, 0, 1] * g1y + w2o[o, 0, 2] * g1z
    x1y = w2o[o, 1, 0] * g1x + w2o[o, 1, 1] * g1y + w2o[o, 1, 2] * g1z
    x1z = w2o[o, 2, 0] * g1x + w2o[o, 2, 1] * g1y + w2o[o, 2, 2] * g1z
    x2x = w2o[o, 0, 0] * g2x + w2o[o, 0, 1] * g2y + w2o[o, 0, 2] * g2z
    x2y = w2o[o, 1, 0] * g2x + w2o[o, 1, 1] * g2y + w2o[o, 1, 2] * g2z
    x2z = w2o[o, 2, 0] * g2x + w2o[o, 2, 1] * g2y + w2o[o, 2, 2] * g2z
    if world_derivs:
        du1, dv1, du2, dv2 = uv_axes1(g1x, g1y, g1z, g2x, g2y, g2z, ux, uy, uz, vx, vy, vz)
    else:
        du1, dv1, du2, dv2 = uv_axes1(x1x, x1y, x1z, x2x, x2y, x2z, ux, uy, uz, vx, vy, vz)
    return (px, py, pz, u, v, ux, uy, uz, vx, vy, vz, du1, dv1, du2, dv2, x1x, x1y, x1z, x2x, x2y, x2z, pfw)


@njit(cache=True, inline="always")
def _record_context(ctx, r, c):
    # Write the context c of hit r into row r of ctx (CTX_RECORD), with the isotropic summary of its footprint.
    px, py, pz, u, v, ux, uy, uz, vx, vy, vz, du1, dv1, du2, dv2, x1x, x1y, x1z, x2x, x2y, x2z, pfw = c
    fp = aniso_setup(du1, dv1, du2, dv2, 0.0)[0]  # the isotropic summary, for the tests
    ctx[r, 0], ctx[r, 1], ctx[r, 2] = px, py, pz
    ctx[r, 3], ctx[r, 4] = u, v
    ctx[r, 5], ctx[r, 6], ctx[r, 7] = ux, uy, uz
    ctx[r, 8], ctx[r, 9], ctx[r, 10] = vx, vy, vz
    ctx[r, C_FP], ctx[r, C_PFW] = fp, pfw
    ctx[r, C_DUV], ctx[r, C_DUV + 1], ctx[r, C_DUV + 2], ctx[r, C_DUV + 3] = du1, dv1, du2, dv2
    ctx[r, C_DP], ctx[r, C_DP + 1], ctx[r, C_DP + 2] = x1x, x1y, x1z
    ctx[r, C_DP + 3], ctx[r, C_DP + 4], ctx[r, C_DP + 5] = x2x, x2y, x2z


@njit(cache=True, inline="always")
def _bump_setup(ints, floats, tb, c):
    # Where the four height samples of bump texture tb go at the context c (see each texture's
    # height_derivatives): (kind code, image centre u0, v0, width f (and fv, checkers), steps du, dv, MIP level,
    # solid textures' finite dP/du xyz, dP/dv xyz).
    u, v, ux, uy, uz, vx, vy, vz, du1, dv1, du2, dv2 = c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11], c[12], \
        c[13], c[14]
    b_u0 = b_v0 = b_f = b_fv = b_du = b_dv = b_lvl = 0.0
    bux = buy = buz = bvx = bvy = bvz = 0.0
    bcode = ints[tb, I_KIND]
    if bcode == K_IMAGE:  # central differences one texel of the selected level either side
        b_u0 = u * floats[tb, F_SU] + floats[tb, F_OU] if math.isfinite(u) else 0.0
        b_v0 = v * floats[tb, F_SV] + floats[tb, F_OV] if math.isfinite(v) else 0.0
        b_f = aniso_setup(du1 * floats[tb, F_SU], dv1 * floats[tb, F_SV], du2 * floats[tb, F_SU],
                          dv2 * floats[tb, F_SV], max(ints[tb, I_WIDTH], ints[tb, I_HEIGHT]))[0]
        step = 1.0
        if ints[tb, I_FILTER] == 2:  # the four samples share this MIP level
            b_lvl = _level_of(b_f, max(ints[tb, I_WIDTH], ints[tb, I_HEIGHT]), ints[tb, I_LUMN])
            step = 2.0 ** b_lvl
        b_du = step / ints[tb, I_WIDTH]
        b_dv = step / ints[tb, I_HEIGHT]
    elif bcode == K_UV_CHECKER:  # the checker box-filtered over max(footprint, 4% of a square) per axis
        b_f = max(_fin(math.sqrt(du1 * du1 + du2 * du2)), 0.04 / floats[tb, F_FREQ])
        b_fv = max(_fin(math.sqrt(dv1 * dv1 + dv2 * dv2)), 0.04 / floats[tb, F_FREQ])
        b_du = 0.5 * b_f
        b_dv = 0.5 * b_fv
    else:  # solid: 1% of the finest feature along dP/du and dP/dv
        bux, buy, buz, bvx, bvy, bvz = _fin(ux), _fin(uy), _fin(uz), _fin(vx), _fin(vy), _fin(vz)
        lu = math.sqrt(bux * bux + buy * buy + buz * buz)
        lv = math.sqrt(bvx * bvx + bvy * bvy + bvz * bvz)
        step = floats[tb, F_STEP]
        b_du = step / lu if lu > 0 else 0.0
        b_dv = step / lv if lv > 0 else 0.0
    return bcode, b_u0, b_v0, b_f, b_fv, b_du, b_dv, b_lvl, bux, buy, buz, bvx, bvy, bvz


@njit(cache=True, inline="always")
def _no_bump():
    # the bump set-up of a material without a bump map (never read)
    return np.int64(-1), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


@njit(cache=True, inline="always")
def _image_texels(tab, ti, uc, vc, lvl, probes, bump):
    # Return the colour of image texture ti filtered at (uc, vc), MIP level lvl (trilinear), averaged over the
    # probes = (count, major axis mu, mv): as image.lookup_aniso_kernel (colours) and image.lookup_kernel (bump).
    ints, texels, lev_off, lev_w, lev_h = tab[0], tab[3], tab[4], tab[5], tab[6]
    filt = ints[ti, I_FILTER]
    wrap = ints[ti, I_WRAP]
    nl_probe, mu, mv = probes
    lev0, nl = (ints[ti, I_LUM0], ints[ti, I_LUMN]) if bump else (ints[ti, I_RGB0], ints[ti, I_RGBN])
    c0 = c1 = c2 = 0.0
    l0 = 0
    t = 0.0
    nsteps = 1
    if filt == 2:
        l0 = int(np.floor(lvl))
        t = lvl - l0
        if l0 >= nl - 1:
            l0 = nl - 1
        elif t > 0.0:
            nsteps = 2
    inv_n = 1.0 / nl_probe
    for pr in range(nl_probe):
        po = (pr + 0.5) * inv_n - 0.5
        uu = _reduce(uc + po * mu, wrap)
        vv = _reduce(vc + po * mv, wrap)
        for st in range(nsteps):
            lev = lev0 + l0 + st
            wt = (1.0 if nsteps == 1 else (1.0 - t if st == 0 else t)) * inv_n
            w = lev_w[lev]
            h = lev_h[lev]
            off = lev_off[lev]
            if filt == 0:
                base = off + _nearest_index(vv, h, wrap) * w + _nearest_index(uu, w, wrap)
                c0 += wt * texels[base, 0]
                c1 += wt * texels[base, 1]
                c2 += wt * texels[base, 2]
            else:
                i0, i1, tx = _linear_indices(uu, w, wrap)
                j0, j1, ty = _linear_indices(vv, h, wrap)
                r0 = off + j0 * w
                r1 = off + j1 * w
                w00 = (1.0 - tx) * (1.0 - ty) * wt
                w10 = tx * (1.0 - ty) * wt
                w01 = (1.0 - tx) * ty * wt
                w11 = tx * ty * wt
                c0 += (w00 * texels[r0 + i0, 0] + w10 * texels[r0 + i1, 0]
                       + w01 * texels[r1 + i0, 0] + w11 * texels[r1 + i1, 0])
                c1 += (w00 * texels[r0 + i0, 1] + w10 * texels[r0 + i1, 1]
                       + w01 * texels[r1 + i0, 1] + w11 * texels[r1 + i1, 1])
                c2 += (w00 * texels[r0 + i0, 2] + w10 * texels[r0 + i1, 2]
                       + w01 * texels[r1 + i0, 2] + w11 * texels[r1 + i1, 2])
    return c0, c1, c2


@njit(cache=True, inline="always")
def _image_value(tab, ti, bump, s, c, bs):
    # Return the colour of image texture ti at the context c, or (bump) its height sample s of the bump set-up bs.
    ints, floats = tab[0], tab[1]
    if bump:
        b_u0, b_v0, b_du, b_dv = bs[1], bs[2], bs[5], bs[6]
        uc, vc = b_u0, b_v0
        if s == 0:
            uc = b_u0 + b_du
        elif s == 1:
            uc = b_u0 - b_du
        elif s == 2:
            vc = b_v0 + b_dv
        else:
            vc = b_v0 - b_dv
        return _image_texels(tab, ti, uc, vc, bs[7], (1, 0.0, 0.0), True)
    u, v, du1, dv1, du2, dv2 = c[3], c[4], c[11], c[12], c[13], c[14]
    su_, sv_ = floats[ti, F_SU], floats[ti, F_SV]
    uc = u * su_ + floats[ti, F_OU]
    vc = v * sv_ + floats[ti, F_OV]
    lvl = 0.0
    nl_probe = 1
    mu = mv = 0.0
    if ints[ti, I_FILTER] == 2:
        md = max(ints[ti, I_WIDTH], ints[ti, I_HEIGHT])
        f, nl_probe, mu, mv = aniso_setup(du1 * su_, dv1 * sv_, du2 * su_, dv2 * sv_, md)
        lvl = _level_of(f, md, ints[ti, I_RGBN])
    return _image_texels(tab, ti, uc, vc, lvl, (nl_probe, mu, mv), False)


@njit(cache=True, inline="always")
def _checker_value(floats, ti, bump, s, c, bs):
    # Return the value of uv checker ti at the context c, or (bump) its height sample s of the bump set-up bs.
    u, v = c[3], c[4]
    fq = floats[ti, F_FREQ]
    if bump:
        b_f, b_fv, b_du, b_dv = bs[3], bs[4], bs[5], bs[6]
        uu, vv = u, v
        if s == 0:
            uu = u + b_du
        elif s == 1:
            uu = u - b_du
        elif s == 2:
            vv = v + b_dv
        else:
            vv = v - b_dv
        return checker2(uu * fq, vv * fq, b_f * fq, b_fv * fq)
    du1, dv1, du2, dv2 = c[11], c[12], c[13], c[14]
    return min(max(checker2(u * fq, v * fq, math.sqrt(du1 * du1 + du2 * du2) * fq,
                            math.sqrt(dv1 * dv1 + dv2 * dv2) * fq), 0.0), 1.0)


@njit(cache=True, inline="always")
def _solid_value(tab, ti, code, bump, s, c, bs):
    # Return the value of solid texture ti (kind `code`) at the context c, or (bump) its height sample s of the
    # bump set-up bs (0 where the step along dP/du or dP/dv is 0).
    ints, floats, perms = tab[0], tab[1], tab[2]
    octaves = ints[ti, I_OCTAVES]
    px, py, pz = c[0], c[1], c[2]
    x1, x2 = (c[15], c[16], c[17]), (c[18], c[19], c[20])
    if not bump:
        return solid_value1(floats, perms, ti, code, octaves, (px, py, pz), x1, x2)
    b_du, b_dv, bux, buy, buz, bvx, bvy, bvz = bs[5], bs[6], bs[8], bs[9], bs[10], bs[11], bs[12], bs[13]
    val = 0.0
    if s == 0 and b_du > 0:
        val = solid_value1(floats, perms, ti, code, octaves, (px + b_du * bux, py + b_du * buy, pz + b_du * buz), x1, x2)
    elif s == 1 and b_du > 0:
        val = solid_value1(floats, perms, ti, code, octaves, (px - b_du * bux, py - b_du * buy, pz - b_du * buz), x1, x2)
    elif s == 2 and b_dv > 0:
        val = solid_value1(floats, perms, ti, code, octaves, (px + b_dv * bvx, py + b_dv * bvy, pz + b_dv * bvz), x1, x2)
    elif s == 3 and b_dv > 0:
        val = solid_value1(floats, perms, ti, code, octaves, (px - b_dv * bvx, py - b_dv * bvy, pz - b_dv * bvz), x1, x2)
    return val


@njit(cache=True, inline="always")
def _field(sh, r, e):
    # Return colour field e (kd, ks, ke, kr, kt) of hit r.
    a = sh[0] if e == 0 else (sh[1] if e == 1 else (sh[2] if e == 2 else (sh[3] if e == 3 else sh[4])))
    return a[r, 0], a[r, 1], a[r, 2]


@njit(cache=True, inline="always")
def _set_field(sh, r, e, c0, c1, c2):
    # Set colour field e (kd, ks, ke, kr, kt) of hit r.
    kd, ks, ke, kr, kt = sh
    if e == 0:
        kd[r, 0], kd[r, 1], kd[r, 2] = c0, c1, c2
    elif e == 1:
        ks[r, 0], ks[r, 1], ks[r, 2] = c0, c1, c2
    elif e == 2:
        ke[r, 0], ke[r, 1], ke[r, 2] = c0, c1, c2
    elif e == 3:
        kr[r, 0], kr[r, 1], kr[r, 2] = c0, c1, c2
    else:
        kt[r, 0], kt[r, 1], kt[r, 2] = c0, c1, c2


@njit(cache=True, inline="always")
def _lookup(tab, ti, bump, s, c, bs):
    # Return (kind code, value, colour) of texture ti at the context c, or (bump) of height sample s; a
    # procedural colour is the ramp colors[0] + value (colors[1] - colors[0]).
    ints, floats = tab[0], tab[1]
    code = ints[ti, I_KIND]
    c0 = c1 = c2 = 0.0
    if code == K_IMAGE:
        c0, c1, c2 = _image_value(tab, ti, bump, s, c, bs)
        val = c0
    elif code == K_UV_CHECKER:
        val = _checker_value(floats, ti, bump, s, c, bs)
    else:
        val = _solid_value(tab, ti, code, bump, s, c, bs)
    if code != K_IMAGE and not bump:
        c0 = floats[ti, F_C0] + val * (floats[ti, F_C1] - floats[ti, F_C0])
        c1 = floats[ti, F_C0 + 1] + val * (floats[ti, F_C1 + 1] - floats[ti, F_C0 + 1])
        c2 = floats[ti, F_C0 + 2] + val * (floats[ti, F_C1 + 2] - floats[ti, F_C0 + 2])
    return code, val, c0, c1, c2


@njit(cache=True, inline="always")
def _bump_normal(sf, r, rd, j, c, bs, h, floats, tb, bscale):
    # Bump the shading normal of hit r (ray j) by the height samples h = (h0, h1, h2, h3) of bump texture tb
    # (set-up bs, context c): Blinn's normal, bounded so the mirror direction stays above the surface.
    ns, ng = sf.ns, sf.ng
    h0, h1, h2, h3 = h
    bcode, b_du, b_dv = bs[0], bs[5], bs[6]
    if bcode == K_IMAGE:
        hu = (h0 - h1) / (2.0 * b_du) * floats[tb, F_SU]
        hv = (h2 - h3) / (2.0 * b_dv) * floats[tb, F_SV]
    elif bcode == K_UV_CHECKER:
        hu = (h0 - h1) / (2 * b_du)
        hv = (h2 - h3) / (2 * b_dv)
    else:
        hu = (h0 - h1) / (2.0 * b_du) if b_du > 0 else 0.0
        hv = (h2 - h3) / (2.0 * b_dv) if b_dv > 0 else 0.0
    bx, by, bz = blinn1(ns[r, 0], ns[r, 1], ns[r, 2], c[5], c[6], c[7], c[8], c[9], c[10], hu, hv, bscale)
    ns[r, 0], ns[r, 1], ns[r, 2] = bound1(bx, by, bz, ng[r, 0], ng[r, 1], ng[r, 2], -rd[j, 0], -rd[j, 1], -rd[j, 2],
                                          0.01)


@njit(cache=True)
def texture_stage_kernel(sf, rays, idx, geo, mats, tab, spread, sh, counts, ctx, ctx_mode, spread_out):
    """Texture and bump every hit whose material needs it, in one pass; edits `sh` and ``sf.ns`` in place.

    Parameters
    ----------
    sf : the m hits' Surface record: p, ng, ns (m, 3) float64 C-contiguous (``ns`` is bumped in place), mat,
        obj, kind, prim (m,), u, v (m,) float64 barycentrics
    rays : the Rays record (o, d (n, 3) and dist (n,) are read); idx : (m,) int64 ray of each hit
    geo : (obj_mapping (o,), world_to_object (o, 4, 4), plane_u, plane_v (planes, 3), box_min, box_max
        (boxes, 3), triangles (t, 3) int64, vertices (v, 3), vertex_uvs (v, 2), tri_has_uv (t,) bool)
    mats : (tex (materials, 5) int64, bump_tex (materials,) int64, bump_scale (materials,) float64)
    tab : :meth:`TextureTable.arrays`
    spread : (m,) float64 width per unit distance of each hit's ray cone (renderer.surface.sample_spread)
    sh : the Shading record (kd, ks, ke, kr, kt (m, 3) float64 C-contiguous): textured fields are overwritten
    counts : (3,) int64, incremented by [textured hits, texture lookups, bump lookups]
    ctx : (m, N_CTX) float64 texture contexts (columns ``C_*``), or (0, N_CTX) with CTX_COMPUTE
    ctx_mode : CTX_COMPUTE (compute the contexts), CTX_RECORD (compute and write them to `ctx`) or
        CTX_GIVEN (read them from `ctx`, for tests that feed arbitrary contexts)
    spread_out : (m,) float64 or (0,): where given, the relative spread of the diffuse texture's luminance over
        each hit's footprint, sqrt(E[Y^2] - E[Y]^2) / E[Y] (:func:`checker_spread`; 0 where the diffuse
        colour is not a checker): what one filtered lookup hides of the detail under it
    """
    mtex, mbump, mbscale = mats
    ints, floats = tab[0], tab[1]
    nf = mtex.shape[1]
    for r in range(sf.p.shape[0]):
        mi = sf.mat[r]
        tb = mbump[mi]
        need = tb >= 0
        for k in range(nf):
            if mtex[mi, k] >= 0:
                need = True
        if not need:
            continue
        counts[0] += 1
        j = idx[r]
        # the texture context: object-space point, uv, dP/du, dP/dv, footprints
        if ctx_mode == CTX_GIVEN:
            c = _given_context(ctx, r)
        else:
            c = _hit_context(sf, r, rays, j, geo, spread[r])
            if ctx_mode == CTX_RECORD:
                _record_context(ctx, r, c)
        bs = _bump_setup(ints, floats, tb, c) if tb >= 0 else _no_bump()
        # lookups: the colour fields, then the four height samples of the bump map
        h0 = h1 = h2 = h3 = 0.0
        ne = nf + 4 if tb >= 0 else nf
        for e in range(ne):
            bump = e >= nf
            s = e - nf
            if bump:
                ti = tb
            else:
                ti = mtex[mi, e]
                if ti < 0:
                    continue
                dup = -1
                for k2 in range(e):
                    if mtex[mi, k2] == ti:
                        dup = k2
                        break
                if dup >= 0:  # the same texture as an earlier field: copy its colour
                    c0, c1, c2 = _field(sh, r, dup)
                    _set_field(sh, r, e, c0, c1, c2)
                    continue
                counts[1] += 1
            code, val, c0, c1, c2 = _lookup(tab, ti, bump, s, c, bs)
            if bump:
                if s == 0:
                    h0 = val
                elif s == 1:
                    h1 = val
                elif s == 2:
                    h2 = val
                else:
                    h3 = val
                continue
            if e == 0 and spread_out.shape[0] > 0 and (code == K_UV_CHECKER or code == K_OBJECT_CHECKER):
                spread_out[r] = checker_spread(val, floats[ti, F_C0], floats[ti, F_C0 + 1], floats[ti, F_C0 + 2],
                                               floats[ti, F_C1], floats[ti, F_C1 + 1], floats[ti, F_C1 + 2])
            _set_field(sh, r, e, c0, c1, c2)
        if tb >= 0:
            counts[2] += 1
            _bump_normal(sf, r, rays.d, j, c, bs, (h0, h1, h2, h3), floats, tb, mbscale[mi])


# --------------------------------------------------------------------------- array loops (tests)


@njit(cache=True)
def mapping_kernel(code, p, uv, dpdu, dpdv):
    """Spherical (code 1) or cylindrical (3) mapping of points p (n, 3) into uv (n, 2), dpdu, dpdv (n, 3)."""
    for r in range(p.shape[0]):
        if code == M_SPHERICAL:
            c = spherical1(p[r, 0], p[r, 1], p[r, 2])
        else:
            c = cylindrical1(p[r, 0], p[r, 1], p[r, 2])
        uv[r, 0], uv[r, 1] = c[0], c[1]
        dpdu[r, 0], dpdu[r, 1], dpdu[r, 2] = c[2], c[3], c[4]
        dpdv[r, 0], dpdv[r, 1], dpdv[r, 2] = c[5], c[6], c[7]


@njit(cache=True)
def triangle_derivatives_kernel(p0, p1, p2, uv0, uv1, uv2, dpdu, dpdv):
    """Mogenet derivatives of n triangles (p (n, 3), uv (n, 2)) into dpdu, dpdv (n, 3)."""
    for r in range(p0.shape[0]):
        c = triangle_derivatives1((p0[r, 0], p0[r, 1], p0[r, 2]), (p1[r, 0], p1[r, 1], p1[r, 2]),
                                  (p2[r, 0], p2[r, 1], p2[r, 2]), (uv0[r, 0], uv0[r, 1]), (uv1[r, 0], uv1[r, 1]),
                                  (uv2[r, 0], uv2[r, 1]))
        dpdu[r, 0], dpdu[r, 1], dpdu[r, 2] = c[0], c[1], c[2]
        dpdv[r, 0], dpdv[r, 1], dpdv[r, 2] = c[3], c[4], c[5]


@njit(cache=True)
def bump_kernel(n, dpdu, dpdv, hu, hv, scale, ng, wo, out):
    """out = bound_shading_normal(blinn_normal(n, dpdu, dpdv, hu, hv, scale), ng, wo), all (k, 3) / (k,)."""
    for r in range(n.shape[0]):
        b = blinn1(n[r, 0], n[r, 1], n[r, 2], dpdu[r, 0], dpdu[r, 1], dpdu[r, 2], dpdv[r, 0], dpdv[r, 1],
                   dpdv[r, 2], hu[r], hv[r], scale[r])
        out[r, 0], out[r, 1], out[r, 2] = bound1(b[0], b[1], b[2], ng[r, 0], ng[r, 1], ng[r, 2], wo[r, 0],
                                                 wo[r, 1], wo[r, 2], 0.01)
