"""The texture stage: texture coordinates, footprints, texture lookups and bump mapping at hits.

Entered only when the compiled scene lists ``textures`` or ``bump`` in its
features, and then only for the hits whose material uses a texture.

Texture coordinates per object (``mapping``):

* ``uv`` — mesh vertex uvs, interpolated; dP/du, dP/dv from the triangle's
  positions and uvs (Mogenet's method, :func:`renderer.textures.bump.triangle_derivatives`).
* ``spherical`` / ``cylindrical`` — of the point relative to the object's centre
  (a sphere's centre, a box's centre, a mesh's object-space origin), see
  :mod:`renderer.textures.mapping` (pole +y, seam +x).
* ``planar`` — planes: the plane's own (u, v) axes in world units from its
  ``point``; boxes: each face is the unit square [0, 1]^2 across its extent;
  meshes without uvs: object-space (x, y).

Footprint (for MIP level selection): the width of a camera-sample cell (half a
pixel: the adaptive sampler starts at quadrants) grows linearly with the path
length, ``w = pixel_spread / 2 * distance``, is stretched by ``1 / |cos theta|``
at grazing incidence (so a receding checkerboard blurs to its mean instead of
aliasing) and converted to uv units by the geometric mean of |dP/du| and |dP/dv|.

Implementation: :func:`apply_textures` runs the whole stage in one numba loop
(:func:`renderer.textures.kernels.texture_stage_kernel`) over a table of the
scene's textures packed on first use (:func:`texture_table`, cached on the
CompiledScene).  :func:`texture_context` and :func:`apply_textures_numpy` are the
vectorised numpy implementation it replaced, kept as the tests' oracle (and as
the fallback for a texture class the table does not know).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from . import accel as A
from . import profiling
from .compile import MAPPING_CODES, CompiledScene

_UV, _SPHERICAL, _PLANAR, _CYLINDRICAL = (MAPPING_CODES[k] for k in ("uv", "spherical", "planar", "cylindrical"))


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=1)


def texture_context(cs: CompiledScene, sf, rays, idx: np.ndarray, rows: np.ndarray):
    """Return the TextureContext of hits `rows` (indices into the Surface `sf`): the numpy oracle.

    sf : Surface of m hits; rays : RayQueue; idx : (m,) int ray of each hit; rows : (k,) int hits to map.
    The context's p, dpdu, dpdv are (k, 3), uv (k, 2), footprint and p_footprint (k,) float64.
    """
    from .textures import TextureContext
    from .textures import bump as B
    from .textures import mapping as M

    m = len(rows)
    p = sf.p[rows]
    obj = sf.obj[rows]
    kind = sf.kind[rows]
    prim = sf.prim[rows]
    w2o = cs.obj_world_to_object[obj]
    p_obj = np.einsum("nij,nj->ni", w2o[:, :3, :3], p) + w2o[:, :3, 3]
    uv = np.zeros((m, 2))
    dpdu = np.zeros((m, 3))
    dpdv = np.zeros((m, 3))
    mapping = cs.obj_mapping[obj]

    def put(sel, res):
        uv[sel], dpdu[sel], dpdv[sel] = res

    tri_uv = (kind == A.TRIANGLE) & (mapping == _UV)
    if tri_uv.any():
        s = np.nonzero(tri_uv)[0]
        t = cs.accel.triangles[prim[s]]
        has = cs.tri_has_uv[prim[s]]
        V = cs.accel.vertices
        T = cs.vertex_uvs
        bu, bv = sf.u[rows[s]], sf.v[rows[s]]
        w = 1.0 - bu - bv
        uv[s] = T[t[:, 0]] * w[:, None] + T[t[:, 1]] * bu[:, None] + T[t[:, 2]] * bv[:, None]
        du, dv = B.triangle_derivatives(V[t[:, 0]], V[t[:, 1]], V[t[:, 2]], T[t[:, 0]], T[t[:, 1]], T[t[:, 2]])
        dpdu[s], dpdv[s] = du, dv
        if not has.all():  # a uv mapping on a mesh without uvs falls back to planar object (x, y)
            put(s[~has], M.planar(p_obj[s[~has]]))
    sph = mapping == _SPHERICAL
    if sph.any():
        put(sph, M.spherical(p_obj[sph]))
    cyl = mapping == _CYLINDRICAL
    if cyl.any():
        put(cyl, M.cylindrical(p_obj[cyl]))
    pla = mapping == _PLANAR
    if pla.any():
        s = np.nonzero(pla & (kind == A.PLANE))[0]
        if len(s):
            k = prim[s]
            pu, pv = cs.plane_u[k], cs.plane_v[k]
            put(s, (np.stack([np.einsum("ij,ij->i", p_obj[s], pu), np.einsum("ij,ij->i", p_obj[s], pv)], 1), pu, pv))
        s = np.nonzero(pla & (kind == A.BOX))[0]
        if len(s):
            k = prim[s]
            lo, hi = cs.accel.box_min[k], cs.accel.box_max[k]
            axis = np.argmax(np.abs(sf.ng[rows[s]]), axis=1)
            au, av = (axis + 1) % 3, (axis + 2) % 3
            r = np.arange(len(s))
            size = hi - lo
            uv[s, 0] = (p[s, au] - lo[r, au]) / size[r, au]
            uv[s, 1] = (p[s, av] - lo[r, av]) / size[r, av]
            du = np.zeros((len(s), 3))
            dv = np.zeros((len(s), 3))
            du[r, au] = size[r, au]
            dv[r, av] = size[r, av]
            dpdu[s], dpdv[s] = du, dv
        s = np.nonzero(pla & (kind == A.TRIANGLE))[0]
        if len(s):
            put(s, M.planar(p_obj[s]))
        s = np.nonzero(pla & (kind == A.SPHERE))[0]
        if len(s):
            put(s, M.planar(p_obj[s]))

    d = rays.d[idx[rows]]
    dist = rays.dist[idx[rows]] + np.linalg.norm(p - rays.o[idx[rows]], axis=1)
    width = 0.5 * cs.camera.pixel_spread * dist
    cos = np.abs(np.einsum("ij,ij->i", d, sf.ng[rows]))
    width_obj = width / np.maximum(cos, 1e-3)
    scale_uv = np.sqrt(np.maximum(_norm(dpdu) * _norm(dpdv), 1e-300))
    footprint = np.where(scale_uv > 1e-300, width_obj / scale_uv, 0.0)
    return TextureContext(p=p_obj, uv=uv, dpdu=dpdu, dpdv=dpdv, footprint=footprint, p_footprint=width)


def apply_textures_numpy(cs: CompiledScene, sf, rays, idx: np.ndarray, vals: list[np.ndarray],
                         stats: Counter) -> None:
    """Replace textured material values in `vals` (in place) and bump `sf.ns`: the numpy oracle of apply_textures."""
    mt = cs.materials
    tex = mt.tex[sf.mat]  # (m, 5)
    btex = mt.bump_tex[sf.mat]
    need = (tex >= 0).any(axis=1) | (btex >= 0)
    rows = np.nonzero(need)[0]
    if not len(rows):
        return
    stats["stage_texture"] += 1
    ctx = texture_context(cs, sf, rays, idx, rows)
    from .textures import TextureContext

    def sub(sel: np.ndarray) -> "TextureContext":
        return TextureContext(ctx.p[sel], ctx.uv[sel], ctx.dpdu[sel], ctx.dpdv[sel], ctx.footprint[sel],
                              None if ctx.p_footprint is None else ctx.p_footprint[sel])

    t_rows = tex[rows]
    for ti in np.unique(t_rows[t_rows >= 0]):
        uses = (t_rows == ti).any(axis=1)
        sel = np.nonzero(uses)[0]
        color = cs.textures[ti].color(sub(sel))
        stats["texture_lookups"] += len(sel)
        for k in range(t_rows.shape[1]):
            on = t_rows[sel, k] == ti
            if on.any():
                vals[k][rows[sel[on]]] = color[on]
    b_rows = btex[rows]
    if (b_rows >= 0).any():
        from .textures.bump import blinn_normal, bound_shading_normal

        for ti in np.unique(b_rows[b_rows >= 0]):
            sel = np.nonzero(b_rows == ti)[0]
            c = sub(sel)
            hu, hv = cs.textures[ti].height_derivatives(c)
            stats["bump_lookups"] += len(sel)
            r = rows[sel]
            scale = mt.bump_scale[sf.mat[r]]
            ns = blinn_normal(sf.ns[r], c.dpdu, c.dpdv, hu, hv, scale)
            sf.ns[r] = bound_shading_normal(ns, sf.ng[r], -rays.d[idx[r]])


# --------------------------------------------------------------------------- the compiled stage

_TABLE_ATTR = "_texture_stage_table"


def texture_table(cs: CompiledScene):
    """Return (TextureTable or None, geometry tuple, materials tuple) of `cs`, built on first use and cached on it.

    The table is None when a texture is of a class the kernel does not know (then the
    numpy path runs).  Only image textures used as a colour build their RGB pyramid,
    only those used as a bump map their luminance pyramid.
    """
    cached = cs.__dict__.get(_TABLE_ATTR)
    key = (cs.textures, cs.materials, cs.accel, cs.obj_world_to_object)
    if cached is not None and all(a is b for a, b in zip(cached[0], key)):
        return cached[1]
    from .textures.kernels import build_table

    mt = cs.materials
    tex = np.ascontiguousarray(mt.tex, np.int64)
    btex = np.ascontiguousarray(mt.bump_tex, np.int64)
    table = build_table(cs.textures, {int(t) for t in tex[tex >= 0]}, {int(t) for t in btex[btex >= 0]})
    ac = cs.accel
    uvs = cs.vertex_uvs if cs.vertex_uvs is not None else np.zeros((0, 2))
    c = np.ascontiguousarray
    geo = (c(cs.obj_mapping, np.int64), c(cs.obj_world_to_object, np.float64).reshape(-1, 4, 4),
           c(cs.plane_u, np.float64).reshape(-1, 3), c(cs.plane_v, np.float64).reshape(-1, 3),
           c(ac.box_min, np.float64), c(ac.box_max, np.float64), c(ac.triangles, np.int64),
           c(ac.vertices, np.float64), c(uvs, np.float64).reshape(-1, 2), c(cs.tri_has_uv, np.bool_))
    mats = (tex, btex, c(mt.bump_scale, np.float64))
    cached = (table, geo, mats)
    cs.__dict__[_TABLE_ATTR] = (key, cached)  # rebuilt if a (shallow) copy swaps what it was built from
    return cached


def _c3(a: np.ndarray) -> np.ndarray:
    """Return `a` if it is a C-contiguous (m, 3) float64 array, else a contiguous copy."""
    return a if (a.dtype == np.float64 and a.flags.c_contiguous) else np.ascontiguousarray(a, np.float64)


def apply_textures(cs: CompiledScene, sf, rays, idx: np.ndarray, vals: list[np.ndarray], stats: Counter) -> None:
    """Replace textured material values in `vals` (in place) and bump the shading normals of `sf`.

    sf : Surface of m hits; rays : the RayQueue; idx : (m,) int index of each hit's ray in `rays`;
    vals : [kd, ks, ke, kr, kt], each (m, 3) float64, edited in place; `sf.ns` (m, 3) is bumped in place;
    stats : Counter, increments ``stage_texture`` (once, if any hit is textured), ``texture_lookups``
    (hits x distinct textures looked up as colours) and ``bump_lookups``.
    """
    m = len(sf.mat)
    if not m:
        return
    t0 = profiling.clock()
    table, geo, mats = texture_table(cs)
    if table is None:
        apply_textures_numpy(cs, sf, rays, idx, vals, stats)
        profiling.add("textures", t0, m)
        return
    from .textures.kernels import CTX_COMPUTE, N_CTX, texture_stage_kernel

    outs = [_c3(v) for v in vals]
    ns = _c3(sf.ns)
    counts = np.zeros(3, np.int64)
    texture_stage_kernel(_c3(sf.p), _c3(sf.ng), ns, sf.mat, sf.obj, sf.kind, sf.prim, sf.u, sf.v,
                         rays.o, rays.d, rays.dist, np.asarray(idx, np.int64), geo, mats, table.arrays(),
                         float(cs.camera.pixel_spread), *outs, counts, np.zeros((0, N_CTX)), CTX_COMPUTE)
    for v, o in zip(vals, outs):
        if o is not v:
            v[...] = o
    if ns is not sf.ns:
        sf.ns[...] = ns
    if counts[0]:
        stats["stage_texture"] += 1
        if counts[1]:
            stats["texture_lookups"] += int(counts[1])
        if counts[2]:
            stats["bump_lookups"] += int(counts[2])
    profiling.add("textures", t0, m)


def warm_kernels() -> None:
    """Compile (or load from the numba cache) the texture stage kernel, with the argument types of a render."""
    from .textures.kernels import CTX_COMPUTE, N_CTX, build_table, texture_stage_kernel

    table = build_table([], set(), set())
    f, i = np.zeros((1, 3)), np.zeros(1, np.int64)
    geo = (i, np.zeros((1, 4, 4)), f, f, f, f, np.zeros((1, 3), np.int64), f, np.zeros((1, 2)), np.zeros(1, np.bool_))
    mats = (np.full((1, 5), -1, np.int64), np.full(1, -1, np.int64), np.zeros(1))
    texture_stage_kernel(f, f, f.copy(), i, i, np.zeros(1, np.int8), i, np.zeros(1), np.zeros(1), f, f, np.zeros(1),
                         i, geo, mats, table.arrays(), 1.0, *(f.copy() for _ in range(5)), np.zeros(3, np.int64),
                         np.zeros((0, N_CTX)), CTX_COMPUTE)
