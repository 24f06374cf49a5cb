"""Geometric edge cases: grazing and tangent rays, coincident/coplanar triangles, rays through shared edges and
vertices of closed meshes, degenerate triangles, huge and tiny spheres.

Every render goes through `render_checked` (no exception, finite non-negative pixels, consistent statistics,
nonfinite == 0); each test adds the invariant the case is about.
"""

from __future__ import annotations

import numpy as np
import pytest

from renderer import accel as A
from renderer.compile import compile_scene
from renderer.scene import parse_scene

from .common import doc_of, pixel_rays, rel_mse, render_checked

# ----------------------------------------------------------------------------- meshes

CUBE_V = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
CUBE_T = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
OCTA_V = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
OCTA_T = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]


def geosphere(levels: int = 2):
    """Return (vertices, triangles) of a closed octahedron subdivided `levels` times onto the unit sphere."""
    verts = [np.array(v, float) for v in OCTA_V]
    tris = [tuple(t) for t in OCTA_T]
    for _ in range(levels):
        cache: dict = {}

        def mid(a, b):
            k = (min(a, b), max(a, b))
            if k not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[k] = len(verts) - 1
            return cache[k]

        new = []
        for a, b, c in tris:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        tris = new
    return [v.tolist() for v in verts], [list(t) for t in tris]


def moved(points, s=1.0, t=0.0):
    return (np.asarray(points, float) * s + t).tolist()


SCALES = [(1.0, 0.0), (1e-3, 0.0), (1e4, 0.0), (1.0, 1e5), (1e-3, 1e5)]
SCALE_IDS = [f"s{s:g}-t{t:g}" for s, t in SCALES]

# ----------------------------------------------------------------------------- grazing rays on mirrors


def _mirror_doc(obj, camera, s=1.0, t=0.0, size=(32, 24)):
    # A perfect mirror with no diffuse term under a white sky, max_depth 1: a pixel is 1 whether its ray misses
    # or reflects into the sky, and 0 only if the reflected ray re-hits the (convex) mirror it left.
    return doc_of(image={"width": size[0], "height": size[1]}, background=[1, 1, 1], max_depth=1,
                  materials={"mirror": {"diffuse": 0, "reflect": 1.0}},
                  camera={**camera, "position": moved(camera["position"], s, t), "look_at": moved(camera["look_at"], s, t)},
                  objects=[dict(obj, material="mirror")])


def _convex(kind, s, t):
    if kind == "sphere":
        return {"type": "sphere", "center": moved([0, 0, 0], s, t), "radius": s}
    if kind == "box":
        return {"type": "box", "min": moved([-1, -1, -1], s, t), "max": moved([1, 1, 1], s, t)}
    if kind == "octahedron":
        return {"type": "mesh", "vertices": moved(OCTA_V, s, t), "triangles": OCTA_T, "smooth": False}
    if kind == "geosphere":
        v, tr = geosphere(2)
        return {"type": "mesh", "vertices": moved(v, s, t), "triangles": tr, "smooth": False}
    if kind == "cube_mesh":
        return {"type": "mesh", "vertices": moved(CUBE_V, s, t), "triangles": CUBE_T, "smooth": False}
    raise ValueError(kind)


# look at the silhouette with a narrow field of view: most rays that hit, hit at grazing incidence
LIMB = {"position": [0.3, 0.2, 6.0], "look_at": [1.0, 0.05, 0.0], "fov": 6.0}
EDGE = {"position": [0.2, 0.1, 6.0], "look_at": [1.0, 0.02, 1.0], "fov": 4.0}


@pytest.mark.parametrize("kind", ["sphere", "box", "octahedron", "geosphere", "cube_mesh"])
@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_grazing_reflections_off_convex_mirrors_never_rehit_the_mirror(kind, s, t):
    for cam in (LIMB, EDGE):
        f = render_checked(_mirror_doc(_convex(kind, s, t), cam, s, t), max_radiance=1.0)
        hits = f.stats["reflection"]
        assert hits > 20, "the view must show the mirror"
        dark = f.rgb.min(axis=2) < 1 - 1e-6
        assert dark.sum() == 0, f"{int(dark.sum())} reflected rays re-hit the convex {kind} they left"


@pytest.mark.parametrize("kind", ["plane", "quad_mesh"])
@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_grazing_reflections_off_a_mirror_floor_escape(kind, s, t):
    # eye 1e-3 above a mirror floor looking at the horizon: incidence within a few degrees of 90
    n = [0.01, 1.0, -0.02]
    if kind == "plane":
        obj = {"type": "plane", "point": moved([0, 0, 0], s, t), "normal": n}
    else:
        big = 1e4
        quad = [[-big, 0, -big], [big, 0, -big], [big, 0, big], [-big, 0, big]]
        nn = np.array(n) / np.linalg.norm(n)
        # tilt the quad to the same plane
        q = np.array(quad, float)
        q[:, 1] = -(q[:, 0] * nn[0] + q[:, 2] * nn[2]) / nn[1]
        obj = {"type": "mesh", "vertices": moved(q, s, t), "triangles": [[0, 2, 1], [0, 3, 2]], "smooth": False}
    cam = {"position": [0.0, 1e-3, 4.0], "look_at": [0.0, -0.02, 0.0], "fov": 3.0}
    f = render_checked(_mirror_doc(obj, cam, s, t), max_radiance=1.0)
    assert f.stats["reflection"] > 100
    dark = f.rgb.min(axis=2) < 1 - 1e-6
    assert dark.sum() == 0, f"{int(dark.sum())} grazing reflections re-hit the {kind} floor"


# ----------------------------------------------------------------------------- tangent and in-plane rays

ODD = {"width": 25, "height": 25}  # odd sizes: the middle row/column rays have an exactly-zero y/x component


def test_rays_exactly_tangent_to_spheres_and_along_planes():
    # camera at z=5 looking down -z: the centre ray is (0,0,-1) exactly and grazes both spheres where they touch,
    # the middle row lies exactly in the plane y=0 and the middle column exactly in the box face x=0
    objects = [
        {"type": "sphere", "center": [0, 1, 0], "radius": 1, "material": "e"},
        {"type": "sphere", "center": [0, -1, 0], "radius": 1, "material": "e"},
        {"type": "plane", "point": [0, 0, -3], "normal": [0, 1, 0], "material": "e"},
        {"type": "box", "min": [0, -3, -6], "max": [2, 3, -4], "material": "e"},
    ]
    for max_depth, mat in ((0, {"emissive": 1.0, "diffuse": 0}),
                           (6, {"diffuse": 0, "transmit": 1.0, "ior": 1.5}),
                           (6, {"diffuse": 0.5, "reflect": 0.5, "specular": 0.5, "shininess": 50})):
        doc = doc_of(image=ODD, materials={"e": mat}, max_depth=max_depth, background=[0.3, 0.3, 0.3],
                     camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 50},
                     lights=[{"type": "point", "position": [0, 0, 5], "color": [1, 1, 1]},
                             {"type": "directional", "direction": [0, -1, 0]}],
                     objects=objects)
        f = render_checked(doc, max_radiance=None)
        if max_depth == 0:  # an emissive object or the background: never anything in between
            assert set(np.unique(f.rgb).tolist()) <= {np.float32(0.3), 1.0}


def test_rays_in_the_plane_of_a_quad_and_along_its_diagonal():
    # eye exactly in the plane y=0 of a triangle pair: the middle row of rays lies in the triangles' plane
    quad = [[-2, 0, -2], [2, 0, -2], [2, 0, 2], [-2, 0, 2]]
    for eye_y in (0.0, 1e-300, 1e-9):
        doc = doc_of(image=ODD, background=[0, 0, 1], materials={"e": {"emissive": [0, 1, 0], "diffuse": 0}},
                     camera={"position": [0, eye_y, 6], "look_at": [0, eye_y, 0], "fov": 30},
                     objects=[{"type": "mesh", "vertices": quad, "triangles": [[0, 2, 1], [0, 3, 2]], "material": "e"},
                              {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "e"}])
        f = render_checked(doc, max_radiance=1.0)
        # every pixel is either the floor or the sky: never a blend, never anything else
        vals = {tuple(v) for v in f.rgb.reshape(-1, 3).tolist()}
        assert vals <= {(0.0, 1.0, 0.0), (0.0, 0.0, 1.0)}


# ----------------------------------------------------------------------------- coincident and coplanar triangles

A_COL, B_COL, BG = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def _fan(n=8, r=1.0):
    v = [[0.0, 0.0, 0.0]] + [[r * np.cos(2 * np.pi * k / n), r * np.sin(2 * np.pi * k / n), 0.0] for k in range(n)]
    t = [[0, 1 + k, 1 + (k + 1) % n] for k in range(n)]
    return v, t


def _inside_disk_mask(cs, centre, normal, radius):
    o, d = pixel_rays(cs)
    n = np.asarray(normal, float)
    t = ((np.asarray(centre) - o) @ n) / (d @ n)
    p = o + d * t[:, None]
    return (np.linalg.norm(p - centre, axis=1) < radius).reshape(cs.height, cs.width)


@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_coincident_triangles_and_fan_edges_leave_no_holes(s, t):
    # two identical triangle fans (8 triangles about a shared centre vertex) with different colours;
    # the centre ray passes exactly through the shared vertex, the middle row/column along shared edges
    v, tr = _fan(8)
    vv = moved(v, s, t)
    doc = doc_of(image=ODD, background=list(BG),
                 materials={"a": {"emissive": list(A_COL), "diffuse": 0}, "b": {"emissive": list(B_COL), "diffuse": 0}},
                 camera={"position": moved([0, 0, 3], s, t), "look_at": moved([0, 0, 0], s, t), "fov": 45},
                 objects=[{"type": "mesh", "vertices": vv, "triangles": tr, "material": "a"},
                          {"type": "mesh", "vertices": vv, "triangles": [x[::-1] for x in tr], "material": "b"}])
    f = render_checked(doc, max_radiance=1.0)
    cs = compile_scene(parse_scene(doc))
    inner = _inside_disk_mask(cs, np.array(moved([0, 0, 0], s, t)), [0, 0, 1], 0.9 * np.cos(np.pi / 8) * s)
    assert inner.sum() > 200 and inner[12, 12]
    px = f.rgb[inner]
    is_a = (px == A_COL).all(axis=1)
    is_b = (px == B_COL).all(axis=1)
    assert (is_a | is_b).all(), f"{int((~(is_a | is_b)).sum())} pixels inside the fans show neither fan (holes)"


def test_coplanar_mesh_on_an_analytic_plane_never_shows_through():
    # a triangle quad lying exactly on an analytic plane, plus a second quad 1e-5 above it: ten times the
    # triangle error bound (TRIANGLE_REL_ERR * extent), so it must win everywhere inside
    quad = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
    above = [[x, y, 1e-5] for x, y, _ in quad]
    doc = doc_of(image=ODD, background=list(BG),
                 materials={"a": {"emissive": list(A_COL), "diffuse": 0}, "b": {"emissive": list(B_COL), "diffuse": 0}},
                 camera={"position": [0.3, 0.2, 4], "look_at": [0, 0, 0], "fov": 40},
                 lights=[{"type": "point", "position": [0, 0, 3]}],
                 objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "a"},
                          {"type": "mesh", "vertices": quad, "triangles": [[0, 1, 2], [0, 2, 3]], "material": "b"},
                          {"type": "mesh", "vertices": above, "triangles": [[0, 1, 2], [0, 2, 3]], "material": "b"}])
    f = render_checked(doc, max_radiance=1.0)
    vals = {tuple(v) for v in f.rgb.reshape(-1, 3).tolist()}
    assert vals <= {A_COL, B_COL}, "the plane fills the view; each pixel is the plane or a quad"
    cs = compile_scene(parse_scene(doc))
    inner = _inside_disk_mask(cs, np.zeros(3), [0, 0, 1], 0.95)
    assert (f.rgb[inner] == B_COL).all(axis=1).all(), "the quad 1e-5 above the plane must win inside it"


# ----------------------------------------------------------------------------- closed meshes seen from inside


def _inside_doc(verts, tris, look, s=1.0, t=0.0, eye=(0.0, 0.0, 0.0), mirror=False, fov=90, size=ODD):
    mat = {"diffuse": 0, "emissive": [0, 0.1, 0], "reflect": 0.9} if mirror else {"diffuse": 0, "emissive": [0, 1, 0]}
    return doc_of(image=size, background=[1, 0, 0], max_depth=8 if mirror else 0,
                  materials={"wall": mat}, min_weight=0.0,
                  camera={"position": moved(eye, s, t), "look_at": moved(look, s, t), "fov": fov},
                  objects=[{"type": "mesh", "vertices": moved(verts, s, t), "triangles": tris, "material": "wall",
                            "smooth": False}])


LOOKS = {"vertex": [1, 1, 1], "edge": [1, 1, 0], "face": [1, 0, 0], "skew": [0.3, 0.8, -0.5]}


@pytest.mark.parametrize("look", list(LOOKS), ids=list(LOOKS))
@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_closed_cube_mesh_seen_from_inside_never_shows_the_background(look, s, t):
    # the centre ray points exactly at a vertex / edge midpoint / face centre; fov 120 covers many edges
    for mirror in (False, True):
        doc = _inside_doc(CUBE_V, CUBE_T, LOOKS[look], s, t, mirror=mirror, fov=120)
        f = render_checked(doc)
        leaks = f.rgb[..., 0] > 0
        assert leaks.sum() == 0, f"{int(leaks.sum())} pixels see the background through the closed cube"
        if mirror:
            assert f.stats["reflection"] >= 8 * f.stats["camera"]  # every ray bounced to max_depth inside


@pytest.mark.parametrize("eye", [(0, 0, 0), (0.31, -0.2, 0.45), (0.0, 0.0, 0.98)])
@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_closed_geosphere_seen_from_inside_never_shows_the_background(eye, s, t):
    v, tr = geosphere(2)
    for mirror, smooth in ((False, False), (True, False), (True, True)):
        doc = _inside_doc(v, tr, [v[0][0] + 0.0, v[0][1], v[0][2]], s, t, eye=eye, mirror=mirror, fov=100)
        doc["objects"][0]["smooth"] = smooth  # smooth: reflections about interpolated normals
        f = render_checked(doc)
        leaks = f.rgb[..., 0] > 0
        assert leaks.sum() == 0, f"{int(leaks.sum())} pixels see the background through the closed mesh"


def test_rays_through_every_vertex_and_edge_midpoint_of_a_closed_mesh_stay_inside():
    # direct accelerator query: from the centre, rays aimed exactly at each vertex and each edge midpoint
    v, tr = geosphere(2)
    doc = _inside_doc(v, tr, [1, 0, 0])
    cs = compile_scene(parse_scene(doc))
    V = np.array(v)
    edges = {tuple(sorted((a, b))) for t_ in tr for a, b in ((t_[0], t_[1]), (t_[1], t_[2]), (t_[2], t_[0]))}
    targets = np.concatenate([V, np.array([(V[a] + V[b]) / 2 for a, b in edges])])
    for eye in (np.zeros(3), np.array([0.2, -0.1, 0.05])):
        d = targets - eye
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(eye, d.shape).copy()
        hit = cs.accel.intersect(o, d)
        assert (hit.kind == A.TRIANGLE).all(), f"{int((hit.kind != A.TRIANGLE).sum())} rays leaked"
        assert np.isfinite(hit.t).all() and (hit.t < 2).all()
        # and nothing occludes less than all of them
        assert cs.accel.occluded(o, d, np.full(len(d), 10.0)).all()


# ----------------------------------------------------------------------------- degenerate triangles


def test_zero_area_triangles_are_invisible_and_harmless():
    good_v = [[-1, -1, 0], [1, -1, 0], [0, 1, 0]]
    # degenerate: a repeated index, three collinear vertices along y=0 (hit edge-on by the middle row),
    # a triangle collapsed to a point, and one sharing the good triangle's vertices
    degen_v = good_v + [[-1, 0, 0.5], [0, 0, 0.5], [1, 0, 0.5], [0.2, 0.3, 0.2]]
    degen_t = [[0, 1, 2], [0, 0, 1], [3, 4, 5], [6, 6, 6], [2, 2, 0], [3, 5, 4]]
    for smooth in (True, False):
        for lit in (False, True):
            lights = [{"type": "point", "position": [0.5, 0.5, 4]}] if lit else []
            base = dict(image=ODD, background=[0.2, 0.2, 0.2], lights=lights,
                        materials={"m": {"diffuse": 0.7, "specular": 0.3, "emissive": 0.1, "shininess": 30}},
                        camera={"position": [0, 0, 4], "look_at": [0, 0, 0], "fov": 40})
            clean = render_checked(doc_of(**base, objects=[
                {"type": "mesh", "vertices": good_v, "triangles": [[0, 1, 2]], "material": "m", "smooth": smooth}]))
            dirty = render_checked(doc_of(**base, objects=[
                {"type": "mesh", "vertices": degen_v, "triangles": degen_t, "material": "m", "smooth": smooth}]))
            np.testing.assert_array_equal(dirty.rgb, clean.rgb)


def test_a_mesh_of_only_degenerate_triangles():
    v = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]]
    doc = doc_of(image=ODD, background=[0.2, 0.2, 0.2], lights=[{"type": "point", "position": [0, 1, 3]}],
                 objects=[{"type": "mesh", "vertices": v, "triangles": [[0, 1, 2], [0, 3, 1], [1, 1, 1]],
                           "material": "white"}])
    f = render_checked(doc)
    assert (f.rgb == np.float32(0.2)).all()


# ----------------------------------------------------------------------------- huge and tiny spheres


def _sphere_doc(r, camera_distance, light_factor=None):
    lf = light_factor if light_factor is not None else r
    return doc_of(image={"width": 32, "height": 24}, ambient=[0.05, 0.05, 0.05],
                  materials={"m": {"diffuse": [0.7, 0.6, 0.5], "specular": 0.4, "shininess": 25}},
                  camera={"position": [0.2 * r, 0.3 * r, camera_distance * r], "look_at": [0, 0, 0], "fov": 35},
                  lights=[{"type": "point", "position": [2 * lf, 3 * lf, 4 * lf]}],
                  objects=[{"type": "sphere", "center": [0, 0, 0], "radius": r, "material": "m"}])


@pytest.mark.parametrize("r", [1e-6, 1e6, 1e8])
def test_tiny_and_huge_spheres_render_like_the_unit_sphere(r):
    ref = render_checked(_sphere_doc(1.0, 4.0)).rgb
    img = render_checked(_sphere_doc(r, 4.0)).rgb
    assert rel_mse(img, ref) <= 1e-4
    inner = ref.max(axis=2) > 0.1
    assert (np.abs(img - ref)[inner] <= 1 / 255).all()


def test_a_tiny_sphere_far_away_is_subpixel_and_harmless():
    doc = _sphere_doc(1.0, 4.0)
    doc["objects"].append({"type": "sphere", "center": [0.5, 0.5, 1.2], "radius": 1e-6, "material": "m"})
    doc["lights"].append({"type": "point", "position": [0.5, 0.5, 1.2 + 2e-6]})  # light right on its surface
    render_checked(doc)


@pytest.mark.parametrize("r", [1e6, 1e9 - 10])
def test_a_huge_sphere_under_the_camera_looks_like_a_flat_floor(r):
    def doc(floor):
        return doc_of(image={"width": 32, "height": 24}, background=[0.1, 0.1, 0.3],
                      materials={"m": {"diffuse": 0.8, "specular": 0.3, "shininess": 15}},
                      camera={"position": [0, 1.5, 6], "look_at": [0, 0, 0], "fov": 50},
                      lights=[{"type": "point", "position": [2, 4, 3]}],
                      objects=[floor, {"type": "sphere", "center": [0.5, 0.6, 0], "radius": 0.6, "material": "m"}])
    flat = render_checked(doc({"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "m"}))
    huge = render_checked(doc({"type": "sphere", "center": [0, -r, 0], "radius": r, "material": "m"}))
    cs = compile_scene(parse_scene(doc({"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "m"})))
    o, d = pixel_rays(cs)
    hit = cs.accel.intersect(o, d)
    near = ((hit.kind == A.PLANE) & (hit.t < 40)).reshape(cs.height, cs.width)
    assert near.sum() > 200
    diff = np.abs(huge.rgb - flat.rgb).max(axis=2)
    assert (diff[near] <= 1 / 255).all(), f"max difference {diff[near].max()} on the near floor"


@pytest.mark.parametrize("look", list(LOOKS), ids=list(LOOKS))
@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_analytic_box_and_sphere_seen_from_inside_never_show_the_background(look, s, t):
    shells = [{"type": "box", "min": moved([-1, -1, -1], s, t), "max": moved([1, 1, 1], s, t)},
              {"type": "sphere", "center": moved([0, 0, 0], s, t), "radius": s}]
    for shell in shells:
        for mirror in (False, True):
            doc = _inside_doc(CUBE_V, CUBE_T, LOOKS[look], s, t, mirror=mirror, fov=120,
                              eye=(0.0, 0.0, 0.0) if look != "skew" else (0.2, -0.3, 0.1))
            doc["objects"] = [dict(shell, material="wall")]
            f = render_checked(doc)
            leaks = f.rgb[..., 0] > 0
            assert leaks.sum() == 0, f"{int(leaks.sum())} pixels see the background through the {shell['type']}"


@pytest.mark.parametrize("look", list(LOOKS), ids=list(LOOKS))
@pytest.mark.parametrize("s,t", SCALES, ids=SCALE_IDS)
def test_ior_one_closed_shapes_are_invisible_even_through_edges_and_vertices(look, s, t):
    # glass of ior 1 bends nothing: rays entering exactly at an edge or a vertex must come out the far side
    # and see the sky, whatever face the entry and exit points were assigned to
    tgt = np.array(LOOKS[look], float)
    eye = tgt / np.linalg.norm(tgt) * 4.0 + [0.0, 0.0, 0.0]
    shapes = [{"type": "mesh", "vertices": moved(CUBE_V, s, t), "triangles": CUBE_T, "smooth": False},
              {"type": "box", "min": moved([-1, -1, -1], s, t), "max": moved([1, 1, 1], s, t)}]
    for shape in shapes:
        doc = doc_of(image=ODD, background=[1, 1, 1], max_depth=4, min_weight=0.0,
                     materials={"g": {"diffuse": 0, "transmit": 1.0, "ior": 1.0}},
                     camera={"position": moved(eye, s, t), "look_at": moved(tgt, s, t), "fov": 20},
                     objects=[dict(shape, material="g")])
        f = render_checked(doc, max_radiance=1.0)
        assert f.stats["refraction"] > 100
        dark = f.rgb.min(axis=2) < 1.0 - 1e-6
        assert dark.sum() == 0, f"{int(dark.sum())} rays got lost in an ior-1 {shape['type']} looking at its {look}"


@pytest.mark.parametrize("width", [1e-3, 1e-7, 1e-9])
def test_hits_on_sliver_triangles_stay_where_the_ray_meets_them(width):
    # a 10-unit long, `width` wide sliver (thinner than the triangle error bound for the last two): a ray
    # that hits it must get a hit point within the error bound of where it crosses the sliver's plane
    L = 10.0
    v = [[-L / 2, 0, 0], [L / 2, 0, 0], [0.3, width, 0]]
    doc = doc_of(objects=[{"type": "mesh", "vertices": v, "triangles": [[0, 1, 2]], "material": "white", "smooth": False}])
    cs = compile_scene(parse_scene(doc))
    xs = np.linspace(-4.5, 4.5, 101)
    o = np.stack([xs, np.full_like(xs, 0.3 * width * 0.5), np.full_like(xs, 3.0)], axis=1)
    o[:, 1] = np.minimum(o[:, 1], width * (1 - np.abs(xs - 0.3) / (L / 2 + 0.3)) * 0.5)
    d = np.tile([0.0, 0.0, -1.0], (len(xs), 1))
    hit = cs.accel.intersect(o, d)
    got = hit.kind == A.TRIANGLE
    if width >= 1e-3:
        assert got.all()
    p = cs.accel.triangle_point(hit.prim[got], hit.u[got], hit.v[got])
    expected = o[got] + d[got] * 3.0
    assert (np.linalg.norm(p - expected, axis=1) <= 64 * cs.accel.tri_err[0]).all()
    assert np.abs(p[:, 2]).max() <= 1e-12  # never off the triangle's plane
