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
