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

Footprint (texture filtering).  Each camera sample stands for a share of its
pixel, so its footprint is a cone of width ``w = spread * distance`` (path
length) with ``spread = pixel_spread / sqrt(N)`` (:func:`sample_spread`), N the
samples per pixel the sample stands among (:func:`samples_per_pixel`: uniform
``spp``; adaptive ``4**level`` of its cell; progressive the power-of-two prefix of
the pixel's sequence it completes, at least ``min_spp``) -- the way pbrt scales ray differentials by
1/sqrt(spp).  It is a pure function of the sample's in-pixel index, computed once
per ``radiance()`` call and looked up by each ray's camera sample (``rays.out``),
so secondary rays inherit it and images stay bit-identical for any tiling,
batching or worker count.  As N grows every footprint shrinks and the pixel
converges to the texture's area average over the pixel, not to a blurred one.

On the surface the footprint is two full-width axes in the tangent plane (a
square cross-section's covariance is isotropic, so any pair of perpendicular
axes describes it, whatever the square's rotation):
``a1`` along the ray direction projected on the plane, of length
``w / max(|cos theta|, COS_MIN)`` (theta between ray and geometric normal,
COS_MIN = 1e-3), and ``a2 = n x a1`` of length w.  They are carried into object
space by the object's world-to-object matrix (``ctx.dp``) and into uv by a
least-squares solve ``a = du dP/du + dv dP/dv`` in the derivatives' own space
(``ctx.duv``; where dP/du and dP/dv are parallel or zero, width |a| over the
geometric mean of |dP/du|, |dP/dv|).  The textures use them as
:mod:`renderer.textures.image` (MIP level from the minor width, up to 8 probes
along the major axis) and :mod:`renderer.textures.procedural` (a box per uv or
texture-space axis for checkers; an isotropic width for noise) document.
``ctx.footprint`` (the minor width in uv) and ``ctx.p_footprint`` (w) remain
as the isotropic summaries that contexts without axes use.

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
from .compile import MAPPING_CODES, CompiledScene
from .textures.kernels import COS_MIN

_UV, _SPHERICAL, _PLANAR, _CYLINDRICAL = (MAPPING_CODES[k] for k in ("uv", "spherical", "planar", "cylindrical"))


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=1)


def samples_per_pixel(sampling, sidx: np.ndarray) -> np.ndarray:
    """Return (n,) float64: how many samples of its pixel each camera sample stands among.

    sampling : the scene's Sampling; sidx : (n,) int64 index of each sample within its pixel.
    uniform: ``spp``; adaptive: ``4**level`` of the cell (``renderer.adaptive.cell_id`` numbers a
    pixel's cells level by level, level 1 holding ids 1..4, level 2 ids 5..20, ...); progressive: the
    first power of two above the index (the prefix of the pixel's sequence it completes, a
    stratified net), at least ``min_spp`` (every pixel takes that many) and at most ``max_spp``.
    A pure function of the sample, so images do not depend on tiling, batching or workers.
    """
    i = np.asarray(sidx, np.int64)
    if sampling.mode == "uniform":
        return np.full(i.shape, float(sampling.spp))
    if sampling.mode == "adaptive":
        level = np.ones(i.shape, np.int64)
        for k in range(2, 2 + sampling.max_depth):
            level += i >= (4 ** k - 1) // 3
        return np.ldexp(1.0, 2 * level)  # 4.0 ** level exactly, without a pow per sample
    n = np.ones(i.shape, np.int64)
    while (n <= i).any():  # the smallest power of two n > i
        n = np.where(n <= i, 2 * n, n)
    return np.minimum(np.maximum(n, sampling.min_spp), sampling.max_spp).astype(np.float64)


def sample_spread(cs: CompiledScene, sidx: np.ndarray | None, n: int) -> np.ndarray:
    """Return (n,) float64 ray-cone width per unit distance of n camera samples with in-pixel indices `sidx`.

    ``pixel_spread / sqrt(samples_per_pixel)``: the side of the pixel's share each sample stands for
    (pbrt scales its ray differentials the same way); `sidx` None means one sample per pixel.
    """
    spread = float(cs.camera.pixel_spread)
    if sidx is None:
        return np.full(n, spread)
    return spread / np.sqrt(samples_per_pixel(cs.scene.sampling, sidx))


def texture_context(cs: CompiledScene, sf, rays, idx: np.ndarray, rows: np.ndarray, spread=None):
    """Return the TextureContext of hits `rows` (indices into the Surface `sf`): the numpy oracle.

    sf : Surface of m hits; rays : RayQueue; idx : (m,) int ray of each hit; rows : (k,) int hits to map;
    spread : (samples,) float64 cone width per unit distance of each camera sample (indexed by
    ``rays.out``), None for ``cs.camera.pixel_spread`` everywhere.
    The context's p, dpdu, dpdv are (k, 3), uv (k, 2), footprint and p_footprint (k,) float64,
    duv (k, 2, 2) and dp (k, 2, 3) the footprint's axes in uv and object space.
    """
    from .textures import TextureContext
    from .textures import bump as B
    from .textures import mapping as M
    from .textures.image import aniso_widths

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

    # the footprint: the ray cone's width at the path length, two axes on the tangent plane
    d = rays.d[idx[rows]]
    ng = sf.ng[rows]
    dist = rays.dist[idx[rows]] + np.linalg.norm(p - rays.o[idx[rows]], axis=1)
    sp = np.full(m, float(cs.camera.pixel_spread)) if spread is None else np.asarray(spread, np.float64)[rays.out[idx[rows]]]
    width = sp * dist
    dn = np.einsum("ij,ij->i", d, ng)
    t = d - dn[:, None] * ng
    lt = _norm(t)
    frame, _ = B.orthonormal_frame(ng)
    t1 = np.where((lt > 1e-6)[:, None], t / np.where(lt > 1e-6, lt, 1.0)[:, None], frame)
    g1 = (width / np.maximum(np.abs(dn), COS_MIN))[:, None] * t1
    g2 = width[:, None] * np.cross(ng, t1)
    x1 = np.einsum("nij,nj->ni", w2o[:, :3, :3], g1)
    x2 = np.einsum("nij,nj->ni", w2o[:, :3, :3], g2)
    world = (kind == A.TRIANGLE) & (mapping == _UV) & cs.tri_has_uv[np.where(kind == A.TRIANGLE, prim, 0)] \
        if len(cs.tri_has_uv) else np.zeros(m, bool)
    y1 = np.where(world[:, None], g1, x1)
    y2 = np.where(world[:, None], g2, x2)
    duv = np.stack([_to_uv(y1, dpdu, dpdv), _to_uv(y2, dpdu, dpdv)], axis=1)
    # the isotropic uv width (a summary; lookups use the axes): the minor width
    iso = _fallback_scale(dpdu, dpdv)
    deg = ~_regular(dpdu, dpdv)
    duv[deg, 0, 0], duv[deg, 0, 1] = _norm(y1[deg]) / iso[deg], 0.0
    duv[deg, 1, 0], duv[deg, 1, 1] = 0.0, _norm(y2[deg]) / iso[deg]
    footprint = np.empty(m)
    aniso_widths(np.ascontiguousarray(duv), 1.0, 1.0, 0.0, footprint)
    return TextureContext(p=p_obj, uv=uv, dpdu=dpdu, dpdv=dpdv, footprint=footprint, p_footprint=width,
                          duv=duv, dp=np.stack([x1, x2], axis=1))


def _gram(dpdu: np.ndarray, dpdv: np.ndarray):
    # (guu, guv, gvv, det) of the derivative pairs, each (k,)
    guu = np.einsum("ij,ij->i", dpdu, dpdu)
    gvv = np.einsum("ij,ij->i", dpdv, dpdv)
    guv = np.einsum("ij,ij->i", dpdu, dpdv)
    return guu, guv, gvv, guu * gvv - guv * guv


def _regular(dpdu: np.ndarray, dpdv: np.ndarray) -> np.ndarray:
    # (k,) bool: dP/du and dP/dv span the tangent plane well enough to solve for uv
    guu, _, gvv, det = _gram(dpdu, dpdv)
    with np.errstate(invalid="ignore", over="ignore"):
        return (det > 1e-12 * (guu * gvv)) & np.isfinite(det)


def _fallback_scale(dpdu: np.ndarray, dpdv: np.ndarray) -> np.ndarray:
    # (k,) the isotropic fallback's world units per uv unit: the geometric mean of |dP/du| and |dP/dv|
    return np.sqrt(np.maximum(_norm(dpdu) * _norm(dpdv), 1e-300))


def _to_uv(y: np.ndarray, dpdu: np.ndarray, dpdv: np.ndarray) -> np.ndarray:
    """Return (k, 2) (du, dv) of tangent vectors y (k, 3): y = du dP/du + dv dP/dv in the least-squares sense."""
    guu, guv, gvv, det = _gram(dpdu, dpdv)
    ru = np.einsum("ij,ij->i", y, dpdu)
    rv = np.einsum("ij,ij->i", y, dpdv)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        inv = np.where(_regular(dpdu, dpdv), 1.0 / np.where(det != 0, det, 1.0), 0.0)
        return np.stack([(gvv * ru - guv * rv) * inv, (guu * rv - guv * ru) * inv], axis=1)


def apply_textures_numpy(cs: CompiledScene, sf, rays, idx: np.ndarray, vals: list[np.ndarray],
                         stats: Counter, spread=None) -> None:
    """Replace textured material values in `vals` (in place) and bump `sf.ns`: the numpy oracle of apply_textures."""
    mt = cs.materials
    tex = mt.tex[sf.mat]  # (m, 5)
    btex = mt.bump_tex[sf.mat]
    need = (tex >= 0).any(axis=1) | (btex >= 0)
    rows = np.nonzero(need)[0]
    if not len(rows):
        return
    stats["stage_texture"] += 1
    ctx = texture_context(cs, sf, rays, idx, rows, spread)
    from .textures import TextureContext

    def sub(sel: np.ndarray) -> "TextureContext":
        return TextureContext(ctx.p[sel], ctx.uv[sel], ctx.dpdu[sel], ctx.dpdv[sel], ctx.footprint[sel],
                              ctx.p_footprint[sel], ctx.duv[sel], ctx.dp[sel])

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


def apply_textures(cs: CompiledScene, sf, rays, idx: np.ndarray, vals: list[np.ndarray], stats: Counter,
                   spread: np.ndarray | None = None, detail: np.ndarray | None = None) -> None:
    """Replace textured material values in `vals` (in place) and bump the shading normals of `sf`.

    sf : Surface of m hits; rays : the RayQueue; idx : (m,) int index of each hit's ray in `rays`;
    spread : (samples,) float64 ray-cone width per unit distance of each camera sample, indexed by
    ``rays.out`` (:func:`sample_spread`); None gives every ray ``cs.camera.pixel_spread`` (one sample
    per pixel);
    vals : [kd, ks, ke, kr, kt], each (m, 3) float64, edited in place; `sf.ns` (m, 3) is bumped in place;
    stats : Counter, increments ``stage_texture`` (once, if any hit is textured), ``texture_lookups``
    (hits x distinct textures looked up as colours) and ``bump_lookups``;
    detail : (m,) float64 zeros, or None: filled with the relative spread of each hit's diffuse texture over its
    footprint (``textures.kernels.checker_spread``; checkers only, 0 elsewhere and on the numpy path)
    """
    m = len(sf.mat)
    if not m:
        return
    table, geo, mats = texture_table(cs)
    if table is None:
        apply_textures_numpy(cs, sf, rays, idx, vals, stats, spread)
        return
    from .textures.kernels import CTX_COMPUTE, N_CTX, texture_stage_kernel

    outs = [_c3(v) for v in vals]
    ns = _c3(sf.ns)
    counts = np.zeros(3, np.int64)
    idx = np.asarray(idx, np.int64)
    if spread is None:
        hit_spread = np.full(m, float(cs.camera.pixel_spread))
    else:
        hit_spread = np.ascontiguousarray(np.asarray(spread, np.float64)[rays.out[idx]])
    texture_stage_kernel(_c3(sf.p), _c3(sf.ng), ns, sf.mat, sf.obj, sf.kind, sf.prim, sf.u, sf.v,
                         rays.o, rays.d, rays.dist, idx, geo, mats, table.arrays(),
                         hit_spread, *outs, counts, np.zeros((0, N_CTX)), CTX_COMPUTE,
                         np.zeros(0) if detail is None else detail)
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


def warm_kernels() -> None:
    """Compile (or load from the numba cache) the texture stage kernel, with the argument types of a render."""
    from .textures.kernels import CTX_COMPUTE, N_CTX, build_table, texture_stage_kernel

    table = build_table([], set(), set())
    f, i = np.zeros((1, 3)), np.zeros(1, np.int64)
    geo = (i, np.zeros((1, 4, 4)), f, f, f, f, np.zeros((1, 3), np.int64), f, np.zeros((1, 2)), np.zeros(1, np.bool_))
    mats = (np.full((1, 5), -1, np.int64), np.full(1, -1, np.int64), np.zeros(1))
    texture_stage_kernel(f, f, f.copy(), i, i, np.zeros(1, np.int8), i, np.zeros(1), np.zeros(1), f, f, np.zeros(1),
                         i, geo, mats, table.arrays(), np.ones(1), *(f.copy() for _ in range(5)), np.zeros(3, np.int64),
                         np.zeros((0, N_CTX)), CTX_COMPUTE, np.zeros(0))
