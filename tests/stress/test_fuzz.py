"""Fuzzing the renderer and the scene contract with hypothesis.

* Small random *valid* scenes (every object, light, material and sampling kind, extreme parameters, a random
  global scale and offset) render without exceptions to finite images with consistent statistics.
* Random *invalid* documents (valid documents with a leaf replaced by junk, a key deleted or added, a type
  tag changed; broken JSON text) are rejected with renderer.scene.SceneError -- never another exception --
  and within a bounded time.  A mutation that happens to stay valid must compile (or fail with AssetError)
  and, when small, render finitely.
"""

from __future__ import annotations

import copy
import json
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from renderer.assets import AssetError
from renderer.compile import compile_scene
from renderer.render import render
from renderer.scene import SceneError, parse_scene

from .common import check_image, check_ray_tally, check_stats, counting_queries

# CPU seconds of this process per example: a hang or a runaway ray tree fails here.  CPU time, not the wall
# clock, which a loaded machine stretches (everything here runs in this process: render's default is one worker).
TIME_LIMIT = 20.0

unit = st.floats(0.0, 1.0, allow_nan=False)
signed = st.floats(-1.0, 1.0, allow_nan=False)
color = st.one_of(unit, st.tuples(unit, unit, unit).map(list), st.sampled_from([0.0, 1.0, 1e4]))
coef = st.one_of(unit, st.tuples(unit, unit, unit).map(list))
vec = st.tuples(signed, signed, signed)
size = st.sampled_from([1e-6, 1e-3, 0.05, 0.5, 1.0, 2.0, 1e3, 1e6])


def _nonzero(v):
    v = np.asarray(v, float)
    return v if np.linalg.norm(v) > 1e-3 else np.array([0.0, 1.0, 0.0])


@st.composite
def materials(draw, textures):
    mats = {}
    for i in range(draw(st.integers(1, 3))):
        m = {"diffuse": draw(color), "specular": draw(color),
             "shininess": draw(st.one_of(st.sampled_from([0.0, 1.0, 20.0, 1e6, 1e7]), st.floats(0, 1e3))),
             "emissive": draw(st.one_of(st.just(0.0), color)), "reflect": draw(coef), "transmit": draw(coef),
             "ior": draw(st.one_of(st.sampled_from([0.1, 1.0, 1.5, 3.0, 10.0]), st.floats(0.1, 10.0)))}
        if draw(st.booleans()):
            m["glossy"] = {"exponent": draw(st.sampled_from([0.0, 1.0, 50.0, 1e4, 1e7])), "samples": draw(st.integers(1, 2))}
        if draw(st.booleans()):
            m["translucent"] = {"exponent": draw(st.sampled_from([0.0, 3.0, 300.0, 1e7])), "samples": draw(st.integers(1, 2))}
        if textures and draw(st.booleans()):
            field = draw(st.sampled_from(["diffuse", "emissive", "specular", "reflect", "transmit"]))
            m[field] = draw(st.sampled_from(sorted(textures)))
        if textures and draw(st.booleans()):
            m["bump"] = {"texture": draw(st.sampled_from(sorted(textures))), "scale": draw(st.sampled_from([-1e3, -1.0, 0.0, 0.5, 1e3]))}
        mats[f"m{i}"] = m
    return mats


TEXTURES = st.dictionaries(
    st.sampled_from(["t0", "t1"]),
    st.one_of(
        st.builds(lambda f, sp: {"type": "checker", "frequency": f, "space": sp},
                  st.sampled_from([1e-3, 1.0, 8.0, 1e4]), st.sampled_from(["uv", "object"])),
        st.builds(lambda f, s: {"type": "noise", "frequency": f, "seed": s}, st.sampled_from([0.1, 1.0, 50.0]), st.integers(0, 9)),
        st.builds(lambda o: {"type": "turbulence", "octaves": o}, st.integers(1, 6)),
        st.just({"type": "marble"}), st.just({"type": "wood"}),
    ),
    max_size=2,
)


@st.composite
def objects(draw, mats, textures):
    names = sorted(mats)
    out = []
    for _ in range(draw(st.integers(0, 5))):
        kind = draw(st.sampled_from(["sphere", "plane", "box", "mesh", "volume"]))
        m = draw(st.sampled_from(names))
        c = (np.array(draw(vec)) * 2).tolist()
        r = draw(size)
        if kind == "sphere":
            out.append({"type": "sphere", "center": c, "radius": r, "material": m})
        elif kind == "plane":
            out.append({"type": "plane", "point": c, "normal": _nonzero(draw(vec)).tolist(), "material": m})
        elif kind == "box":
            ext = np.array([draw(size), draw(size), draw(size)])
            out.append({"type": "box", "min": (np.array(c) - ext).tolist(), "max": (np.array(c) + ext).tolist(),
                        "material": m})
        elif kind == "mesh":
            n = draw(st.integers(3, 7))
            verts = [(np.array(c) + np.array(draw(vec)) * r).tolist() for _ in range(n)]
            if draw(st.booleans()):  # a duplicate vertex: degenerate triangles
                verts[-1] = list(verts[0])
            tris = draw(st.lists(st.tuples(*[st.integers(0, n - 1)] * 3).map(list), min_size=1, max_size=8))
            obj = {"type": "mesh", "vertices": verts, "triangles": tris, "material": m, "smooth": draw(st.booleans())}
            if draw(st.booleans()):
                obj["transform"] = {"scale": draw(st.sampled_from([1e-3, 1.0, 1e3])),
                                    "rotate": (np.array(draw(vec)) * 180).tolist(), "translate": c}
            if draw(st.booleans()):
                obj["uvs"] = [[draw(unit), draw(unit)] for _ in range(n)]
            out.append(obj)
        else:
            shape = ({"type": "sphere", "center": c, "radius": r} if draw(st.booleans()) else
                     {"type": "box", "min": (np.array(c) - r).tolist(), "max": (np.array(c) + r).tolist()})
            dens = draw(st.one_of(
                st.builds(lambda v: {"type": "constant", "value": v}, st.sampled_from([0.0, 0.5, 1.0, 1e3, 1e4])),
                st.just({"type": "noise"}), st.just({"type": "turbulence", "octaves": 2}),
                *([st.sampled_from(sorted(textures))] if textures else [])))
            # at most ~100 steps across the shape (1e-4 is the contract's smallest step)
            step = max(1e-4, 2 * r * draw(st.sampled_from([0.01, 0.1, 0.5, 2.0])))
            if step > 1e3:
                step = 1e3
            out.append({"type": "volume", "shape": shape, "density": dens, "step": step,
                        "density_scale": draw(st.sampled_from([0.0, 0.06, 1.0])),
                        "emission": draw(st.tuples(unit, unit, unit).map(list))})
    return out


LIGHTS = st.lists(st.one_of(
    st.builds(lambda p, f, c: {"type": "point", "position": (np.array(p) * 5).tolist(), "falloff": f, "color": c},
              vec, st.sampled_from(["none", "inverse_square"]), color),
    st.builds(lambda d: {"type": "directional", "direction": _nonzero(d).tolist()}, vec),
    st.builds(lambda p, r, n, f: {"type": "area", "shape": {"type": "sphere", "center": (np.array(p) * 4).tolist(),
                                                             "radius": r}, "samples": n, "falloff": f},
              vec, size, st.integers(1, 4), st.sampled_from(["none", "inverse_square"])),
), max_size=3)


def _move(doc, s, t):
    """Scale every position and length of a document by s and translate positions by t (in place)."""
    def P(p):
        return (np.asarray(p, float) * s + t).tolist()
    cam = doc["camera"]
    cam["position"], cam["look_at"] = P(cam["position"]), P(cam["look_at"])
    for l in doc["lights"]:
        if l["type"] == "point":
            l["position"] = P(l["position"])
        elif l["type"] == "area":
            l["shape"]["center"] = P(l["shape"]["center"])
            l["shape"]["radius"] *= s
    for o in doc["objects"]:
        shp = o["shape"] if o["type"] == "volume" else o
        for k in ("center", "point", "min", "max"):
            if k in shp:
                shp[k] = P(shp[k])
        if "radius" in shp:
            shp["radius"] *= s
        if o["type"] == "volume":
            o["step"] = min(max(o["step"] * s, 1e-4), 1e3)
        if o["type"] == "mesh":
            if "transform" in o:
                o["transform"]["translate"] = P(o["transform"]["translate"])
                o["transform"]["scale"] *= s
            else:
                o["vertices"] = [P(v) for v in o["vertices"]]
    return doc


@st.composite
def scenes(draw):
    textures = draw(TEXTURES)
    mats = draw(materials(textures))
    pos = (np.array(draw(vec)) * 6).tolist()
    look = (np.array(pos) + _nonzero(draw(vec)) * 3).tolist()
    mode = draw(st.sampled_from(["uniform", "adaptive"]))
    sampling = {"mode": mode, "jitter": draw(st.booleans()), "seed": draw(st.integers(0, 2**63 - 1)),
                "lobe_sampling": draw(st.sampled_from(["importance", "seed"]))}
    if mode == "uniform":
        sampling["spp"] = draw(st.integers(1, 4))
    else:
        sampling["max_depth"] = draw(st.integers(0, 1))
        sampling["contrast"] = draw(st.sampled_from(["mitchell", "sum"]))
    doc = {
        "image": {"width": draw(st.integers(1, 12)), "height": draw(st.integers(1, 9))},
        "camera": {"position": pos, "look_at": look, "up": _nonzero(draw(vec)).tolist(),
                   "fov": draw(st.sampled_from([1e-3, 1.0, 40.0, 120.0, 179.9]))},
        "background": draw(st.tuples(unit, unit, unit).map(list)),
        "ambient": draw(st.tuples(unit, unit, unit).map(list)),
        "max_depth": draw(st.integers(0, 4)),
        "min_weight": draw(st.sampled_from([0.0, 1e-3, 0.1])),
        "volume_shadows": draw(st.booleans()),
        "sampling": sampling,
        "textures": textures,
        "materials": mats,
        "lights": draw(LIGHTS),
        "objects": draw(objects(mats, textures)),
    }
    if draw(st.booleans()):
        doc["camera"]["aperture"] = draw(st.sampled_from([1e-3, 0.1, 1.0]))
    s = draw(st.sampled_from([1e-3, 1.0, 1e3]))
    t = draw(st.sampled_from([0.0, 1e5]))
    return _move(doc, s, t)


def _render_ok(doc):
    try:
        scene = parse_scene(doc)
    except SceneError:
        return None
    t0 = time.process_time()
    cs = compile_scene(scene)
    with counting_queries() as tally:
        film = render(scene)
    check_image(film)
    check_stats(film, scene, cs)
    check_ray_tally(film, scene, tally)
    assert time.process_time() - t0 < TIME_LIMIT
    return film


# The default (CI) set is derandomized: the same examples every run, so its run time is stable; the slow
# variants explore fresh random examples.
FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@FUZZ
@given(doc=scenes())
def test_random_valid_scenes_render_finite_images(doc):
    try:
        parse_scene(doc)
    except SceneError:  # the generator aims at valid scenes; the rare camera/up collinearity is rejected
        assume(False)
    _render_ok(doc)


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(doc=scenes())
def test_many_random_valid_scenes_render_finite_images(doc):
    try:
        parse_scene(doc)
    except SceneError:
        assume(False)
    _render_ok(doc)


# ----------------------------------------------------------------------------- invalid documents

JUNK = st.sampled_from([
    math.nan, math.inf, -math.inf, 1e308, -1e308, 1e10, -1.0, 0, 0.0, -0.0, 2**70, -(2**70), True, None, "", "x",
    "NaN", "sha256:zz", "data:", "../../etc/passwd", [], {}, [1, 2], [1, 2, 3, 4], [[0, 0, 0]], {"type": "bogus"},
    [math.nan, 0, 0], [0, 0, 0], [1e300, 0, 0], "\x00", "é" * 70,
]).map(copy.deepcopy)  # fresh containers: a later mutation must not alter the strategy's constants


def _paths(node, prefix=()):
    """Yield the paths of every key/index in a JSON-like document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def _get_parent(doc, path):
    node = doc
    for p in path[:-1]:
        node = node[p]
    return node


@st.composite
def mutated(draw):
    doc = copy.deepcopy(draw(scenes()))
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(doc))
        op = draw(st.sampled_from(["replace", "delete", "add", "retag", "root"]))
        if op == "root" or not paths:
            # an earlier round may have deleted (or replaced) "objects": the bare list is then whatever is there
            return draw(st.one_of(JUNK, st.just(doc.get("objects", [])), st.just({"objects": {"a": 1}})))
        path = draw(st.sampled_from(paths))
        parent = _get_parent(doc, path)
        key = path[-1]
        if op == "replace":
            parent[key] = draw(JUNK)
        elif op == "delete":
            del parent[key]
        elif op == "add":
            if isinstance(parent, dict):
                parent[draw(st.sampled_from(["bogus", "Radius", "type", "materials"]))] = draw(JUNK)
            else:
                parent.append(draw(JUNK))
        else:
            if isinstance(parent, dict) and "type" in parent:
                parent["type"] = draw(st.sampled_from(["sphere", "plane", "box", "mesh", "volume", "point", "area",
                                                       "checker", "constant", "Sphere", ""]))
    return doc


def _validate_only(data):
    """parse_scene(data) must return a Scene or raise SceneError with named problems -- nothing else."""
    t0 = time.process_time()
    try:
        scene = parse_scene(data)
    except SceneError as e:
        assert e.problems and all(isinstance(p, str) and p for p in e.problems)
        scene = None
    assert time.process_time() - t0 < 5.0
    return scene


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(doc=mutated())
def test_random_invalid_documents_raise_scene_errors_only(doc):
    scene = _validate_only(doc)
    if isinstance(doc, (dict, list)):
        # the same document as JSON text (NaN/Infinity tokens included) behaves the same
        text = json.dumps(doc, allow_nan=True)
        again = _validate_only(text)
        if scene is not None and not any(isinstance(x, float) and not math.isfinite(x) for x in _leaves(doc)):
            assert again is not None
    if scene is None:
        return
    # a mutation that stays valid must compile (or name a bad asset) and, when small, render finitely
    try:
        cs = compile_scene(scene)
    except AssetError:
        return
    if scene.image.width * scene.image.height <= 200 and cs.max_samples_per_pixel <= 16:
        t0 = time.process_time()
        with counting_queries() as tally:
            film = render(scene)
        check_image(film)
        check_stats(film, scene, cs)
        check_ray_tally(film, scene, tally)
        assert time.process_time() - t0 < TIME_LIMIT


def _leaves(node):
    if isinstance(node, dict):
        for v in node.values():
            yield from _leaves(v)
    elif isinstance(node, list):
        for v in node:
            yield from _leaves(v)
    else:
        yield node


@settings(max_examples=150, deadline=None, derandomize=True)
@given(text=st.one_of(
    st.text(max_size=200),
    st.binary(max_size=200),
    st.builds(lambda d, n: json.dumps(d)[:n], scenes(), st.integers(0, 400)),  # truncated JSON
    st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
                 lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                 max_leaves=20).map(lambda x: json.dumps(x, allow_nan=True)),
))
def test_random_text_is_rejected_with_scene_errors(text):
    _validate_only(text)


def test_deeply_nested_and_huge_documents_are_rejected_quickly():
    deep = "[" * 100_000 + "]" * 100_000
    _validate_only(deep)
    _validate_only({"objects": [{"type": "sphere"}] * 20_000})
    _validate_only({"image": {"width": 16384, "height": 16384}})
    _validate_only({"lights": [{"type": "point", "position": [0, 0, 0]}] * 65})


@pytest.mark.slow
@settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck))
@given(doc=mutated())
def test_many_random_invalid_documents_raise_scene_errors_only(doc):
    test_random_invalid_documents_raise_scene_errors_only.hypothesis.inner_test(doc)
