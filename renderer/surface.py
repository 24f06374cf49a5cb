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
CompiledScene).  The vectorised numpy implementation it replaced,
``renderer.reference.texture_stage``, is the tests' oracle (and the fallback for a
texture class the table does not know).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from .compile import CompiledScene
from .wavefront import Rays, Shading, Surface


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
    # the smallest power of two n > i: frexp writes i as m * 2**e with 0.5 <= m < 1 (e = 0 for i = 0), so n = 2**e,
    # exact in float64 for any index (one pass, where doubling n until it passes i took one per power of two)
    n = np.ldexp(1.0, np.frexp(i.astype(np.float64))[1])
    return np.minimum(np.maximum(n, float(sampling.min_spp)), float(sampling.max_spp))


def sample_spread(cs: CompiledScene, sidx: np.ndarray | None, n: int) -> np.ndarray:
    """Return (n,) float64 ray-cone width per unit distance of n camera samples with in-pixel indices `sidx`.

    ``pixel_spread / sqrt(samples_per_pixel)``: the side of the pixel's share each sample stands for
    (pbrt scales its ray differentials the same way); `sidx` None means one sample per pixel.
    """
    spread = float(cs.camera.pixel_spread)
    if sidx is None:
        return np.full(n, spread)
    return spread / np.sqrt(samples_per_pixel(cs.scene.sampling, sidx))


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
        from .reference.texture_stage import apply_textures_numpy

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
    texture_stage_kernel(sf._replace(p=_c3(sf.p), ng=_c3(sf.ng), ns=ns), rays.record(), idx, geo, mats,
                         table.arrays(), hit_spread, Shading(*outs), counts, np.zeros((0, N_CTX)), CTX_COMPUTE,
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
    sf = Surface(f, f, f.copy(), np.ones(1, np.bool_), np.zeros(1), i, i, np.zeros(1, np.int8), i, np.zeros(1),
                 np.zeros(1))
    rays = Rays(f, f, f, i, np.zeros(1, np.uint64), i, np.zeros(1))
    texture_stage_kernel(sf, rays, i, geo, mats, table.arrays(), np.ones(1), Shading(*(f.copy() for _ in range(5))),
                         np.zeros(3, np.int64), np.zeros((0, N_CTX)), CTX_COMPUTE, np.zeros(0))
