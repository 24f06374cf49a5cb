"""Light sampling: shadow-ray candidates and their unshadowed contributions, in one numba kernel.

For every hit and every light sample the kernel computes the direction to the
light, the classic shading term ``color * (diffuse * N.L + specular * (R.V)^n)``
(with the light's falloff), and the shadow ray that decides its visibility.  The
integrator then answers all shadow rays of a wavefront with one occlusion query
and adds the visible contributions.  Fusing sampling and shading into one
compiled loop avoids the dozen full-size temporary arrays per light sample that
the numpy formulation needs (it was the largest cost in profiles of scenes with
area lights).

Lights:

* point: position, colour, falloff none or inverse_square.
* directional: the direction the light travels; no falloff.
* area (a sphere): ``samples`` stratified points on the cone of directions the
  sphere subtends (uniform in solid angle), each carrying ``colour / samples``;
  below the first bounce one sample per hit.  A point inside the sphere sees it
  as a point light at its centre.

Random numbers follow :mod:`renderer.sampling` exactly (the same splitmix-based
hash of the ray key and a dimension), so results do not depend on batching.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .jit import njit
from .powers import power, whole_exponent
from .sampling import Dim
from .sampling_kernels import basis as _basis
from .sampling_kernels import cos_sin_2pi as _cos_sin_2pi
from .sampling_kernels import uniform as _uniform
from .sobol import DimPair
from .sobol import sample_2d_seeded, seeds

T_INF = 1e300
_LIGHT_PAIR = DimPair.LIGHT
_PAIR_DEPTH = DimPair.DEPTH
_LIGHT_DIM = Dim.LIGHT_U


class ShadowCandidates(NamedTuple):
    """The shadow-ray candidates `light_samples` fills, k of them: rows (k,) int64 (the hit each belongs to),
    org, ldir (k, 3) float64 origin and unit direction, tmax (k,) float64, contrib (k, 3) float64 (the
    unshadowed contribution, times the ray's throughput)."""

    rows: np.ndarray
    org: np.ndarray
    ldir: np.ndarray
    tmax: np.ndarray
    contrib: np.ndarray


@njit(cache=True, inline="always")
def _point_light(lt, j, px, py, pz):
    # Return (direction, distance, colour with falloff) from the point (px, py, pz) to point light j; a distance
    # <= 1e-300 (the point on the light) gives no light.
    lx, ly, lz = lt.point_pos[j, 0] - px, lt.point_pos[j, 1] - py, lt.point_pos[j, 2] - pz
    dist = math.sqrt(lx * lx + ly * ly + lz * lz)
    if dist <= 1e-300:
        return lx, ly, lz, dist, 0.0, 0.0, 0.0
    lx /= dist
    ly /= dist
    lz /= dist
    c0, c1, c2 = lt.point_color[j, 0], lt.point_color[j, 1], lt.point_color[j, 2]
    if lt.point_inv_sq[j]:
        f = 1.0 / (dist * dist)
        c0 *= f
        c1 *= f
        c2 *= f
    return lx, ly, lz, dist, c0, c1, c2


@njit(cache=True, inline="always")
def _area_sample(lt, a, s, cone, frame, sampler):
    # Return (direction, distance to the surface, colour per sample) of sample s of area light a seen from
    # outside: cone = (centre - point, its distance dc, radius r, cos of the cone's half angle), frame = the
    # cone's basis (t, b, axis), sampler = (lds_here, sample index base, Sobol seeds q_i, q_x, q_y, ray key,
    # random dimension, samples here, 1 / samples here).
    cx, cy, cz, dc, r, cos_max = cone
    tx, ty, tz, bx, by, bz, ax, ay, az = frame
    lds_here, si, q_i, q_x, q_y, kk, dim, n_here, inv_n = sampler
    if lds_here:
        su, sv = sample_2d_seeded(si * n_here + s, q_i, q_x, q_y)
    elif n_here == lt.area_samples[a]:  # stratify the hit's samples over a grid
        gx = lt.area_gx[a]
        su = ((s % gx) + _uniform(kk, dim)) / gx
        sv = ((s // gx) + _uniform(kk, dim + 1)) / lt.area_gy[a]
    else:
        su = _uniform(kk, dim + 2 + s * 16)
        sv = _uniform(kk, dim + 3 + s * 16)
    cos_t = 1.0 - su * (1.0 - cos_max)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    c_phi, s_phi = _cos_sin_2pi(sv)
    cp, sp = c_phi * sin_t, s_phi * sin_t
    lx = tx * cp + bx * sp + ax * cos_t
    ly = ty * cp + by * sp + ay * cos_t
    lz = tz * cp + bz * sp + az * cos_t
    # distance to the light's surface along l
    fx, fy, fz = -cx, -cy, -cz
    bb = -(fx * lx + fy * ly + fz * lz)
    qx, qy, qz = fx + bb * lx, fy + bb * ly, fz + bb * lz
    disc = max(0.0, r * r - (qx * qx + qy * qy + qz * qz))
    dist = max(bb - math.sqrt(disc), 0.0)
    c0, c1, c2 = lt.area_color[a, 0] * inv_n, lt.area_color[a, 1] * inv_n, lt.area_color[a, 2] * inv_n
    return lx, ly, lz, dist, c0, c1, c2


@njit(cache=True, inline="always")
def _add_candidate(cand, k, i, geom, light, hit_shade, spec):
    # Shade hit i by the light sample light = (direction, distance, colour) and, when it adds anything, write it
    # as candidate k: geom = (point, shading normal, geometric normal, err), hit_shade = (diffuse and specular
    # row i of kd, ks, the ray's throughput and view direction), spec = (specular here, shininess, its whole
    # exponent).  Return the next free row.
    (px, py, pz), (nsx, nsy, nsz), (ngx, ngy, ngz), e = geom
    lx, ly, lz, dist, c0, c1, c2 = light
    kd, ks, (w0_, w1_, w2_), (view0, view1, view2) = hit_shade
    spec_here, shin, n_shin = spec
    cos_s = nsx * lx + nsy * ly + nsz * lz
    if cos_s <= 0.0 or ngx * lx + ngy * ly + ngz * lz <= 0.0:
        return k
    t0 = kd[i, 0] * cos_s
    t1 = kd[i, 1] * cos_s
    t2 = kd[i, 2] * cos_s
    if spec_here:
        rx = 2.0 * cos_s * nsx - lx
        ry = 2.0 * cos_s * nsy - ly
        rz = 2.0 * cos_s * nsz - lz
        rv = rx * view0 + ry * view1 + rz * view2
        if rv > 0.0:
            sp = power(rv, shin, n_shin)
            t0 += ks[i, 0] * sp
            t1 += ks[i, 1] * sp
            t2 += ks[i, 2] * sp
    w0, w1, w2 = c0 * t0 * w0_, c1 * t1 * w1_, c2 * t2 * w2_
    if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:
        return k
    cand.rows[k] = i
    cand.org[k, 0] = px + ngx * e
    cand.org[k, 1] = py + ngy * e
    cand.org[k, 2] = pz + ngz * e
    cand.ldir[k, 0] = lx
    cand.ldir[k, 1] = ly
    cand.ldir[k, 2] = lz
    cand.tmax[k] = T_INF if dist >= T_INF else max(dist * (1.0 - 1e-9) - 2.0 * e, 0.0)
    cand.contrib[k, 0] = w0
    cand.contrib[k, 1] = w1
    cand.contrib[k, 2] = w2
    return k + 1


@njit(cache=True, nogil=True)
def light_samples(rays, idx, sf, sh, mt, lds, min_weight, use_spec, lt, cand):
    """Fill the shadow-ray candidates `cand` (a ShadowCandidates); return their count.

    Hit i (row i of the Surface and Shading records `sf`, `sh`) is ray idx[i] of the Rays record `rays`; its
    contribution is weighted by the ray's throughput w, and a hit whose max(w * (kd + ks)) is under
    `min_weight` casts no shadow rays.  With `lds` = (pkey, sidx, on) on, the area-light samples of a hit with
    an index in its pixel's sequences (a first hit: sidx[out]; below it: the ray's li >= 0, renderer/spawn.py)
    are points of the pixel's scrambled Sobol sequence for the light and the hit's depth (renderer/sobol.py):
    pixel key pkey[out], index * samples + s, so all samples of a pixel at that depth are stratified together;
    otherwise they come from the ray key's hash.  `mt`, `lt`: the scene's compile.MaterialKernelTable and
    compile.LightKernelTable.
    """
    d, w, key, depth, out, li = rays.d, rays.w, rays.key, rays.depth, rays.out, rays.li
    kd, ks = sh.kd, sh.ks
    pkey, sidx, lds_on = lds
    n_point, n_dir, n_area = lt.point_pos.shape[0], lt.dir_dir.shape[0], lt.area_center.shape[0]
    k = 0
    for i in range(sf.p.shape[0]):
        ri = idx[i]
        w0_, w1_, w2_ = w[ri, 0], w[ri, 1], w[ri, 2]
        if max(w0_ * (kd[i, 0] + ks[i, 0]), w1_ * (kd[i, 1] + ks[i, 1]), w2_ * (kd[i, 2] + ks[i, 2])) < min_weight:
            continue
        shin = mt.shininess[sf.mat[i]]
        spec = (use_spec and (ks[i, 0] != 0.0 or ks[i, 1] != 0.0 or ks[i, 2] != 0.0), shin,
                whole_exponent(shin))  # a whole shininess multiplies out (renderer/powers.py)
        hit_shade = (kd, ks, (w0_, w1_, w2_), (-d[ri, 0], -d[ri, 1], -d[ri, 2]))
        dep = depth[ri]
        kk = key[ri]
        pk, si = np.uint64(0), np.int64(-1)
        if lds_on:
            si = sidx[out[ri]] if dep == 0 else li[ri]
        lds_here = si >= 0  # the hit has an index in its pixel's sequences
        if lds_here:
            pk = pkey[out[ri]]
        px, py, pz = sf.p[i, 0], sf.p[i, 1], sf.p[i, 2]
        geom = ((px, py, pz), (sf.ns[i, 0], sf.ns[i, 1], sf.ns[i, 2]), (sf.ng[i, 0], sf.ng[i, 1], sf.ng[i, 2]),
                sf.err[i])
        for j in range(n_point):
            light = _point_light(lt, j, px, py, pz)
            if light[3] <= 1e-300:
                continue
            k = _add_candidate(cand, k, i, geom, light, hit_shade, spec)
        for jj in range(n_dir):
            light = (-lt.dir_dir[jj, 0], -lt.dir_dir[jj, 1], -lt.dir_dir[jj, 2], T_INF,
                     lt.dir_color[jj, 0], lt.dir_color[jj, 1], lt.dir_color[jj, 2])
            k = _add_candidate(cand, k, i, geom, light, hit_shade, spec)
        for a in range(n_area):
            k = _area_light(lt, a, cand, k, i, geom, hit_shade, spec, (lds_here, pk, si, kk, dep))
    return k


@njit(cache=True, inline="always")
def _area_light(lt, a, cand, k, i, geom, hit_shade, spec, ray):
    # Add the samples of area light a at hit i to the candidates from row k on (ray = (lds_here, the pixel's
    # Sobol key and sample index, the ray key, its depth)); return the next free row.  A point inside the
    # sphere sees it as a point light at its centre.
    lds_here, pk, si, kk, dep = ray
    px, py, pz = geom[0]
    cx, cy, cz = lt.area_center[a, 0] - px, lt.area_center[a, 1] - py, lt.area_center[a, 2] - pz
    dc = math.sqrt(cx * cx + cy * cy + cz * cz)
    r = lt.area_radius[a]
    if dc <= r * (1.0 + 1e-9):  # inside
        if dc > 0.0:
            lx, ly, lz = cx / dc, cy / dc, cz / dc
        else:
            lx, ly, lz = 0.0, 1.0, 0.0
        c0, c1, c2 = lt.area_color[a, 0], lt.area_color[a, 1], lt.area_color[a, 2]
        if lt.area_inv_sq[a]:
            f = 1.0 / max(dc, 1e-300) ** 2
            c0 *= f
            c1 *= f
            c2 *= f
        return _add_candidate(cand, k, i, geom, (lx, ly, lz, dc, c0, c1, c2), hit_shade, spec)
    n_here = lt.area_samples[a] if dep == 0 else 1
    # what the hit's samples of this light share: the cone's axis, frame and width, the colour per sample, the
    # random dimensions and the Sobol scramble
    ax, ay, az = cx / dc, cy / dc, cz / dc
    cos_max = math.sqrt(max(0.0, 1.0 - (r / dc) ** 2))
    tx, ty, tz, bx, by, bz = _basis(ax, ay, az)
    q_i = q_x = q_y = np.uint64(0)
    if lds_here:  # one sequence per light and depth (the first hit's is the base pair)
        q_i, q_x, q_y = seeds(pk, _LIGHT_PAIR + a + _PAIR_DEPTH * dep)
    sampler = (lds_here, si, q_i, q_x, q_y, kk, _LIGHT_DIM + 16 * (a + 1), n_here, 1.0 / n_here)
    for s in range(n_here):
        lx, ly, lz, dist, c0, c1, c2 = _area_sample(lt, a, s, (cx, cy, cz, dc, r, cos_max),
                                                    (tx, ty, tz, bx, by, bz, ax, ay, az), sampler)
        if lt.area_inv_sq[a]:
            f = 1.0 / max(dist, 1e-300) ** 2
            c0 *= f
            c1 *= f
            c2 *= f
        k = _add_candidate(cand, k, i, geom, (lx, ly, lz, dist, c0, c1, c2), hit_shade, spec)
    return k


def capacity(lights, m: int) -> int:
    """Return the most shadow-ray candidates m hits can produce."""
    per = len(lights.point_pos) + len(lights.dir_dir) + int(lights.area_samples.sum())
    return m * max(per, 1)


