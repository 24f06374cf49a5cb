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
_LIGHT_DIM = Dim.LIGHT_U


@njit(cache=True, nogil=True)
def light_samples(p, ns, ng, err, d, w, idx, kd, ks, mat, shininess, key, depth, out, pkey, sidx, lds,
                  min_weight, use_spec, lt, rows, org, ldir, tmax, contrib):
    """Fill shadow-ray candidates (rows, origins, directions, tmax, contribution); return their count.

    Hit i is ray idx[i] (d, w, key, depth, out are per ray); its contribution is weighted by the ray's
    throughput w, and a hit whose max(w * (kd + ks)) is under `min_weight` casts no shadow rays.
    With `lds`, the area-light samples of first hits are points of the pixel's scrambled Sobol sequence
    (renderer/sobol.py): pixel key pkey[out], index sidx[out] * samples + s, so all samples of a pixel are
    stratified together; otherwise, and below the first hit, they come from the ray key's hash.
    `lt` is the scene's compile.LightKernelTable.
    """
    pt_pos, pt_col, pt_inv, dl_dir, dl_col = lt.point_pos, lt.point_color, lt.point_inv_sq, lt.dir_dir, lt.dir_color
    ar_c, ar_r, ar_col, ar_n, ar_inv = lt.area_center, lt.area_radius, lt.area_color, lt.area_samples, lt.area_inv_sq
    ar_gx, ar_gy = lt.area_gx, lt.area_gy
    m = p.shape[0]
    k = 0
    for i in range(m):
        ri = idx[i]
        w0_, w1_, w2_ = w[ri, 0], w[ri, 1], w[ri, 2]
        if max(w0_ * (kd[i, 0] + ks[i, 0]), w1_ * (kd[i, 1] + ks[i, 1]), w2_ * (kd[i, 2] + ks[i, 2])) < min_weight:
            continue
        view0, view1, view2 = -d[ri, 0], -d[ri, 1], -d[ri, 2]
        shin = shininess[mat[i]]
        n_shin = whole_exponent(shin)  # a whole shininess multiplies out (renderer/powers.py)
        dep = depth[ri]
        kk = key[ri]
        spec_here = use_spec and (ks[i, 0] != 0.0 or ks[i, 1] != 0.0 or ks[i, 2] != 0.0)
        q_i = q_x = q_y = np.uint64(0)
        first_lds = lds and dep == 0
        if first_lds:
            pk = pkey[out[ri]]
            si = sidx[out[ri]]
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        nsx, nsy, nsz = ns[i, 0], ns[i, 1], ns[i, 2]
        ngx, ngy, ngz = ng[i, 0], ng[i, 1], ng[i, 2]
        nlights = pt_pos.shape[0] + dl_dir.shape[0] + ar_c.shape[0]
        for j in range(nlights):
            n_here = 1
            inside = False
            if j < pt_pos.shape[0]:
                kind = 0
            elif j < pt_pos.shape[0] + dl_dir.shape[0]:
                kind = 1
            else:
                kind = 2
                a = j - pt_pos.shape[0] - dl_dir.shape[0]
                cx, cy, cz = ar_c[a, 0] - px, ar_c[a, 1] - py, ar_c[a, 2] - pz
                dc = math.sqrt(cx * cx + cy * cy + cz * cz)
                r = ar_r[a]
                inside = dc <= r * (1.0 + 1e-9)
                if not inside:
                    n_here = ar_n[a] if dep == 0 else 1
                    # what the hit's samples of this light share: the cone's axis, frame and width, the
                    # colour per sample, the random dimensions and the Sobol scramble
                    ax, ay, az = cx / dc, cy / dc, cz / dc
                    cos_max = math.sqrt(max(0.0, 1.0 - (r / dc) ** 2))
                    tx, ty, tz, bx, by, bz = _basis(ax, ay, az)
                    dim = _LIGHT_DIM + 16 * (a + 1)
                    inv_n = 1.0 / n_here
                    if first_lds:
                        q_i, q_x, q_y = seeds(pk, _LIGHT_PAIR + a)
            for s in range(n_here):
                if kind == 0:
                    lx, ly, lz = pt_pos[j, 0] - px, pt_pos[j, 1] - py, pt_pos[j, 2] - pz
                    dist = math.sqrt(lx * lx + ly * ly + lz * lz)
                    if dist <= 1e-300:
                        continue
                    lx /= dist
                    ly /= dist
                    lz /= dist
                    c0, c1, c2 = pt_col[j, 0], pt_col[j, 1], pt_col[j, 2]
                    if pt_inv[j]:
                        f = 1.0 / (dist * dist)
                        c0 *= f
                        c1 *= f
                        c2 *= f
                elif kind == 1:
                    jj = j - pt_pos.shape[0]
                    lx, ly, lz = -dl_dir[jj, 0], -dl_dir[jj, 1], -dl_dir[jj, 2]
                    dist = T_INF
                    c0, c1, c2 = dl_col[jj, 0], dl_col[jj, 1], dl_col[jj, 2]
                else:
                    if inside:
                        if dc > 0.0:
                            lx, ly, lz = cx / dc, cy / dc, cz / dc
                        else:
                            lx, ly, lz = 0.0, 1.0, 0.0
                        dist = dc
                        c0, c1, c2 = ar_col[a, 0], ar_col[a, 1], ar_col[a, 2]
                    else:
                        if first_lds:
                            su, sv = sample_2d_seeded(si * n_here + s, q_i, q_x, q_y)
                        elif n_here == ar_n[a]:  # stratify the hit's samples over a grid
                            gx = ar_gx[a]
                            su = ((s % gx) + _uniform(kk, dim)) / gx
                            sv = ((s // gx) + _uniform(kk, dim + 1)) / ar_gy[a]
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
                        c0, c1, c2 = ar_col[a, 0] * inv_n, ar_col[a, 1] * inv_n, ar_col[a, 2] * inv_n
                    if ar_inv[a]:
                        f = 1.0 / max(dist, 1e-300) ** 2
                        c0 *= f
                        c1 *= f
                        c2 *= f
                cos_s = nsx * lx + nsy * ly + nsz * lz
                if cos_s <= 0.0 or ngx * lx + ngy * ly + ngz * lz <= 0.0:
                    continue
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
                    continue
                e = err[i]
                rows[k] = i
                org[k, 0] = px + ngx * e
                org[k, 1] = py + ngy * e
                org[k, 2] = pz + ngz * e
                ldir[k, 0] = lx
                ldir[k, 1] = ly
                ldir[k, 2] = lz
                tmax[k] = T_INF if dist >= T_INF else max(dist * (1.0 - 1e-9) - 2.0 * e, 0.0)
                contrib[k, 0] = w0
                contrib[k, 1] = w1
                contrib[k, 2] = w2
                k += 1
    return k


def capacity(lights, m: int) -> int:
    """Return the most shadow-ray candidates m hits can produce."""
    per = len(lights.point_pos) + len(lights.dir_dir) + int(lights.area_samples.sum())
    return m * max(per, 1)


