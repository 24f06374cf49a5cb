"""Triangle derivatives (Mogenet) and Blinn's bump-mapped normal."""

import numpy as np
import pytest

from renderer.textures.bump import (
    blinn_normal,
    bound_shading_normal,
    orthonormal_frame,
    terminator_factor,
    triangle_derivatives,
)

RNG = np.random.default_rng(1978)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_triangle_derivatives_reproduce_the_edges():
    n = 200
    p0, p1, p2 = RNG.normal(size=(3, n, 3))
    uv0, uv1, uv2 = RNG.random((3, n, 2))
    pu, pv = triangle_derivatives(p0, p1, p2, uv0, uv1, uv2)
    d1, d2 = uv1 - uv0, uv2 - uv0
    assert np.allclose(d1[:, :1] * pu + d1[:, 1:] * pv, p1 - p0, atol=1e-7)
    assert np.allclose(d2[:, :1] * pu + d2[:, 1:] * pv, p2 - p0, atol=1e-7)


def test_triangle_derivatives_of_a_unit_square_triangle():
    pu, pv = triangle_derivatives([[0, 0, 0]], [[2, 0, 0]], [[0, 0, -3]], [[0, 0]], [[1, 0]], [[0, 1]])
    assert np.allclose(pu, [[2, 0, 0]]) and np.allclose(pv, [[0, 0, -3]])


def test_degenerate_uv_triangle_gives_a_finite_orthonormal_frame():
    p0 = np.array([[0.0, 0, 0], [0, 0, 0], [1, 1, 1]])
    p1 = np.array([[1.0, 0, 0], [1, 0, 0], [1, 1, 1]])  # last: zero-area triangle
    p2 = np.array([[0.0, 1, 0], [0, 1, 0], [1, 1, 1]])
    uv0 = np.array([[0.3, 0.3], [0, 0], [0, 0]])
    uv1 = np.array([[0.3, 0.3], [1, 1], [0, 0]])  # all equal / collinear / all equal
    uv2 = np.array([[0.3, 0.3], [2, 2], [0, 0]])
    pu, pv = triangle_derivatives(p0, p1, p2, uv0, uv1, uv2)
    assert np.all(np.isfinite(pu)) and np.all(np.isfinite(pv))
    assert np.allclose(np.linalg.norm(pu, axis=1), 1) and np.allclose(np.linalg.norm(pv, axis=1), 1)
    assert np.allclose(np.einsum("ij,ij->i", pu, pv), 0)
    assert np.allclose(np.cross(pu[:2], pv[:2]), [[0, 0, 1], [0, 0, 1]])  # around the geometric normal
    n = blinn_normal(np.cross(p1 - p0, p2 - p0), pu, pv, RNG.normal(size=3), RNG.normal(size=3), 2.0)
    assert np.all(np.isfinite(n)) and np.allclose(np.linalg.norm(n, axis=1), 1)


def test_orthonormal_frame_everywhere():
    n = unit(RNG.normal(size=(1000, 3)))
    n[:4] = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0]]
    t, b = orthonormal_frame(n)
    assert np.allclose(np.cross(t, b), n, atol=1e-12)


def test_constant_height_leaves_the_normal_unchanged():
    pu = RNG.normal(size=(100, 3))
    pv = RNG.normal(size=(100, 3))
    ng = np.cross(pu, pv)
    out = blinn_normal(ng, pu, pv, np.zeros(100), np.zeros(100), 5.0)
    assert np.allclose(out, unit(ng), atol=1e-12)
    out = blinn_normal(-ng, pu, pv, 0.0, 0.0, 5.0)  # oriented to the input normal's side
    assert np.allclose(out, -unit(ng), atol=1e-12)


@pytest.mark.parametrize("slope,scale", [(0.5, 1.0), (1.0, 2.0), (-3.0, 0.25), (10.0, 1.0)])
def test_linear_ramp_tilts_by_the_analytic_angle(slope, scale):
    # surface z = 0 parameterised P(u, v) = (u, v, 0) * 2, height h = slope * u: the displaced surface
    # has a tilt of atan(slope * scale / |Pu|) towards -x for positive slope
    pu = np.array([[2.0, 0, 0]])
    pv = np.array([[0.0, 2, 0]])
    out = blinn_normal([[0, 0, 1.0]], pu, pv, [slope], [0.0], scale)[0]
    angle = np.arctan2(-out[0], out[2])
    assert angle == pytest.approx(np.arctan(slope * scale / 2.0), abs=1e-12)
    assert out[1] == pytest.approx(0.0, abs=1e-15)
    # the same slope along v tilts towards -y
    out = blinn_normal([[0, 0, 1.0]], pu, pv, [0.0], [slope], scale)[0]
    assert np.arctan2(-out[1], out[2]) == pytest.approx(np.arctan(slope * scale / 2.0), abs=1e-12)


def test_blinn_matches_the_normal_of_the_displaced_surface():
    # P(u,v) on a tilted plane, height h(u,v) = a u + b v: displaced surface P + h N^ has normal Pu' x Pv'
    pu = np.array([[1.0, 0.5, 0.2]])
    pv = np.array([[-0.3, 1.0, 0.4]])
    nn = np.cross(pu, pv)
    nhat = unit(nn)
    a, b = 0.7, -0.4
    expect = unit(np.cross(pu + a * nhat, pv + b * nhat))
    assert np.allclose(blinn_normal(nn, pu, pv, [a], [b], 1.0), expect, atol=1e-12)


def test_mirrored_uvs_still_bump_towards_the_normal():
    pu = np.array([[1.0, 0, 0]])
    pv = np.array([[0.0, 1, 0]])
    n = np.array([[0, 0, 1.0]])
    normal = blinn_normal(n, pu, pv, [1.0], [0.0])
    mirrored = blinn_normal(n, -pu, pv, [-1.0], [0.0])  # u runs the other way, same height field in x
    assert np.allclose(normal, mirrored, atol=1e-12)


def test_smooth_normal_is_perturbed_not_replaced():
    pu = np.array([[1.0, 0, 0]])
    pv = np.array([[0.0, 1, 0]])
    ns = unit(np.array([[0.3, 0.0, 1.0]]))  # interpolated vertex normal, not the facet normal
    assert np.allclose(blinn_normal(ns, pu, pv, [0.0], [0.0]), ns, atol=1e-12)


def test_zero_inputs_never_nan():
    z = np.zeros((4, 3))
    cases = [
        blinn_normal(z, z, z, np.zeros(4), np.zeros(4), 1.0),
        blinn_normal(np.tile([0, 1.0, 0], (4, 1)), z, z, np.ones(4), np.ones(4), 1.0),
        blinn_normal(z, np.tile([1.0, 0, 0], (4, 1)), np.tile([0, 1.0, 0], (4, 1)), [np.nan, np.inf, 1e308, 0], np.ones(4), 1e3),
        bound_shading_normal(z, z, z),
    ]
    for out in cases:
        assert np.all(np.isfinite(out)) and np.allclose(np.linalg.norm(out, axis=1), 1)
    assert np.allclose(cases[1], [[0, 1, 0]] * 4)  # no tangents (a pole): keep the input normal
    assert np.all(np.isfinite(terminator_factor(z, z, z)))
    assert np.all(np.isfinite(triangle_derivatives(z, z, z, z[:, :2], z[:, :2], z[:, :2])[0]))


def test_bound_shading_normal_guarantees():
    n = 5000
    ng = unit(RNG.normal(size=(n, 3)))
    ns = unit(ng + 1.5 * RNG.normal(size=(n, 3)))  # strongly perturbed, some below the surface
    wo = unit(RNG.normal(size=(n, 3)))
    out = bound_shading_normal(ns, ng, wo, cos_min=0.01)
    gf = np.where((np.einsum("ij,ij->i", ng, wo) < 0)[:, None], -ng, ng)
    assert np.allclose(np.linalg.norm(out, axis=1), 1)
    assert np.all(np.einsum("ij,ij->i", out, gf) > 0)
    r = 2 * np.einsum("ij,ij->i", wo, out)[:, None] * out - wo
    assert np.einsum("ij,ij->i", r, gf).min() > 0.01 - 1e-9
    # hits that were fine are untouched
    s = np.where((np.einsum("ij,ij->i", ns, gf) < 0)[:, None], -ns, ns)
    r0 = 2 * np.einsum("ij,ij->i", wo, s)[:, None] * s - wo
    fine = np.einsum("ij,ij->i", r0, gf) >= 0.01
    assert fine.sum() > 1000 and np.allclose(out[fine], s[fine])


def test_terminator_factor():
    ng = np.array([[0, 0, 1.0]] * 3)
    ns = np.array([[0, 0, 1.0], unit(np.array([0.5, 0, 1.0])), unit(np.array([0.5, 0, 1.0]))])
    wi = np.array([unit(np.array([1.0, 0, 1])), unit(np.array([1.0, 0, 1])), unit(np.array([1.0, 0, -0.1]))])
    g = terminator_factor(ns, ng, wi)
    assert g[0] == pytest.approx(1.0)
    assert 0.0 < g[1] <= 1.0
    assert g[2] == 0.0  # light below the geometric surface
    # grazing light on a normal tilted towards it is faded, not full strength
    wi_graze = unit(np.array([[1.0, 0, 0.05]]))
    tilt = unit(np.array([[1.0, 0, 1.0]]))
    assert terminator_factor(tilt, ng[:1], wi_graze)[0] < 0.2
