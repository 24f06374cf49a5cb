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


def test_transform_order_is_scale_rotate_translate():
    m = transform_matrix(Transform(scale=(2, 2, 2), rotate=(0, 90, 0), translate=(1, 0, 0)))
    p = m @ np.array([1.0, 0, 0, 1])
    np.testing.assert_allclose(p[:3], [1, 0, -2], atol=1e-12)
