"""The wavefront integrator: radiance for a batch of camera samples, one stage at a time.

A wavefront is a struct of arrays (`RayQueue`).  Each bounce runs named stages
over the whole queue: intersect -> misses -> volumes -> surface interaction ->
material evaluation (textures, bump) -> direct lighting with one batched shadow
query -> spawn reflection / refraction / glossy / translucent rays -> compact.
No stage loops over rays in Python; stages the compiled scene does not list in
`features` are never entered.  Radiance scatters back by each ray's `out` index.

Shading is the classic model (per hit, with the shading normal N facing the
incoming ray):

    L = emissive + ambient * diffuse
        + sum_lights visibility * color * (diffuse * max(0, N.L) + specular * max(0, R.V)^shininess)
        + reflect * L_reflected + transmit * L_transmitted

Refraction follows Snell's law; entering or leaving is decided by the side of the
geometric normal; on total internal reflection the transmitted share is added to
the reflected one.  A ray tree stops at `max_depth` and wherever a ray's
throughput falls below `min_weight` (max over channels).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from . import accel as A
from . import lights as L
from .compile import CompiledScene
from .wavefront import RayQueue, Shading, Surface
from .sampling import Dim, combine, sample_phong_lobe, seed_lobe_jitter, stratified_2d, uniform



def accumulate(L: np.ndarray, idx: np.ndarray, values: np.ndarray) -> None:
    """L[idx] += values for (n,3) L with repeated indices (bincount per channel: 4x faster than np.add.at)."""
    n = len(L)
    for c in range(L.shape[1]):
        L[:, c] += np.bincount(idx, weights=values[:, c], minlength=n)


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
        if "smooth_normals" in cs.features:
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
    if "textures" in cs.features or "bump" in cs.features:
        from .surface import apply_textures

        apply_textures(cs, sf, rays, idx, vals, stats)
    return Shading(*vals)


# --------------------------------------------------------------------------- stage: direct lighting


def direct_lighting(cs: CompiledScene, sf: Surface, sh: Shading, d: np.ndarray, key: np.ndarray,
                    depth: np.ndarray, w: np.ndarray, stats: Counter) -> np.ndarray:
    """Return (m,3) light reflected directly from the scene's lights, shadows from one batched query.

    Hits whose throughput `w` times (diffuse + specular) is under the scene's `min_weight`
    cast no shadow rays: their direct light could not change the pixel by more than the
    pruning threshold that already stops their ray trees.
    """
    m = len(sf.p)
    out = np.zeros((m, 3))
    if "lights" not in cs.features:
        return out
    lit = (w * (sh.kd + sh.ks)).max(axis=1) >= max(cs.scene.min_weight, 1e-300)
    if not lit.any():
        return out
    lt = cs.lights
    cap = L.capacity(lt, int(lit.sum()))
    rows = np.empty(cap, np.int64)
    origin = np.empty((cap, 3))
    ldir = np.empty((cap, 3))
    tmax = np.empty(cap)
    contrib = np.empty((cap, 3))
    gx, gy = L.area_grids(lt)
    k = L.light_samples(
        sf.p, sf.ns, sf.ng, sf.err, np.ascontiguousarray(-d), sh.kd, sh.ks, cs.materials.shininess[sf.mat],
        key, depth, lit, "specular" in cs.features,
        lt.point_pos, lt.point_color, lt.point_inv_sq, lt.dir_dir, lt.dir_color,
        lt.area_center, lt.area_radius, lt.area_color, lt.area_samples, gx, gy, lt.area_inv_sq, L.LIGHT_DIM,
        rows, origin, ldir, tmax, contrib)
    if k == 0:
        return out
    rows, origin, ldir, tmax, contrib = rows[:k], origin[:k], ldir[:k], tmax[:k], contrib[:k]
    stats["shadow"] += k
    visible = ~cs.accel.occluded(origin, ldir, tmax)
    contrib *= visible[:, None]
    if "volumes" in cs.features and cs.scene.volume_shadows:
        from .volumes import transmittance

        live = np.nonzero(visible)[0]
        if len(live):
            contrib[live] *= transmittance(cs, origin[live], ldir[live], tmax[live], stats)
    for c in range(3):
        out[:, c] = np.bincount(rows, weights=contrib[:, c], minlength=m)
    return out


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

    if "refraction" in cs.features:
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

    if "reflection" in cs.features or "refraction" in cs.features:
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
    """Return child rays: one ideal ray where there is no lobe, else lobe rays (several at the first hit)."""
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
        count = np.where(depth[lob] == 0, samples[lob], 1).astype(np.int64)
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
        if cs.scene.sampling.lobe_sampling == "seed":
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


# --------------------------------------------------------------------------- the loop


def radiance(cs: CompiledScene, o: np.ndarray, d: np.ndarray, key: np.ndarray, stats: Counter) -> np.ndarray:
    """Return (n,3) float64 radiance along camera rays (o, d) with RNG keys `key`."""
    n = len(o)
    L = np.zeros((n, 3))
    stats["camera"] += n
    rays = RayQueue(o, d, np.ones((n, 3)), np.arange(n, dtype=np.int64), key, np.zeros(n, np.int64), np.zeros(n))
    background = np.array(cs.scene.background, np.float64)
    ambient = np.array(cs.scene.ambient, np.float64)
    while len(rays):
        stats["wavefronts"] += 1
        hit = cs.accel.intersect(rays.o, rays.d)
        missed = np.nonzero(hit.kind == A.MISS)[0]
        hits = np.nonzero(hit.kind != A.MISS)[0]
        w = rays.w
        if "volumes" in cs.features:
            from .volumes import volume_stage

            # Adds the media in front of each hit (or along each miss) and attenuates throughput.
            emitted, w = volume_stage(cs, rays, hit.t, stats)
            accumulate(L, rays.out, emitted)
        if len(missed) and background.any():
            accumulate(L, rays.out[missed], w[missed] * background)
        if not len(hits):
            break
        rays.w = w
        sf = interact(cs, rays, hit, hits)
        sh = evaluate_materials(cs, sf, rays, hits, stats)
        local = sh.ke + ambient * sh.kd
        local = local + direct_lighting(cs, sf, sh, rays.d[hits], rays.key[hits], rays.depth[hits], w[hits], stats)
        accumulate(L, rays.out[hits], w[hits] * local)
        children = spawn_secondary(cs, rays, hits, sf, sh, hit.t[hits], stats)
        rays = _within_budget(RayQueue.concat(children), n, stats)
    bad = ~np.isfinite(L).all(axis=1)
    if bad.any():  # never let a NaN/Inf reach the film; counted so tests can insist on zero
        stats["nonfinite"] += int(bad.sum())
        L[bad] = 0.0
    return L


# Live rays one camera sample may have in a wavefront.  Trees of ordinary scenes stay far below it
# (a glass tree at depth 6 has 64 leaves; lobe rays fan out once); materials with reflect + transmit
# near 2 and min_weight 0 would otherwise grow as 2^depth.
TREE_BUDGET = 256


def _within_budget(rays: RayQueue, n: int, stats: Counter) -> RayQueue:
    """Return `rays` with each sample's live rays cut to TREE_BUDGET, keeping its heaviest (ties by key).

    The choice depends only on the sample's own rays, so images stay independent of tiling.
    """
    if len(rays) <= TREE_BUDGET:
        return rays
    counts = np.bincount(rays.out, minlength=n)
    if counts.max() <= TREE_BUDGET:
        return rays
    order = np.lexsort((rays.key, -rays.w.max(axis=1), rays.out))
    out_sorted = rays.out[order]
    first = np.searchsorted(out_sorted, out_sorted, side="left")
    rank = np.arange(len(order)) - first
    keep = np.sort(order[rank < TREE_BUDGET])
    stats["pruned_by_budget"] += len(rays) - len(keep)
    return RayQueue(rays.o[keep], rays.d[keep], rays.w[keep], rays.out[keep], rays.key[keep],
                    rays.depth[keep], rays.dist[keep])


def camera_rays(cs: CompiledScene, px: np.ndarray, py: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return camera rays through film positions (pixels), with lens samples from the keys."""
    if "depth_of_field" in cs.features:
        return cs.camera.generate(px, py, uniform(key, Dim.LENS_U), uniform(key, Dim.LENS_V))
    return cs.camera.generate(px, py)
