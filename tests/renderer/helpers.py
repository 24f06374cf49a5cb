"""Small scene builders shared by the renderer tests."""

from __future__ import annotations

import copy
import math

import numpy as np

from renderer.compile import compile_scene
from renderer.render import render
from renderer.scene import parse_scene

BASE = {
    "image": {"width": 32, "height": 24},
    "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 40},
    "background": [0.0, 0.0, 0.0],
    "ambient": [0.0, 0.0, 0.0],
    "materials": {"white": {"diffuse": [0.8, 0.8, 0.8]}},
    "lights": [{"type": "point", "position": [4, 5, 6], "color": [1, 1, 1]}],
    "objects": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "white"}],
}


def scene_doc(**changes):
    """Return a copy of BASE with top-level keys replaced."""
    doc = copy.deepcopy(BASE)
    doc.update(copy.deepcopy(changes))
    return doc


def compiled(doc):
    return compile_scene(parse_scene(doc))


def film(doc, **kw):
    return render(parse_scene(doc), **kw)


def chi2_pvalue(stat: float, dof: int) -> float:
    """Upper tail of the chi-square distribution (Wilson-Hilferty normal approximation)."""
    z = ((stat / dof) ** (1 / 3) - (1 - 2 / (9 * dof))) / math.sqrt(2 / (9 * dof))
    return 0.5 * math.erfc(z / math.sqrt(2))


def subdivided_triangle(a, b, c, k: int) -> dict:
    """Return a mesh's "vertices" and "triangles": k*k triangles tiling triangle abc (with k >= 5, enough
    of them to go to Embree rather than the small-mesh kernels: see renderer.accel.SMALL_MESH)."""
    a, b, c = (np.asarray(x, float) for x in (a, b, c))
    index, verts = {}, []
    for i in range(k + 1):
        for j in range(k + 1 - i):
            index[i, j] = len(verts)
            verts.append((a + (b - a) * i / k + (c - a) * j / k).tolist())
    tris = []
    for i in range(k):
        for j in range(k - i):
            tris.append([index[i, j], index[i + 1, j], index[i, j + 1]])
            if i + j + 1 < k:
                tris.append([index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]])
    return {"vertices": verts, "triangles": tris}
