"""The numpy formulation of the per-hit stages, kept as the test oracle of the numba kernels.

`interact`, `evaluate_materials` and `spawn_secondary` are the vectorised versions that
renderer/interaction.py and renderer/spawn.py replaced; tests/renderer/test_hit_kernels.py
checks the kernels against them on random scenes and rays.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from renderer import accel as A
from renderer.compile import CompiledScene
from renderer.sampling import Dim, combine, sample_phong_lobe, seed_lobe_jitter, stratified_2d, uniform
from renderer.wavefront import RayQueue, Shading, Surface


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 1e-300, n, 1.0)


# --------------------------------------------------------------------------- stage: surface interaction


def interact(cs: CompiledScene, rays: RayQueue, hit: A.Hit, idx: np.ndarray) -> Surface:
    """Return the surface records of the rays at `idx` (all of which hit something)."""
    m = len(idx)
    o, d, t = rays.o[idx], rays.d[idx], hit.t[idx]
    kind, prim = hit.kind[idx], hit.prim[idx]
    p = o + d * t[:, None]
    ng = np.zeros((m, 3))
    ns = None
    err = np.zeros(m)
    mat = np.zeros(m, np.int64)
    obj = np.zeros(m, np.int64)
    ac = cs.accel
    rel = A.ANALYTIC_REL_ERR

    s = np.nonzero(kind == A.SPHERE)[0]
    if len(s):
        k = prim[s]
        c, r = ac.sph_c[k], ac.sph_r[k]
        n_ = _normalize(p[s] - c)
        p[s] = c + n_ * r[:, None]  # reproject onto the sphere
        ng[s] = n_
        err[s] = rel * (np.abs(c).max(axis=1) + r)
        mat[s], obj[s] = cs.sphere_mat[k], cs.sphere_obj[k]
    s = np.nonzero(kind == A.PLANE)[0]
    if len(s):
        k = prim[s]
        n_, q = ac.pl_n[k], ac.pl_p[k]
        p[s] -= n_ * _dot(p[s] - q, n_)[:, None]  # project onto the plane
        ng[s] = n_
        err[s] = rel * (np.abs(p[s]).max(axis=1) + np.abs(q).max(axis=1))
        mat[s], obj[s] = cs.plane_mat[k], cs.plane_obj[k]
    s = np.nonzero(kind == A.BOX)[0]
    if len(s):
        k = prim[s]
        face = hit.face[idx][s].astype(np.int64)
        axis, hi = face // 2, face % 2
        bound = np.where(hi == 1, ac.box_max[k, axis], ac.box_min[k, axis])
        p[s, axis] = bound  # snap onto the face
        g = np.zeros((len(s), 3))
        g[np.arange(len(s)), axis] = np.where(hi == 1, 1.0, -1.0)
        ng[s] = g
        err[s] = rel * (np.abs(p[s]).max(axis=1) + np.abs(ac.box_max[k] - ac.box_min[k]).max(axis=1))
        # Keep the point inside the face by err on its other axes: a hit exactly on an edge then lies on the
        # closed side of the neighbouring face too, so a ray spawned there cannot leave through that face.
        mid = (ac.box_min[k] + ac.box_max[k]) * 0.5
        q = np.clip(p[s], np.minimum(ac.box_min[k] + err[s][:, None], mid), np.maximum(ac.box_max[k] - err[s][:, None], mid))
        q[np.arange(len(s)), axis] = bound
        p[s] = q
        mat[s], obj[s] = cs.box_mat[k], cs.box_obj[k]
    s = np.nonzero(kind == A.TRIANGLE)[0]
    bu, bv = hit.u[idx], hit.v[idx]
    if len(s):
        k = prim[s]
        tri = ac.triangles[k]
        v0, v1, v2 = ac.vertices[tri[:, 0]], ac.vertices[tri[:, 1]], ac.vertices[tri[:, 2]]
        w = 1.0 - bu[s] - bv[s]
        p[s] = v0 * w[:, None] + v1 * bu[s][:, None] + v2 * bv[s][:, None]
        g = np.cross(v1 - v0, v2 - v0)
        gl = np.linalg.norm(g, axis=1)
        degenerate = gl <= 1e-300
        g = g / np.where(degenerate, 1.0, gl)[:, None]
        g[degenerate] = -d[s][degenerate]
        ng[s] = g
        err[s] = ac.tri_err[k]
        mat[s], obj[s] = cs.tri_mat[k], cs.tri_obj[k]
        if cs.features.smooth_normals:
            smooth = cs.tri_smooth[k]
            if smooth.any():
                vn = cs.vertex_normals
                interp = vn[tri[:, 0]] * w[:, None] + vn[tri[:, 1]] * bu[s][:, None] + vn[tri[:, 2]] * bv[s][:, None]
                il = np.linalg.norm(interp, axis=1)
                ok = smooth & (il > 1e-12)
                ns = ng.copy()
                ns[s[ok]] = interp[ok] / il[ok][:, None]
    front = _dot(d, ng) < 0.0
    sign = np.where(front, 1.0, -1.0)[:, None]
    ng = ng * sign
    if ns is None:
        ns = ng.copy()
    else:
        ns = ns * sign
        # An interpolated normal may not face the ray even though the geometric one does:
        # bend it back into the visible hemisphere (bounds shading-normal artefacts).
        back = _dot(ns, -d) <= 1e-6
        if back.any():
            fix = ns[back] + ng[back] * (1e-6 - _dot(ns[back], -d[back]))[:, None] * 2.0
            ns[back] = _normalize(fix)
    return Surface(p, ng, ns, front, err, mat, obj, kind, prim, bu, bv)


# --------------------------------------------------------------------------- stage: materials


def evaluate_materials(cs: CompiledScene, sf: Surface, rays: RayQueue, idx: np.ndarray, stats: Counter) -> Shading:
    """Return the material coefficients at the hits, with textures looked up and bump normals applied."""
    mt = cs.materials
    vals = [mt.diffuse[sf.mat], mt.specular[sf.mat], mt.emissive[sf.mat], mt.reflect[sf.mat], mt.transmit[sf.mat]]
    if cs.features.textures or cs.features.bump:
        from renderer.surface import apply_textures

        apply_textures(cs, sf, rays, idx, vals, stats)
    return Shading(*vals)


# --------------------------------------------------------------------------- stage: spawn


def _lobe(cs: CompiledScene, axis: np.ndarray, exponent: np.ndarray, key: np.ndarray, j: np.ndarray,
          count: np.ndarray, n_side: np.ndarray, transmit: bool) -> tuple[np.ndarray, np.ndarray]:
    """Return (directions, weights) of lobe ray j of `count` about `axis`; weights of a node sum to one."""
    s = cs.scene.sampling
    u1 = uniform(key, Dim.LOBE_U + 16 * j)
    u2 = uniform(key, Dim.LOBE_V + 16 * j)
    su, sv = u1.copy(), u2.copy()
    for c in np.unique(count[count > 1]):  # stratify a node's lobe rays: ray j takes stratum j of c
        m = count == c
        su[m], sv[m] = stratified_2d(j, int(c), u1[m], u2[m])
    if s.lobe_sampling == "importance":
        dirs = sample_phong_lobe(axis, exponent, su, sv)
        weight = 1.0 / count
    else:
        dirs, weight = seed_lobe_jitter(axis, s.lobe_scale, exponent, su, sv)  # log weights, normalised by the caller
    # Directions that fall on the wrong side of the surface are mirrored about its tangent plane.
    side = _dot(dirs, n_side)
    wrong = side > 0 if transmit else side < 0
    if wrong.any():
        dirs[wrong] = dirs[wrong] - 2.0 * side[wrong, None] * n_side[wrong]
    return dirs, np.broadcast_to(weight, (len(dirs),)).astype(np.float64)


def spawn_secondary(cs: CompiledScene, rays: RayQueue, idx: np.ndarray, sf: Surface, sh: Shading,
                    t: np.ndarray, stats: Counter) -> list[RayQueue]:
    """Return the reflection / refraction (and glossy / translucent lobe) rays of the hits."""
    scene = cs.scene
    out: list[RayQueue] = []
    depth = rays.depth[idx]
    room = depth < scene.max_depth
    if not room.any():
        return out
    d = rays.d[idx]
    w = rays.w[idx]
    mt = cs.materials
    kr = sh.kr.copy()
    cos_i = -_dot(d, sf.ns)

    if cs.features.refraction:
        kt = sh.kt
        want = room & (kt.max(axis=1) > 0) & ((w * kt).max(axis=1) >= scene.min_weight)
        if want.any():
            ior = mt.ior[sf.mat]
            eta = np.where(sf.front, 1.0 / ior, ior)
            k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
            tir = want & (k < 0.0)
            kr[tir] += kt[tir]  # total internal reflection: the transmitted share reflects
            go = np.nonzero(want & ~tir)[0]
            if len(go):
                n_ = sf.ns[go]
                T = eta[go, None] * d[go] + (eta[go] * cos_i[go] - np.sqrt(k[go]))[:, None] * n_
                bad = _dot(T, sf.ng[go]) >= 0.0  # bent to the wrong side by the shading normal
                if bad.any():  # refract about the geometric normal instead
                    b = go[bad]
                    ci = -_dot(d[b], sf.ng[b])
                    kk = np.maximum(1.0 - eta[b] ** 2 * (1.0 - ci * ci), 0.0)
                    T[bad] = eta[b, None] * d[b] + (eta[b] * ci - np.sqrt(kk))[:, None] * sf.ng[b]
                T = _normalize(T)
                texp = mt.translucent_exp[sf.mat[go]]
                out += _spawn(cs, rays, idx[go], sf, go, T, w[go] * kt[go], texp, mt.translucent_samples[sf.mat[go]],
                              Dim.CHILD_REFRACT, "refraction", "translucent", True, t[go], stats)

    if cs.features.reflection or cs.features.refraction:
        want = room & (kr.max(axis=1) > 0) & ((w * kr).max(axis=1) >= scene.min_weight)
        go = np.nonzero(want)[0]
        if len(go):
            n_ = sf.ns[go]
            R = d[go] + 2.0 * cos_i[go, None] * n_
            bad = _dot(R, sf.ng[go]) <= 0.0
            if bad.any():
                g = sf.ng[go[bad]]
                R[bad] = d[go[bad]] - 2.0 * _dot(d[go[bad]], g)[:, None] * g
            R = _normalize(R)
            gexp = mt.glossy_exp[sf.mat[go]]
            out += _spawn(cs, rays, idx[go], sf, go, R, w[go] * kr[go], gexp, mt.glossy_samples[sf.mat[go]],
                          Dim.CHILD_REFLECT, "reflection", "glossy", False, t[go], stats)
    return out


def _spawn(cs, rays, ridx, sf, go, ideal, weight, exponent, samples, child_dim, kind, lobe_kind, transmit, t, stats):
    """Return child rays: one ideal ray where there is no lobe, else lobe rays (several at the first hit, and
    for a translucent lobe where a ray that entered there leaves)."""
    parts = []
    depth = rays.depth[ridx]
    key = rays.key[ridx]
    dist = rays.dist[ridx] + t
    has_lobe = exponent >= 0
    sharp = np.nonzero(~has_lobe)[0]
    if len(sharp):
        dd = ideal[sharp]
        o = A.spawn_origin(sf.p[go[sharp]], sf.ng[go[sharp]], sf.err[go[sharp]], dd)
        parts.append(RayQueue(o, dd, weight[sharp], rays.out[ridx[sharp]], combine(key[sharp], child_dim),
                              depth[sharp] + 1, dist[sharp]))
        stats[kind] += len(sharp)
    lob = np.nonzero(has_lobe)[0]
    if len(lob):
        # several at the first hit, and for a translucent lobe where a ray that entered there leaves
        fan = (depth[lob] == 0) | ((depth[lob] == 1) & ~sf.front[go[lob]] if transmit else False)
        count = np.where(fan, samples[lob], 1).astype(np.int64)
        dirs_all, w_all, rows_all, j_all = [], [], [], []
        for j in range(int(count.max())):
            sel = np.nonzero(count > j)[0]
            kk = key[lob[sel]]
            dirs, lw = _lobe(cs, ideal[lob[sel]], exponent[lob[sel]], kk, j, count[sel],
                             sf.ng[go[lob[sel]]], transmit)
            dirs_all.append(dirs)
            w_all.append(lw)
            rows_all.append(sel)
            j_all.append(np.full(len(sel), j))
        dirs = np.concatenate(dirs_all)
        lw = np.concatenate(w_all)
        rows = np.concatenate(rows_all)
        jj = np.concatenate(j_all)
        if cs.scene.sampling.lobe_sampling == "cone_jitter":
            # lw holds log weights: normalise each node's rays to sum to one, relative to the node's best ray
            best = np.full(len(lob), -np.inf)
            np.maximum.at(best, rows, lw)
            finite = np.isfinite(best[rows])
            lw = np.where(finite, np.exp(lw - np.where(finite, best[rows], 0.0)), 1.0)
            total = np.bincount(rows, weights=lw, minlength=len(lob))
            lw = lw / total[rows]
        src = lob[rows]
        o = A.spawn_origin(sf.p[go[src]], sf.ng[go[src]], sf.err[go[src]], dirs)
        ww = weight[src] * lw[:, None]
        parts.append(RayQueue(o, dirs, ww, rays.out[ridx[src]], combine(key[src], child_dim + 16 * (jj + 1)),
                              depth[src] + 1, dist[src]))
        stats[lobe_kind] += len(src)
    return parts


