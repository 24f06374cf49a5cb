"""The numba kernels of the analytic intersectors (float64 spheres, planes, boxes), and of small meshes.

Imported by :mod:`renderer.accel` on the first query that has an analytic primitive to test
(and by the volume stage for `sphere_interval` / `box_interval`), so a scene with nothing
analytic to intersect never imports numba.  Compiled kernels are cached on disk
(``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import numpy as np

from .jit import njit


# --------------------------------------------------------------------------- analytic kernels


@njit(cache=True, inline="always")
def _sphere_t(ox, oy, oz, dx, dy, dz, cx, cy, cz, r, tmax):
    # Ray Tracing Gems ch. 7: b' from f.d, discriminant from the perpendicular
    # offset, q = b' + sign(b') sqrt(disc), roots c/q and q.  d is unit length.
    fx, fy, fz = ox - cx, oy - cy, oz - cz
    b = -(fx * dx + fy * dy + fz * dz)
    lx, ly, lz = fx + b * dx, fy + b * dy, fz + b * dz
    disc = r * r - (lx * lx + ly * ly + lz * lz)
    if disc < 0.0:
        return -1.0
    c = fx * fx + fy * fy + fz * fz - r * r
    q = b + np.sqrt(disc) if b >= 0.0 else b - np.sqrt(disc)
    if q == 0.0:
        return -1.0
    t0 = c / q
    t1 = q
    if t0 > t1:
        t0, t1 = t1, t0
    if t0 > 0.0 and t0 < tmax:
        return t0
    if t1 > 0.0 and t1 < tmax:
        return t1
    return -1.0


@njit(cache=True, inline="always")
def _plane_t(ox, oy, oz, dx, dy, dz, pl_p, pl_n, p, tmax):
    # distance to plane p along the ray, or -1 if parallel, behind, or beyond tmax
    den = dx * pl_n[p, 0] + dy * pl_n[p, 1] + dz * pl_n[p, 2]
    if den == 0.0:
        return -1.0
    t = ((pl_p[p, 0] - ox) * pl_n[p, 0] + (pl_p[p, 1] - oy) * pl_n[p, 1] + (pl_p[p, 2] - oz) * pl_n[p, 2]) / den
    return t if 0.0 < t < tmax else -1.0


@njit(cache=True, inline="always")
def _box_t(ox, oy, oz, dx, dy, dz, bmin, bmax, k, tmax):
    # Slab test; returns (t, face) for the first crossing with t > 0.
    t_near = -np.inf
    t_far = np.inf
    f_near = -1
    f_far = -1
    o = (ox, oy, oz)
    d = (dx, dy, dz)
    for a in range(3):
        lo = bmin[k, a]
        hi = bmax[k, a]
        if d[a] == 0.0:
            if o[a] < lo or o[a] > hi:
                return -1.0, -1
            continue
        inv = 1.0 / d[a]
        t1 = (lo - o[a]) * inv
        t2 = (hi - o[a]) * inv
        f1 = 2 * a
        f2 = 2 * a + 1
        if t1 > t2:
            t1, t2 = t2, t1
            f1, f2 = f2, f1
        if t1 > t_near:
            t_near = t1
            f_near = f1
        if t2 < t_far:
            t_far = t2
            f_far = f2
        if t_near > t_far:
            return -1.0, -1
    if t_near > 0.0 and t_near < tmax:
        return t_near, f_near
    if t_far > 0.0 and t_far < tmax:
        return t_far, f_far
    return -1.0, -1


@njit(cache=True)
def intersect_analytic(o, d, prims, hit):
    """Write the closest analytic hit of each ray into the record `hit` (t, kind, prim, face) where it is
    closer than hit.t; `prims` is the accelerator's accel.AnalyticTable."""
    sph_c, sph_r, pl_p, pl_n, box_min, box_max = prims
    n = o.shape[0]
    for i in range(n):
        ox, oy, oz = o[i, 0], o[i, 1], o[i, 2]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        best = hit.t[i]
        kind = -1
        prim = -1
        face = -1
        for s in range(sph_r.shape[0]):
            t = _sphere_t(ox, oy, oz, dx, dy, dz, sph_c[s, 0], sph_c[s, 1], sph_c[s, 2], sph_r[s], best)
            if t > 0.0:
                best = t
                kind = 0
                prim = s
        for p in range(pl_n.shape[0]):
            t = _plane_t(ox, oy, oz, dx, dy, dz, pl_p, pl_n, p, best)
            if t > 0.0:
                best = t
                kind = 1
                prim = p
        for b in range(box_min.shape[0]):
            t, f = _box_t(ox, oy, oz, dx, dy, dz, box_min, box_max, b, best)
            if t > 0.0:
                best = t
                kind = 2
                prim = b
                face = f
        if kind >= 0:
            hit.t[i] = best
            hit.kind[i] = kind
            hit.prim[i] = prim
            hit.face[i] = face


@njit(cache=True)
def occluded_analytic(o, d, tmax, prims, out):
    """out[i] |= any analytic hit with 0 < t < tmax[i] (`prims`: an accel.AnalyticTable)."""
    sph_c, sph_r, pl_p, pl_n, box_min, box_max = prims
    n = o.shape[0]
    for i in range(n):
        if out[i]:
            continue
        ox, oy, oz = o[i, 0], o[i, 1], o[i, 2]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        tm = tmax[i]
        hit = False
        for s in range(sph_r.shape[0]):
            if _sphere_t(ox, oy, oz, dx, dy, dz, sph_c[s, 0], sph_c[s, 1], sph_c[s, 2], sph_r[s], tm) > 0.0:
                hit = True
                break
        if not hit:
            for p in range(pl_n.shape[0]):
                if _plane_t(ox, oy, oz, dx, dy, dz, pl_p, pl_n, p, tm) > 0.0:
                    hit = True
                    break
        if not hit:
            for b in range(box_min.shape[0]):
                t, f = _box_t(ox, oy, oz, dx, dy, dz, box_min, box_max, b, tm)
                if t > 0.0:
                    hit = True
                    break
        out[i] = hit


# --------------------------------------------------------------------------- small meshes


@njit(cache=True, inline="always")
def _triangle_t(ox, oy, oz, dx, dy, dz, tv, k, mg, tmax):
    # Return (t, u, v) of the ray's hit with triangle k of tv (m, 9): corner 0, edge 1, edge 2) in float64
    # (Moller-Trumbore), the barycentrics accepted up to `mg` outside the triangle (so two faces sharing an
    # edge leave no gap); t = -1 when there is no hit with 0 < t < tmax (NaN input included).  The tests
    # run on the numerators scaled by |det|, so a miss costs no division.
    ax, ay, az = tv[k, 0], tv[k, 1], tv[k, 2]
    e1x, e1y, e1z = tv[k, 3], tv[k, 4], tv[k, 5]
    e2x, e2y, e2z = tv[k, 6], tv[k, 7], tv[k, 8]
    px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    adet = abs(det)
    if not adet > 1e-300:
        return -1.0, 0.0, 0.0
    sg = 1.0 if det > 0.0 else -1.0
    sx, sy, sz = ox - ax, oy - ay, oz - az
    u = (sx * px + sy * py + sz * pz) * sg
    lo, hi = -mg * adet, (1.0 + mg) * adet
    if not (u >= lo and u <= hi):
        return -1.0, 0.0, 0.0
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = (dx * qx + dy * qy + dz * qz) * sg
    if not (v >= lo and u + v <= hi):
        return -1.0, 0.0, 0.0
    t = (e2x * qx + e2y * qy + e2z * qz) * sg
    if not (t > 0.0 and t < tmax * adet):
        return -1.0, 0.0, 0.0
    inv = 1.0 / adet
    return t * inv, u * inv, v * inv


@njit(cache=True, inline="always")
def _pulled_inside(bu, bv, mg):
    # Return barycentrics (u, v) moved at least `mg` inside the triangle (all three weights >= mg, renormalised):
    # a hit on a shared edge then lies on the closed side of both faces, so a ray spawned there cannot escape.
    b0 = max(1.0 - bu - bv, mg)
    b1 = max(bu, mg)
    b2 = max(bv, mg)
    sb = b0 + b1 + b2
    return b1 / sb, b2 / sb


@njit(cache=True, inline="always")
def _record_triangle_hit(i, tt, k, bu, bv, t_out, kind_out, prim_out, u_out, v_out):
    # Write ray i's hit of triangle k at distance tt (barycentrics bu, bv) when it is ahead and closer.
    if tt > 0.0 and tt < t_out[i]:
        t_out[i] = tt
        kind_out[i] = 3
        prim_out[i] = k
        u_out[i] = bu
        v_out[i] = bv


@njit(cache=True)
def intersect_triangles(o, d, tv, margin, t_out, kind_out, prim_out, u_out, v_out):
    """Closest hit per ray with the triangles tv (m, 9) (corner 0, edges 1 and 2), written where closer than t_out.

    As the Embree path of ``Accelerator.intersect``: the barycentrics are pulled inside the triangle by
    its `margin` (m,), and the distance is that of the barycentric point, in float64, along the ray.
    """
    n = o.shape[0]
    for i in range(n):
        ox, oy, oz = o[i, 0], o[i, 1], o[i, 2]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        best = t_out[i]
        hit = -1
        bu = bv = 0.0
        for k in range(tv.shape[0]):
            t, u, v = _triangle_t(ox, oy, oz, dx, dy, dz, tv, k, margin[k], best)
            if t > 0.0:
                best, hit, bu, bv = t, k, u, v
        if hit < 0:
            continue
        b1, b2 = _pulled_inside(bu, bv, margin[hit])
        # the point at those barycentrics, and its distance along the ray
        tt = 0.0
        for c in range(3):
            pc = tv[hit, c] + tv[hit, 3 + c] * b1 + tv[hit, 6 + c] * b2
            tt += (pc - o[i, c]) * d[i, c]
        _record_triangle_hit(i, tt, hit, b1, b2, t_out, kind_out, prim_out, u_out, v_out)


@njit(cache=True)
def occluded_triangles(o, d, tmax, tv, margin, out):
    """out[i] |= the ray meets one of the triangles tv (m, 9) (corner 0, edges 1 and 2) with 0 < t < tmax[i]."""
    for i in range(o.shape[0]):
        if out[i]:
            continue
        ox, oy, oz = o[i, 0], o[i, 1], o[i, 2]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        tm = tmax[i]
        for k in range(tv.shape[0]):
            t, _, _ = _triangle_t(ox, oy, oz, dx, dy, dz, tv, k, margin[k], tm)
            if t > 0.0:
                out[i] = True
                break


@njit(cache=True, nrt=True)
def sphere_interval(o, d, c, r, t_lo, t_hi):
    """Return (n, 2) [enter, exit] distances of rays through sphere (c, r), clipped to [0, t_hi]; enter >= exit means none."""
    n = o.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        fx, fy, fz = o[i, 0] - c[0], o[i, 1] - c[1], o[i, 2] - c[2]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        b = -(fx * dx + fy * dy + fz * dz)
        lx, ly, lz = fx + b * dx, fy + b * dy, fz + b * dz
        disc = r * r - (lx * lx + ly * ly + lz * lz)
        if disc <= 0.0:
            out[i, 0] = 1.0
            out[i, 1] = 0.0
            continue
        cc = fx * fx + fy * fy + fz * fz - r * r
        q = b + np.sqrt(disc) if b >= 0.0 else b - np.sqrt(disc)
        t0 = cc / q if q != 0.0 else 0.0
        t1 = q
        if t0 > t1:
            t0, t1 = t1, t0
        out[i, 0] = max(t0, t_lo[i])
        out[i, 1] = min(t1, t_hi[i])
    return out


@njit(cache=True, nrt=True)
def box_interval(o, d, bmin, bmax, t_lo, t_hi):
    """Return (n, 2) [enter, exit] distances of rays through an axis-aligned box, clipped to [t_lo, t_hi]."""
    n = o.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        tn = t_lo[i]
        tf = t_hi[i]
        for a in range(3):
            if d[i, a] == 0.0:
                if o[i, a] < bmin[a] or o[i, a] > bmax[a]:
                    tn = 1.0
                    tf = 0.0
                continue
            inv = 1.0 / d[i, a]
            t1 = (bmin[a] - o[i, a]) * inv
            t2 = (bmax[a] - o[i, a]) * inv
            if t1 > t2:
                t1, t2 = t2, t1
            tn = max(tn, t1)
            tf = min(tf, t2)
        out[i, 0] = tn
        out[i, 1] = tf
    return out


@njit(cache=True)
def embree_rays(o, d, tmax, centre, o32, d32, t32):
    """Fill Embree's float32 rays: origins o (n, 3) relative to `centre`, directions d, distances tmax (n,) capped at 3e37."""
    for i in range(o.shape[0]):
        for c in range(3):
            o32[i, c] = o[i, c] - centre[c]
            d32[i, c] = d[i, c]
        t = tmax[i]
        t32[i] = 3e37 if t > 3e37 else t


@njit(cache=True)
def embree_hits(prim_id, hit_u, hit_v, o, d, mesh, hit):
    """Write Embree's closest hits (prim_id (n,) int32, -1 for a miss; float32 barycentrics) into the record
    `hit` (t, kind, prim, u, v) where closer than hit.t.

    As `intersect_triangles`: barycentrics pulled inside the triangle by its margin, and the hit distance
    recomputed in float64 from the float64 triangle along the ray (`mesh`: the accelerator's accel.MeshTable).
    """
    vertices, triangles, margin = mesh
    for i in range(prim_id.shape[0]):
        k = prim_id[i]
        if k < 0:
            continue
        bu, bv = _pulled_inside(np.float64(hit_u[i]), np.float64(hit_v[i]), margin[k])
        w = 1.0 - bu - bv
        a, b, c = triangles[k, 0], triangles[k, 1], triangles[k, 2]
        tt = 0.0
        for j in range(3):
            pj = vertices[a, j] * w + vertices[b, j] * bu + vertices[c, j] * bv
            tt += (pj - o[i, j]) * d[i, j]
        _record_triangle_hit(i, tt, k, bu, bv, hit.t, hit.kind, hit.prim, hit.u, hit.v)
