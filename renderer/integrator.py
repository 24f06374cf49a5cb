"""The wavefront integrator: radiance for a batch of camera samples, one named stage at a time.

A wavefront is a struct of arrays (:class:`renderer.wavefront.RayQueue`).  Each bounce
runs these stages over the whole queue, each a compiled kernel or one batched call:

============  ===========================================================================
intersect     closest hits: Embree for triangles, numba for spheres, planes, boxes (accel)
volumes       media in front of each hit: emitted light and attenuated throughput (volumes)
film          misses add the background; every stage's radiance scatters to its sample
interact      hit points, normals, error bounds and material constants (interaction)
textures      textured material fields and bump-mapped normals (surface)
lighting      light samples, shading terms and shadow rays of every hit (lights)
shadow        one any-hit query for all shadow rays, volume transmittance along them
spawn         reflection / refraction / glossy / translucent children (spawn)
============  ===========================================================================

Stages the compiled scene's :class:`renderer.features.Features` do not list are never
entered.  Stages return arrays and this loop combines them; radiance is added to the
camera sample each ray belongs to (``out``) by one scatter kernel, in queue order, so
a sample's sum does not depend on what else shares the wavefront.

Shading is the classic model (per hit, with the shading normal N facing the
incoming ray):

    L = emissive + ambient * diffuse
        + sum_lights visibility * color * (diffuse * max(0, N.L) + specular * max(0, R.V)^shininess)
        + reflect * L_reflected + transmit * L_transmitted

A ray tree stops at `max_depth` and wherever a ray's throughput falls below
`min_weight` (max over channels).  Time per stage is recorded by
:mod:`renderer.profiling` when a benchmark turns it on.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from . import lights as L
from . import profiling as prof
from .bluenoise import uses_mask
from .compile import CompiledScene
from .interaction import interact
from .jit import njit
from .sampling import Dim, uniform_pair
from .sobol import DimPair, film_2d_np, sample_2d_np
from .spawn import spawn_secondary
from .wavefront import AOV_CHANNELS, MISS, RayQueue, Shading, Surface, miss_aovs  # noqa: F401 (AOV_CHANNELS re-exported)


@njit(cache=True, nogil=True)
def scatter_add(acc, out, values):
    """acc[out[k]] += values[k] for every k, in order."""
    for k in range(values.shape[0]):
        r = out[k]
        acc[r, 0] += values[k, 0]
        acc[r, 1] += values[k, 1]
        acc[r, 2] += values[k, 2]


@njit(cache=True, nogil=True)
def add_unoccluded(acc, out, idx, rows, values, occluded):
    """acc[out[idx[rows[k]]]] += values[k] for every k whose shadow ray is not occluded, in order."""
    for k in range(values.shape[0]):
        if occluded[k]:
            continue
        r = out[idx[rows[k]]]
        acc[r, 0] += values[k, 0]
        acc[r, 1] += values[k, 1]
        acc[r, 2] += values[k, 2]


@njit(cache=True, nogil=True)
def add_misses(acc, out, w, kind, background):
    """acc[out[i]] += w[i] * background for every ray i that missed."""
    for i in range(kind.shape[0]):
        if kind[i] == -1:
            r = out[i]
            acc[r, 0] += w[i, 0] * background[0]
            acc[r, 1] += w[i, 1] * background[1]
            acc[r, 2] += w[i, 2] * background[2]


@njit(cache=True, nogil=True)
def add_local(acc, out, w, idx, ke, kd, ambient):
    """acc[out[idx[j]]] += w[idx[j]] * (ke[j] + ambient * kd[j]) for every hit j (emission and ambient light)."""
    for j in range(idx.shape[0]):
        i = idx[j]
        r = out[i]
        for c in range(3):
            acc[r, c] += w[i, c] * (ke[j, c] + ambient[c] * kd[j, c])


@njit(cache=True, nogil=True)
def zero_nonfinite(acc):
    """Set every row of acc (n, 3) holding a NaN or an infinity to 0; return how many rows were."""
    bad = 0
    for r in range(acc.shape[0]):
        if not (math.isfinite(acc[r, 0]) and math.isfinite(acc[r, 1]) and math.isfinite(acc[r, 2])):
            acc[r, 0] = acc[r, 1] = acc[r, 2] = 0.0
            bad += 1
    return bad


_NO_KEYS = np.zeros(0, np.uint64)
_NO_INDEX = np.zeros(0, np.int64)


# --------------------------------------------------------------------------- stage: direct lighting


def direct_lighting(cs: CompiledScene, sf: Surface, sh: Shading, rays: RayQueue, idx: np.ndarray,
                    acc: np.ndarray, lds: tuple, stats: Counter) -> None:
    """Add the light reflected directly from the scene's lights at hits `idx` of `rays` to `acc`.

    One kernel samples every light at every hit and computes its unshadowed contribution
    (already times the ray's throughput); one any-hit query answers all shadow rays.
    Hits whose throughput times (diffuse + specular) is under the scene's `min_weight`
    cast no shadow rays: their direct light could not change the pixel by more than the
    pruning threshold that already stops their ray trees.  `lds` is (pkey, sidx, on): the camera
    samples' pixel keys and sample indices for low-discrepancy first-hit samples (see `radiance`).
    """
    t0 = prof.clock()
    lt = cs.lights
    m = len(idx)
    if cs.dark_inside is not None and cs.dark_inside.any():
        # hits inside a closed object that no light is in: every shadow ray would stop at its surface, so they
        # take no light samples (the kernel skips a hit with no diffuse or specular weight)
        dark = ~sf.front & cs.dark_inside[sf.obj]
        if dark.any():
            sh = sh._replace(kd=np.where(dark[:, None], 0.0, sh.kd), ks=np.where(dark[:, None], 0.0, sh.ks))
    cap = L.capacity(lt, m)
    rows = np.empty(cap, np.int64)
    origin = np.empty((cap, 3))
    ldir = np.empty((cap, 3))
    tmax = np.empty(cap)
    contrib = np.empty((cap, 3))
    k = L.light_samples(rays.record(), idx, sf, sh, cs.material_kernel_table, lds, max(cs.scene.min_weight, 1e-300),
                        cs.features.specular, cs.light_kernel_table, L.ShadowCandidates(rows, origin, ldir, tmax, contrib))
    prof.add("lighting", t0, m)
    if k == 0:
        return
    t0 = prof.clock()
    rows, origin, ldir, tmax, contrib = rows[:k], origin[:k], ldir[:k], tmax[:k], contrib[:k]
    stats["shadow"] += k
    occluded = cs.accel.occluded(origin, ldir, tmax)
    if cs.features.volumes and cs.scene.volume_shadows:
        live = np.flatnonzero(~occluded)
        if len(live):
            from .volumes import transmittance

            contrib[live] *= transmittance(cs, origin[live], ldir[live], tmax[live], stats)
    add_unoccluded(acc, rays.out, idx, rows, contrib, occluded)
    prof.add("shadow", t0, k)


# --------------------------------------------------------------------------- the loop


def radiance(cs: CompiledScene, o: np.ndarray, d: np.ndarray, key: np.ndarray, stats: Counter,
             pkey: np.ndarray | None = None, sidx: np.ndarray | None = None, aov: dict | None = None) -> np.ndarray:
    """Return (n, 3) float64 radiance along camera rays (o (n, 3), unit d (n, 3)) with RNG keys `key` (n,).

    Given each sample's pixel key `pkey` (n,) uint64 and index within its pixel `sidx` (n,) int64, and
    ``sampling.sequence == "sobol"``, the first hit's area-light and lobe samples are drawn from the
    pixel's scrambled Sobol sequences (stratified over all samples of the pixel); deeper decisions, and
    all of them without pixel keys, use the ray keys' hash.  Texture footprints shrink with the
    sample density `sidx` implies (``renderer.surface.sample_spread``; one sample per pixel without it).

    Given a dict `aov`, it is filled with the denoiser's features of every sample (see `AOV_CHANNELS`),
    which follow ideal mirror and glass bounces to the first surface that is not one (as Open Image
    Denoise recommends): ``albedo`` (n, 3) is, in [0, 1], the sum over the hits of that tree of their
    throughput (the reflect / transmit weights of the ideal bounces before them) times their own albedo
    ``diffuse + reflect (glossy lobes) + transmit (translucent lobes)`` after textures, plus the
    background where a branch misses; a mirror's is so the albedo of what it shows, a glass ball's the
    transmit-weighted albedo behind it and the reflect-weighted one it reflects.  ``N`` (n, 3) is the
    shading normals of those hits, each weighted by its share of the tree's albedo (one hit that is not a
    mirror or glass: its normal; 0 on a miss).  ``Z`` (n,) and ``id`` (n,) are the first hit's distance
    along the ray and object index (inf and -1 on a miss); ``detail`` (n,) the relative spread of the
    first hit's diffuse texture over its footprint (renderer.surface.apply_textures; 0 where untextured).
    """
    n = len(o)
    feats = aov is not None
    if feats:
        aov.update({"albedo": np.zeros((n, 3)), "N": np.zeros((n, 3)), "Z": np.full(n, np.inf),
                    "id": np.full(n, -1, np.int64), "detail": np.zeros(n)})
    if pkey is not None and cs.scene.sampling.sequence == "sobol":
        lds = (np.ascontiguousarray(pkey, np.uint64), np.ascontiguousarray(sidx, np.int64), True)
    else:
        lds = (_NO_KEYS, _NO_INDEX, False)
    acc = np.zeros((n, 3))
    stats["camera"] += n
    f = cs.features
    rays = RayQueue(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64), np.ones((n, 3)),
                    np.arange(n, dtype=np.int64), key, np.zeros(n, np.int64), np.zeros(n),
                    fa=np.ones((n, 3)) if feats else None, fn=np.ones(n) if feats else None)
    background = np.array(cs.scene.background, np.float64)
    ambient = np.array(cs.scene.ambient, np.float64)
    first_wavefront = stats["wavefronts"] + 1
    spread = None
    while len(rays):
        stats["wavefronts"] += 1
        t0 = prof.clock()
        hit = cs.accel.intersect(rays.o, rays.d)
        prof.add("intersect", t0, len(rays))
        if f.volumes:
            from .volumes import volume_stage

            t0 = prof.clock()
            emitted, rays.w = volume_stage(cs, rays, hit.t, stats)
            scatter_add(acc, rays.out, emitted)
            prof.add("volumes", t0, len(rays))
        t0 = prof.clock()
        if background.any():
            add_misses(acc, rays.out, rays.w, hit.kind, background)
        if feats:  # a feature branch that misses adds the background as its albedo
            add_misses(aov["albedo"], rays.out, rays.fa, hit.kind, np.clip(background, 0.0, 1.0))
        hits = np.flatnonzero(hit.kind != MISS)
        prof.add("film", t0, len(rays))
        if not len(hits):
            break
        t0 = prof.clock()
        sf, sh = interact(cs, rays, hit, hits)
        prof.add("interact", t0, len(hits))
        if f.textures or f.bump:
            from .surface import apply_textures

            t0 = prof.clock()
            if spread is None:  # each camera sample's ray-cone width per unit distance (texture footprints)
                from .surface import sample_spread

                spread = sample_spread(cs, sidx, n)
            detail = np.zeros(len(hits)) if feats and stats["wavefronts"] == first_wavefront else None
            apply_textures(cs, sf, rays, hits, [sh.kd, sh.ks, sh.ke, sh.kr, sh.kt], stats, spread, detail)
            if detail is not None:
                aov["detail"][hits] = detail
            prof.add("textures", t0, len(hits))
        if feats:
            if stats["wavefronts"] == first_wavefront:  # camera rays: out == row
                aov["Z"][hits] = hit.t[hits]
                aov["id"][hits] = sf.obj
            share = _add_features(cs, aov, rays, hits, sf, sh)
        t0 = prof.clock()
        add_local(acc, rays.out, rays.w, hits, sh.ke, sh.kd, ambient)
        prof.add("film", t0, len(hits))
        if f.lights:
            direct_lighting(cs, sf, sh, rays, hits, acc, lds, stats)
        t0 = prof.clock()
        if feats:
            children, src, kind = spawn_secondary(cs, rays, hits, sf, sh, hit.t, stats, lds, sources=True)
            _child_features(rays, hits, children, src, kind, share)
        else:
            children = spawn_secondary(cs, rays, hits, sf, sh, hit.t, stats, lds)
        rays = _within_budget(children, n, stats)
        prof.add("spawn", t0, len(hits))
    bad = zero_nonfinite(acc)  # never let a NaN/Inf reach the film; counted so tests can insist on zero
    if bad:
        stats["nonfinite"] += bad
    if feats:
        np.clip(aov["albedo"], 0.0, 1.0, out=aov["albedo"])
    return acc


def _add_features(cs: CompiledScene, aov: dict, rays: RayQueue, hits: np.ndarray, sf: Surface, sh: Shading) -> np.ndarray:
    """Add the albedo and normal features of the hits `hits` of `rays` to their camera samples' (see `radiance`).

    Returns (m,) float64: each hit's feature share per unit of its ideal reflect / transmit weight (what an ideal
    child passes on of its parent's normal share, `_child_features`).
    """
    mt = cs.materials
    share = np.empty(len(hits))
    add_features(np.ascontiguousarray(mt.glossy_exp, np.float64), np.ascontiguousarray(mt.translucent_exp, np.float64),
                 np.ascontiguousarray(sf.mat, np.int64), Shading(*(np.ascontiguousarray(a, np.float64) for a in sh)),
                 rays.out, hits, rays.fa, rays.fn, np.ascontiguousarray(sf.ns, np.float64), aov["albedo"], aov["N"],
                 share)
    return share


@njit(cache=True, nogil=True)
def add_features(glossy_exp, translucent_exp, mat, sh, out, hits, fa, fn, ns, albedo, normal, share):
    """Add hits' albedo and normal features to their camera samples' sums; fill share (m,) (see `_add_features`).

    glossy_exp, translucent_exp : (materials,) float64, >= 0 where the material has that lobe; mat : (m,) int64 and
    sh : Shading the hits' materials and coefficients after textures (kd, kr, kt read); out : (n,) int64 and fa (n, 3),
    fn (n,) float64 the rays' camera samples and feature shares; hits : (m,) int64 rows of the rays; ns : (m, 3)
    the shading normals; albedo, normal : (samples, 3) float64 the sums, added to in hit order.

    A lobe's weight stays with the hit's own albedo (``local = kd + kr [glossy] + kt [translucent]``); ideal mirror
    and glass weights pass on to the children (``ideal``); a hit keeps the share ``mean(local) / mean(local +
    ideal)`` of its ray's normal share (all of it when it has nothing to pass on), and passes on ``1 / mean(local +
    ideal)`` per unit of an ideal child's weight.  One loop over the hits where the numpy form took a dozen passes
    over the wavefront; the same operations in the same order, so the same bits.
    """
    kd, kr, kt = sh.kd, sh.kr, sh.kt
    for j in range(hits.shape[0]):
        m = mat[j]
        g = 1.0 if glossy_exp[m] >= 0.0 else 0.0
        t = 1.0 if translucent_exp[m] >= 0.0 else 0.0
        l0 = kd[j, 0] + kr[j, 0] * g + kt[j, 0] * t
        l1 = kd[j, 1] + kr[j, 1] * g + kt[j, 1] * t
        l2 = kd[j, 2] + kr[j, 2] * g + kt[j, 2] * t
        i0 = kr[j, 0] * (1.0 - g) + kt[j, 0] * (1.0 - t)
        i1 = kr[j, 1] * (1.0 - g) + kt[j, 1] * (1.0 - t)
        i2 = kr[j, 2] * (1.0 - g) + kt[j, 2] * (1.0 - t)
        lm = (l0 + l1 + l2) / 3.0
        total = lm + (i0 + i1 + i2) / 3.0
        safe = total if total > 0.0 else 1.0
        own = lm / safe if total > 0.0 else 1.0
        h = hits[j]
        r = out[h]
        albedo[r, 0] += fa[h, 0] * l0
        albedo[r, 1] += fa[h, 1] * l1
        albedo[r, 2] += fa[h, 2] * l2
        wn = fn[h] * own
        normal[r, 0] += wn * ns[j, 0]
        normal[r, 1] += wn * ns[j, 1]
        normal[r, 2] += wn * ns[j, 2]
        share[j] = 1.0 / safe if total > 0.0 else 0.0


def _child_features(rays: RayQueue, hits: np.ndarray, children: RayQueue, src: np.ndarray, kind: np.ndarray,
                    share: np.ndarray) -> None:
    """Give the children of hits `hits` of `rays` their feature shares (in place): an ideal reflection or
    refraction carries its parent's times its weight (child throughput / parent's: reflect or transmit, both
    after a total internal reflection); a lobe ray carries none."""
    if not len(children):
        children.fa, children.fn = np.zeros((0, 3)), np.zeros(0)
        return
    children.fa, children.fn = np.empty((len(children), 3)), np.empty(len(children))
    child_features(hits, np.ascontiguousarray(src, np.int64), np.ascontiguousarray(kind, np.int8), rays.w,
                   np.ascontiguousarray(children.w, np.float64), rays.fa, rays.fn, share, children.fa, children.fn)


@njit(cache=True, nogil=True)
def child_features(hits, src, kind, w, child_w, fa, fn, share, child_fa, child_fn):
    """Fill child_fa (k, 3) and child_fn (k,) float64, the feature shares of children whose parents are rays
    hits[src] (see `_child_features`): an ideal child (kind <= 1) carries fa * coef and fn * mean(coef) * share,
    coef its throughput child_w over its parent's w (0 where the parent's is 0); a lobe child none.
    """
    for k in range(src.shape[0]):
        p = hits[src[k]]
        c0 = child_w[k, 0] / w[p, 0] if w[p, 0] > 0.0 else 0.0
        c1 = child_w[k, 1] / w[p, 1] if w[p, 1] > 0.0 else 0.0
        c2 = child_w[k, 2] / w[p, 2] if w[p, 2] > 0.0 else 0.0
        if kind[k] <= 1:
            child_fa[k, 0] = fa[p, 0] * c0
            child_fa[k, 1] = fa[p, 1] * c1
            child_fa[k, 2] = fa[p, 2] * c2
            child_fn[k] = fn[p] * ((c0 + c1 + c2) / 3.0) * share[src[k]]
        else:
            child_fa[k, 0] = 0.0
            child_fa[k, 1] = 0.0
            child_fa[k, 2] = 0.0
            child_fn[k] = 0.0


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
    return rays.take(keep)


def camera_rays(cs: CompiledScene, px: np.ndarray, py: np.ndarray, key: np.ndarray,
                pkey: np.ndarray | None = None, sidx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return camera rays (origins (n, 3), directions (n, 3)) through film positions in pixels.

    Lens samples come from the pixels' Sobol sequences given `pkey` and `sidx` (and sequence "sobol"),
    else from the ray keys.
    """
    t0 = prof.clock()
    if cs.features.depth_of_field:
        s = cs.scene.sampling
        if pkey is not None and uses_mask(s):  # blue-noise lens samples (renderer/bluenoise.py)
            lu, lv = film_2d_np(pkey, sidx, np.floor(px).astype(np.int64), np.floor(py).astype(np.int64), s.seed,
                                DimPair.LENS)
        elif pkey is not None and s.sequence == "sobol":
            lu, lv = sample_2d_np(pkey, sidx, DimPair.LENS)
        else:
            lu, lv = uniform_pair(key, Dim.LENS_U, Dim.LENS_V)
        o, d = cs.camera.generate(px, py, lu, lv)
    else:
        o, d = cs.camera.generate(px, py)
    prof.add("camera", t0, len(px))
    return o, d
