"""Property tests: intersections are where they should be and spawned rays never re-hit their surface."""


import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from renderer import accel as A
from renderer.compile import compile_scene
from renderer.interaction import interact
from renderer.wavefront import RayQueue
from renderer.scene import parse_scene

scales = st.sampled_from([1e-3, 1e-1, 1.0, 10.0, 1e3, 1e5])
offsets = st.sampled_from([0.0, 1e5])
unit = st.floats(-1, 1, allow_nan=False)


def _unit(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


def _scene(kind, scale, offset):
    c = [offset, offset * 0.5, -offset]
    if kind == "sphere":
        obj = {"type": "sphere", "center": c, "radius": scale, "material": "m"}
    elif kind == "box":
        obj = {"type": "box", "min": [x - scale for x in c], "max": [x + scale for x in c], "material": "m"}
    elif kind == "plane":
        obj = {"type": "plane", "point": c, "normal": [0.3, 1, 0.2], "material": "m"}
    else:  # a closed tetrahedron of triangles
        v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) * scale + c
        obj = {"type": "mesh", "vertices": v.tolist(), "triangles": [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]],
               "material": "m", "smooth": False}
    doc = {"materials": {"m": {}}, "objects": [obj], "camera": {"position": [0, 0, 1], "look_at": [0, 0, 0]}}
    return compile_scene(parse_scene(doc)), np.array(c, float)


def _queue(o, d):
    n = len(o)
    return RayQueue(o, d, np.ones((n, 3)), np.arange(n), np.zeros(n, np.uint64), np.zeros(n, np.int64), np.zeros(n))


@settings(max_examples=80, deadline=None)
@given(kind=st.sampled_from(["sphere", "box", "plane", "mesh", "mesh_embree"]), scale=scales, offset=offsets,
       dx=unit, dy=unit, dz=unit, ox=unit, oy=unit, oz=unit, rx=unit, ry=unit, rz=unit)
def test_spawned_rays_never_rehit_their_own_surface(kind, scale, offset, dx, dy, dz, ox, oy, oz, rx, ry, rz):
    # "mesh": the small-mesh kernels (renderer.accel.SMALL_MESH); "mesh_embree": the same mesh through Embree
    cs, c = _scene("mesh" if kind == "mesh_embree" else kind, scale, offset)
    if kind == "mesh_embree":
        cs.accel.small_mesh, kind = False, "mesh"
    # shoot from outside at the object's centre region
    start = c + _unit([ox, oy, oz]) * 5 * scale
    target = c + np.array([rx, ry, rz]) * 0.3 * scale
    d = _unit(target - start)
    rays = _queue(start[None], d[None])
    hit = cs.accel.intersect(rays.o, rays.d)
    if hit.kind[0] == A.MISS:
        return
    sf, _ = interact(cs, rays, hit, np.array([0]))
    assert np.isfinite(sf.p).all() and np.isfinite(sf.ng).all()
    # leave on the front side in a random direction: reflection-like; must not hit the same surface at ~0
    out = _unit([dx, dy, dz])
    if out @ sf.ng[0] < 0:
        out = -out
    if abs(out @ sf.ng[0]) < 1e-3:
        return
    o2 = A.spawn_origin(sf.p, sf.ng, sf.err, out[None])
    h2 = cs.accel.intersect(o2, out[None])
    if kind in ("sphere", "plane"):
        assert h2.kind[0] == A.MISS, f"convex {kind} re-hit from its outside at t={h2.t[0]}"
    elif h2.kind[0] != A.MISS:
        # at an edge a neighbouring face may lie ahead; the surface the ray left must not
        assert h2.prim[0] != hit.prim[0] or h2.face[0] != hit.face[0] or h2.t[0] > 1e-4 * scale
    # continuing straight into a closed object (refraction with ior 1) must reach its far side
    if kind in ("sphere", "box", "mesh"):
        o3 = A.spawn_origin(sf.p, sf.ng, sf.err, d[None])
        h3 = cs.accel.intersect(o3, d[None])
        assert h3.kind[0] != A.MISS, "a ray into a closed object must leave it"
        if kind == "mesh" and h3.t[0] <= 4 * sf.err[0]:
            # entering exactly on an edge: the offset along one face's normal crosses the neighbour's
            # plane, so the neighbour is met at once; continuing from it must then reach the far side
            assert h3.prim[0] != hit.prim[0]
            q = _queue(o3 + d[None] * h3.t[0], d[None])
            sf3, _ = interact(cs, q, h3, np.array([0]))
            o4 = A.spawn_origin(sf3.p, sf3.ng, sf3.err, d[None])
            h3 = cs.accel.intersect(o4, d[None])
            assert h3.kind[0] != A.MISS
        assert h3.t[0] > 0.05 * scale  # the target lies >= 0.05 scale inside


@settings(max_examples=60, deadline=None)
@given(scale=scales, offset=offsets, ox=unit, oy=unit, oz=unit)
def test_sphere_hit_lies_on_the_sphere(scale, offset, ox, oy, oz):
    cs, c = _scene("sphere", scale, offset)
    start = c + _unit([ox, oy, oz]) * 3 * scale
    d = _unit(c - start)
    rays = _queue(start[None], d[None])
    hit = cs.accel.intersect(rays.o, rays.d)
    assert hit.kind[0] == A.SPHERE
    assert abs(hit.t[0] - 2 * scale) <= 1e-9 * (scale + abs(offset))
    sf, _ = interact(cs, rays, hit, np.array([0]))
    assert abs(np.linalg.norm(sf.p[0] - c) - scale) <= 1e-12 * (scale + abs(offset))


@settings(max_examples=60, deadline=None)
@given(u=st.floats(0.01, 0.98), v=st.floats(0.01, 0.98), scale=scales, offset=offsets, small=st.booleans())
def test_triangle_hit_point_matches_barycentrics(u, v, scale, offset, small):
    if u + v >= 0.99:
        return
    cs, c = _scene("mesh", scale, offset)
    cs.accel.small_mesh = small
    tri = cs.accel.triangles[0]
    P = cs.accel.vertices[tri]
    target = P[0] * (1 - u - v) + P[1] * u + P[2] * v
    n = _unit(np.cross(P[1] - P[0], P[2] - P[0]))
    start = target + n * 2 * scale
    rays = _queue(start[None], (-n)[None])
    hit = cs.accel.intersect(rays.o, rays.d)
    assert hit.kind[0] == A.TRIANGLE
    sf, _ = interact(cs, rays, hit, np.array([0]))
    assert np.linalg.norm(sf.p[0] - target) <= 1e-5 * scale


def test_closed_box_seen_from_inside_never_shows_the_background():
    # rays from the centre of a closed mesh cube through every edge and vertex direction
    from renderer.render import render

    verts = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    doc = {"image": {"width": 64, "height": 64}, "background": [1, 0, 0],
           "camera": {"position": [0, 0, 0], "look_at": [1, 1, 1], "fov": 120},
           "materials": {"m": {"diffuse": 0, "emissive": [0, 1, 0]}},
           "sampling": {"mode": "uniform", "spp": 4},
           "objects": [{"type": "mesh", "vertices": verts, "triangles": faces, "material": "m"}]}
    f = render(parse_scene(doc))
    assert f.rgb[..., 0].max() == 0.0


def _cube_accel():
    verts = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    z = np.zeros((0, 3))
    return A.Accelerator(z, np.zeros(0), z, z, z, z, verts, faces)


def test_small_mesh_kernels_agree_with_embree():
    small, embree = _cube_accel(), _cube_accel()
    assert small.small_mesh and len(small.triangles) <= A.SMALL_MESH
    embree.small_mesh = False
    rng = np.random.default_rng(5)
    n = 20000
    o = rng.normal(size=(n, 3)) * 3
    d = rng.uniform(-1.5, 1.5, (n, 3)) - o  # aimed near the cube: most rays hit it, many graze it
    d /= np.linalg.norm(d, axis=1)[:, None]
    hs, he = small.intersect(o, d), embree.intersect(o, d)
    assert 0.2 < (hs.kind == A.TRIANGLE).mean() < 0.8
    assert np.array_equal(hs.kind, he.kind)
    both = hs.kind == A.TRIANGLE
    # the same face (a ray exactly through an edge may pick either neighbour), the same distance
    assert (hs.prim[both] == he.prim[both]).mean() > 0.999
    assert np.abs(hs.t[both] - he.t[both]).max() < 1e-5
    tmax = rng.uniform(0, 6, n)
    assert np.array_equal(small.occluded(o, d, tmax), embree.occluded(o, d, tmax))
    # from inside, through every edge and corner direction: never a gap between faces
    inner = rng.uniform(-0.5, 0.5, (n, 3))
    aim = np.round(rng.uniform(-1, 1, (n, 3)))
    di = aim - inner
    di /= np.linalg.norm(di, axis=1)[:, None]
    assert (small.intersect(inner, di).kind == A.TRIANGLE).all()
    assert small.occluded(inner, di, np.full(n, 10.0)).all()
    # rays with NaN or a zero direction hit nothing
    bad = small.intersect(np.array([[np.nan, 0, 0], [0, 0, 5]]), np.array([[0, 0, -1.0], [0, 0, 0]]))
    assert (bad.kind == A.MISS).all()
    assert not small.occluded(np.array([[np.nan, 0, 0]]), np.array([[0, 0, -1.0]]), np.array([10.0])).any()
