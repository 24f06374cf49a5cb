"""The texture stage as one compiled loop: a scene's textures packed into a table, then per hit the
mapping, the footprint, every textured colour field and the bumped shading normal.

:func:`build_table` packs compiled textures (the classes of :mod:`.image` and
:mod:`.procedural`) into flat arrays (:class:`TextureTable`): a kind code per
texture, an int and a float parameter row, the noise lattices and the MIP
pyramids of all image textures concatenated (levels addressed by global level
index, as :func:`renderer.textures.image.lookup_kernel` addresses one pyramid).
:func:`texture_stage_kernel` then makes one pass over the hits; it computes the
same quantities as the numpy implementations it replaces, which stay as the
tests' oracles:

* the texture context (``renderer.surface.texture_context``): object-space
  point, uv per mapping (:mod:`.mapping`, Mogenet triangle derivatives of
  :func:`.bump.triangle_derivatives`, plane axes, box faces), dP/du, dP/dv, the
  uv footprint and the object-space footprint width;
* colours: ``CompiledTexture.color`` of every kind (image nearest / bilinear /
  trilinear with repeat / clamp / mirror wrapping, box-filtered checkers, noise,
  turbulence, wood, marble);
* bump: ``CompiledTexture.height_derivatives``, :func:`.bump.blinn_normal`
  (``project=True``) and :func:`.bump.bound_shading_normal` (``cos_min=0.01``).

The results agree with the numpy path to rounding (the transcendental functions
of numpy and of LLVM may differ in the last bit); nothing is NaN for finite hits.

The small ``*_kernel`` loops at the end run single pieces over arrays, for the
tests that compare them with the numpy oracles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from renderer.wavefront import BOX, PLANE, SPHERE, TRIANGLE

from .image import ImageTextureData, _level_of, _linear_indices, _nearest_index, _reduce
from .noise import noise3, turbulence3, turbulence3_aa, wood3, marble3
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

TWO_PI = 2.0 * math.pi


@dataclass
class TextureTable:
    """A scene's textures as flat arrays for :func:`texture_stage_kernel`, t textures.

    ints : (t, N_INT) int64 kind code and integer parameters (columns ``I_*``)
    floats : (t, N_FLOAT) float64 colours, transform and scalar parameters (columns ``F_*``)
    perms : (t, 512) int32 noise lattices (zeros for textures without one)
    rgb : (texels, 3) float32 all RGB MIP levels; rgb_off, rgb_w, rgb_h : (levels,) int64 per level
    lum : (texels, 1) float32 all luminance MIP levels; lum_off, lum_w, lum_h : (levels,) int64
    """

    ints: np.ndarray
    floats: np.ndarray
    perms: np.ndarray
    rgb: np.ndarray
    rgb_off: np.ndarray
    rgb_w: np.ndarray
    rgb_h: np.ndarray
    lum: np.ndarray
    lum_off: np.ndarray
    lum_w: np.ndarray
    lum_h: np.ndarray

    def arrays(self) -> tuple:
        """Return the table as the tuple the kernels take."""
        return (self.ints, self.floats, self.perms, self.rgb, self.rgb_off, self.rgb_w, self.rgb_h,
                self.lum, self.lum_off, self.lum_w, self.lum_h)


class _Pyramids:
    """Concatenates MIP pyramids; returns each one's first global level index."""

    def __init__(self, channels: int):
        self.channels = channels
        self.data: list[np.ndarray] = []
        self.off: list[np.ndarray] = []
        self.w: list[np.ndarray] = []
        self.h: list[np.ndarray] = []
        self.texels = 0
        self.levels = 0

    def add(self, pyr) -> tuple[int, int]:
        first = self.levels
        self.data.append(pyr.data)
        self.off.append(pyr.offsets + self.texels)
        self.w.append(pyr.widths)
        self.h.append(pyr.heights)
        self.texels += pyr.data.shape[0]
        self.levels += pyr.nlevels
        return first, pyr.nlevels

    def arrays(self):
        if not self.data:
            return (np.zeros((1, self.channels), np.float32), np.zeros(1, np.int64), np.ones(1, np.int64),
                    np.ones(1, np.int64))
        return (np.ascontiguousarray(np.concatenate(self.data), dtype=np.float32),
                np.concatenate(self.off).astype(np.int64), np.concatenate(self.w).astype(np.int64),
                np.concatenate(self.h).astype(np.int64))


def _solid_floats(row: np.ndarray, tex) -> None:
    row[F_A:F_A + 9] = np.asarray(tex.A, np.float64).reshape(9)
    row[F_B:F_B + 3] = tex.b
    row[F_FWSCALE] = tex._fw_scale
    row[F_STEP] = tex._step


def build_table(textures, color_used, bump_used) -> TextureTable | None:
    """Return the TextureTable of `textures` (a CompiledScene's list), or None if one is of an unknown class.

    `color_used` / `bump_used` : sets of texture indices looked up as a colour / as a bump map;
    only those image textures build their RGB / luminance pyramids.
    """
    t = len(textures)
    ints = np.zeros((max(t, 1), N_INT), np.int64)
    floats = np.zeros((max(t, 1), N_FLOAT), np.float64)
    perms = np.zeros((max(t, 1), 512), np.int32)
    rgb, lum = _Pyramids(3), _Pyramids(1)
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
                ir[I_RGB0], ir[I_RGBN] = rgb.add(tex.rgb_pyramid)
            if i in bump_used:
                ir[I_LUM0], ir[I_LUMN] = lum.add(tex.lum_pyramid)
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
    ra, la = rgb.arrays(), lum.arrays()
    return TextureTable(ints, floats, perms, *ra, *la)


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
def triangle_derivatives1(p0x, p0y, p0z, p1x, p1y, p1z, p2x, p2y, p2z, u0, v0, u1, v1, u2, v2):
    """Mogenet's (dpdu xyz, dpdv xyz) of one triangle; see :func:`renderer.textures.bump.triangle_derivatives`."""
    p0x, p0y, p0z, p1x, p1y, p1z = _fin(p0x), _fin(p0y), _fin(p0z), _fin(p1x), _fin(p1y), _fin(p1z)
    p2x, p2y, p2z = _fin(p2x), _fin(p2y), _fin(p2z)
    u0, v0, u1, v1, u2, v2 = _fin(u0), _fin(v0), _fin(u1), _fin(v1), _fin(u2), _fin(v2)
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
def _context(r, p, ng, obj, kind, prim, bu, bv, ro, rd, rdist, j, geo, pixel_spread):
    # the TextureContext of hit r (ray j): p_obj xyz, u, v, dpdu xyz, dpdv xyz, footprint, p_footprint
    obj_map, w2o, plane_u, plane_v, box_min, box_max, tris, verts, vuvs, has_uv = geo
    o = obj[r]
    k = kind[r]
    q = prim[r]
    wx, wy, wz = p[r, 0], p[r, 1], p[r, 2]
    px = w2o[o, 0, 0] * wx + w2o[o, 0, 1] * wy + w2o[o, 0, 2] * wz + w2o[o, 0, 3]
    py = w2o[o, 1, 0] * wx + w2o[o, 1, 1] * wy + w2o[o, 1, 2] * wz + w2o[o, 1, 3]
    pz = w2o[o, 2, 0] * wx + w2o[o, 2, 1] * wy + w2o[o, 2, 2] * wz + w2o[o, 2, 3]
    mp = obj_map[o]
    u = v = 0.0
    ux = uy = uz = vx = vy = vz = 0.0
    planar_xy = False
    if mp == M_UV:
        if k == TRIANGLE:
            if has_uv[q]:
                i0, i1, i2 = tris[q, 0], tris[q, 1], tris[q, 2]
                b1, b2 = bu[r], bv[r]
                b0 = 1.0 - b1 - b2
                u = vuvs[i0, 0] * b0 + vuvs[i1, 0] * b1 + vuvs[i2, 0] * b2
                v = vuvs[i0, 1] * b0 + vuvs[i1, 1] * b1 + vuvs[i2, 1] * b2
                ux, uy, uz, vx, vy, vz = triangle_derivatives1(
                    verts[i0, 0], verts[i0, 1], verts[i0, 2], verts[i1, 0], verts[i1, 1], verts[i1, 2],
                    verts[i2, 0], verts[i2, 1], verts[i2, 2], vuvs[i0, 0], vuvs[i0, 1], vuvs[i1, 0], vuvs[i1, 1],
                    vuvs[i2, 0], vuvs[i2, 1])
            else:  # a uv mapping on a mesh without uvs falls back to planar object (x, y)
                planar_xy = True
    elif mp == M_SPHERICAL:
        u, v, ux, uy, uz, vx, vy, vz = spherical1(px, py, pz)
    elif mp == M_CYLINDRICAL:
        u, v, ux, uy, uz, vx, vy, vz = cylindrical1(px, py, pz)
    elif mp == M_PLANAR:
        if k == PLANE:
            ux, uy, uz = plane_u[q, 0], plane_u[q, 1], plane_u[q, 2]
            vx, vy, vz = plane_v[q, 0], plane_v[q, 1], plane_v[q, 2]
            u = px * ux + py * uy + pz * uz
            v = px * vx + py * vy + pz * vz
        elif k == BOX:
            a0, a1, a2 = abs(ng[r, 0]), abs(ng[r, 1]), abs(ng[r, 2])
            axis = 0
            if a1 > a0:
                axis = 1
                if a2 > a1:
                    axis = 2
            elif a2 > a0:
                axis = 2
            au = (axis + 1) % 3
            av = (axis + 2) % 3
            su = box_max[q, au] - box_min[q, au]
            sv = box_max[q, av] - box_min[q, av]
            u = (p[r, au] - box_min[q, au]) / su
            v = (p[r, av] - box_min[q, av]) / sv
            if au == 0:
                ux = su
            elif au == 1:
                uy = su
            else:
                uz = su
            if av == 0:
                vx = sv
            elif av == 1:
                vy = sv
            else:
                vz = sv
        elif k == TRIANGLE or k == SPHERE:
            planar_xy = True
    if planar_xy:
        u, v = _fin(px), _fin(py)
        ux, vy = 1.0, 1.0
    # footprint
    dx, dy, dz = rd[j, 0], rd[j, 1], rd[j, 2]
    ex, ey, ez = wx - ro[j, 0], wy - ro[j, 1], wz - ro[j, 2]
    dist = rdist[j] + math.sqrt(ex * ex + ey * ey + ez * ez)
    width = 0.5 * pixel_spread * dist
    cos = abs(dx * ng[r, 0] + dy * ng[r, 1] + dz * ng[r, 2])
    width_obj = width / max(cos, 1e-3)
    lu = math.sqrt(ux * ux + uy * uy + uz * uz)
    lv = math.sqrt(vx * vx + vy * vy + vz * vz)
    scale_uv = math.sqrt(max(lu * lv, 1e-300))
    fp = width_obj / scale_uv if scale_uv > 1e-300 else 0.0
    return px, py, pz, u, v, ux, uy, uz, vx, vy, vz, fp, width


@njit(cache=True, inline="always")
def _image_at(data, offs, ws, hs, lev0, nl, u, v, fp, filt, wrap):
    # filtered lookup (channels 0..2; channel 0 only for 1-channel data) at uv' = (u, v), footprint fp
    # in uv' units, of the pyramid whose levels are lev0 .. lev0 + nl - 1; as image.lookup_kernel
    nc = data.shape[1]
    u = _reduce(u, wrap)
    v = _reduce(v, wrap)
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    l0 = 0
    t = 0.0
    nsteps = 1
    if filt == 2:
        lv = _level_of(fp, max(ws[lev0], hs[lev0]), nl)
        l0 = int(np.floor(lv))
        t = lv - l0
        if l0 >= nl - 1:
            l0 = nl - 1
        elif t > 0.0:
            nsteps = 2
    for s in range(nsteps):
        lev = lev0 + l0 + s
        wt = 1.0 if nsteps == 1 else (1.0 - t if s == 0 else t)
        w = ws[lev]
        h = hs[lev]
        off = offs[lev]
        if filt == 0:
            base = off + _nearest_index(v, h, wrap) * w + _nearest_index(u, w, wrap)
            a0 += wt * data[base, 0]
            if nc > 1:
                a1 += wt * data[base, 1]
                a2 += wt * data[base, 2]
        else:
            i0, i1, tx = _linear_indices(u, w, wrap)
            j0, j1, ty = _linear_indices(v, h, wrap)
            r0 = off + j0 * w
            r1 = off + j1 * w
            w00 = (1.0 - tx) * (1.0 - ty) * wt
            w10 = tx * (1.0 - ty) * wt
            w01 = (1.0 - tx) * ty * wt
            w11 = tx * ty * wt
            a0 += (w00 * data[r0 + i0, 0] + w10 * data[r0 + i1, 0] + w01 * data[r1 + i0, 0] + w11 * data[r1 + i1, 0])
            if nc > 1:
                a1 += (w00 * data[r0 + i0, 1] + w10 * data[r0 + i1, 1]
                       + w01 * data[r1 + i0, 1] + w11 * data[r1 + i1, 1])
                a2 += (w00 * data[r0 + i0, 2] + w10 * data[r0 + i1, 2]
                       + w01 * data[r1 + i0, 2] + w11 * data[r1 + i1, 2])
    return a0, a1, a2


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
def checker2(x, y, w):
    """Box-filtered checker parity of (x, y) over width w; as procedural.checker_value for 2 coords."""
    w = _width(w)
    a = _square_mean(_fin(x), w)
    d = _square_mean(_fin(y), w)
    return a + d - 2.0 * a * d


@njit(cache=True)
def checker3(x, y, z, w):
    """Box-filtered checker parity of (x, y, z) over width w; as procedural.checker_value for 3 coords."""
    w = _width(w)
    a = _square_mean(_fin(x), w)
    d = _square_mean(_fin(y), w)
    a = a + d - 2.0 * a * d
    d = _square_mean(_fin(z), w)
    return a + d - 2.0 * a * d


@njit(cache=True, inline="always")
def _solid_value(code, ir, fr, perm, px, py, pz, p_fw):
    # value in [0, 1] of a solid texture at object point p with object-space footprint p_fw (_Solid.value_at)
    qx = px * fr[F_A + 0] + py * fr[F_A + 1] + pz * fr[F_A + 2] + fr[F_B + 0]
    qy = px * fr[F_A + 3] + py * fr[F_A + 4] + pz * fr[F_A + 5] + fr[F_B + 1]
    qz = px * fr[F_A + 6] + py * fr[F_A + 7] + pz * fr[F_A + 8] + fr[F_B + 2]
    fw = p_fw * fr[F_FWSCALE]
    if code == K_NOISE:
        f = fr[F_FREQ]
        t = _width(fw * f)
        k = 1.0
        if t > 0.25:
            k = max(0.0, 2.0 - 4.0 * t)
        val = 0.5 * ((k * noise3(qx * f, qy * f, qz * f, perm) if k > 0.0 else 0.0) + 1.0)
    elif code == K_TURBULENCE:
        f = fr[F_FREQ]
        val = turbulence3_aa(qx * f, qy * f, qz * f, perm, ir[I_OCTAVES], fr[F_LAM], fr[F_OMEGA], _width(fw * f))
    elif code == K_WOOD:
        val = wood3(qx, qy, qz, perm, fr[F_BANDS], fr[F_AMOUNT], fr[F_FREQ], ir[I_OCTAVES], _width(fw))
    elif code == K_MARBLE:
        val = marble3(qx, qy, qz, perm, fr[F_BANDS], fr[F_AMOUNT], fr[F_FREQ], ir[I_OCTAVES], _width(fw))
    else:  # K_OBJECT_CHECKER
        f = fr[F_FREQ]
        val = checker3(qx * f, qy * f, qz * f, fw * f)
    return min(max(val, 0.0), 1.0)


@njit(cache=True, inline="always")
def _color(tab, ti, px, py, pz, u, v, fp, p_fw):
    # CompiledTexture.color of texture ti at one hit: (r, g, b)
    ints, floats, perms, rgb, rgb_off, rgb_w, rgb_h, lum, lum_off, lum_w, lum_h = tab
    ir = ints[ti]
    fr = floats[ti]
    code = ir[I_KIND]
    if code == K_IMAGE:
        return _image_at(rgb, rgb_off, rgb_w, rgb_h, ir[I_RGB0], ir[I_RGBN], u * fr[F_SU] + fr[F_OU],
                         v * fr[F_SV] + fr[F_OV], fp * fr[F_FSCALE], ir[I_FILTER], ir[I_WRAP])
    if code == K_UV_CHECKER:
        f = fr[F_FREQ]
        t = min(max(checker2(u * f, v * f, fp * f), 0.0), 1.0)
    else:
        t = _solid_value(code, ir, fr, perms[ti], px, py, pz, p_fw)
    return (fr[F_C0] + t * (fr[F_C1] - fr[F_C0]), fr[F_C0 + 1] + t * (fr[F_C1 + 1] - fr[F_C0 + 1]),
            fr[F_C0 + 2] + t * (fr[F_C1 + 2] - fr[F_C0 + 2]))


@njit(cache=True, inline="always")
def _height(tab, ti, px, py, pz, u, v, ux, uy, uz, vx, vy, vz, fp, p_fw):
    # CompiledTexture.height_derivatives of texture ti at one hit: (h_u, h_v)
    ints, floats, perms, rgb, rgb_off, rgb_w, rgb_h, lum, lum_off, lum_w, lum_h = tab
    ir = ints[ti]
    fr = floats[ti]
    code = ir[I_KIND]
    if code == K_IMAGE:
        su, sv = fr[F_SU], fr[F_SV]
        up = u * su + fr[F_OU] if math.isfinite(u) else 0.0
        vp = v * sv + fr[F_OV] if math.isfinite(v) else 0.0
        f = fp * fr[F_FSCALE]
        lev0, nl, filt, wrap = ir[I_LUM0], ir[I_LUMN], ir[I_FILTER], ir[I_WRAP]
        w, h = ir[I_WIDTH], ir[I_HEIGHT]
        step = 1.0
        if filt == 2:
            step = 2.0 ** _level_of(f, max(w, h), nl)
        du = step / w
        dv = step / h
        a = _image_at(lum, lum_off, lum_w, lum_h, lev0, nl, up + du, vp, f, filt, wrap)[0]
        b = _image_at(lum, lum_off, lum_w, lum_h, lev0, nl, up - du, vp, f, filt, wrap)[0]
        c = _image_at(lum, lum_off, lum_w, lum_h, lev0, nl, up, vp + dv, f, filt, wrap)[0]
        d = _image_at(lum, lum_off, lum_w, lum_h, lev0, nl, up, vp - dv, f, filt, wrap)[0]
        return (a - b) / (2.0 * du) * su, (c - d) / (2.0 * dv) * sv
    if code == K_UV_CHECKER:
        f = fr[F_FREQ]
        w = max(fp if math.isfinite(fp) else 0.0, 0.04 / f)
        d = 0.5 * w
        a = checker2((u + d) * f, v * f, w * f)
        b = checker2((u - d) * f, v * f, w * f)
        c = checker2(u * f, (v + d) * f, w * f)
        e = checker2(u * f, (v - d) * f, w * f)
        return (a - b) / (2 * d), (c - e) / (2 * d)
    perm = perms[ti]
    step = fr[F_STEP]
    ux, uy, uz, vx, vy, vz = _fin(ux), _fin(uy), _fin(uz), _fin(vx), _fin(vy), _fin(vz)
    lu = math.sqrt(ux * ux + uy * uy + uz * uz)
    lv = math.sqrt(vx * vx + vy * vy + vz * vz)
    hu = 0.0
    hv = 0.0
    du = step / lu if lu > 0 else 0.0
    dv = step / lv if lv > 0 else 0.0
    if du > 0:
        a = _solid_value(code, ir, fr, perm, px + du * ux, py + du * uy, pz + du * uz, p_fw)
        b = _solid_value(code, ir, fr, perm, px - du * ux, py - du * uy, pz - du * uz, p_fw)
        hu = (a - b) / (2.0 * du)
    if dv > 0:
        a = _solid_value(code, ir, fr, perm, px + dv * vx, py + dv * vy, pz + dv * vz, p_fw)
        b = _solid_value(code, ir, fr, perm, px - dv * vx, py - dv * vy, pz - dv * vz, p_fw)
        hv = (a - b) / (2.0 * dv)
    return hu, hv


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


@njit(cache=True)
def texture_stage_kernel(p, ng, ns, mat, obj, kind, prim, bu, bv, ro, rd, rdist, idx, geo, mats, tab,
                         pixel_spread, vals, counts):
    """Texture and bump every hit whose material needs it, in one pass; edits `vals` and `ns` in place.

    Parameters
    ----------
    p, ng, ns : (m, 3) float64 hit points, geometric and shading normals (``ns`` is bumped in place)
    mat, obj, kind, prim : (m,) material, object, primitive kind and index; bu, bv : (m,) float64 barycentrics
    ro, rd : (n, 3) float64 ray origins and directions; rdist : (n,) path lengths; idx : (m,) ray of each hit
    geo : (obj_mapping (o,), world_to_object (o, 4, 4), plane_u, plane_v (planes, 3), box_min, box_max
        (boxes, 3), triangles (t, 3) int64, vertices (v, 3), vertex_uvs (v, 2), tri_has_uv (t,) bool)
    mats : (tex (materials, 5) int64, bump_tex (materials,) int64, bump_scale (materials,) float64)
    tab : :meth:`TextureTable.arrays`
    pixel_spread : float, the camera's pixel width per unit distance
    vals : 5-tuple of (m, 3) float64 kd, ks, ke, kr, kt; textured fields are overwritten
    counts : (3,) int64, incremented by [textured hits, texture lookups, bump lookups]
    """
    mtex, mbump, mbscale = mats
    nf = mtex.shape[1]
    for r in range(p.shape[0]):
        mi = mat[r]
        tb = mbump[mi]
        need = tb >= 0
        for k in range(nf):
            if mtex[mi, k] >= 0:
                need = True
        if not need:
            continue
        counts[0] += 1
        j = idx[r]
        px, py, pz, u, v, ux, uy, uz, vx, vy, vz, fp, pfw = _context(r, p, ng, obj, kind, prim, bu, bv, ro, rd,
                                                                     rdist, j, geo, pixel_spread)
        for k in range(nf):
            ti = mtex[mi, k]
            if ti < 0:
                continue
            dup = -1
            for k2 in range(k):
                if mtex[mi, k2] == ti:
                    dup = k2
                    break
            out = vals[k]
            if dup >= 0:
                src = vals[dup]
                out[r, 0], out[r, 1], out[r, 2] = src[r, 0], src[r, 1], src[r, 2]
                continue
            counts[1] += 1
            out[r, 0], out[r, 1], out[r, 2] = _color(tab, ti, px, py, pz, u, v, fp, pfw)
        if tb >= 0:
            counts[2] += 1
            hu, hv = _height(tab, tb, px, py, pz, u, v, ux, uy, uz, vx, vy, vz, fp, pfw)
            bx, by, bz = blinn1(ns[r, 0], ns[r, 1], ns[r, 2], ux, uy, uz, vx, vy, vz, hu, hv, mbscale[mi])
            ns[r, 0], ns[r, 1], ns[r, 2] = bound1(bx, by, bz, ng[r, 0], ng[r, 1], ng[r, 2],
                                                  -rd[j, 0], -rd[j, 1], -rd[j, 2], 0.01)


# --------------------------------------------------------------------------- array loops (tests)


@njit(cache=True)
def context_kernel(p, ng, obj, kind, prim, bu, bv, ro, rd, rdist, idx, geo, pixel_spread,
                   p_obj, uv, dpdu, dpdv, footprint, p_footprint):
    """Fill the TextureContext arrays ((m, 3) p_obj, dpdu, dpdv; (m, 2) uv; (m,) footprints) of m hits."""
    for r in range(p.shape[0]):
        c = _context(r, p, ng, obj, kind, prim, bu, bv, ro, rd, rdist, idx[r], geo, pixel_spread)
        p_obj[r, 0], p_obj[r, 1], p_obj[r, 2] = c[0], c[1], c[2]
        uv[r, 0], uv[r, 1] = c[3], c[4]
        dpdu[r, 0], dpdu[r, 1], dpdu[r, 2] = c[5], c[6], c[7]
        dpdv[r, 0], dpdv[r, 1], dpdv[r, 2] = c[8], c[9], c[10]
        footprint[r], p_footprint[r] = c[11], c[12]


@njit(cache=True)
def color_kernel(tab, ti, p, uv, footprint, p_footprint, out):
    """out[k] = colour (3,) of texture ti at a context (p (n, 3), uv (n, 2), footprints (n,))."""
    for r in range(p.shape[0]):
        out[r, 0], out[r, 1], out[r, 2] = _color(tab, ti, p[r, 0], p[r, 1], p[r, 2], uv[r, 0], uv[r, 1],
                                                 footprint[r], p_footprint[r])


@njit(cache=True)
def height_kernel(tab, ti, p, uv, dpdu, dpdv, footprint, p_footprint, hu, hv):
    """hu[k], hv[k] = height derivatives of texture ti at a context (as color_kernel, plus dpdu, dpdv (n, 3))."""
    for r in range(p.shape[0]):
        hu[r], hv[r] = _height(tab, ti, p[r, 0], p[r, 1], p[r, 2], uv[r, 0], uv[r, 1], dpdu[r, 0], dpdu[r, 1],
                               dpdu[r, 2], dpdv[r, 0], dpdv[r, 1], dpdv[r, 2], footprint[r], p_footprint[r])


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
        c = triangle_derivatives1(p0[r, 0], p0[r, 1], p0[r, 2], p1[r, 0], p1[r, 1], p1[r, 2], p2[r, 0], p2[r, 1],
                                  p2[r, 2], uv0[r, 0], uv0[r, 1], uv1[r, 0], uv1[r, 1], uv2[r, 0], uv2[r, 1])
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
