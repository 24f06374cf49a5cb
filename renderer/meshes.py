"""Triangle meshes: a small Wavefront OBJ reader, transforms and vertex normals."""

from __future__ import annotations

import math
import re
from array import array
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

    Coordinates are gathered in flat float arrays and faces are parsed in batches by numpy
    (:func:`_parse_faces`), a few bytes per character of the face lines, not a Python tuple
    per corner: a one-line fan of millions of corners costs tens of MB, not gigabytes.
    """
    pos, tex, nor = array("d"), array("d"), array("d")
    faces = _FaceBatches()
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
                xyz = [float(x) for x in rest.split(None, 3)[:3]]
                if len(xyz) != 3:
                    raise ValueError("a vertex needs x y z")
                pos.extend(xyz)
            elif tag == "vt":
                uv = [float(x) for x in rest.split(None, 2)[:2]]
                tex.extend(uv + [0.0] * (2 - len(uv)))
            elif tag == "vn":
                n = [float(x) for x in rest.split(None, 3)[:3]]
                if len(n) != 3:
                    raise ValueError("a normal needs x y z")
                nor.extend(n)
            elif tag == "f":
                left = max_triangles - ntris  # a face of k corners is k - 2 triangles; k <= (len + 1) // 2
                if (len(rest) + 1) // 2 - 2 > left and _count_fields(rest, left + 2) > left + 2:
                    raise MeshError(f"more than {max_triangles} triangles (the limit max_triangles={max_triangles})")
                k = _count_tokens(rest)
                if k < 3:
                    _corners(rest, len(pos) // 3, len(tex) // 2, len(nor) // 3)  # a bad index is reported first
                    raise ValueError("a face needs at least 3 vertices")
                faces.add(lineno, rest, k, len(pos) // 3, len(tex) // 2, len(nor) // 3)
                ntris += k - 2
        except (ValueError, IndexError) as exc:
            faces.flush()  # an error in an earlier face line, not parsed yet, is the one to report
            raise MeshError(f"OBJ line {lineno}: {exc}") from None
    faces.flush()
    if not faces.corners:
        raise MeshError("OBJ file has no faces")
    positions = np.frombuffer(pos, np.float64).reshape(-1, 3)
    del pos
    if not np.isfinite(positions).all():
        raise MeshError("OBJ file has non-finite vertex coordinates")
    vi, ti, ni, first = (np.concatenate(parts) for parts in zip(*faces.corners))
    faces.corners.clear()
    ntex, nnor = len(tex) // 2, len(nor) // 3
    # one output vertex per distinct (position, uv, normal) corner, in the lexicographic order of those indices
    span = (ntex + 1) * (nnor + 1)
    if len(positions) * span < 2 ** 62:
        corner_key = (vi * (ntex + 1) + (ti + 1)) * (nnor + 1) + (ni + 1)
        del vi, ti, ni
        uniq_key, inverse = np.unique(corner_key, return_inverse=True)
        del corner_key
        uniq = np.empty((len(uniq_key), 3), np.int64)
        uniq[:, 0], r = np.divmod(uniq_key, span)
        uniq[:, 1], uniq[:, 2] = np.divmod(r, nnor + 1)
        uniq[:, 1:] -= 1
        del uniq_key, r
    else:
        uniq, inverse = np.unique(np.stack([vi, ti, ni], axis=1), axis=0, return_inverse=True)
        del vi, ti, ni
    inverse = inverse.reshape(-1)
    # fan triangles (corner 0, corner j, corner j + 1) of each face, from the corners' output vertices
    start = np.flatnonzero(first)
    end = np.append(start[1:], len(first))
    count = end - start - 2
    face_of = np.repeat(np.arange(len(start)), count)
    j = np.arange(len(face_of)) - np.repeat(np.cumsum(count) - count, count) + 1 + start[face_of]
    triangles = np.empty((len(face_of), 3), np.int64)
    triangles[:, 0] = inverse[start[face_of]]
    triangles[:, 1] = inverse[j]
    triangles[:, 2] = inverse[j + 1]
    del face_of, j, inverse, first
    positions = positions[uniq[:, 0]]
    uvs = None
    if ntex and (uniq[:, 1] >= 0).all():
        uvs = np.frombuffer(tex, np.float64).reshape(-1, 2)[uniq[:, 1]]
    normals = None
    if nnor and (uniq[:, 2] >= 0).all():
        normals = np.frombuffer(nor, np.float64).reshape(-1, 3)[uniq[:, 2]]
    return TriangleData(positions, triangles, normals, uvs)


_TOKEN = re.compile(r"\S+")  # one whitespace-separated field, as str.split() finds them
_SPACE = re.compile(r"\s")
# the bytes str.split() splits ASCII text on
_WHITESPACE = np.zeros(256, bool)
_WHITESPACE[[9, 10, 11, 12, 13, 28, 29, 30, 31, 32]] = True
_CHUNK = 1 << 16  # characters of face lines parsed at once: their temporaries are ~100 bytes a character


def _count_fields(rest: str, stop: int) -> int:
    """Return the number of whitespace-separated fields in `rest`, or stop + 1 once it exceeds `stop`."""
    n = 0
    for _ in _TOKEN.finditer(rest):
        n += 1
        if n > stop:
            break
    return n


def _count_tokens(rest: str) -> int:
    """Return len(rest.split()) without building the list (a face line may hold millions of corners)."""
    if len(rest) < 4096 or not rest.isascii():
        return len(rest.split())
    n, prev_space = 0, True
    for at in range(0, len(rest), _CHUNK):  # a piece at a time: small temporaries whatever the line
        space = _WHITESPACE[np.frombuffer(rest[at:at + _CHUNK].encode("ascii"), np.uint8)]
        n += int(np.count_nonzero(~space[0] & prev_space)) + int(np.count_nonzero(~space[1:] & space[:-1]))
        prev_space = bool(space[-1])
    return n


class _FaceBatches:
    """Face lines gathered and parsed a batch at a time; `corners` holds each batch's (vi, ti, ni, first) arrays:
    0-based position, uv and normal index of every corner (-1: none), first = the corner starts its face."""

    def __init__(self):
        self.corners: list[tuple[np.ndarray, ...]] = []
        self._pending: list[tuple[int, str, int, int, int, int, bool]] = []
        self._chars = 0

    def add(self, lineno: int, rest: str, k: int, npos: int, ntex: int, nnor: int) -> None:
        if len(rest) <= _CHUNK:
            self._add(lineno, rest, k, npos, ntex, nnor, True)
            return
        # a long line in pieces of about _CHUNK characters, cut at whitespace: each piece's temporaries stay small
        at = 0
        while at < len(rest):
            space = _SPACE.search(rest, at + _CHUNK) if at + _CHUNK < len(rest) else None
            cut = -1 if space is None else space.start()
            piece = rest[at:] if cut < 0 else rest[at:cut]
            self._add(lineno, piece, _count_tokens(piece), npos, ntex, nnor, at == 0)
            at = len(rest) if cut < 0 else cut

    def _add(self, *face) -> None:
        self._pending.append(face)
        self._chars += len(face[1]) + 1
        if self._chars >= _CHUNK:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            self.corners.append(_parse_faces(self._pending))
            self._pending, self._chars = [], 0


def _parse_faces(batch: list[tuple[int, str, int, int, int, int, bool]]) -> tuple[np.ndarray, ...]:
    """Return (vi, ti, ni, first) of the corners of face lines (lineno, rest, corners, #v, #vt, #vn before it,
    whether `rest` starts its face: a long line comes in pieces).

    Plain ASCII faces of 'i', 'i/j', 'i//k' and 'i/j/k' corners are parsed by numpy over the lines' bytes;
    anything else (a malformed corner, an index out of range, other characters) is read again by
    `_parse_face_slow`, corner by corner, which raises the MeshError naming the line."""
    text = "\n".join(rest for _, rest, *_ in batch)
    fast = text.isascii() and _parse_faces_fast(text, batch)
    if fast:
        return fast
    parts = [_parse_face_slow(*face) for face in batch]
    return tuple(np.concatenate(p) for p in zip(*parts))


def _parse_faces_fast(text: str, batch) -> tuple[np.ndarray, ...] | None:
    b = np.frombuffer(text.encode("ascii"), np.uint8)
    nl = b == 10
    sep = _WHITESPACE[b]
    slash = b == 47
    digit = (b >= 48) & (b <= 57)
    sign = (b == 45) | (b == 43)
    if not (sep | slash | digit | sign).all():
        return None
    tok = ~sep
    prev_tok = np.concatenate([[False], tok[:-1]])
    tok_start = tok & ~prev_tok
    if slash[tok_start].any():  # an empty position index
        return None
    ntok = int(np.count_nonzero(tok_start))
    tok_id = np.cumsum(tok_start, dtype=np.int32) - 1
    cs = np.cumsum(slash, dtype=np.int32)
    starts = np.flatnonzero(tok_start)
    field = cs - cs[starts][tok_id]  # slashes before this byte within its token: 0 position, 1 uv, 2 normal
    if (field[tok] > 2).any():
        return None
    prev = np.concatenate([[47], b[:-1]])
    field_start = tok & ~slash & (prev_tok & (prev == 47) | tok_start)
    nxt_digit = np.concatenate([digit[1:], [False]])
    if (sign & ~(field_start & nxt_digit)).any():  # a sign not leading a number
        return None
    # every run of digits is one number: its value by place, its sign from the byte before it
    pos = np.flatnonzero(digit)
    run_start = np.ones(len(pos), bool)
    run_start[1:] = pos[1:] != pos[:-1] + 1
    runs = np.flatnonzero(run_start)
    length = np.diff(np.append(runs, len(pos)))
    if len(length) and length.max() > 18:
        return None
    place = np.repeat(runs + length, length) - np.arange(len(pos)) - 1
    values = np.add.reduceat((b[pos] - 48).astype(np.int64) * 10 ** place, runs) if len(runs) else np.zeros(0, np.int64)
    head = pos[runs]
    values[prev[head] == 45] *= -1
    line = np.cumsum(nl, dtype=np.int32)[starts]
    k = np.array([face[2] for face in batch], np.int64)
    if k.sum() != ntok:
        return None
    out = []
    for f in range(3):  # position, uv, normal indices, one column at a time
        at = field[head] == f
        col = np.zeros(ntok, np.int64)  # 0: not given ('1//3' gives no uv; OBJ indices are never 0)
        col[tok_id[head[at]]] = values[at]
        given = np.zeros(ntok, bool)
        given[tok_id[head[at]]] = True
        if f == 0 and not given.all():
            return None
        count = np.array([face[3 + f] for face in batch], np.int64)[line]
        col = np.where(col > 0, col - 1, count + col)
        if ((col < 0) | (col >= count))[given].any():  # (an index 0 lands here too: -1 or count)
            return None
        col[~given] = -1
        out.append(col)
    first = np.zeros(ntok, bool)
    first[(np.cumsum(k) - k)[[face[6] for face in batch]]] = True
    return out[0], out[1], out[2], first


def _parse_face_slow(lineno: int, rest: str, k: int, npos: int, ntex: int, nnor: int,
                     starts_face: bool) -> tuple[np.ndarray, ...]:
    try:
        vi, ti, ni = _corners(rest, npos, ntex, nnor)
    except (ValueError, IndexError) as exc:
        raise MeshError(f"OBJ line {lineno}: {exc}") from None
    first = np.zeros(len(vi), bool)
    first[0] = starts_face
    return (np.frombuffer(vi, np.int64), np.frombuffer(ti, np.int64), np.frombuffer(ni, np.int64), first)


def _corners(rest: str, npos: int, ntex: int, nnor: int) -> tuple[array, array, array]:
    # the 0-based position, uv and normal indices (-1: none) of a face's corners, one by one
    vi, ti, ni = array("q"), array("q"), array("q")
    for ref in rest.split():
        fields = ref.split("/")
        vi.append(_index(fields[0], npos))
        ti.append(_index(fields[1], ntex) if len(fields) > 1 and fields[1] else -1)
        ni.append(_index(fields[2], nnor) if len(fields) > 2 and fields[2] else -1)
    return vi, ti, ni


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
    del v0, v1, v2
    # one bincount over the corners in the order np.add.at would visit them (corner 0 of every triangle, then 1,
    # then 2): the same sums, bit for bit, at a fraction of add.at's time on millions of triangles
    corners = triangles.T.reshape(-1)
    acc = np.empty_like(vertices)
    for c in range(3):
        acc[:, c] = np.bincount(corners, weights=np.tile(fn[:, c], 3), minlength=len(vertices))
    return _normalize(acc)


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    out = np.where(n > 1e-300, v / np.where(n > 1e-300, n, 1.0), 0.0)
    bad = n[:, 0] <= 1e-300
    out[bad] = (0.0, 1.0, 0.0)
    return out


def visible_triangles(vertices: np.ndarray, triangles: np.ndarray, chunk: int = 1 << 20) -> np.ndarray | None:
    """Return the indices of the triangles worth intersecting, in order, or None when that is all of them.

    Dropped: triangles of zero area (two corners at one position, or three in a line: no ray can hit them)
    and repeats of a triangle over the same three positions in the same winding (a ray sees the first
    one only).  Neither changes an image, but a BVH cannot separate coincident primitives: a fan of one
    polygon over a few vertices (a short OBJ line of millions of corners) is millions of copies of a
    few triangles, each tested by every ray that reaches them."""
    nt = len(triangles)
    if nt == 0:
        return None
    # positions, not vertex indices: split vertices (uv seams) at one position are one corner here
    _, pid = np.unique(vertices, axis=0, return_inverse=True)
    pid = pid.reshape(-1).astype(np.int64)
    n = int(pid.max()) + 1
    area0 = np.zeros(nt, bool)
    # each triangle as its positions from the lowest one on (its winding kept), one int64 where n**3 < 2**63
    keys = np.empty(nt, np.int64) if n <= 2_000_000 else np.empty((nt, 3), np.int64)
    for at in range(0, nt, chunk):  # in chunks: a few tens of MB of temporaries at most
        t = triangles[at:at + chunk]
        v0 = vertices[t[:, 0]]
        area0[at:at + chunk] = ~np.cross(vertices[t[:, 1]] - v0, vertices[t[:, 2]] - v0).any(axis=1)
        p = pid[t]
        p = np.take_along_axis(p, (np.argmin(p, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
        keys[at:at + chunk] = (p[:, 0] * n + p[:, 1]) * n + p[:, 2] if keys.ndim == 1 else p
    del pid
    _, first = np.unique(keys, return_index=True, axis=None if keys.ndim == 1 else 0)
    del keys
    keep = np.zeros(nt, bool)
    keep[first] = True
    keep &= ~area0
    if keep.all():
        return None
    return np.flatnonzero(keep)
