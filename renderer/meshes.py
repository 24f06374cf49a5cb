"""Triangle meshes: a small Wavefront OBJ reader, transforms and vertex normals."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from .scene import Transform


class MeshError(ValueError):
    """A mesh file is malformed; the message names the line."""


@dataclass
class TriangleData:
    """vertices (nv,3) float64, triangles (nt,3) int64, normals (nv,3) or None, uvs (nv,2) or None."""

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray | None
    uvs: np.ndarray | None


def parse_obj(text: str, max_triangles: int = 5_000_000) -> TriangleData:
    """Return the triangles of an OBJ document (v, vt, vn, f; polygons fan-triangulated; negative indices).

    Vertices with different texture coordinates or normals are split so each output
    vertex has one position, uv and normal, as the renderer interpolates per vertex.
    The triangle count is checked before each face is split into corners (a face of k
    corners is k - 2 triangles), so a face that takes the mesh beyond `max_triangles`
    raises MeshError without its corners ever being built.
    """
    pos: list[list[float]] = []
    tex: list[list[float]] = []
    nor: list[list[float]] = []
    corners: list[tuple[int, int, int]] = []
    ntris = 0
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        head = line.split(None, 1)  # the tag and the rest, unsplit (a line may be megabytes long)
        tag = head[0]
        rest = head[1] if len(head) > 1 else ""
        try:
            if tag == "v":
                pos.append([float(x) for x in rest.split(None, 3)[:3]])
                if len(pos[-1]) != 3:
                    raise ValueError("a vertex needs x y z")
            elif tag == "vt":
                uv = [float(x) for x in rest.split(None, 2)[:2]]
                tex.append(uv + [0.0] * (2 - len(uv)))
            elif tag == "vn":
                nor.append([float(x) for x in rest.split(None, 3)[:3]])
            elif tag == "f":
                left = max_triangles - ntris  # a face of k corners is k - 2 triangles; k <= (len + 1) // 2
                if (len(rest) + 1) // 2 - 2 > left and _count_fields(rest, left + 2) > left + 2:
                    raise MeshError(f"more than {max_triangles} triangles (the limit max_triangles={max_triangles})")
                face = []
                for ref in rest.split():
                    fields = ref.split("/")
                    vi = _index(fields[0], len(pos))
                    ti = _index(fields[1], len(tex)) if len(fields) > 1 and fields[1] else -1
                    ni = _index(fields[2], len(nor)) if len(fields) > 2 and fields[2] else -1
                    face.append((vi, ti, ni))
                if len(face) < 3:
                    raise ValueError("a face needs at least 3 vertices")
                for k in range(1, len(face) - 1):
                    corners.extend((face[0], face[k], face[k + 1]))
                ntris += len(face) - 2
        except (ValueError, IndexError) as exc:
            raise MeshError(f"OBJ line {lineno}: {exc}") from None
    if not corners:
        raise MeshError("OBJ file has no faces")
    keys = np.array(corners, dtype=np.int64)
    if not np.isfinite(np.array(pos, dtype=np.float64)).all():
        raise MeshError("OBJ file has non-finite vertex coordinates")
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    positions = np.array(pos, np.float64)[uniq[:, 0]]
    uvs = None
    if tex and (uniq[:, 1] >= 0).all():
        uvs = np.array(tex, np.float64)[uniq[:, 1]]
    normals = None
    if nor and (uniq[:, 2] >= 0).all():
        normals = np.array(nor, np.float64)[uniq[:, 2]]
    return TriangleData(positions, inverse.reshape(-1, 3), normals, uvs)


_TOKEN = re.compile(r"\S+")  # one whitespace-separated field, as str.split() finds them


def _count_fields(rest: str, stop: int) -> int:
    """Return the number of whitespace-separated fields in `rest`, or stop + 1 once it exceeds `stop`."""
    n = 0
    for _ in _TOKEN.finditer(rest):
        n += 1
        if n > stop:
            break
    return n


def _index(token: str, count: int) -> int:
    i = int(token)
    i = i - 1 if i > 0 else count + i
    if i < 0 or i >= count:
        raise ValueError(f"index {token} out of range 1..{count}")
    return i


def transform_matrix(t: Transform | None) -> np.ndarray:
    """Return the 4x4 object-to-world matrix: scale, then rotate x, y, z (degrees), then translate."""
    m = np.eye(4)
    if t is None:
        return m
    s = np.diag(list(t.scale) + [1.0])
    rx, ry, rz = (math.radians(a) for a in t.rotate)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    rot_x = np.array([[1, 0, 0, 0], [0, cx, -sx, 0], [0, sx, cx, 0], [0, 0, 0, 1]])
    rot_y = np.array([[cy, 0, sy, 0], [0, 1, 0, 0], [-sy, 0, cy, 0], [0, 0, 0, 1]])
    rot_z = np.array([[cz, -sz, 0, 0], [sz, cz, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    tr = np.eye(4)
    tr[:3, 3] = t.translate
    return tr @ rot_z @ rot_y @ rot_x @ s


def apply_points(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Return (n,3) points transformed by the 4x4 matrix m."""
    return p @ m[:3, :3].T + m[:3, 3]


def apply_normals(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Return (n,3) unit normals transformed by the inverse transpose of m."""
    out = n @ np.linalg.inv(m[:3, :3])
    return _normalize(out)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Return (nv,3) area-weighted unit vertex normals (zero-area neighbourhoods get +y)."""
    v0, v1, v2 = vertices[triangles[:, 0]], vertices[triangles[:, 1]], vertices[triangles[:, 2]]
    fn = np.cross(v1 - v0, v2 - v0)
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, triangles[:, k], fn)
    return _normalize(acc)


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    out = np.where(n > 1e-300, v / np.where(n > 1e-300, n, 1.0), 0.0)
    bad = n[:, 0] <= 1e-300
    out[bad] = (0.0, 1.0, 0.0)
    return out
