"""The compiled texture stage against its numpy oracle: every texture kind, mapping and bump path.

``renderer.surface.apply_textures`` runs one numba loop
(:func:`renderer.textures.kernels.texture_stage_kernel`); ``renderer.reference.texture_stage`` and the
``CompiledTexture`` methods are the vectorised reference it must reproduce (to rounding).
"""

from collections import Counter

import numpy as np
import pytest

from renderer import imageio
from renderer import surface as S
from renderer.assets import AssetResolver
from renderer.compile import MAPPING_CODES, compile_scene
from renderer.reference import texture_stage as R
from renderer.scene import parse_scene
from renderer.textures import TextureContext
from renderer.textures import kernels as K
from renderer.textures.bump import blinn_normal, bound_shading_normal, triangle_derivatives
from renderer.textures.image import ImageTextureData
from renderer.textures.mapping import cylindrical, spherical
from renderer.wavefront import BOX, PLANE, SPHERE, TRIANGLE, RayQueue, Rays, Shading, Surface

TOL = 1e-9
QUAD = {"vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], "triangles": [[0, 1, 2], [0, 2, 3]]}


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _images(tmp_path):
    rng = np.random.default_rng(7)
    imageio.write_exr(tmp_path / "rgb.exr", rng.random((5, 7, 3)).astype(np.float32))  # odd sizes
    imageio.write_exr(tmp_path / "wide.exr", rng.random((8, 32, 3)).astype(np.float32))
    grey = np.repeat(rng.random((9, 6, 1)), 3, axis=2).astype(np.float32)
    imageio.write_exr(tmp_path / "grey.exr", grey)


TEXTURES = {
    "img_n": {"type": "image", "file": "rgb.exr", "filter": "nearest", "wrap": "repeat", "scale": [2, 3],
              "offset": [0.1, -0.2]},
    "img_b": {"type": "image", "file": "grey.exr", "filter": "bilinear", "wrap": "clamp"},
    "img_t": {"type": "image", "file": "wide.exr", "filter": "trilinear", "wrap": "mirror", "scale": [-1.5, 2]},
    "img_r": {"type": "image", "file": "rgb.exr", "filter": "trilinear", "wrap": "repeat"},
    "chk_uv": {"type": "checker", "frequency": 3.0, "colors": [[0.9, 0.2, 0.1], [0.1, 0.3, 0.8]]},
    "chk_obj": {"type": "checker", "space": "object", "frequency": 2.0,
                "transform": {"scale": [1, 2, 0.5], "rotate": [10, 20, 30], "translate": [0.3, 0, -0.2]}},
    "noise": {"type": "noise", "frequency": 2.5, "seed": 3, "transform": {"rotate": [0, 45, 0]}},
    "turb": {"type": "turbulence", "octaves": 4, "lambda": 2.3, "omega": 0.6, "frequency": 1.7, "seed": 5},
    "wood": {"type": "wood", "ring_frequency": 5.0, "turbulence": 0.7, "octaves": 3,
             "transform": {"rotate": [90, 0, 20], "translate": [0.3, 0.0, 0.2]}},
    "marble": {"type": "marble", "vein_frequency": 3.0, "turbulence": 2.0, "octaves": 5, "seed": 9},
}
MATERIALS = {
    "m0": {"diffuse": "img_n", "specular": "img_n", "bump": {"texture": "img_r", "scale": 0.5}},
    "m1": {"diffuse": "img_b", "reflect": "chk_uv", "bump": {"texture": "chk_uv", "scale": 1.0}},
    "m2": {"diffuse": "img_t", "emissive": "noise", "bump": {"texture": "noise", "scale": 2.0}},
    "m3": {"diffuse": "chk_obj", "transmit": "turb", "bump": {"texture": "wood", "scale": 1.0}},
    "m4": {"diffuse": "wood", "specular": "marble", "bump": {"texture": "marble", "scale": -0.7}},
    "m5": {"diffuse": "marble", "transmit": "marble", "bump": {"texture": "img_b", "scale": 3.0}},
    "m6": {"diffuse": [0.5, 0.5, 0.5]},
    "m7": {"diffuse": [0.2, 0.4, 0.6], "bump": {"texture": "chk_obj", "scale": 1.0}},
    "m8": {"diffuse": "turb", "bump": {"texture": "turb", "scale": 1.0}},
    "m9": {"diffuse": "img_r", "specular": "chk_obj", "emissive": "img_t", "reflect": "img_n", "transmit": "noise",
           "bump": {"texture": "img_t", "scale": 1.0}},
}
OBJECTS = [
    {"type": "sphere", "center": [0, 1, 0], "radius": 1.0, "material": "m0"},
    {"type": "sphere", "center": [3, 0, 0], "radius": 0.5, "material": "m0", "mapping": "planar"},
    {"type": "sphere", "center": [-3, 0, 1], "radius": 2.0, "material": "m0", "mapping": "cylindrical"},
    {"type": "sphere", "center": [0, -3, 0], "radius": 1.0, "material": "m0", "mapping": "uv"},  # no uvs: (0, 0)
    {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "m0"},
    {"type": "plane", "point": [1, 2, 3], "normal": [1, 1, 0.5], "material": "m0", "mapping": "spherical"},
    {"type": "box", "min": [-1, -1, -1], "max": [1, 2, 0.5], "material": "m0"},
    {"type": "box", "min": [2, 0, 2], "max": [3, 3, 4], "material": "m0", "mapping": "cylindrical"},
    dict(QUAD, type="mesh", material="m0", uvs=[[0, 0], [1, 0], [1, 1], [0, 1]],
         transform={"scale": [2, 1, 1], "rotate": [30, 0, 10], "translate": [0, 0, -2]}),
    dict(QUAD, type="mesh", material="m0", uvs=[[0, 0], [1, 0], [1, 1], [0, 1]], mapping="spherical"),
    dict(QUAD, type="mesh", material="m0"),  # no uvs: planar
    dict(QUAD, type="mesh", material="m0", mapping="uv"),  # uv mapping without uvs: planar fallback
    dict(QUAD, type="mesh", material="m0", uvs=[[0.3, 0.3], [0.3, 0.3], [0.3, 0.3], [0.3, 0.3]]),  # degenerate
    dict(QUAD, type="mesh", material="m0", uvs=[[0, 0], [1, 1], [2, 2], [0, 1]], mapping="cylindrical"),
]


@pytest.fixture(scope="module")
def cs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kernels")
    _images(tmp)
    doc = {"image": {"width": 64, "height": 48}, "camera": {"position": [0, 1, 8], "look_at": [0, 0, 0], "fov": 40},
           "textures": TEXTURES, "materials": MATERIALS, "objects": OBJECTS}
    return compile_scene(parse_scene(doc), AssetResolver(base_dir=tmp))


def _prims(cs):
    """(kind, prim, obj) of every primitive of the compiled scene."""
    rows = [(SPHERE, i, o) for i, o in enumerate(cs.sphere_obj)]
    rows += [(PLANE, i, o) for i, o in enumerate(cs.plane_obj)]
    rows += [(BOX, i, o) for i, o in enumerate(cs.box_obj)]
    rows += [(TRIANGLE, i, o) for i, o in enumerate(cs.tri_obj)]
    return rows


def random_hits(cs, n, seed):
    """Return (Surface, RayQueue, idx) of n hits on random primitives with random materials and rays.

    Points lie on their primitive (with sphere poles, centres, triangle corners and box edges over-
    represented); normals, ray directions and path lengths are random, some grazing or zero-length.
    """
    rng = np.random.default_rng(seed)
    ac = cs.accel
    prims = _prims(cs)
    pick = rng.integers(0, len(prims), n)
    kind = np.array([prims[i][0] for i in pick], np.int8)
    prim = np.array([prims[i][1] for i in pick], np.int64)
    obj = np.array([prims[i][2] for i in pick], np.int64)
    mat = rng.integers(0, len(cs.materials.names), n)
    p = np.zeros((n, 3))
    bu = rng.random(n)
    bv = rng.random(n) * (1 - bu)
    special = rng.random(n) < 0.2
    for r in range(n):
        k, q = kind[r], prim[r]
        if k == SPHERE:
            d = unit(rng.normal(size=3))
            if special[r]:
                d = [np.array([0.0, 1, 0]), np.array([0.0, -1, 0]), np.zeros(3)][r % 3]
            p[r] = ac.sph_c[q] + ac.sph_r[q] * d
        elif k == PLANE:
            p[r] = ac.pl_p[q] + rng.normal(size=3) * 3
            p[r] -= np.dot(p[r] - ac.pl_p[q], ac.pl_n[q]) * ac.pl_n[q]
        elif k == BOX:
            lo, hi = ac.box_min[q], ac.box_max[q]
            p[r] = lo + rng.random(3) * (hi - lo)
            ax = rng.integers(0, 3)
            p[r, ax] = lo[ax] if rng.random() < 0.5 else hi[ax]
            if special[r]:
                p[r] = np.where(rng.random(3) < 0.5, lo, hi)  # a corner
        else:
            if special[r]:
                bu[r], bv[r] = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)][r % 3]
            t = ac.triangles[q]
            V = ac.vertices
            p[r] = V[t[0]] * (1 - bu[r] - bv[r]) + V[t[1]] * bu[r] + V[t[2]] * bv[r]
    ng = unit(rng.normal(size=(n, 3)))
    ns = unit(ng + 0.3 * rng.normal(size=(n, 3)))
    d = unit(rng.normal(size=(n, 3)))
    graze = rng.random(n) < 0.1
    # grazing: |cos| = 1e-4 < the footprint's 1e-3 clamp (not exactly 0: which side a tangent ray is on is
    # decided by rounding, differently by the two implementations' dot products)
    tangent = unit(np.cross(ng[graze], rng.normal(size=(graze.sum(), 3))))
    d[graze] = unit(tangent + 1e-4 * np.where(rng.random((graze.sum(), 1)) < 0.5, -1, 1) * ng[graze])
    dist = rng.random(n) * 10
    dist[rng.random(n) < 0.1] = 0.0
    t = rng.random(n) * 5
    t[rng.random(n) < 0.05] = 0.0  # zero footprint where dist is 0 too
    nr = n + 7
    idx = rng.permutation(nr)[:n]
    o = np.zeros((nr, 3))
    dd = np.zeros((nr, 3))
    dl = np.zeros(nr)
    o[idx], dd[idx], dl[idx] = p - d * t[:, None], d, dist
    rays = RayQueue(o, dd, np.ones((nr, 3)), np.arange(nr), np.zeros(nr, np.uint64), np.zeros(nr, np.int64), dl)
    sf = Surface(p, ng, ns, np.ones(n, bool), np.zeros(n), mat, obj, kind, prim, bu, bv)
    return sf, rays, idx


def _run(fn, cs, sf, rays, idx):
    mt = cs.materials
    vals = [mt.diffuse[sf.mat], mt.specular[sf.mat], mt.emissive[sf.mat], mt.reflect[sf.mat], mt.transmit[sf.mat]]
    s = Surface(*(a.copy() for a in sf))
    stats = Counter()
    fn(cs, s, rays, idx, vals, stats)
    return vals, s.ns, stats


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_stage_matches_the_numpy_stage(cs, seed):
    sf, rays, idx = random_hits(cs, 3000, seed)
    kv, kns, kst = _run(S.apply_textures, cs, sf, rays, idx)
    nv, nns, nst = _run(R.apply_textures_numpy, cs, sf, rays, idx)
    assert kst == nst and kst["bump_lookups"] > 0
    for k in range(5):
        assert np.isfinite(kv[k]).all()
        assert np.abs(kv[k] - nv[k]).max() < TOL, k
    assert np.isfinite(kns).all() and np.allclose(np.linalg.norm(kns, axis=1), 1.0)
    assert np.abs(kns - nns).max() < TOL
    bumped = cs.materials.bump_tex[sf.mat] >= 0
    assert np.array_equal(kns[~bumped], sf.ns[~bumped])  # untouched where no bump map
    assert (np.abs(kns - sf.ns).max(axis=1)[bumped] > 1e-6).mean() > 0.5  # and changed where there is one


def test_recorded_contexts_match_texture_context(cs):
    sf, rays, idx = random_hits(cs, 4000, 3)
    table, geo, mats = S.texture_table(cs)
    m = len(sf.mat)
    ctx = np.zeros((m, K.N_CTX))
    mt = cs.materials
    vals = [np.ascontiguousarray(a[sf.mat]) for a in (mt.diffuse, mt.specular, mt.emissive, mt.reflect, mt.transmit)]
    spread = np.random.default_rng(3).uniform(0.2, 1.0, len(rays)) * cs.camera.pixel_spread  # per camera sample
    K.texture_stage_kernel(sf._replace(ns=sf.ns.copy()), rays.record(), idx, geo, mats, table.arrays(),
                           spread[rays.out[idx]], Shading(*vals), np.zeros(3, np.int64), ctx, K.CTX_RECORD, np.zeros(0))
    need = (mt.tex[sf.mat] >= 0).any(axis=1) | (mt.bump_tex[sf.mat] >= 0)
    rows = np.nonzero(need)[0]
    ref = R.texture_context(cs, sf, rays, idx, rows, spread)
    c = ctx[rows]
    # finite, but for the MIP width of zero derivatives (a sphere's centre: the coarsest level)
    assert np.isfinite(np.delete(c, K.C_FP, axis=1)).all() and not np.isnan(c[:, K.C_FP]).any()
    for got, want in ((c[:, 0:3], ref.p), (c[:, 3:5], ref.uv), (c[:, 5:8], ref.dpdu), (c[:, 8:11], ref.dpdv)):
        assert np.abs(got - want).max() < TOL
    # the minor width of a thin footprint is a difference of large products: compare it relative to the major
    major = np.linalg.norm(ref.duv, axis=2).max(axis=1)
    with np.errstate(invalid="ignore"):
        err = np.abs(c[:, K.C_FP] - ref.footprint)
    assert ((c[:, K.C_FP] == ref.footprint) | (err <= 1e-9 * (ref.footprint + major))).all()
    assert np.allclose(c[:, K.C_PFW], ref.p_footprint, rtol=1e-12, atol=0)
    # the footprint's axes, in uv and object space
    scale = np.abs(ref.duv).max(axis=(1, 2))[:, None]
    assert np.abs(c[:, K.C_DUV:K.C_DUV + 4] - ref.duv.reshape(-1, 4)).max(axis=1).max() < TOL * max(1, scale.max())
    assert np.allclose(c[:, K.C_DUV:K.C_DUV + 4], ref.duv.reshape(-1, 4), rtol=1e-8, atol=1e-12)
    assert np.allclose(c[:, K.C_DP:K.C_DP + 6], ref.dp.reshape(-1, 6), rtol=1e-12, atol=1e-15)
    assert (ref.footprint == 0).any() or (c[:, K.C_PFW] == 0).any()  # zero path lengths were exercised
    # the major axis is the minor one stretched by 1 / |cos| (at most 1 / COS_MIN), both in the tangent plane
    d, ng = rays.d[idx[rows]], sf.ng[rows]
    cos = np.maximum(np.abs(np.einsum("ij,ij->i", d, ng)), K.COS_MIN)
    world = np.einsum("nij,nkj->nki", np.linalg.inv(cs.obj_world_to_object[sf.obj[rows]][:, :3, :3]), ref.dp)
    l1, l2 = np.linalg.norm(world[:, 0], axis=1), np.linalg.norm(world[:, 1], axis=1)
    assert np.allclose(l2, ref.p_footprint) and np.allclose(l1, ref.p_footprint / cos)
    assert np.abs(np.einsum("nkj,nj->nk", world, ng)).max() < 1e-9 * max(1.0, l1.max())


def _given(cs, ti, ctx: TextureContext, ns, ng, wo, scale):
    """Run the kernel on contexts `ctx` for a one-material scene using texture ti as diffuse and bump."""
    _, geo, _ = S.texture_table(cs)
    every = set(range(len(cs.textures)))
    table = K.build_table(cs.textures, every, every)
    n = ctx.n
    mats = (np.array([[ti, -1, -1, -1, -1]], np.int64), np.array([ti], np.int64), np.array([scale], np.float64))
    c = np.concatenate([ctx.p, ctx.uv, ctx.dpdu, ctx.dpdv, ctx.footprint[:, None], ctx.p_footprint[:, None],
                        ctx.duv.reshape(n, 4), ctx.dp.reshape(n, 6)], axis=1)
    vals = [np.zeros((n, 3)) for _ in range(5)]
    out_ns = ns.copy()
    z = np.zeros(n, np.int64)
    sf = Surface(np.zeros((n, 3)), ng, out_ns, np.ones(n, bool), np.zeros(n), z, z, z.astype(np.int8), z, np.zeros(n),
                 np.zeros(n))
    rays = Rays(np.zeros((n, 3)), -wo, np.zeros((n, 3)), z, np.zeros(n, np.uint64), z, np.zeros(n))
    K.texture_stage_kernel(sf, rays, np.arange(n), geo, mats, table.arrays(), np.ones(n), Shading(*vals),
                           np.zeros(3, np.int64), np.ascontiguousarray(c), K.CTX_GIVEN, np.zeros(0))
    return vals[0], out_ns


def random_contexts(n, seed):
    """TextureContexts of n hits with wild uvs, zero / negative / NaN / inf footprints, zero derivatives, and
    anisotropic footprint axes (isotropic, slanted, up to 100:1, zero, NaN, inf)."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * 2
    uv = rng.normal(size=(n, 2)) * 3
    uv[::7] = rng.random((len(uv[::7]), 2))
    dpdu = rng.normal(size=(n, 3))
    dpdv = rng.normal(size=(n, 3))
    dpdu[::5] = 0.0  # zero-length derivatives (a sphere's pole)
    dpdv[::11] = 0.0
    fp = rng.random(n) * 0.3
    fp[::6] = 0.0
    fp[1::13] = -1.0
    fp[2::17] = np.inf
    fp[3::19] = np.nan
    fp[4::23] = 1e6
    pfw = rng.random(n) * 0.1
    pfw[::9] = 0.0
    pfw[5::29] = np.inf
    # axes: a random direction, a perpendicular one shorter by up to 100x
    ang = rng.random(n) * 2 * np.pi
    major = rng.random(n) * 0.3
    ratio = np.exp(rng.uniform(0, np.log(100), n))
    e = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    duv = np.stack([major[:, None] * e, (major / ratio)[:, None] * np.stack([-e[:, 1], e[:, 0]], axis=1)], axis=1)
    duv[::8, 1] = duv[::8, 0][:, ::-1] * [1, -1]  # isotropic
    duv[1::10] = rng.normal(size=(len(duv[1::10]), 2, 2)) * 0.1  # not perpendicular
    duv[2::12] = 0.0
    duv[3::31, 0, 0] = np.nan
    duv[4::37, 1, 1] = np.inf
    dp = rng.normal(size=(n, 2, 3)) * 0.1
    dp[::9] = 0.0
    dp[1::21, 0] = 0.0  # a line footprint
    dp[5::29, 1, 2] = np.inf
    return TextureContext(p=p, uv=uv, dpdu=dpdu, dpdv=dpdv, footprint=fp, p_footprint=pfw, duv=duv, dp=dp)


@pytest.mark.parametrize("name", sorted(TEXTURES))
def test_every_texture_kind_matches_its_compiled_texture(cs, name):
    ti = cs.texture_names.index(name)
    tex = cs.textures[ti]
    n = 2000
    ctx = random_contexts(n, ti)
    rng = np.random.default_rng(100 + ti)
    ng = unit(rng.normal(size=(n, 3)))
    ns = unit(ng + 0.2 * rng.normal(size=(n, 3)))
    wo = unit(rng.normal(size=(n, 3)))
    color, bumped = _given(cs, ti, ctx, ns, ng, wo, 1.5)
    want = tex.color(ctx)
    assert np.isfinite(color).all() and np.abs(color - want).max() < TOL
    hu, hv = tex.height_derivatives(ctx)
    ref = bound_shading_normal(blinn_normal(ns, ctx.dpdu, ctx.dpdv, hu, hv, 1.5), ng, wo)
    assert np.isfinite(bumped).all() and np.abs(bumped - ref).max() < TOL


def test_the_kernel_uses_the_compilers_mapping_codes():
    assert (K.M_UV, K.M_SPHERICAL, K.M_PLANAR, K.M_CYLINDRICAL) == tuple(
        MAPPING_CODES[k] for k in ("uv", "spherical", "planar", "cylindrical"))


def test_mapping_kernels_match_numpy_including_poles_and_the_centre():
    rng = np.random.default_rng(11)
    p = rng.normal(size=(500, 3))
    p[:6] = [[0, 1, 0], [0, -2, 0], [0, 0, 0], [1e-320, 3, 0], [np.inf, 1, 0], [np.nan, 0, 1]]
    p[6:20, 2] = 0.0  # on the seam plane
    for code, fn in ((K.M_SPHERICAL, spherical), (K.M_CYLINDRICAL, cylindrical)):
        uv, du, dv = np.empty((500, 2)), np.empty((500, 3)), np.empty((500, 3))
        K.mapping_kernel(code, p, uv, du, dv)
        ruv, rdu, rdv = fn(p)
        for a, b in ((uv, ruv), (du, rdu), (dv, rdv)):
            assert np.isfinite(a).all() and np.abs(a - b).max() < 1e-12
        assert ((uv[:, 0] >= 0) & (uv[:, 0] < 1)).all()


def test_triangle_derivatives_kernel_matches_mogenet_including_degenerate_triangles():
    rng = np.random.default_rng(12)
    n = 400
    p0, p1, p2 = rng.normal(size=(3, n, 3))
    uv0, uv1, uv2 = rng.random((3, n, 2))
    uv1[:20] = uv0[:20]  # degenerate uv triangles
    uv2[:20] = uv0[:20]
    uv2[20:40] = 2 * uv1[20:40] - uv0[20:40]  # collinear uvs
    p1[40:50] = p0[40:50]  # zero-area triangles
    p2[40:50] = p0[40:50]
    uv1[50:55] = 1e300  # overflowing solve
    du, dv = np.empty((n, 3)), np.empty((n, 3))
    K.triangle_derivatives_kernel(p0, p1, p2, uv0, uv1, uv2, du, dv)
    rdu, rdv = triangle_derivatives(p0, p1, p2, uv0, uv1, uv2)
    assert np.isfinite(du).all() and np.isfinite(dv).all()
    assert np.allclose(du, rdu, rtol=1e-9, atol=1e-9) and np.allclose(dv, rdv, rtol=1e-9, atol=1e-9)


def test_bump_kernel_matches_blinn_and_bound_on_degenerate_inputs():
    rng = np.random.default_rng(13)
    n = 600
    nrm = rng.normal(size=(n, 3))
    du, dv = rng.normal(size=(2, n, 3))
    hu, hv = rng.normal(size=(2, n)) * 3
    scale = rng.normal(size=n)
    ng = rng.normal(size=(n, 3))
    wo = rng.normal(size=(n, 3))
    nrm[:10] = 0.0  # zero normal
    du[10:20] = 0.0  # zero derivatives
    dv[15:25] = du[15:25]  # parallel derivatives: N = 0
    hu[25:30] = np.nan
    hv[30:35] = np.inf
    scale[35:40] = 1e9
    ng[40:45] = 0.0
    wo[45:50] = 0.0
    wo[50:60] = -ng[50:60]  # viewer exactly below
    out = np.empty((n, 3))
    K.bump_kernel(nrm, du, dv, hu, hv, scale, ng, wo, out)
    ref = bound_shading_normal(blinn_normal(nrm, du, dv, hu, hv, scale), ng, wo)
    assert np.isfinite(out).all() and np.allclose(np.linalg.norm(out, axis=1), 1.0)
    assert np.abs(out - ref).max() < 1e-9


def test_batches_give_bit_identical_results(cs):
    sf, rays, idx = random_hits(cs, 1000, 4)
    whole, ns_whole, _ = _run(S.apply_textures, cs, sf, rays, idx)
    parts = []
    for sl in (slice(0, 1), slice(1, 377), slice(377, None)):
        sub = Surface(*(a[sl] for a in sf))
        parts.append(_run(S.apply_textures, cs, sub, rays, idx[sl]))
    for k in range(5):
        assert np.array_equal(whole[k], np.concatenate([p[0][k] for p in parts]))
    assert np.array_equal(ns_whole, np.concatenate([p[1] for p in parts]))


def test_values_are_edited_in_place_even_when_not_contiguous(cs):
    sf, rays, idx = random_hits(cs, 200, 5)
    want, want_ns, _ = _run(S.apply_textures, cs, sf, rays, idx)
    mt = cs.materials
    big = [np.zeros((200, 6)) for _ in range(5)]
    vals = [b[:, ::2] for b in big]  # strided views
    for v, a in zip(vals, (mt.diffuse, mt.specular, mt.emissive, mt.reflect, mt.transmit)):
        v[...] = a[sf.mat]
    s = Surface(*(a.copy() for a in sf))
    ns_big = np.zeros((200, 6))
    ns_big[:, ::2] = s.ns
    s = s._replace(ns=ns_big[:, ::2])
    S.apply_textures(cs, s, rays, idx, vals, Counter())
    for k in range(5):
        assert np.array_equal(big[k][:, ::2], want[k])
    assert np.array_equal(ns_big[:, ::2], want_ns)


def test_only_the_pyramids_a_scene_uses_are_built(tmp_path):
    _images(tmp_path)
    doc = {"image": {"width": 8, "height": 8}, "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0]},
           "textures": {"a": {"type": "image", "file": "rgb.exr"}, "b": {"type": "image", "file": "grey.exr"}},
           "materials": {"x": {"diffuse": "a", "bump": {"texture": "b"}}},
           "objects": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "x"}]}
    c = compile_scene(parse_scene(doc), AssetResolver(base_dir=tmp_path))
    table, _, _ = S.texture_table(c)
    assert S.texture_table(c)[0] is table  # cached
    a, b = c.textures
    assert a._rgb is not None and a._lum is None  # colour only
    assert b._rgb is None and b._lum is not None  # bump only
    assert table.texels.shape[0] == a.rgb_pyramid.data.shape[0] + b.lum_pyramid.data.shape[0]
    assert np.shares_memory(a.rgb_pyramid.data, table.texels)  # held once
    uv = np.random.default_rng(0).random((50, 2))
    fresh = ImageTextureData(imageio.read_image(tmp_path / "rgb.exr"))
    assert np.array_equal(a.lookup(uv, 0.01), fresh.lookup(uv, 0.01))  # the shared view holds the same texels


def test_an_unknown_texture_class_falls_back_to_the_numpy_stage(cs):
    class Flat:
        uses_uv = False

        def color(self, ctx):
            return np.full((ctx.n, 3), 0.25)

        def value(self, ctx):
            return np.full(ctx.n, 0.25)

        def height_derivatives(self, ctx):
            return np.zeros(ctx.n), np.zeros(ctx.n)

    import copy

    S.texture_table(cs)
    odd = copy.copy(cs)  # carries the cached table along: it must be rebuilt for the new textures
    odd.textures = list(cs.textures) + [Flat()]
    odd.materials = copy.copy(cs.materials)
    odd.materials.tex = cs.materials.tex.copy()
    odd.materials.tex[:, 0] = len(cs.textures)
    sf, rays, idx = random_hits(odd, 100, 6)
    vals, _, stats = _run(S.apply_textures, odd, sf, rays, idx)
    assert S.texture_table(odd)[0] is None
    assert np.all(vals[0] == 0.25) and stats["texture_lookups"] > 0


def test_warm_kernels_compiles_the_specialisation_a_render_uses(cs):
    S.warm_kernels()
    before = len(K.texture_stage_kernel.signatures)
    sf, rays, idx = random_hits(cs, 50, 8)
    _run(S.apply_textures, cs, sf, rays, idx)
    assert len(K.texture_stage_kernel.signatures) == before
