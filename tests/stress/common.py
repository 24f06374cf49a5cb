"""Shared machinery of the numerical stability stress suite.

`render_checked(doc)` renders a scene document and asserts what every stress case
must hold, whatever it is about:

* no exception; every pixel of ``film.rgb`` finite and >= 0 (radiance is a sum of
  non-negative terms), ``film.samples`` > 0 everywhere;
* ``stats["nonfinite"] == 0`` (no sample was sanitised from NaN/Inf);
* statistics consistent -- see :func:`check_stats` for the relations between counters, and
  :func:`check_ray_tally` for the exact count of rays given to the accelerator.
"""

from __future__ import annotations

import contextlib
import copy
import math

import numpy as np

from renderer.accel import MISS, Accelerator
from renderer.adaptive import needs_tracing
from renderer.compile import compile_scene
from renderer.render import render
from renderer.scene import parse_scene
from renderer.tiles import split_tiles

SECONDARY = ("reflection", "refraction", "glossy", "translucent")


def doc_of(**parts) -> dict:
    """Return a scene document: small image, pixel-centre sampling, no lights unless given."""
    doc = {
        "image": {"width": 24, "height": 16},
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 40},
        "background": [0.0, 0.0, 0.0],
        "ambient": [0.0, 0.0, 0.0],
        "sampling": {"mode": "uniform", "spp": 1, "jitter": False},
        "materials": {"white": {"diffuse": [0.8, 0.8, 0.8]}},
        "lights": [],
        "objects": [],
    }
    doc.update(copy.deepcopy(parts))
    return doc


def radiance_calls(scene, tile_size: int = 64) -> tuple[int, int]:
    """Return (least, most) calls of integrator.radiance a render makes (one call = one batch of ray trees).

    Uniform sampling: exactly ceil(spp / per) per tile; adaptive: one per level that splits, 1..1+max_depth.
    """
    s = scene.sampling
    lo = hi = 0
    for t in split_tiles(scene.image.width, scene.image.height, tile_size):
        P = t.width * t.height
        if s.mode == "uniform":
            per = max(1, min(s.spp, (1 << 16) // max(P, 1)))
            lo += math.ceil(s.spp / per)
            hi += math.ceil(s.spp / per)
        else:
            lo += 1
            hi += 1 + s.max_depth
    return lo, hi


def check_stats(film, scene, cs=None) -> None:
    """Assert the ray statistics of a render are consistent with its image and its scene.

    With C camera rays, S = sum of secondary rays, D = scene.max_depth:

    * C == sum(film.samples); pixels == width*height; nonfinite == 0;
    * uniform: every pixel has exactly spp samples; adaptive: 4 + 3k samples, at most
      4**(max_depth+1), and splits == (sum(samples) - 4 P) / 3;
    * stage gating: a secondary kind (reflection/glossy, refraction/translucent),
      shadow rays and volume counters are zero unless the scene has that feature;
    * branching: a depth-0 hit spawns at most b0 = G + T children (G/T: the largest glossy /
      translucent sample counts, 1 without lobes); a depth-1 hit at most b1 = max(2, T + 1) (a translucent
      lobe fans out again where a ray that entered at the first hit leaves: renderer/spawn.py), deeper hits
      at most 2 (1 without refraction); so S <= C * b0 * (1 + b1 * (2^(D-1) - 1))  (S <= C * b0 * D without
      refraction), and S == 0 when D == 0;
    * shadow rays <= (C + S) * light slots (1 per point/directional light, `samples` per area light);
      volume shadow rays <= shadow rays;
    * radiance calls <= wavefronts <= (D + 1) * radiance calls, and with volumes every wavefront
      enters the volume stage once (stage_volume == wavefronts);
    * at most one Embree build.
    """
    st = film.stats
    cs = cs or compile_scene(scene)
    feats = cs.features.names()
    h, w = film.samples.shape
    assert (w, h) == (scene.image.width, scene.image.height)
    C = int(st.get("camera", 0))
    P = w * h
    assert st.get("nonfinite", 0) == 0, f"{st['nonfinite']} samples were NaN/Inf"
    assert st.get("pixels", 0) == P
    assert C == int(film.samples.sum()), (C, int(film.samples.sum()))
    s = scene.sampling
    if s.mode == "uniform":
        assert (film.samples == s.spp).all()
        assert st.get("splits", 0) == 0
    else:
        assert ((film.samples - 4) % 3 == 0).all() and (film.samples >= 4).all()
        assert film.samples.max() <= 4 ** (s.max_depth + 1)
        assert st.get("splits", 0) * 3 == C - 4 * P
    if "reflection" not in feats and "refraction" not in feats:
        assert st.get("reflection", 0) == 0 and st.get("glossy", 0) == 0
    if "refraction" not in feats:
        assert st.get("refraction", 0) == 0 and st.get("translucent", 0) == 0
    if "glossy" not in feats:
        assert st.get("glossy", 0) == 0
    if "translucent" not in feats:
        assert st.get("translucent", 0) == 0
    S = sum(int(st.get(k, 0)) for k in SECONDARY)
    D = scene.max_depth
    mt = cs.materials
    G = int(mt.glossy_samples[mt.glossy_exp >= 0].max(initial=1))
    T = int(mt.translucent_samples[mt.translucent_exp >= 0].max(initial=1))
    if D == 0:
        assert S == 0
    elif "refraction" in feats:
        assert S <= C * (G + T) * (1 + max(2, T + 1) * (2 ** (D - 1) - 1)), (S, C, G, T, D)
    else:
        assert S <= C * G * D, (S, C, G, D)
    lt = cs.lights
    slots = len(lt.point_pos) + len(lt.dir_dir) + int(lt.area_samples.sum())
    shadow = int(st.get("shadow", 0))
    assert shadow <= (C + S) * slots, (shadow, C, S, slots)
    if "lights" not in feats:
        assert shadow == 0
    assert st.get("volume_shadow_rays", 0) <= shadow
    lo, hi = radiance_calls(scene)
    waves = int(st.get("wavefronts", 0))
    assert lo <= waves <= (D + 1) * hi, (waves, lo, hi, D)
    if "volumes" in feats:
        assert st.get("stage_volume", 0) == waves
    else:
        assert st.get("stage_volume", 0) == 0 and st.get("volume_steps", 0) == 0
        assert st.get("volume_shadow_rays", 0) == 0
    assert st.get("embree_builds", 0) <= (1 if "triangles" in feats else 0)


def check_image(film) -> None:
    rgb = film.rgb
    assert np.isfinite(rgb).all(), f"{int((~np.isfinite(rgb)).sum())} non-finite pixel values"
    assert (rgb >= 0).all(), f"negative radiance {rgb.min()}"
    assert (film.samples > 0).all()


@contextlib.contextmanager
def counting_queries():
    """Count the rays given to Accelerator.intersect / occluded and the hits intersect returns."""
    tally = {"traced": 0, "hits": 0, "occluded": 0}
    orig_i, orig_o = Accelerator.intersect, Accelerator.occluded

    def intersect(self, o, d, tmax=None):
        hit = orig_i(self, o, d, tmax)
        tally["traced"] += len(o)
        tally["hits"] += int((hit.kind != MISS).sum())
        assert np.isfinite(hit.t).all() and (hit.t > 0).all()
        return hit

    def occluded(self, o, d, tmax):
        assert np.isfinite(o).all() and np.isfinite(d).all() and (np.asarray(tmax) >= 0).all()
        tally["occluded"] += len(o)
        return orig_o(self, o, d, tmax)

    Accelerator.intersect, Accelerator.occluded = intersect, occluded
    try:
        yield tally
    finally:
        Accelerator.intersect, Accelerator.occluded = orig_i, orig_o


def check_ray_tally(film, scene, tally) -> None:
    """Exact bookkeeping: every counted ray was traced once, every shadow ray queried once, children come from hits.

    traced == camera + secondary; occluded == shadow; secondary <= hits * (G + T) (a hit spawns at most G
    reflection-side and T refraction-side rays); shadow <= hits * light slots.
    """
    st = film.stats
    S = sum(int(st.get(k, 0)) for k in SECONDARY)
    # a scene with nothing to intersect samples one pixel and copies it: no ray reaches the accelerator
    traced = int(st.get("camera", 0)) + S if needs_tracing(compile_scene(scene)) else 0
    assert tally["traced"] == traced, (tally, dict(st))
    assert tally["occluded"] == int(st.get("shadow", 0)), (tally, dict(st))
    cs = compile_scene(scene)
    mt = cs.materials
    G = int(mt.glossy_samples[mt.glossy_exp >= 0].max(initial=1))
    T = int(mt.translucent_samples[mt.translucent_exp >= 0].max(initial=1))
    assert S <= tally["hits"] * (G + T)
    lt = cs.lights
    slots = len(lt.point_pos) + len(lt.dir_dir) + int(lt.area_samples.sum())
    assert int(st.get("shadow", 0)) <= tally["hits"] * slots


def render_checked(doc: dict, max_radiance: float | None = None, **kw):
    """Render `doc`; assert finite non-negative pixels and consistent statistics; return the Film."""
    scene = parse_scene(doc)
    if kw.get("workers", 1) <= 1:
        with counting_queries() as tally:
            film = render(scene, **kw)
        check_ray_tally(film, scene, tally)
    else:
        film = render(scene, **kw)
    check_image(film)
    check_stats(film, scene)
    if max_radiance is not None:
        assert film.rgb.max() <= max_radiance * (1 + 1e-5) + 1e-6, (film.rgb.max(), max_radiance)
    return film


def rel_mse(img: np.ndarray, ref: np.ndarray, eps: float = 1e-2) -> float:
    """Return mean((img - ref)^2 / (ref^2 + eps)) over pixels and channels."""
    img = np.asarray(img, np.float64)
    ref = np.asarray(ref, np.float64)
    return float(np.mean((img - ref) ** 2 / (ref ** 2 + eps)))


def pixel_rays(cs, jitter: bool = False):
    """Return (o, d) of the pixel-centre camera rays of a compiled scene, row-major (h*w rays)."""
    ys, xs = np.mgrid[0:cs.height, 0:cs.width]
    return cs.camera.generate(xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5)
