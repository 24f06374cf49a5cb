"""Spherical, cylindrical and planar texture mappings."""

import numpy as np
import pytest

from renderer.textures.mapping import cylindrical, planar, plane_axes, spherical

RNG = np.random.default_rng(42)


def test_spherical_known_points():
    r = 2.5
    pts = r * np.array([[1.0, 0, 0], [0, 0, -1], [-1, 0, 0], [0, 0, 1], [0, 1, 0], [0, -1, 0]])
    uv, _, _ = spherical(pts)
    assert np.allclose(uv, [[0, 0.5], [0.25, 0.5], [0.5, 0.5], [0.75, 0.5], [0, 1], [0, 0]], atol=1e-12)
    # 45 degrees above the equator, half-way between +x and -z
    uv, _, _ = spherical(np.array([[0.5, np.sqrt(0.5), -0.5]]))
    assert np.allclose(uv, [[0.125, 0.75]])


def test_spherical_u_in_range_and_seam():
    uv, _, _ = spherical(np.array([[1.0, 0, 1e-18], [1.0, 0, -1e-18], [1.0, 0.0, 1e-3]]))
    assert np.all((uv[:, 0] >= 0) & (uv[:, 0] < 1))
    assert uv[2, 0] == pytest.approx(1 - 1e-3 / (2 * np.pi), abs=1e-9)  # just past the seam on the +z side


def test_spherical_derivatives_match_finite_differences():
    r = 1.7
    u = RNG.uniform(0.01, 0.99, 200)
    v = RNG.uniform(0.02, 0.98, 200)

    def point(u, v):  # the documented parameterisation
        phi, theta = 2 * np.pi * u, np.pi * (1 - v)
        return r * np.stack([np.sin(theta) * np.cos(phi), np.cos(theta), -np.sin(theta) * np.sin(phi)], axis=1)

    p = point(u, v)
    uv, pu, pv = spherical(p)
    assert np.allclose(uv, np.stack([u, v], axis=1), atol=1e-12)
    h = 1e-6
    assert np.allclose(pu, (point(u + h, v) - point(u - h, v)) / (2 * h), atol=1e-6)
    assert np.allclose(pv, (point(u, v + h) - point(u, v - h)) / (2 * h), atol=1e-6)
    # tangent to the sphere, and Pu x Pv points outward
    assert np.allclose(np.einsum("ij,ij->i", pu, p), 0, atol=1e-9)
    assert np.allclose(np.einsum("ij,ij->i", pv, p), 0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", np.cross(pu, pv), p) > 0)


def test_spherical_finite_at_poles_and_centre():
    uv, pu, pv = spherical(np.array([[0, 3.0, 0], [0, -3.0, 0], [0, 0, 0], [np.nan, 1, 0]]))
    for a in (uv, pu, pv):
        assert np.all(np.isfinite(a))
    assert np.allclose(pu[:2], 0)
    assert np.allclose(np.linalg.norm(pv[:2], axis=1), np.pi * 3.0)
    assert np.allclose(pv[:2] @ np.array([0, 1.0, 0]), 0)  # tangent at the poles


def test_cylindrical():
    pts = np.array([[2.0, 0.3, 0], [0, -1.5, -2.0], [-2.0, 7, 0]])
    uv, pu, pv = cylindrical(pts)
    assert np.allclose(uv, [[0, 0.3], [0.25, -1.5], [0.5, 7]])
    assert np.allclose(pv, [[0, 1, 0]] * 3)
    radial = pts * [1, 0, 1]
    assert np.allclose(np.einsum("ij,ij->i", pu, radial), 0)
    assert np.all(np.einsum("ij,ij->i", np.cross(pu, pv), radial) > 0)
    assert np.allclose(np.linalg.norm(pu, axis=1), 2 * np.pi * 2.0)  # arc length per unit u
    assert np.all(np.isfinite(cylindrical(np.zeros((1, 3)))[0]))


def test_planar_orthonormal_and_skewed_axes():
    p = RNG.normal(size=(50, 3))
    uv, pu, pv = planar(p, (1.0, 0, 0), (0, 0, -1.0))
    assert np.allclose(uv, np.stack([p[:, 0], -p[:, 2]], axis=1))
    assert np.allclose(pu, [[1, 0, 0]] * 50) and np.allclose(pv, [[0, 0, -1]] * 50)
    # skewed, scaled axes: moving by dpdu changes u by 1 and v by 0
    au, av = np.array([2.0, 0, 0]), np.array([1.0, 1.0, 0])
    uv, pu, pv = planar(p, au, av)
    uv2, _, _ = planar(p + pu, au, av)
    assert np.allclose(uv2 - uv, [[1, 0]] * 50)
    uv3, _, _ = planar(p + pv, au, av)
    assert np.allclose(uv3 - uv, [[0, 1]] * 50)
    # degenerate axes: finite
    assert np.all(np.isfinite(planar(p, au, 2 * au)[1]))


def test_plane_axes():
    for n in ([0, 1.0, 0], [0, 0, -2.0], [1.0, 1.0, 0.3], [1.0, 0, 0]):
        au, av = plane_axes(n)
        nn = np.asarray(n) / np.linalg.norm(n)
        assert np.allclose(np.cross(au, av), nn)
        assert abs(au @ av) < 1e-12
    au, av = plane_axes([0, 1.0, 0])
    assert np.allclose(au, [1, 0, 0]) and np.allclose(av, [0, 0, -1])
