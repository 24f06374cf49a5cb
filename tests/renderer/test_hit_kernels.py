"""The per-hit numba kernels (interaction, spawn, lighting) against their numpy oracle on random scenes and rays."""

from collections import Counter

import numpy as np
import pytest

from renderer.interaction import interact
from renderer.sampling import ray_keys
from renderer.spawn import spawn_secondary
from renderer.wavefront import RayQueue

from . import oracle_integrator as O
from .helpers import compiled, scene_doc

MATERIALS = {
    "diffuse": {"diffuse": [0.7, 0.5, 0.3], "specular": 0.2, "shininess": 30, "emissive": [0.01, 0.02, 0.03]},
    "mirror": {"diffuse": 0, "reflect": [0.9, 0.8, 0.7]},
    "glass": {"diffuse": 0, "transmit": 0.9, "reflect": 0.1, "ior": 1.5},
    "glossy": {"diffuse": 0.1, "reflect": 0.8, "glossy": {"exponent": 40, "samples": 6}},
    "frosted": {"diffuse": 0, "transmit": 0.8, "reflect": 0.1, "ior": 1.3,
                "translucent": {"exponent": 25, "samples": 5}, "glossy": {"exponent": 200, "samples": 3}},
}


def _scene(lobe_sampling: str, smooth: bool):
    # every primitive kind, every material kind; a smooth mesh whose normals are not the face normals
    verts = [[-3, -1, -3], [3, -1, -3], [0, 2.5, -3.5], [0, -1, -1.5]]
    tris = [[0, 1, 2], [0, 3, 1], [1, 3, 2]]
    objects = [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "glass"},
        {"type": "sphere", "center": [2, 0.5, -1], "radius": 0.7, "material": "frosted"},
        {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0.1], "material": "diffuse"},
        {"type": "box", "min": [-2.5, -1, -1], "max": [-1.5, 0.2, 0], "material": "glossy"},
        {"type": "mesh", "vertices": verts, "triangles": tris, "material": "mirror", "smooth": smooth},
    ]
    doc = scene_doc(materials=MATERIALS, objects=objects, max_depth=4,
                    sampling={"mode": "uniform", "spp": 1, "lobe_sampling": lobe_sampling})
    return compiled(doc)


def _rays(n: int, seed: int, depth_mix: bool) -> RayQueue:
    # random rays from a shell around the scene aimed through it; some deeper than the first hit
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = o / np.linalg.norm(o, axis=1, keepdims=True) * 6.0
    target = rng.uniform(-2, 2, size=(n, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = rng.uniform(0.2, 1.0, size=(n, 3))
    depth = rng.integers(0, 4, n) if depth_mix else np.zeros(n, np.int64)
    key = ray_keys(seed, np.arange(n), np.zeros(n, np.int64))
    return RayQueue(o, d, w, np.arange(n, dtype=np.int64), key, depth.astype(np.int64), rng.uniform(0, 3, n))


@pytest.mark.parametrize("smooth", [False, True])
def test_interaction_kernel_matches_the_numpy_oracle(smooth):
    cs = _scene("importance", smooth)
    rays = _rays(4000, 3, False)
    hit = cs.accel.intersect(rays.o, rays.d)
    idx = np.flatnonzero(hit.kind >= 0)
    assert len(np.unique(hit.kind[idx])) == 4  # every primitive kind was hit
    sf, sh = interact(cs, rays, hit, idx)
    ref = O.interact(cs, rays, hit, idx)
    ref_sh = O.evaluate_materials(cs, ref, rays, idx, Counter())
    np.testing.assert_allclose(sf.p, ref.p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sf.ng, ref.ng, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sf.ns, ref.ns, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sf.front, ref.front)
    np.testing.assert_allclose(sf.err, ref.err, rtol=1e-12)
    np.testing.assert_array_equal(sf.mat, ref.mat)
    np.testing.assert_array_equal(sf.obj, ref.obj)
    for a, b in zip((sh.kd, sh.ks, sh.ke, sh.kr, sh.kt), (ref_sh.kd, ref_sh.ks, ref_sh.ke, ref_sh.kr, ref_sh.kt)):
        np.testing.assert_array_equal(a, b)
    if smooth:  # the interpolated normals differ from the face normals somewhere
        assert (np.abs(sf.ns - sf.ng).max(axis=1) > 1e-3).any()


@pytest.mark.parametrize("lobe_sampling", ["importance", "seed"])
@pytest.mark.parametrize("depth_mix", [False, True])
def test_spawn_kernel_matches_the_numpy_oracle(lobe_sampling, depth_mix):
    cs = _scene(lobe_sampling, True)
    rays = _rays(3000, 11, depth_mix)
    hit = cs.accel.intersect(rays.o, rays.d)
    idx = np.flatnonzero(hit.kind >= 0)
    sf, sh = interact(cs, rays, hit, idx)
    stats, ref_stats = Counter(), Counter()
    kids = spawn_secondary(cs, rays, idx, sf, sh, hit.t, stats)
    ref = RayQueue.concat(O.spawn_secondary(cs, rays, idx, sf, sh, hit.t[idx], ref_stats))
    assert stats == ref_stats
    assert all(stats[k] > 0 for k in ("reflection", "refraction", "glossy", "translucent"))
    # the oracle groups children by kind, the kernel by hit: compare as sets keyed by their unique RNG key
    assert len(np.unique(kids.key)) == len(kids)
    a, b = np.argsort(kids.key), np.argsort(ref.key)
    np.testing.assert_array_equal(kids.key[a], ref.key[b])
    np.testing.assert_array_equal(kids.out[a], ref.out[b])
    np.testing.assert_array_equal(kids.depth[a], ref.depth[b])
    np.testing.assert_allclose(kids.dist[a], ref.dist[b], rtol=1e-15)
    np.testing.assert_allclose(kids.o[a], ref.o[b], rtol=0, atol=1e-12)
    np.testing.assert_allclose(kids.d[a], ref.d[b], rtol=0, atol=1e-9)
    np.testing.assert_allclose(kids.w[a], ref.w[b], rtol=1e-9, atol=1e-15)
    # the rays of one sample keep their relative order (bit-identical images whatever shares the wavefront)
    assert (np.diff(kids.out) >= 0).all()


def test_kernels_give_finite_records_on_degenerate_input():
    # zero-area triangles, rays grazing a plane, a ray starting on a sphere
    doc = scene_doc(materials=MATERIALS, objects=[
        {"type": "mesh", "vertices": [[0, 0, 0], [1, 1, 1], [2, 2, 2]], "triangles": [[0, 1, 2]], "material": "glass"},
        {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "mirror"},
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "frosted"},
    ], sampling={"mode": "uniform", "spp": 1})
    cs = compiled(doc)
    o = np.array([[0.0, 0.0, 5.0], [-5.0, -1.0 + 1e-12, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 5.0]])
    d = np.array([[0.0, 0.0, -1.0], [1.0, -1e-15, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = RayQueue(o, d, np.ones((4, 3)), np.arange(4), ray_keys(1, np.arange(4), np.zeros(4, np.int64)),
                    np.zeros(4, np.int64), np.zeros(4))
    hit = cs.accel.intersect(rays.o, rays.d)
    idx = np.flatnonzero(hit.kind >= 0)
    sf, sh = interact(cs, rays, hit, idx)
    for a in (sf.p, sf.ng, sf.ns, sf.err):
        assert np.isfinite(a).all()
    kids = spawn_secondary(cs, rays, idx, sf, sh, hit.t, Counter())
    assert np.isfinite(kids.o).all() and np.isfinite(kids.d).all() and np.isfinite(kids.w).all()


def test_zero_nonfinite_clears_exactly_the_rows_holding_nan_or_inf():
    from renderer.integrator import zero_nonfinite

    rng = np.random.default_rng(5)
    acc = rng.random((1000, 3))
    bad_rows = rng.choice(1000, 37, replace=False)
    acc[bad_rows, rng.integers(0, 3, 37)] = rng.choice([np.nan, np.inf, -np.inf], 37)
    good = np.setdiff1d(np.arange(1000), bad_rows)[0]
    acc[good] = [1e308, -1e308, 5e-324]  # large and subnormal values are finite
    expect = acc.copy()
    expect[~np.isfinite(expect).all(axis=1)] = 0.0
    assert zero_nonfinite(acc) == 37
    np.testing.assert_array_equal(acc, expect)
    assert zero_nonfinite(acc) == 0
