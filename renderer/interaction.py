"""Surface interaction and material gather: one numba kernel from hit records to surface and shading records.

For every ray that hit something the kernel computes, in float64,

* the hit point, re-projected onto the primitive (sphere surface, plane, box face;
  triangles from their barycentrics on the float64 vertices);
* the unit geometric normal and the shading normal (interpolated vertex normals on
  smooth meshes), both turned to face the incoming ray, a shading normal that would
  face away from the viewer bent back into the visible hemisphere;
* the absolute error bound of the hit point (the input of the one offset policy,
  :func:`renderer.accel.spawn_origin`);
* the material's constant coefficients (textured fields are zero here and filled by
  the texture stage, :mod:`renderer.surface`).

It replaces about forty numpy passes over (m, 3) temporaries per bounce; the numpy
formulation it was ported from is kept as the test oracle in
``tests/renderer/oracle_integrator.py``.
"""

from __future__ import annotations

import math
import numpy as np

from .jit import njit
from .wavefront import Shading, Surface

# (the tables the kernel reads, GeometryTable and MaterialKernelTable, are built in renderer/compile.py)

# Relative hit-point error of the float64 analytic intersectors (== accel.ANALYTIC_REL_ERR).
ANALYTIC_REL_ERR = 1e-12


@njit(cache=True, inline="always")
def _box_hit(g, k, f, px, py, pz, rel):
    # box k hit on face f: snap onto the face, keep the point err inside the face's other axes;
    # return (point, normal, err, material, object)
    axis = f // 2
    hi = f % 2
    lo0, lo1, lo2 = g.box_min[k, 0], g.box_min[k, 1], g.box_min[k, 2]
    hi0, hi1, hi2 = g.box_max[k, 0], g.box_max[k, 1], g.box_max[k, 2]
    bound = g.box_max[k, axis] if hi == 1 else g.box_min[k, axis]
    if axis == 0:
        px = bound
    elif axis == 1:
        py = bound
    else:
        pz = bound
    sgn = 1.0 if hi == 1 else -1.0
    nx = sgn if axis == 0 else 0.0
    ny = sgn if axis == 1 else 0.0
    nz = sgn if axis == 2 else 0.0
    err = rel * (max(abs(px), abs(py), abs(pz)) + max(abs(hi0 - lo0), abs(hi1 - lo1), abs(hi2 - lo2)))
    # a hit exactly on an edge then lies on the closed side of the neighbouring face too
    if axis != 0:
        mid = (lo0 + hi0) * 0.5
        px = min(max(px, min(lo0 + err, mid)), max(hi0 - err, mid))
    if axis != 1:
        mid = (lo1 + hi1) * 0.5
        py = min(max(py, min(lo1 + err, mid)), max(hi1 - err, mid))
    if axis != 2:
        mid = (lo2 + hi2) * 0.5
        pz = min(max(pz, min(lo2 + err, mid)), max(hi2 - err, mid))
    m = g.box_mat[k]
    ob = g.box_obj[k]
    return px, py, pz, nx, ny, nz, err, m, ob


@njit(cache=True, inline="always")
def _triangle_hit(g, k, u, v, dx, dy, dz, smooth_on):
    # triangle k hit at barycentrics (u, v): the float64 point at Embree's barycentrics; return (point,
    # geometric normal, err, material, object, interpolated shading normal, whether there is one)
    has_ns = False
    sx = sy = sz = 0.0
    a0, a1, a2 = g.triangles[k, 0], g.triangles[k, 1], g.triangles[k, 2]
    w = 1.0 - u - v
    V = g.vertices
    px = V[a0, 0] * w + V[a1, 0] * u + V[a2, 0] * v
    py = V[a0, 1] * w + V[a1, 1] * u + V[a2, 1] * v
    pz = V[a0, 2] * w + V[a1, 2] * u + V[a2, 2] * v
    e1x, e1y, e1z = V[a1, 0] - V[a0, 0], V[a1, 1] - V[a0, 1], V[a1, 2] - V[a0, 2]
    e2x, e2y, e2z = V[a2, 0] - V[a0, 0], V[a2, 1] - V[a0, 1], V[a2, 2] - V[a0, 2]
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    ln = math.sqrt(nx * nx + ny * ny + nz * nz)
    if ln <= 1e-300:  # zero-area triangle: face the ray
        nx, ny, nz = -dx, -dy, -dz
    else:
        nx /= ln
        ny /= ln
        nz /= ln
    err = g.tri_err[k]
    m = g.tri_mat[k]
    ob = g.tri_obj[k]
    if smooth_on and g.tri_smooth[k]:
        N = g.vertex_normals
        ix = N[a0, 0] * w + N[a1, 0] * u + N[a2, 0] * v
        iy = N[a0, 1] * w + N[a1, 1] * u + N[a2, 1] * v
        iz = N[a0, 2] * w + N[a1, 2] * u + N[a2, 2] * v
        il = math.sqrt(ix * ix + iy * iy + iz * iz)
        if il > 1e-12:
            sx, sy, sz = ix / il, iy / il, iz / il
            has_ns = True
    return px, py, pz, nx, ny, nz, err, m, ob, sx, sy, sz, has_ns


@njit(cache=True, nogil=True)
def interaction_kernel(o, d, hit, idx, g, mt, smooth_on, sf, sh):
    """Fill the surface and shading records `sf` (p, ng, ns, front, err, mat, obj) and `sh` of the hits `idx`
    (rows of the rays o, d and of the Hit record `hit`); return nothing.  `g`, `mt`: the scene's
    compile.GeometryTable and compile.MaterialKernelTable."""
    rel = ANALYTIC_REL_ERR
    t, kind, prim, bu, bv, face = hit
    p_out, ng_out, ns_out, front_out, err_out, mat_out, obj_out = sf.p, sf.ng, sf.ns, sf.front, sf.err, sf.mat, sf.obj
    kd, ks, ke, kr, kt = sh
    for j in range(idx.shape[0]):
        i = idx[j]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        px = o[i, 0] + dx * t[i]
        py = o[i, 1] + dy * t[i]
        pz = o[i, 2] + dz * t[i]
        k = prim[i]
        c = kind[i]
        has_ns = False
        sx = sy = sz = 0.0
        if c == 0:  # sphere: reproject onto the surface
            cx, cy, cz = g.sph_c[k, 0], g.sph_c[k, 1], g.sph_c[k, 2]
            r = g.sph_r[k]
            nx, ny, nz = px - cx, py - cy, pz - cz
            ln = math.sqrt(nx * nx + ny * ny + nz * nz)
            if ln > 1e-300:
                nx /= ln
                ny /= ln
                nz /= ln
            px, py, pz = cx + nx * r, cy + ny * r, cz + nz * r
            err = rel * (max(abs(cx), abs(cy), abs(cz)) + r)
            m = g.sphere_mat[k]
            ob = g.sphere_obj[k]
        elif c == 1:  # plane: project onto it
            nx, ny, nz = g.pl_n[k, 0], g.pl_n[k, 1], g.pl_n[k, 2]
            qx, qy, qz = g.pl_p[k, 0], g.pl_p[k, 1], g.pl_p[k, 2]
            s = (px - qx) * nx + (py - qy) * ny + (pz - qz) * nz
            px -= nx * s
            py -= ny * s
            pz -= nz * s
            err = rel * (max(abs(px), abs(py), abs(pz)) + max(abs(qx), abs(qy), abs(qz)))
            m = g.plane_mat[k]
            ob = g.plane_obj[k]
        elif c == 2:
            px, py, pz, nx, ny, nz, err, m, ob = _box_hit(g, k, face[i], px, py, pz, rel)
        else:
            px, py, pz, nx, ny, nz, err, m, ob, sx, sy, sz, has_ns = _triangle_hit(g, k, bu[i], bv[i], dx, dy, dz,
                                                                                   smooth_on)
        front = dx * nx + dy * ny + dz * nz < 0.0
        if not front:
            nx, ny, nz = -nx, -ny, -nz
            sx, sy, sz = -sx, -sy, -sz
        if not has_ns:
            sx, sy, sz = nx, ny, nz
        if smooth_on:
            # An interpolated normal may not face the ray although the geometric one does: bend it back.
            vis = -(sx * dx + sy * dy + sz * dz)
            if vis <= 1e-6:
                f2 = (1e-6 - vis) * 2.0
                fx, fy, fz = sx + nx * f2, sy + ny * f2, sz + nz * f2
                lf = math.sqrt(fx * fx + fy * fy + fz * fz)
                if lf > 1e-300:
                    fx /= lf
                    fy /= lf
                    fz /= lf
                sx, sy, sz = fx, fy, fz
        p_out[j, 0], p_out[j, 1], p_out[j, 2] = px, py, pz
        ng_out[j, 0], ng_out[j, 1], ng_out[j, 2] = nx, ny, nz
        ns_out[j, 0], ns_out[j, 1], ns_out[j, 2] = sx, sy, sz
        front_out[j] = front
        err_out[j] = err
        mat_out[j] = m
        obj_out[j] = ob
        for ch in range(3):
            kd[j, ch] = mt.diffuse[m, ch]
            ks[j, ch] = mt.specular[m, ch]
            ke[j, ch] = mt.emissive[m, ch]
            kr[j, ch] = mt.reflect[m, ch]
            kt[j, ch] = mt.transmit[m, ch]


def interact(cs, rays, hit, idx: np.ndarray) -> tuple[Surface, Shading]:
    """Return the surface and (untextured) shading records of the rays at `idx`, all of which hit something.

    Parameters
    ----------
    cs : CompiledScene
    rays : RayQueue of n rays; hit : Hit of the same n rays; idx : (m,) int64 rows that hit
    """
    m = len(idx)
    f = np.empty
    sf = Surface(f((m, 3)), f((m, 3)), f((m, 3)), f(m, np.bool_), f(m), f(m, np.int64), f(m, np.int64),
                 hit.kind[idx], hit.prim[idx], hit.u[idx], hit.v[idx])
    sh = Shading(f((m, 3)), f((m, 3)), f((m, 3)), f((m, 3)), f((m, 3)))
    if m:
        interaction_kernel(rays.o, rays.d, hit, idx, cs.geometry_table, cs.material_kernel_table,
                           cs.features.smooth_normals, sf, sh)
    return sf, sh
