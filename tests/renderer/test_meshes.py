"""OBJ loading, mesh transforms and the CLI on mesh files."""

import numpy as np
import pytest

from renderer.meshes import MeshError, parse_obj, transform_matrix
from renderer.scene import Transform

OBJ = """
# a unit square as a quad, with uvs and normals
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
f 1/1/1 2/2/1 3/3/1 4/4/1
"""


def test_quad_is_fan_triangulated_with_attributes():
    m = parse_obj(OBJ)
    assert m.triangles.shape == (2, 3)
    assert m.uvs is not None and m.normals is not None
    # every triangle corner's uv equals its position's xy for this square
    np.testing.assert_allclose(m.uvs, m.vertices[:, :2])


def test_negative_indices_and_plain_faces():
    m = parse_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    assert m.triangles.tolist() == [[0, 1, 2]] and m.uvs is None


@pytest.mark.parametrize("text,needle", [("v 0 0 0\nf 1 2 3\n", "line 2"), ("v 0 0\nf 1 1 1\n", "line 1"), ("v 0 0 0\n", "no faces")])
def test_bad_obj_names_the_line(text, needle):
    with pytest.raises(MeshError, match=needle):
        parse_obj(text)



def _fan(corners: int, sep: str = " ") -> str:
    """One polygon face of `corners` corners over 3 vertices (corners - 2 fan triangles)."""
    return "v 0 0 0\nv 1 0 0\nv 0 1 0\nf " + sep.join("123"[k % 3] for k in range(corners)) + "\n"


@pytest.mark.parametrize("sep", [" ", " \t  "])
def test_triangle_limit_counts_a_face_before_splitting_it(sep):
    # a polygon of k corners is k - 2 triangles: exactly at the limit passes, one more corner fails
    assert parse_obj(_fan(12, sep), max_triangles=10).triangles.shape == (10, 3)
    with pytest.raises(MeshError, match=r"line 4: more than 10 triangles \(the limit max_triangles=10\)"):
        parse_obj(_fan(13, sep), max_triangles=10)
    # the running count over several faces
    two = "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "f 1 2 3 1 2 3\n" * 2 + "f 1 2 3\n"  # 4 + 4 + 1 triangles
    assert parse_obj(two, max_triangles=9).triangles.shape == (9, 3)
    with pytest.raises(MeshError, match=r"line 6: more than 8 triangles"):
        parse_obj(two, max_triangles=8)


def test_a_huge_fan_line_is_rejected_without_materialising_it():
    import tracemalloc

    text = _fan(500_000)  # a 1 MB line: 499,998 triangles
    tracemalloc.start()
    try:
        with pytest.raises(MeshError, match=r"the limit max_triangles=1000\b"):
            parse_obj(text, max_triangles=1000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * len(text), peak  # a few copies of the line, not 500k corner tuples (~100 MB)

def test_transform_order_is_scale_rotate_translate():
    m = transform_matrix(Transform(scale=(2, 2, 2), rotate=(0, 90, 0), translate=(1, 0, 0)))
    p = m @ np.array([1.0, 0, 0, 1])
    np.testing.assert_allclose(p[:3], [1, 0, -2], atol=1e-12)


# --------------------------------------------------------------------------- faces parsed in batches by numpy


def _corner_by_corner(text: str):
    """The reference reader: every corner a tuple, split vertices by np.unique over (position, uv, normal)."""
    pos, tex, nor, corners = [], [], [], []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].split()
        if not line:
            continue
        tag, rest = line[0], line[1:]
        if tag in ("v", "vn"):
            (pos if tag == "v" else nor).append([float(x) for x in rest[:3]])
        elif tag == "vt":
            tex.append(([float(x) for x in rest[:2]] + [0.0])[:2])
        elif tag == "f":
            def ix(tok, n):
                i = int(tok)
                return i - 1 if i > 0 else n + i

            face = []
            for ref in rest:
                f = ref.split("/") + ["", ""]
                face.append((ix(f[0], len(pos)), ix(f[1], len(tex)) if f[1] else -1, ix(f[2], len(nor)) if f[2] else -1))
            for k in range(1, len(face) - 1):
                corners += [face[0], face[k], face[k + 1]]
    uniq, inv = np.unique(np.array(corners), axis=0, return_inverse=True)
    uvs = np.array(tex)[uniq[:, 1]] if tex and (uniq[:, 1] >= 0).all() else None
    nrm = np.array(nor)[uniq[:, 2]] if nor and (uniq[:, 2] >= 0).all() else None
    return np.array(pos)[uniq[:, 0]], inv.reshape(-1, 3), nrm, uvs


def _random_obj(rng) -> str:
    lines, counts = [], [0, 0, 0]
    for _ in range(rng.integers(3, 6)):
        lines.append("v %.3f %.3f %.3f" % tuple(rng.random(3)))
        counts[0] += 1
    uvs, normals = rng.random() < 0.5, rng.random() < 0.5
    for _ in range(rng.integers(1, 4) if uvs else 0):
        lines.append("vt %.3f %.3f" % tuple(rng.random(2)))
        counts[1] += 1
    for _ in range(rng.integers(1, 3) if normals else 0):
        lines.append("vn 0 0 1")
        counts[2] += 1

    def ref(n):  # a 1-based or a negative (relative) index
        i = int(rng.integers(1, n + 1))
        return str(i) if rng.random() < 0.7 else str(i - n - 1)

    for _ in range(rng.integers(1, 8)):
        corners = []
        for _ in range(rng.choice([3, 3, 4, 5, 9])):
            c = ref(counts[0])
            if uvs and normals:
                c += "/" + ref(counts[1]) + "/" + ref(counts[2])
            elif uvs:
                c += "/" + ref(counts[1])
            elif normals:
                c += "//" + ref(counts[2])
            corners.append(c)
        lines.append("f " + rng.choice([" ", "\t", "  "]).join(corners) + rng.choice(["", " # note"]))
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("chunk", [1 << 20, 16])  # 16: every face line cut into pieces, every batch a line or two
def test_numpy_faces_match_the_corner_by_corner_reader(monkeypatch, chunk):
    from renderer import meshes

    monkeypatch.setattr(meshes, "_CHUNK", chunk)
    rng = np.random.default_rng(29)
    for _ in range(150):
        text = _random_obj(rng)
        got = parse_obj(text)
        want = _corner_by_corner(text)
        for name, a, b in zip(("vertices", "triangles", "normals", "uvs"), (got.vertices, got.triangles, got.normals, got.uvs), want):
            assert (a is None) == (b is None) and (a is None or np.array_equal(a, b)), (name, text)


@pytest.mark.parametrize("text,needle", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 x\n", "line 5: invalid literal"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3/1\n", r"line 4: index 1 out of range 1\.\.0"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "line 4: index 0 out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 -4\n", "line 4: index -4 out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 9 3\nv 1 1\n", "line 5: index 9"),  # the first error in line order
    ("v 0 0 0\nf 1 1\n", "line 2: a face needs at least 3 vertices"),
])
def test_a_bad_face_is_named_by_its_line(text, needle):
    with pytest.raises(MeshError, match=needle):
        parse_obj(text)


def test_a_one_line_fan_parses_in_a_few_copies_of_its_text():
    import tracemalloc

    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf " + " ".join("1234"[k % 4] for k in range(300_000)) + "\n"
    tracemalloc.start()
    try:
        m = parse_obj(text)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert m.triangles.shape == (299_998, 3) and m.triangles[:3].tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 0]]
    # the triangles are 24 bytes each, and parsing a piece of the line at a time adds little to the arrays of the
    # corners and their sort (a Python tuple per corner took ~380 bytes a corner)
    assert peak < 130 * 300_000, peak


def test_visible_triangles_drop_zero_area_and_repeats_only():
    from renderer.meshes import visible_triangles

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0], [1, 0, 0.0]])  # 5 is at 1's position
    tris = np.array([[0, 1, 2],   # kept
                     [1, 2, 0],   # the same triangle from another corner: dropped
                     [0, 2, 1],   # the opposite winding: kept
                     [0, 1, 4],   # three corners on a line: dropped
                     [0, 1, 1],   # a repeated corner: dropped
                     [0, 5, 2],   # triangle 0 over a split vertex: dropped
                     [1, 3, 2]])  # kept
    assert visible_triangles(v, tris).tolist() == [0, 2, 6]
    assert visible_triangles(v, tris[[0, 2, 6]]) is None


def test_vertex_normals_are_the_area_weighted_sums_bit_for_bit():
    from renderer.meshes import _normalize, vertex_normals

    rng = np.random.default_rng(3)
    v = rng.random((50, 3))
    t = rng.integers(0, 50, (400, 3))
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, t[:, k], fn)
    assert np.array_equal(vertex_normals(v, t), _normalize(acc))


def test_a_fan_of_a_few_vertices_compiles_to_its_distinct_triangles(tmp_path):
    from renderer.assets import AssetResolver
    from renderer.compile import compile_scene
    from renderer.scene import parse_scene

    from .helpers import scene_doc, subdivided_triangle

    ring = [(np.cos(a), np.sin(a), 0.0) for a in 2 * np.pi * np.arange(9) / 9]
    (tmp_path / "fan.obj").write_text("".join("v %.6f %.6f %.6f\n" % p for p in ring)
                                      + "f " + " ".join(str(1 + k % 9) for k in range(100_000)) + "\n")
    doc = scene_doc(objects=[{"type": "mesh", "file": "fan.obj", "material": "white"},
                             {"type": "mesh", "material": "white", **subdivided_triangle([-1, 0, -2], [1, 0, -2],
                                                                                         [0, 1, -2], 6)}])
    cs = compile_scene(parse_scene(doc), AssetResolver(base_dir=tmp_path))
    # 99,998 fan triangles over 9 ring vertices: 7 distinct triangles (vertex 1 with 2 3, 3 4, ..., 8 9), the rest
    # repeats or zero-area (a corner twice); the 36 of the subdivided triangle are kept
    assert len(cs.accel.triangles) == 7 + 36 == len(cs.tri_mat) == len(cs.tri_obj) == len(cs.accel.tri_err)
    assert cs.tri_obj.tolist() == [0] * 7 + [1] * 36
    # the kernels' dtypes, and nothing per triangle beyond what they read (no brute-force corners for Embree)
    g = cs.geometry_table
    assert g.vertices.dtype == np.float64 and g.triangles.dtype == np.int64 and g.tri_err.dtype == np.float64
    assert cs.accel.uses_embree and cs.accel._tri_corners is None
    per_triangle = [cs.accel.triangles, cs.accel.tri_err, cs.accel.tri_margin, cs.tri_mat, cs.tri_obj, cs.tri_has_uv,
                    cs.tri_smooth]
    assert sum(a.nbytes for a in per_triangle) == len(cs.accel.triangles) * (24 + 8 + 8 + 8 + 8 + 1 + 1)


def test_release_large_drops_only_the_compiled_scenes_past_the_budget():
    from renderer import compile as C
    from renderer.scene import parse_scene

    from .helpers import scene_doc, subdivided_triangle

    C._CACHE.clear()
    small = parse_scene(scene_doc())
    big = parse_scene(scene_doc(objects=[{"type": "mesh", "material": "white",
                                          **subdivided_triangle([-1, 0, -2], [1, 0, -2], [0, 1, -2], 40)}]))
    cs_small, cs_big = C.get_compiled(small), C.get_compiled(big)
    # 1,600 triangles: their indices, bounds and margins, materials and objects, and the 861 vertices' tables
    assert cs_big.array_bytes >= 1600 * 56 + 861 * 24 > cs_small.array_bytes
    assert C.release_large(keep_bytes=cs_big.array_bytes - 1) == 1
    assert C.cached(C.cache_key(big)) is None and C.cached(C.cache_key(small)) is cs_small
    C._CACHE.clear()
