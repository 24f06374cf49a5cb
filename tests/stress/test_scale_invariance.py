"""Scale and translation invariance: the same scene at scales 1e-3..1e4 and 1e5 from the origin renders the same image.

Every coordinate x of the reference scene (objects, camera, lights) becomes s * x + T; radii and box extents
scale by s.  Point lights with falloff "none" make the image independent of s; with "inverse_square" the
light colour is multiplied by s^2 instead.  Sampling is at pixel centres (or jittered with a fixed seed,
since the RNG is keyed by pixel and sample, not by position).

Invariants: relMSE <= 1e-4 against scale 1, and no acne: in the flat lit regions (floor, box faces,
mesh faces, away from their borders and from shadow edges) not a single pixel differs from the
scale-1 render by more than 1/255.
"""

from __future__ import annotations

import numpy as np
import pytest

from renderer import accel as A
from renderer.compile import compile_scene
from renderer.scene import parse_scene

from .common import doc_of, pixel_rays, rel_mse, render_checked

OCTA = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
OCTA_T = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]


def reference(s: float = 1.0, t=(0.0, 0.0, 0.0), falloff: str = "none", width: int = 48, height: int = 32,
              sampling: dict | None = None) -> dict:
    """The reference scene scaled by s about the origin, then translated by t."""
    T = np.array(t, np.float64)

    def P(p):
        return (np.array(p, np.float64) * s + T).tolist()

    k = s * s if falloff == "inverse_square" else 1.0
    light_scale = 30.0 if falloff == "inverse_square" else 1.0
    octa = (np.array(OCTA, float) * 0.45 + [0.9, 0.15, -0.9]).tolist()
    return doc_of(
        image={"width": width, "height": height},
        camera={"position": P([0.6, 1.25, 4.4]), "look_at": P([0.0, -0.45, 0.2]), "up": [0, 1, 0], "fov": 44},
        ambient=[0.04, 0.04, 0.04],
        background=[0.1, 0.15, 0.2],
        max_depth=3,
        sampling=sampling or {"mode": "uniform", "spp": 1, "jitter": False},
        materials={
            "floor": {"diffuse": [0.75, 0.7, 0.65]},
            "matte": {"diffuse": [0.2, 0.5, 0.8], "specular": 0.4, "shininess": 40},
            "mirror": {"diffuse": 0.1, "reflect": 0.7},
            "glass": {"diffuse": 0.0, "transmit": 0.8, "reflect": 0.1, "ior": 1.45},
            "red": {"diffuse": [0.8, 0.2, 0.15], "specular": 0.2, "shininess": 10},
        },
        lights=[
            {"type": "point", "position": P([3.1, 4.3, 5.2]), "color": [0.85 * k * light_scale] * 3, "falloff": falloff},
            {"type": "point", "position": P([-4.2, 2.7, 1.9]), "color": [0.35 * k * light_scale] * 3, "falloff": falloff},
        ],
        objects=[
            {"type": "plane", "point": P([0, -1, 0]), "normal": [0.03, 1, 0.045], "material": "floor"},
            {"type": "sphere", "center": P([-0.75, -0.25, 0.1]), "radius": 0.75 * s, "material": "matte"},
            {"type": "sphere", "center": P([0.35, -0.68, 1.25]), "radius": 0.32 * s, "material": "mirror"},
            {"type": "sphere", "center": P([-1.55, -0.62, 1.6]), "radius": 0.38 * s, "material": "glass"},
            {"type": "box", "min": P([0.45, -1.0, -0.3]), "max": P([1.35, -0.1, 0.55]), "material": "red"},
            {"type": "mesh", "vertices": [P(v) for v in octa], "triangles": OCTA_T, "material": "matte",
             "smooth": False},
        ],
    )


def flat_lit_mask(doc: dict) -> np.ndarray:
    """Return (h, w) bool: pixels whose centre ray hits a flat surface (plane, box face, triangle) lit by every
    light, with all 8 neighbours on the same face and lit too (no borders, no shadow edges)."""
    cs = compile_scene(parse_scene(doc))
    o, d = pixel_rays(cs)
    hit = cs.accel.intersect(o, d)
    h, w = cs.height, cs.width
    flat = np.isin(hit.kind, [A.PLANE, A.BOX, A.TRIANGLE])
    ident = hit.kind.astype(np.int64) * 10**6 + hit.prim * 10 + hit.face
    p = o + d * np.where(flat, hit.t, 0.0)[:, None]
    lit = flat.copy()
    # geometric normal towards the camera, then each light must be in front and unoccluded
    ng = np.zeros_like(p)
    for kind in (A.PLANE, A.BOX, A.TRIANGLE):
        sel = np.nonzero(hit.kind == kind)[0]
        if not len(sel):
            continue
        if kind == A.PLANE:
            n = cs.accel.pl_n[hit.prim[sel]]
        elif kind == A.BOX:
            n = np.zeros((len(sel), 3))
            f = hit.face[sel].astype(int)
            n[np.arange(len(sel)), f // 2] = np.where(f % 2 == 1, 1.0, -1.0)
        else:
            tri = cs.accel.triangles[hit.prim[sel]]
            V = cs.accel.vertices
            n = np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]])
            n /= np.linalg.norm(n, axis=1, keepdims=True)
        n = n * np.where(np.einsum("ij,ij->i", n, d[sel]) < 0, 1.0, -1.0)[:, None]
        ng[sel] = n
    scale = cs.scene_scale
    for lp in cs.lights.point_pos:
        to = lp - p
        dist = np.linalg.norm(to, axis=1)
        l = to / np.maximum(dist, 1e-300)[:, None]
        facing = np.einsum("ij,ij->i", ng, l) > 1e-3
        o2 = p + ng * (1e-7 * scale)
        blocked = cs.accel.occluded(o2, l, dist * (1 - 1e-7))
        lit &= facing & ~blocked
    lit = lit.reshape(h, w)
    ident = ident.reshape(h, w)
    ok = lit.copy()
    ok[0, :] = ok[-1, :] = ok[:, 0] = ok[:, -1] = False
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ok[1:-1, 1:-1] &= lit[1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx]
            ok[1:-1, 1:-1] &= ident[1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx] == ident[1:-1, 1:-1]
    return ok


_REF: dict = {}


def _ref(falloff="none", **kw):
    key = (falloff, tuple(sorted((k, repr(v)) for k, v in kw.items())))
    if key not in _REF:
        doc = reference(1.0, falloff=falloff, **kw)
        _REF[key] = (render_checked(doc).rgb.astype(np.float64), flat_lit_mask(doc))
    return _REF[key]


def assert_same_image(img, ref, mask, what):
    img = img.astype(np.float64)
    err = rel_mse(img, ref)
    assert err <= 1e-4, f"{what}: relMSE {err:.3g} against scale 1"
    acne = (np.abs(img - ref) > 1 / 255).any(axis=2) & mask
    assert mask.sum() > 150, "the flat lit region must be a good part of the image"
    assert acne.sum() == 0, f"{what}: {int(acne.sum())} acne pixels in the flat lit region at {np.argwhere(acne)[:8].tolist()}"


CASES = [(1e-3, 0.0), (1e-1, 0.0), (10.0, 0.0), (1e4, 0.0), (1.0, 1e5), (1e-3, 1e5), (1e4, 1e5)]


@pytest.mark.parametrize("s,t", CASES, ids=[f"scale{s:g}-offset{t:g}" for s, t in CASES])
def test_scaled_and_translated_scene_renders_the_same_image(s, t):
    ref, mask = _ref()
    img = render_checked(reference(s, (t, t, t))).rgb
    assert_same_image(img, ref, mask, f"scale {s:g}, offset {t:g}")


@pytest.mark.parametrize("s", [1e-3, 1e-1, 10.0])
def test_inverse_square_lights_scaled_by_s_squared_render_the_same_image(s):
    ref, mask = _ref("inverse_square")
    img = render_checked(reference(s, falloff="inverse_square")).rgb
    assert_same_image(img, ref, mask, f"inverse square, scale {s:g}")


def test_reference_scene_exercises_every_primitive_and_ray_kind():
    f = render_checked(reference())
    assert f.stats["shadow"] > 0 and f.stats["reflection"] > 0 and f.stats["refraction"] > 0
    _, mask = _ref()
    assert mask.sum() > 150


JITTERED = {"mode": "uniform", "spp": 4, "seed": 1234}


@pytest.mark.slow
@pytest.mark.parametrize("s,t", [(1e-3, 0.0), (1e4, 0.0), (1.0, 1e5), (1e-3, 1e5), (1e4, 1e5), (1e-1, 1e5)])
def test_jittered_samples_with_a_fixed_seed_are_scale_invariant(s, t):
    ref, mask = _ref(sampling=JITTERED, width=64, height=48)
    img = render_checked(reference(s, (t, t, t), sampling=JITTERED, width=64, height=48)).rgb
    # a jittered sample may fall within rounding distance of a silhouette: compare loosely overall,
    # strictly on the flat lit faces
    assert_same_image(img, ref, mask, f"jittered, scale {s:g}, offset {t:g}")


def test_the_acne_check_catches_a_missing_ray_offset(monkeypatch):
    # the suite's own detector: with every hit's error bound zeroed there is no ray offset, and shadow rays
    # re-hit their own surface
    import renderer.integrator as I

    ref, mask = _ref()
    orig = I.interact

    def no_offset(*args, **kw):
        sf, sh = orig(*args, **kw)
        sf.err[:] = 0.0
        return sf, sh

    monkeypatch.setattr(I, "interact", no_offset)
    img = render_checked(reference(1.0, (1e5, 1e5, 1e5))).rgb.astype(np.float64)
    acne = (np.abs(img - ref) > 1 / 255).any(axis=2) & mask
    assert acne.sum() > 20
