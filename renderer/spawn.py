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
  stratified over an exact grid, one below it.  ``importance`` lobes sample cos^n
  exactly (weight 1 / count); ``cone_jitter`` lobes (the classic scheme, see
  docs/origins.md; ``seed`` is its deprecated alias) jitter over the disk of radius
  1 / scale and weigh each ray by cos^n normalised over the node's rays (in log space,
  so huge n keeps the ray nearest the ideal direction).  Lobe rays that fall on the wrong side
  of the surface are mirrored about its tangent plane.

Origins follow the one offset policy (:func:`renderer.accel.spawn_origin`): the hit
point moved by its error bound along ``ng``, to the side the new ray leaves on.
Children are written hit by hit (refraction first), so the rays of one camera sample
keep their relative order whatever else shares the wavefront.  The numpy formulation
this was ported from is the test oracle in ``tests/renderer/oracle_integrator.py``.
"""

from __future__ import annotations

import math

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
_PAIR_REFLECT, _PAIR_REFRACT = DimPair.LOBE_REFLECT, DimPair.LOBE_REFRACT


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
def _emit(k, px, py, pz, ngx, ngy, ngz, err, dx, dy, dz, w0, w1, w2, out_i, key, depth, dist,
          o_o, o_d, o_w, o_out, o_key, o_depth, o_dist):
    # write child ray k with the offset origin
    side = err if dx * ngx + dy * ngy + dz * ngz >= 0.0 else -err
    o_o[k, 0] = px + ngx * side
    o_o[k, 1] = py + ngy * side
    o_o[k, 2] = pz + ngz * side
    o_d[k, 0], o_d[k, 1], o_d[k, 2] = dx, dy, dz
    o_w[k, 0], o_w[k, 1], o_w[k, 2] = w0, w1, w2
    o_out[k] = out_i
    o_key[k] = key
    o_depth[k] = depth
    o_dist[k] = dist


@njit(cache=True, nogil=True, nrt=True)
def spawn_kernel(d, w, out, key, depth, dist, t, idx, p, ng, ns, front, err, mat, kr, kt, mt,
                 max_depth, min_weight, refraction_on, reflection_on, importance, lobe_scale, pkey, sidx, lds):
    """Return the child rays (o, d, w, out, key, depth, dist), each child's hit row and kind (src (c,) int64 into
    `idx`, kind (c,) int8: the SPAWN_KINDS index, 0/1 an ideal reflection / refraction, 2/3 a lobe ray) and the
    children's counts by SPAWN_KINDS.

    With `lds`, the lobe rays of first hits take points of the pixel's scrambled Sobol sequence
    (pixel key pkey[out], index sidx[out] * count + j); otherwise stratified hashes of the ray key.
    """
    m = idx.shape[0]
    n_t = np.zeros(m, np.int64)
    n_r = np.zeros(m, np.int64)
    tir = np.zeros(m, np.bool_)
    # pass 1: how many children each hit has
    total = 0
    for j in range(m):
        i = idx[j]
        if depth[i] >= max_depth:
            continue
        mj = mat[j]
        first = depth[i] == 0
        kr_max = _max3(kr, j)
        wkr = max(w[i, 0] * kr[j, 0], w[i, 1] * kr[j, 1], w[i, 2] * kr[j, 2])
        if refraction_on and _max3(kt, j) > 0.0 and max(w[i, 0] * kt[j, 0], w[i, 1] * kt[j, 1], w[i, 2] * kt[j, 2]) >= min_weight:
            cos_i = -(d[i, 0] * ns[j, 0] + d[i, 1] * ns[j, 1] + d[i, 2] * ns[j, 2])
            eta = 1.0 / mt.ior[mj] if front[j] else mt.ior[mj]
            if 1.0 - eta * eta * (1.0 - cos_i * cos_i) < 0.0:
                tir[j] = True  # the transmitted share reflects
                kr_max = max(kr[j, 0] + kt[j, 0], kr[j, 1] + kt[j, 1], kr[j, 2] + kt[j, 2])
                wkr = max(w[i, 0] * (kr[j, 0] + kt[j, 0]), w[i, 1] * (kr[j, 1] + kt[j, 1]),
                          w[i, 2] * (kr[j, 2] + kt[j, 2]))
            else:
                n_t[j] = mt.translucent_samples[mj] if (mt.translucent_exp[mj] >= 0.0 and first) else 1
        if (reflection_on or refraction_on) and kr_max > 0.0 and wkr >= min_weight:
            n_r[j] = mt.glossy_samples[mj] if (mt.glossy_exp[mj] >= 0.0 and first) else 1
        total += n_t[j] + n_r[j]

    o_o = np.empty((total, 3))
    o_d = np.empty((total, 3))
    o_w = np.empty((total, 3))
    o_out = np.empty(total, np.int64)
    o_key = np.empty(total, np.uint64)
    o_depth = np.empty(total, np.int64)
    o_dist = np.empty(total)
    o_src = np.empty(total, np.int64)
    o_kind = np.empty(total, np.int8)
    counts = np.zeros(4, np.int64)
    logw = np.empty(64)
    # pass 2: the children, hit by hit, refraction first
    k = 0
    for j in range(m):
        if n_t[j] == 0 and n_r[j] == 0:
            continue
        i = idx[j]
        mj = mat[j]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        nsx, nsy, nsz = ns[j, 0], ns[j, 1], ns[j, 2]
        ngx, ngy, ngz = ng[j, 0], ng[j, 1], ng[j, 2]
        px, py, pz = p[j, 0], p[j, 1], p[j, 2]
        e = err[j]
        cos_i = -(dx * nsx + dy * nsy + dz * nsz)
        cdepth = depth[i] + 1
        cdist = dist[i] + t[i]
        for branch in range(2):
            if branch == 0:
                c = n_t[j]
                if c == 0:
                    continue
                eta = 1.0 / mt.ior[mj] if front[j] else mt.ior[mj]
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
            if expo < 0.0:  # no lobe: the ideal ray
                _emit(k, px, py, pz, ngx, ngy, ngz, e, ax, ay, az, w0, w1, w2, out[i], combine(key[i], child_dim),
                      cdepth, cdist, o_o, o_d, o_w, o_out, o_key, o_depth, o_dist)
                o_src[k] = j
                o_kind[k] = sharp_kind
                k += 1
                counts[sharp_kind] += 1
                continue
            if c > logw.shape[0]:
                logw = np.empty(c)
            gy = c // gx if c > 1 else 1
            best = -np.inf
            use_lds = lds and cdepth == 1
            q_i = q_x = q_y = np.uint64(0)
            if use_lds:
                q_i, q_x, q_y = seeds(pkey[out[i]], pair)
            for jj in range(c):
                if use_lds:
                    u1, u2 = sample_2d_seeded(sidx[out[i]] * c + jj, q_i, q_x, q_y)
                else:
                    u1 = uniform(key[i], _LOBE_U + 16 * jj)
                    u2 = uniform(key[i], _LOBE_V + 16 * jj)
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
                _emit(k + jj, px, py, pz, ngx, ngy, ngz, e, lx, ly, lz, w0, w1, w2, out[i],
                      combine(key[i], child_dim + 16 * (jj + 1)), cdepth, cdist,
                      o_o, o_d, o_w, o_out, o_key, o_depth, o_dist)
                o_src[k + jj] = j
                o_kind[k + jj] = lobe_kind
            if importance:
                for jj in range(c):
                    for ch in range(3):
                        o_w[k + jj, ch] /= c
            else:  # normalise the node's weights to sum to one, relative to its best ray
                tot = 0.0
                for jj in range(c):
                    logw[jj] = math.exp(logw[jj] - best) if best > -np.inf else 1.0
                    tot += logw[jj]
                for jj in range(c):
                    s = logw[jj] / tot
                    for ch in range(3):
                        o_w[k + jj, ch] *= s
            k += c
            counts[lobe_kind] += c
    return o_o, o_d, o_w, o_out, o_key, o_depth, o_dist, o_src, o_kind, counts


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
    *arrays, src, kind, counts = spawn_kernel(
        rays.d, rays.w, rays.out, rays.key, rays.depth, rays.dist, t, idx, sf.p, sf.ng, sf.ns, sf.front, sf.err,
        sf.mat, sh.kr, sh.kt, cs.material_kernel_table, scene.max_depth, scene.min_weight, f.refraction,
        f.reflection, s.lobe_sampling == "importance", float(s.lobe_scale), *(lds or _NO_LDS))
    for name, c in zip(SPAWN_KINDS, counts):
        if c:
            stats[name] += int(c)
    return (RayQueue(*arrays), src, kind) if sources else RayQueue(*arrays)
