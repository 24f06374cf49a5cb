"""The texture stage in numpy: the oracle of `renderer.surface.apply_textures` and its numba kernel.

`texture_context` computes the texture context of hits (object-space point, uv per mapping, dP/du, dP/dv,
the footprint's axes in uv and object space) and `apply_textures_numpy` the textured colours and bumped
normals through the textures' own vectorised methods (``CompiledTexture.color`` / ``height_derivatives``),
as ``renderer.textures.kernels.texture_stage_kernel`` does in one loop; see renderer/surface.py for the
definitions.  `apply_textures` also falls back to `apply_textures_numpy` for a texture class the kernel's
table cannot hold (none of the scene model's).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from .. import accel as A
from ..compile import MAPPING_CODES, CompiledScene
from ..textures.kernels import COS_MIN

__all__ = ["texture_context", "apply_textures_numpy"]

_UV, _SPHERICAL, _PLANAR, _CYLINDRICAL = (MAPPING_CODES[k] for k in ("uv", "spherical", "planar", "cylindrical"))


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=1)


def texture_context(cs: CompiledScene, sf, rays, idx: np.ndarray, rows: np.ndarray, spread=None):
    """Return the TextureContext of hits `rows` (indices into the Surface `sf`): the numpy oracle.

    sf : Surface of m hits; rays : RayQueue; idx : (m,) int ray of each hit; rows : (k,) int hits to map;
    spread : (samples,) float64 cone width per unit distance of each camera sample (indexed by
    ``rays.out``), None for ``cs.camera.pixel_spread`` everywhere.
    The context's p, dpdu, dpdv are (k, 3), uv (k, 2), footprint and p_footprint (k,) float64,
    duv (k, 2, 2) and dp (k, 2, 3) the footprint's axes in uv and object space.
    """
    from ..textures import TextureContext
    from ..textures import bump as B
    from ..textures import mapping as M
    from ..textures.image import aniso_widths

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
    from ..textures import TextureContext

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
        from ..textures.bump import blinn_normal, bound_shading_normal

        for ti in np.unique(b_rows[b_rows >= 0]):
            sel = np.nonzero(b_rows == ti)[0]
            c = sub(sel)
            hu, hv = cs.textures[ti].height_derivatives(c)
            stats["bump_lookups"] += len(sel)
            r = rows[sel]
            scale = mt.bump_scale[sf.mat[r]]
            ns = blinn_normal(sf.ns[r], c.dpdu, c.dpdv, hu, hv, scale)
            sf.ns[r] = bound_shading_normal(ns, sf.ng[r], -rays.d[idx[r]])
