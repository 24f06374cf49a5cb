"""Spawning the next wavefront: reflection, refraction, glossy and translucent rays of every hit, one numba kernel.

Per hit (shading normal ``ns`` and geometric normal ``ng`` facing the incoming ray,
``cos_i = -d . ns``), while ``depth < max_depth``:

* **refraction** where the material transmits and ``max(w * kt) >= min_weight``: Snell's
  law with ``eta = 1 / ior`` entering (front side) and ``ior`` leaving; total internal
  reflection adds the transmitted share to the reflected one; a direction the shading
  normal bends to the wrong side of the surface is refracted about ``ng`` instead.
* **reflection** where ``max(w * kr) >= min_weight``: the mirror direction about ``ns``
  (about ``ng`` if that would go below the surface).
* A material with a lobe (``glossy`` for reflection, ``translucent`` for transmission)
  replaces the ideal ray by lobe rays about it: ``samples`` of them at the first hit,
  stratified over an exact grid, one below it, except that a translucent lobe fans out again
  where a ray that entered at the first hit leaves (a hit from inside at depth 1: the glass's
  second interface, whose blur carries as much of the pixel's noise as the first's; each ray
  weighs 1 / samples, so the estimate's mean is the one ray's).  ``importance`` lobes sample cos^n
  exactly (weight 1 / count); ``cone_jitter`` lobes (the classic scheme, see
  docs/origins.md; ``seed`` is its deprecated alias) jitter over the disk of radius
  1 / scale and weigh each ray by cos^n normalised over the node's rays (in log space,
  so huge n keeps the ray nearest the ideal direction).  Lobe rays that fall on the wrong side
  of the surface are mirrored about its tangent plane.

Low-discrepancy lobe samples (``lds`` on): a hit's lobe directions are points of its pixel's
scrambled Sobol sequences, one 2-D sequence per (branch, depth), at the hit's index in them: a
first hit's camera sample index, below it the ray's ``li``.  A hit passes an index on to the
children of one branch, the heavier of refraction and reflection (its largest weight; refraction on
a tie): lobe ray jj of a node of c gets ``index * c + jj``, an ideal ray the index itself; the other
branch's children get -1 and draw from the ray-key hash, so no two rays of a pixel at one depth
share an index.  The pixel's lobe rays below its first hit are so stratified over all of its
samples (a prefix of a (0, 2)-sequence) where they were independent draws.

Origins follow the one offset policy (:func:`renderer.accel.spawn_origin`): the hit
point moved by its error bound along ``ng``, to the side the new ray leaves on.
Children are written hit by hit (refraction first), so the rays of one camera sample
keep their relative order whatever else shares the wavefront.  The numpy formulation
this was ported from is the test oracle in ``tests/renderer/oracle_integrator.py``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .jit import njit
from .sampling import Dim
from .sampling_kernels import combine, phong_lobe, seed_lobe, uniform
from .sobol import DimPair
from .sobol import sample_2d_seeded, seeds
from .wavefront import RayQueue

# Counters returned by the kernel, in this order.
SPAWN_KINDS = ("reflection", "refraction", "glossy", "translucent")
# Decision ids (renderer.sampling.Dim) as module constants, which numba freezes into the kernel.
_LOBE_U, _LOBE_V, _CHILD_REFLECT, _CHILD_REFRACT = Dim.LOBE_U, Dim.LOBE_V, Dim.CHILD_REFLECT, Dim.CHILD_REFRACT
_PAIR_REFLECT, _PAIR_REFRACT, _PAIR_DEPTH = DimPair.LOBE_REFLECT, DimPair.LOBE_REFRACT, DimPair.DEPTH


@njit(cache=True, inline="always")
def _refract(dx, dy, dz, nsx, nsy, nsz, ngx, ngy, ngz, eta, cos_i, k):
    # the refracted unit direction (k = 1 - eta^2 (1 - cos_i^2) >= 0)
    a = eta * cos_i - math.sqrt(k)
    tx, ty, tz = eta * dx + a * nsx, eta * dy + a * nsy, eta * dz + a * nsz
    if tx * ngx + ty * ngy + tz * ngz >= 0.0:  # bent to the wrong side by the shading normal
        ci = -(dx * ngx + dy * ngy + dz * ngz)
        kk = max(1.0 - eta * eta * (1.0 - ci * ci), 0.0)
        a = eta * ci - math.sqrt(kk)
        tx, ty, tz = eta * dx + a * ngx, eta * dy + a * ngy, eta * dz + a * ngz
    ln = math.sqrt(tx * tx + ty * ty + tz * tz)
    if ln > 1e-300:
        tx, ty, tz = tx / ln, ty / ln, tz / ln
    return tx, ty, tz


@njit(cache=True, inline="always")
def _reflect(dx, dy, dz, nsx, nsy, nsz, ngx, ngy, ngz, cos_i):
    # the mirror unit direction
    rx, ry, rz = dx + 2.0 * cos_i * nsx, dy + 2.0 * cos_i * nsy, dz + 2.0 * cos_i * nsz
    if rx * ngx + ry * ngy + rz * ngz <= 0.0:
        c = 2.0 * (dx * ngx + dy * ngy + dz * ngz)
        rx, ry, rz = dx - c * ngx, dy - c * ngy, dz - c * ngz
    ln = math.sqrt(rx * rx + ry * ry + rz * rz)
    if ln > 1e-300:
        rx, ry, rz = rx / ln, ry / ln, rz / ln
    return rx, ry, rz


@njit(cache=True, inline="always")
def _max3(a, j):
    return max(a[j, 0], a[j, 1], a[j, 2])


@njit(cache=True, inline="always")
def _emit(kids, k, origin, dx, dy, dz, w3, out_i, key, depth, dist, li):
    # write child ray k (into the arrays `kids`: o, d, w flat, three numbers a ray, then out, key, depth, dist, li)
    # with the offset origin (origin: the hit point, its geometric normal and error bound).  The arrays are
    # _write_children's parameters, so the compiler no longer knows that they share one length and that o, d
    # and w have rows of 3: indexing (k, c) loaded each array's row length and wrapped a negative k for each
    # array.  Flat arrays and an unsigned index (numba wraps only signed indices) make each store an add.
    (px, py, pz), (ngx, ngy, ngz), err = origin
    o_o, o_d, o_w, o_out, o_key, o_depth, o_dist, o_li = kids
    u = np.uint64(k)
    r0 = u * np.uint64(3)
    r1 = r0 + np.uint64(1)
    r2 = r0 + np.uint64(2)
    side = err if dx * ngx + dy * ngy + dz * ngz >= 0.0 else -err
    o_o[r0] = px + ngx * side
    o_o[r1] = py + ngy * side
    o_o[r2] = pz + ngz * side
    o_d[r0], o_d[r1], o_d[r2] = dx, dy, dz
    o_w[r0], o_w[r1], o_w[r2] = w3
    o_out[u] = out_i
    o_key[u] = key
    o_depth[u] = depth
    o_dist[u] = dist
    o_li[u] = li


class SpawnParams(NamedTuple):
    """The scene's settings `spawn_kernel` reads: max_depth (bounces), min_weight (the pruning threshold),
    refraction_on, reflection_on (the scene's features), importance (lobe sampling "importance", else the
    cone-jitter scheme), lobe_scale (that scheme's disk scale)."""

    max_depth: int
    min_weight: float
    refraction_on: bool
    reflection_on: bool
    importance: bool
    lobe_scale: float


@njit(cache=True, nogil=True)
def _count_children(rays, idx, sf, sh, mt, params, n_t, n_r, tir):
    # Pass 1 of spawn_kernel: how many refracted (n_t) and reflected (n_r) children each hit has, and whether
    # it reflects totally (tir); return (their total, the most lobe rays of one hit).
    d, w, depth = rays.d, rays.w, rays.depth
    kr, kt = sh.kr, sh.kt
    min_weight, refraction_on, reflection_on = params.min_weight, params.refraction_on, params.reflection_on
    total = 0
    most = 0
    for j in range(idx.shape[0]):
        i = idx[j]
        if depth[i] >= params.max_depth:
            continue
        mj = sf.mat[j]
        first = depth[i] == 0
        kr_max = _max3(kr, j)
        wkr = max(w[i, 0] * kr[j, 0], w[i, 1] * kr[j, 1], w[i, 2] * kr[j, 2])
        if refraction_on and _max3(kt, j) > 0.0 and max(w[i, 0] * kt[j, 0], w[i, 1] * kt[j, 1], w[i, 2] * kt[j, 2]) >= min_weight:
            cos_i = -(d[i, 0] * sf.ns[j, 0] + d[i, 1] * sf.ns[j, 1] + d[i, 2] * sf.ns[j, 2])
            eta = 1.0 / mt.ior[mj] if sf.front[j] else mt.ior[mj]
            if 1.0 - eta * eta * (1.0 - cos_i * cos_i) < 0.0:
                tir[j] = True  # the transmitted share reflects
                kr_max = max(kr[j, 0] + kt[j, 0], kr[j, 1] + kt[j, 1], kr[j, 2] + kt[j, 2])
                wkr = max(w[i, 0] * (kr[j, 0] + kt[j, 0]), w[i, 1] * (kr[j, 1] + kt[j, 1]),
                          w[i, 2] * (kr[j, 2] + kt[j, 2]))
            else:
                # a translucent lobe fans out at the first hit and where a ray that entered there leaves (a hit
                # from inside at depth 1): the second interface's blur is as large a share of the pixel's noise
                leaving = depth[i] == 1 and not sf.front[j]
                n_t[j] = mt.translucent_samples[mj] if (mt.translucent_exp[mj] >= 0.0 and (first or leaving)) else 1
        if (reflection_on or refraction_on) and kr_max > 0.0 and wkr >= min_weight:
            n_r[j] = mt.glossy_samples[mj] if (mt.glossy_exp[mj] >= 0.0 and first) else 1
        total += n_t[j] + n_r[j]
        most = max(most, n_t[j], n_r[j])
    return total, most


@njit(cache=True, inline="always")
def _lobe_rays(kids, tags, logw, k, node, axis, origin, parent, sampler):
    # Write the c lobe rays of one hit's node from row k on: node = (c, gx, expo, transmit, lobe kind, the
    # child's random dimension), axis = the ideal direction, origin as _emit's, parent = (weight, out, key,
    # depth, dist) the children inherit, sampler = (importance, lobe_scale, use_lds, the Sobol seeds q_i, q_x,
    # q_y, the hit's index in them, whether the children take indices); tags = (src, kind, counts), j: the hit's row.
    c, gx, expo, transmit, lobe_kind, child_dim, j = node
    ax, ay, az = axis
    ngx, ngy, ngz = origin[1]
    w3, out_i, key_i, cdepth, cdist = parent
    importance, lobe_scale, use_lds, q_i, q_x, q_y, s_i, pass_on = sampler
    o_src, o_kind = tags
    o_w = kids[2]
    gy = c // gx if c > 1 else 1
    best = -np.inf
    for jj in range(c):
        if use_lds:
            u1, u2 = sample_2d_seeded(s_i * c + jj, q_i, q_x, q_y)
        else:
            u1 = uniform(key_i, _LOBE_U + 16 * jj)
            u2 = uniform(key_i, _LOBE_V + 16 * jj)
        if c > 1 and not use_lds:  # ray jj takes stratum jj of an exact gx x gy grid
            u1 = ((jj % gx) + u1) / gx
            u2 = ((jj // gx) + u2) / gy
        if importance:
            lx, ly, lz = phong_lobe(ax, ay, az, expo, u1, u2)
            lw = 0.0
        else:
            lx, ly, lz, lw = seed_lobe(ax, ay, az, lobe_scale, expo, u1, u2)
        side = lx * ngx + ly * ngy + lz * ngz
        if (side > 0.0) if transmit else (side < 0.0):  # mirror about the tangent plane
            lx -= 2.0 * side * ngx
            ly -= 2.0 * side * ngy
            lz -= 2.0 * side * ngz
        logw[jj] = lw
        best = max(best, lw)
        _emit(kids, k + jj, origin, lx, ly, lz, w3, out_i, combine(key_i, child_dim + 16 * (jj + 1)), cdepth, cdist,
              s_i * c + jj if pass_on else np.int64(-1))
        o_src[k + jj] = j
        o_kind[k + jj] = lobe_kind
    if importance:
        for jj in range(c):
            for ch in range(3):
                o_w[3 * (k + jj) + ch] /= c
    else:  # normalise the node's weights to sum to one, relative to its best ray
        tot = 0.0
        for jj in range(c):
            logw[jj] = math.exp(logw[jj] - best) if best > -np.inf else 1.0
            tot += logw[jj]
        for jj in range(c):
            s = logw[jj] / tot
            for ch in range(3):
                o_w[3 * (k + jj) + ch] *= s


@njit(cache=True, nogil=True)
def _write_children(rays, t, idx, sf, sh, mt, params, lds, plan, kids, tags, logw):
    # Pass 2 of spawn_kernel: the children of each hit, refraction first, as `plan` (n_t, n_r, tir) counted
    # them, into `kids` (o, d, w, out, key, depth, dist, li); tags = (src, kind, counts).
    d, w, out, key, depth, dist, li = rays.d, rays.w, rays.out, rays.key, rays.depth, rays.dist, rays.li
    kr, kt, mat = sh.kr, sh.kt, sf.mat
    n_t, n_r, tir = plan
    o_src, o_kind, counts = tags
    pkey, sidx, lds_on = lds
    k = 0
    for j in range(idx.shape[0]):
        if n_t[j] == 0 and n_r[j] == 0:
            continue
        i = idx[j]
        mj = mat[j]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        nsx, nsy, nsz = sf.ns[j, 0], sf.ns[j, 1], sf.ns[j, 2]
        ngx, ngy, ngz = sf.ng[j, 0], sf.ng[j, 1], sf.ng[j, 2]
        origin = ((sf.p[j, 0], sf.p[j, 1], sf.p[j, 2]), (ngx, ngy, ngz), sf.err[j])
        cos_i = -(dx * nsx + dy * nsy + dz * nsz)
        cdepth = depth[i] + 1
        cdist = dist[i] + t[i]
        # the hit's index in its pixel's sequences (-1: none), and the branch its children pass it on in
        s_i = np.int64(-1)
        if lds_on:
            s_i = sidx[out[i]] if depth[i] == 0 else li[i]
        keep = 0 if n_t[j] > 0 and (n_r[j] == 0 or _max3(kt, j) >= _max3(kr, j)) else 1
        for branch in range(2):
            if branch == 0:
                c = n_t[j]
                if c == 0:
                    continue
                eta = 1.0 / mt.ior[mj] if sf.front[j] else mt.ior[mj]
                ax, ay, az = _refract(dx, dy, dz, nsx, nsy, nsz, ngx, ngy, ngz, eta, cos_i,
                                      1.0 - eta * eta * (1.0 - cos_i * cos_i))
                w0, w1, w2 = w[i, 0] * kt[j, 0], w[i, 1] * kt[j, 1], w[i, 2] * kt[j, 2]
                expo = mt.translucent_exp[mj]
                gx = mt.translucent_gx[mj]
                child_dim = np.int64(_CHILD_REFRACT)
                transmit = True
                sharp_kind, lobe_kind = 1, 3
                pair = np.int64(_PAIR_REFRACT)
            else:
                c = n_r[j]
                if c == 0:
                    continue
                ax, ay, az = _reflect(dx, dy, dz, nsx, nsy, nsz, ngx, ngy, ngz, cos_i)
                if tir[j]:
                    w0, w1, w2 = (w[i, 0] * (kr[j, 0] + kt[j, 0]), w[i, 1] * (kr[j, 1] + kt[j, 1]),
                                  w[i, 2] * (kr[j, 2] + kt[j, 2]))
                else:
                    w0, w1, w2 = w[i, 0] * kr[j, 0], w[i, 1] * kr[j, 1], w[i, 2] * kr[j, 2]
                expo = mt.glossy_exp[mj]
                gx = mt.glossy_gx[mj]
                child_dim = np.int64(_CHILD_REFLECT)
                transmit = False
                sharp_kind, lobe_kind = 0, 2
                pair = np.int64(_PAIR_REFLECT)
            pass_on = s_i >= 0 and branch == keep
            if expo < 0.0:  # no lobe: the ideal ray
                _emit(kids, k, origin, ax, ay, az, (w0, w1, w2), out[i], combine(key[i], child_dim), cdepth, cdist,
                      s_i if pass_on else np.int64(-1))
                o_src[k] = j
                o_kind[k] = sharp_kind
                k += 1
                counts[sharp_kind] += 1
                continue
            use_lds = s_i >= 0
            q_i = q_x = q_y = np.uint64(0)
            if use_lds:  # one sequence per branch and depth (the first hit's pairs are the base pairs)
                q_i, q_x, q_y = seeds(pkey[out[i]], pair + _PAIR_DEPTH * depth[i])
            _lobe_rays(kids, (o_src, o_kind), logw, k, (c, gx, expo, transmit, lobe_kind, child_dim, j), (ax, ay, az),
                       origin, ((w0, w1, w2), out[i], key[i], cdepth, cdist),
                       (params.importance, params.lobe_scale, use_lds, q_i, q_x, q_y, max(s_i, np.int64(0)), pass_on))
            k += c
            counts[lobe_kind] += c


@njit(cache=True, nogil=True, nrt=True)
def spawn_kernel(rays, t, idx, sf, sh, mt, params, lds):
    """Return the child rays (o, d, w, out, key, depth, dist, li), each child's hit row and kind (src (c,) int64 into
    `idx`, kind (c,) int8: the SPAWN_KINDS index, 0/1 an ideal reflection / refraction, 2/3 a lobe ray) and the
    children's counts by SPAWN_KINDS.

    `rays`: the wavefront's Rays record; t (n,) its hit distances; `idx` (m,) the rows that hit, whose Surface
    and Shading records are `sf`, `sh`; `mt`: the compile.MaterialKernelTable; `params`: SpawnParams.
    With `lds` = (pkey, sidx, on) on, the lobe rays of a hit with an index in its pixel's sequences (a first
    hit: sidx[out]; below: the ray's li >= 0) take points of the pixel's scrambled Sobol sequence for the branch
    and depth (pixel key pkey[out], index * count + j), and the heavier branch's children inherit indices (see
    the module docstring); otherwise stratified hashes of the ray key.
    """
    m = idx.shape[0]
    n_t = np.zeros(m, np.int64)
    n_r = np.zeros(m, np.int64)
    tir = np.zeros(m, np.bool_)
    total, most = _count_children(rays, idx, sf, sh, mt, params, n_t, n_r, tir)
    o_o, o_d, o_w = np.empty((total, 3)), np.empty((total, 3)), np.empty((total, 3))
    kids = (o_o.reshape(3 * total), o_d.reshape(3 * total), o_w.reshape(3 * total), np.empty(total, np.int64),
            np.empty(total, np.uint64), np.empty(total, np.int64), np.empty(total), np.empty(total, np.int64))
    o_src = np.empty(total, np.int64)
    o_kind = np.empty(total, np.int8)
    counts = np.zeros(4, np.int64)
    _write_children(rays, t, idx, sf, sh, mt, params, lds, (n_t, n_r, tir), kids, (o_src, o_kind, counts),
                    np.empty(max(most, 64)))
    o_out, o_key, o_depth, o_dist, o_li = kids[3:]
    return o_o, o_d, o_w, o_out, o_key, o_depth, o_dist, o_li, o_src, o_kind, counts


_NO_LDS = (np.zeros(0, np.uint64), np.zeros(0, np.int64), False)


def spawn_secondary(cs, rays: RayQueue, idx: np.ndarray, sf, sh, t: np.ndarray, stats, lds: tuple | None = None,
                    sources: bool = False):
    """Return the reflection / refraction (and glossy / translucent lobe) rays of the hits `idx` of `rays`.

    With `sources`, return (rays, src, kind): also each child's row in `idx` and its SPAWN_KINDS index
    (0 / 1 an ideal reflection / refraction, 2 / 3 a lobe ray).

    Parameters
    ----------
    cs : CompiledScene; rays : RayQueue (n rays); idx : (m,) int64 rows of `rays` that hit
    sf : Surface, sh : Shading of the m hits (after the texture stage); t : (n,) float64 hit distances
    lds : (pkey, sidx, on) low-discrepancy first-hit lobe samples (see integrator.radiance), or None
    """
    f = cs.features
    if not (f.reflection or f.refraction) or not len(idx):
        empty = RayQueue.empty(0)
        return (empty, np.zeros(0, np.int64), np.zeros(0, np.int8)) if sources else empty
    scene = cs.scene
    s = scene.sampling
    params = SpawnParams(int(scene.max_depth), float(scene.min_weight), bool(f.refraction), bool(f.reflection),
                         s.lobe_sampling == "importance", float(s.lobe_scale))
    *arrays, src, kind, counts = spawn_kernel(rays.record(), t, idx, sf, sh, cs.material_kernel_table, params,
                                              lds or _NO_LDS)
    for name, c in zip(SPAWN_KINDS, counts):
        if c:
            stats[name] += int(c)
    return (RayQueue(*arrays), src, kind) if sources else RayQueue(*arrays)
