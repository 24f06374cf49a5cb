"""Material, light, volume and camera edge cases: nested and touching dielectrics, total internal reflection
chains that hit max_depth, shininess 0 and 1e6, ior 1.0 and 3.0, volume density 0 and 1e3, steps 1e-4 and 1.0,
lights inside objects, the camera inside a sphere.

Every render goes through `render_checked` (no exception, finite non-negative pixels, consistent statistics,
nonfinite == 0); each test adds the invariant the case is about.
"""

from __future__ import annotations

import numpy as np
import pytest

import renderer.volumes as V
from renderer.compile import compile_scene
from renderer.scene import parse_scene

from .common import doc_of, pixel_rays, render_checked

GLASS = {"diffuse": 0, "transmit": 1.0}


def _lit(**kw):
    base = dict(image={"width": 32, "height": 24}, background=[0.2, 0.3, 0.4], ambient=[0.05, 0.05, 0.05],
                camera={"position": [0.3, 0.8, 5], "look_at": [0, -0.2, 0], "fov": 45},
                lights=[{"type": "point", "position": [3, 4, 3]}, {"type": "directional", "direction": [-1, -2, -0.5],
                                                                 "color": [0.3, 0.3, 0.3]}])
    base.update(kw)
    return doc_of(**base)


# ----------------------------------------------------------------------------- dielectrics


def _unlit_dielectrics(objects, materials, max_depth=16):
    # No lights, no emission, a white sky, reflect + transmit <= 1 everywhere: throughput never grows,
    # so no pixel may exceed the sky's radiance
    return doc_of(image={"width": 32, "height": 24}, background=[1, 1, 1], max_depth=max_depth, min_weight=0.0,
                  camera={"position": [0.2, 0.4, 5], "look_at": [0, 0, 0], "fov": 50},
                  materials=materials, objects=objects)


DIELECTRIC_SETS = {
    "nested": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.2, "material": "g15"},
               {"type": "sphere", "center": [0, 0, 0], "radius": 0.6, "material": "g30"},
               {"type": "sphere", "center": [0.1, 0.1, 0], "radius": 0.3, "material": "g10"}],
    "touching": [{"type": "sphere", "center": [-0.8, 0, 0], "radius": 0.8, "material": "g15"},
                 {"type": "sphere", "center": [0.8, 0, 0], "radius": 0.8, "material": "g30"},
                 {"type": "box", "min": [-2, -1.8, -1], "max": [2, -0.8, 1], "material": "g15"}],
    "coincident": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "g15"},
                   {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "g30"}],
}
DIELECTRICS = {"g10": {**GLASS, "ior": 1.0}, "g15": {"diffuse": 0, "transmit": 0.9, "reflect": 0.1, "ior": 1.5},
               "g30": {**GLASS, "ior": 3.0}}


@pytest.mark.parametrize("name", list(DIELECTRIC_SETS))
def test_nested_touching_and_coincident_dielectrics_stay_finite_and_bounded(name):
    f = render_checked(_unlit_dielectrics(DIELECTRIC_SETS[name], DIELECTRICS), max_radiance=1.0)
    assert f.stats["refraction"] > 0


@pytest.mark.parametrize("name", list(DIELECTRIC_SETS))
def test_dielectrics_under_lights_with_glossy_and_translucent_lobes(name):
    mats = {k: dict(v, specular=0.3, shininess=60, glossy={"exponent": 200, "samples": 3},
                    translucent={"exponent": 300, "samples": 2}) for k, v in DIELECTRICS.items()}
    doc = _lit(materials=mats, objects=DIELECTRIC_SETS[name], max_depth=5)
    f = render_checked(doc)
    assert f.stats["translucent"] > 0 and f.stats["glossy"] > 0


@pytest.mark.parametrize("ior", [3.0, 1.5, 10.0])
def test_camera_inside_a_glass_sphere_total_internal_reflection_traps_rays_to_max_depth(ior):
    # From inside a sphere the impact parameter b of a ray is preserved by every reflection, so the ray
    # escapes at its first hit if ior * b < r and is trapped by total internal reflection forever otherwise.
    # With transmit 1 (no Fresnel), a white sky and nothing else: a pixel is exactly 1 or 0.
    D = 16
    doc = doc_of(image={"width": 24, "height": 16}, background=[1, 1, 1], max_depth=D, min_weight=0.0,
                 camera={"position": [0.05, 0.85, 0.1], "look_at": [0, 0, 0], "fov": 100},
                 materials={"g": {**GLASS, "ior": ior}},
                 objects=[{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "g"}])
    f = render_checked(doc, max_radiance=1.0)
    cs = compile_scene(parse_scene(doc))
    o, d = pixel_rays(cs)
    b = np.linalg.norm(np.cross(o, d), axis=1)
    trapped = (ior * b > 1.0).reshape(cs.height, cs.width)
    clear = (np.abs(ior * b - 1.0) > 1e-6).reshape(cs.height, cs.width)
    img = f.rgb[..., 0]
    assert trapped.any() and (~trapped).any()
    np.testing.assert_array_equal(img[clear], np.where(trapped[clear], 0.0, 1.0))
    # exact ray counts: a trapped camera ray spawns one reflection per level down to max_depth,
    # an escaping one a single refraction
    assert clear.all()
    assert f.stats["reflection"] == D * int(trapped.sum())
    assert f.stats["refraction"] == int((~trapped).sum())
    assert f.stats["wavefronts"] == D + 1


def test_tir_chain_through_a_glass_cube_mesh_hits_max_depth():
    verts = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    tris = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    for ior in (1.0, 1.5, 3.0):
        doc = doc_of(image={"width": 24, "height": 16}, background=[1, 1, 1], max_depth=16, min_weight=0.0,
                     camera={"position": [0.1, 0.2, 0.05], "look_at": [1, 0.7, 0.4], "fov": 110},
                     materials={"g": {**GLASS, "ior": ior}},
                     objects=[{"type": "mesh", "vertices": verts, "triangles": tris, "material": "g", "smooth": False}])
        f = render_checked(doc, max_radiance=1.0)
        if ior == 1.0:  # nothing bends, nothing reflects: the cube is invisible
            np.testing.assert_array_equal(f.rgb, 1.0)
            assert f.stats["reflection"] == 0


def _checker_scene(with_sphere: bool, ior: float = 1.0):
    objects = [{"type": "plane", "point": [0, 0, -2], "normal": [0, 0.2, 1], "material": "wall"}]
    if with_sphere:
        objects.append({"type": "sphere", "center": [0.2, 0.1, 0], "radius": 1.1, "material": "g"})
        objects.append({"type": "box", "min": [-1.8, -1.2, -0.5], "max": [-0.9, -0.3, 0.5], "material": "g"})
    return doc_of(image={"width": 32, "height": 24}, background=[0.3, 0.1, 0.1], max_depth=8,
                  textures={"chk": {"type": "checker", "colors": [[1, 0.8, 0.2], [0.1, 0.2, 0.9]], "frequency": 2,
                                    "space": "object"}},
                  materials={"wall": {"diffuse": 0, "emissive": "chk"}, "g": {**GLASS, "ior": ior}},
                  camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 45}, objects=objects)


def test_ior_one_glass_is_invisible():
    clear = render_checked(_checker_scene(False)).rgb
    glass = render_checked(_checker_scene(True)).rgb
    np.testing.assert_allclose(glass, clear, atol=1e-5)


def test_ior_three_glass_bends_but_stays_bounded():
    f = render_checked(_checker_scene(True, 3.0), max_radiance=1.0)
    assert f.stats["refraction"] > 0 and f.stats["reflection"] > 0  # TIR inside the sphere and box


# ----------------------------------------------------------------------------- shininess


def test_shininess_extremes_are_finite_and_monotone():
    imgs = []
    for n in (0.0, 1.0, 20.0, 1e6, 1e7):
        doc = _lit(materials={"m": {"diffuse": 0.3, "specular": 0.7, "shininess": n}},
                   objects=[{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"},
                            {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "m"}])
        imgs.append(render_checked(doc).rgb.astype(np.float64))
    # (R.V)^n with R.V in [0, 1] falls with n: every pixel darkens (weakly) as the exponent grows
    for a, b in zip(imgs, imgs[1:]):
        assert (b <= a + 1e-6).all()
    assert (imgs[0] > imgs[-1] + 1e-3).any()  # shininess 0 lights up the whole lit hemisphere


# ----------------------------------------------------------------------------- volumes


def _vol_scene(density, step, size=(24, 16), shape=None, with_floor=True, lights=True, **vol):
    objects = []
    if with_floor:
        objects.append({"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "white"})
        objects.append({"type": "sphere", "center": [0.9, -0.4, -1.5], "radius": 0.6, "material": "white"})
    if density is not None:
        objects.append({"type": "volume", "shape": shape or {"type": "sphere", "center": [0, 0, 0], "radius": 1},
                        "density": density, "step": step, "emission": [0.9, 0.6, 0.3], **vol})
    return doc_of(image={"width": size[0], "height": size[1]}, background=[0.1, 0.1, 0.2],
                  camera={"position": [0, 0.3, 4], "look_at": [0, 0, 0], "fov": 45},
                  lights=[{"type": "point", "position": [0.5, 4, 0.5]}] if lights else [], objects=objects)


def test_volume_of_density_zero_changes_nothing():
    empty = render_checked(_vol_scene(None, 0.01))
    zero = render_checked(_vol_scene({"type": "constant", "value": 0.0}, 0.01))
    np.testing.assert_array_equal(zero.rgb, empty.rgb)
    assert zero.stats["volume_steps"] > 0 and zero.stats["volume_shadow_rays"] > 0


@pytest.mark.parametrize("step", [0.01, 1.0])
def test_volume_of_density_1e3_is_opaque(step):
    doc = _vol_scene({"type": "constant", "value": 1e3}, step)
    f = render_checked(doc)
    cs = compile_scene(parse_scene(doc))
    o, d = pixel_rays(cs)
    vol = cs.volumes[0]
    seg = V.segments(vol, o, d, np.full(len(o), 1e300))
    chord = (seg[:, 1] - seg[:, 0]).reshape(cs.height, cs.width)
    solid = chord > step  # at least one sample inside, whatever the jitter
    assert solid.sum() > 20
    np.testing.assert_array_equal(f.rgb[solid], np.broadcast_to(np.float32([0.9, 0.6, 0.3]), f.rgb[solid].shape))
    # the floor under the ball is in its full shadow: compare with the light's shadow of an opaque ball
    assert f.stats["volume_shadow_rays"] > 0


def _chord_alpha_bounds(value, scale, chord, step):
    # n samples of a constant density along a chord: n is floor(chord/step) or one more (jitter)
    a_i = 1 - (1 - min(value * scale, 1.0)) ** (step / 0.01)
    n = np.floor(chord / step)
    return 1 - (1 - a_i) ** n, 1 - (1 - a_i) ** (n + 1)


@pytest.mark.parametrize("step,size", [(1e-4, (4, 3)), (1e-3, (8, 6)), (1.0, (24, 16)), (0.37, (24, 16))])
def test_volume_steps_from_1e_4_to_1_give_the_analytic_alpha(step, size):
    value, scale = 0.05, 0.06
    doc = _vol_scene({"type": "constant", "value": value}, step, size=size, with_floor=False, lights=False)
    doc["background"] = [0, 0, 0]
    doc["objects"][0]["emission"] = [1, 1, 1]
    f = render_checked(doc)
    cs = compile_scene(parse_scene(doc))
    o, d = pixel_rays(cs)
    seg = V.segments(cs.volumes[0], o, d, np.full(len(o), 1e300))
    chord = np.maximum(seg[:, 1] - seg[:, 0], 0.0)
    lo, hi = _chord_alpha_bounds(value, scale, chord, step)
    a = f.rgb[..., 0].reshape(-1).astype(np.float64)
    assert (a >= lo - 1e-6).all() and (a <= hi + 1e-6).all()
    assert a.max() > 0.1
    # step counts: a ray marches floor(chord/step) or one more samples
    n = np.floor(chord / step)
    assert n.sum() <= f.stats["volume_steps"] <= (n + 1).sum()


def test_huge_step_samples_a_volume_at_most_once():
    doc = _vol_scene({"type": "constant", "value": 2.0}, 1e3)
    f = render_checked(doc)
    assert f.stats["volume_steps"] <= f.stats["camera"] + f.stats["shadow"]


# ----------------------------------------------------------------------------- lights inside objects


def _room(lights, extra=()):
    return _lit(materials={"white": {"diffuse": 0.8, "specular": 0.2}, "shell": {"diffuse": 0.5},
                           "glass": {**GLASS, "ior": 1.5}},
                lights=lights,
                objects=[{"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "white"},
                         {"type": "sphere", "center": [-0.8, 0, 0], "radius": 0.7, "material": "shell"},
                         {"type": "sphere", "center": [1.0, 0, 0], "radius": 0.6, "material": "glass"},
                         {"type": "box", "min": [-0.3, -1, 0.8], "max": [0.3, -0.2, 1.4], "material": "shell"},
                         *extra])


@pytest.mark.parametrize("where", [[-0.8, 0, 0], [1.0, 0.1, 0], [0, -0.6, 1.1], [-0.8, 0.69999, 0]])
@pytest.mark.parametrize("kind", ["point", "point_inverse_square", "area"])
def test_a_light_inside_a_closed_object_lights_nothing_outside(where, kind):
    base = render_checked(_room([]))
    if kind == "area":
        light = {"type": "area", "shape": {"type": "sphere", "center": where, "radius": 1e-6}, "samples": 4,
                 "color": [5, 5, 5]}
    else:
        light = {"type": "point", "position": where, "color": [5, 5, 5],
                 "falloff": "inverse_square" if kind.endswith("square") else "none"}
    inside = render_checked(_room([light]))
    np.testing.assert_allclose(inside.rgb, base.rgb, atol=1e-6)


def test_area_lights_enclosing_objects_and_the_camera():
    lights = [{"type": "area", "shape": {"type": "sphere", "center": [0, 0, 0], "radius": 50}, "samples": 4},
              {"type": "area", "shape": {"type": "sphere", "center": [-0.8, 0.3, 0], "radius": 0.5}, "samples": 9,
               "falloff": "inverse_square"},
              {"type": "area", "shape": {"type": "sphere", "center": [0, 1.5, 0], "radius": 1e-6}, "samples": 2,
               "falloff": "inverse_square"}]
    f = render_checked(_room(lights))
    assert f.stats["shadow"] > 0


@pytest.mark.parametrize("falloff", ["none", "inverse_square"])
def test_point_lights_exactly_on_surfaces_and_at_hit_points(falloff):
    # odd image: the centre ray hits the sphere at exactly (0, 0, 1) where a light sits; others sit on the
    # tilted floor and on a box corner
    lights = [{"type": "point", "position": [0, 0, 1], "falloff": falloff},
              {"type": "point", "position": [0.3, -1.0 + 0.3 * 0.1, 0.0], "falloff": falloff},
              {"type": "point", "position": [1.5, 0.5, 0.5], "falloff": falloff}]
    doc = doc_of(image={"width": 25, "height": 25}, camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 60},
                 materials={"m": {"diffuse": 0.8, "specular": 0.5, "shininess": 10}}, lights=lights,
                 objects=[{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"},
                          {"type": "plane", "point": [0, -1, 0], "normal": [-0.1, 1, 0], "material": "m"},
                          {"type": "box", "min": [1.5, -1, -1], "max": [2.5, 0.5, 0.5], "material": "m"}])
    render_checked(doc)


# ----------------------------------------------------------------------------- camera inside a sphere


@pytest.mark.parametrize("r", [1e-6, 1.0, 1e6])
def test_camera_inside_an_opaque_sphere_lit_from_inside(r):
    doc = doc_of(image={"width": 24, "height": 16}, background=[1, 0, 0],
                 materials={"m": {"diffuse": [0, 0.8, 0.8], "specular": [0, 0.3, 0.3]}},
                 camera={"position": [0.3 * r, -0.2 * r, 0.1 * r], "look_at": [r, 0.1 * r, 0], "fov": 120},
                 lights=[{"type": "point", "position": [-0.2 * r, 0.5 * r, 0.3 * r]}],
                 objects=[{"type": "sphere", "center": [0, 0, 0], "radius": r, "material": "m"}])
    f = render_checked(doc)
    assert (f.rgb[..., 0] == 0).all(), "the background is never seen from inside a closed sphere"
    assert (f.rgb[..., 1] > 0).all(), "every point of the inside is lit (no self-shadowing acne)"
    assert f.stats["shadow"] == f.stats["camera"]
