"""Texture-coordinate mappings for analytic shapes: spherical, cylindrical, planar.

All functions take points relative to the shape (``p_local`` (n, 3) float64, e.g.
``hit - centre``) and return ``(uv (n, 2), dpdu (n, 3), dpdv (n, 3))`` with
analytic derivatives, in the same space as ``p_local``.  Nothing is ever NaN.

Spherical (pole on +y, seam at +x)
    ``u = phi / 2 pi`` with ``phi = atan2(-z, x)`` in [0, 2 pi): the azimuth
    increasing counter-clockwise *seen from above* (from +y looking down), so
    +x -> u = 0, -z -> u = 0.25, -x -> u = 0.5, +z -> u = 0.75.
    ``v = 1 - theta / pi`` with theta the polar angle from +y: the -y pole is
    v = 0, the equator v = 0.5, the +y pole v = 1.  With the ``image`` texture
    convention (uv (0, 0) = the image's bottom-left) an equirectangular map
    appears upright, north up, its left edge at +x.
    ``dpdu = 2 pi (z, 0, -x)``, ``dpdv = pi (-x y / rho, rho, -z y / rho)``
    (rho = sqrt(x^2 + z^2)); ``dpdu x dpdv`` points outward.  At the poles
    (rho = 0) dpdu is 0 and dpdv is the phi = 0 limit ``pi r (-/+1, 0, 0)``; at
    the centre (r = 0) uv = (0, 0.5) and both derivatives are 0.
Cylindrical (axis y)
    ``u`` as for the sphere, ``v = y`` (object units along the axis),
    ``dpdu = 2 pi (z, 0, -x)``, ``dpdv = (0, 1, 0)``; ``dpdu x dpdv`` points away
    from the axis.  On the axis u = 0.
Planar
    ``u = p . axis_u``, ``v = p . axis_v``; dpdu, dpdv are the dual basis of
    (axis_u, axis_v) in their plane (equal to the axes when those are
    orthonormal).  :func:`plane_axes` returns an orthonormal pair for a plane
    normal with ``axis_u x axis_v = normal``.
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def _pts(p) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {p.shape}")
    return np.where(np.isfinite(p), p, 0.0)


def _azimuth_u(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    phi = np.arctan2(-z, x)
    u = np.where(phi < 0.0, phi + TWO_PI, phi) / TWO_PI
    return np.where(u >= 1.0, 0.0, u)  # phi just below 0 can round to exactly 2 pi


def spherical(p_local) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spherical uv of points relative to a sphere's centre; see the module docstring."""
    p = _pts(p_local)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r = np.sqrt(x * x + y * y + z * z)
    rho = np.sqrt(x * x + z * z)
    rs = np.where(r > 0.0, r, 1.0)
    cos_t = np.clip(y / rs, -1.0, 1.0)
    theta = np.arccos(cos_t)
    u = _azimuth_u(x, z)
    v = np.where(r > 0.0, 1.0 - theta / np.pi, 0.5)
    uv = np.stack([u, v], axis=1)
    dpdu = TWO_PI * np.stack([z, np.zeros_like(x), -x], axis=1)
    pole = rho <= 1e-300
    rhos = np.where(pole, 1.0, rho)
    # away from the poles: pi (-x y / rho, rho, -z y / rho); at a pole the phi = 0 limit pi r (-cos(theta), 0, 0)
    dx = np.where(pole, -r * cos_t, -x * y / rhos)
    dz = np.where(pole, 0.0, -z * y / rhos)
    dpdv = np.pi * np.stack([dx, np.where(pole, 0.0, rho), dz], axis=1)
    return uv, dpdu, dpdv


def cylindrical(p_local) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cylindrical uv (axis y) of points relative to a point on the axis; see the module docstring."""
    p = _pts(p_local)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    u = _azimuth_u(x, z)
    uv = np.stack([u, y], axis=1)
    dpdu = TWO_PI * np.stack([z, np.zeros_like(x), -x], axis=1)
    dpdv = np.tile([0.0, 1.0, 0.0], (p.shape[0], 1))
    return uv, dpdu, dpdv


def plane_axes(normal) -> tuple[np.ndarray, np.ndarray]:
    """Return an orthonormal (axis_u, axis_v), each (3,), with axis_u x axis_v = normalize(normal).

    For a normal along +y this is axis_u = +x, axis_v = -z (a floor seen from above
    has u to the right and v away from a camera looking down -z).
    """
    n = np.asarray(normal, dtype=np.float64)
    ln = np.linalg.norm(n)
    n = n / ln if ln > 0 and np.isfinite(ln) else np.array([0.0, 1.0, 0.0])
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    a_v = np.cross(n, ref)
    a_v /= np.linalg.norm(a_v)
    a_u = np.cross(a_v, n)
    return a_u, a_v


def planar(p_local, axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planar uv: u = p . axis_u, v = p . axis_v (axes (3,) or (n, 3)); see the module docstring."""
    p = _pts(p_local)
    n = p.shape[0]
    au = np.broadcast_to(np.asarray(axis_u, dtype=np.float64), (n, 3))
    av = np.broadcast_to(np.asarray(axis_v, dtype=np.float64), (n, 3))
    uv = np.stack([np.einsum("ij,ij->i", p, au), np.einsum("ij,ij->i", p, av)], axis=1)
    # dual basis: e_u . au = 1, e_u . av = 0, e_u in span(au, av) (likewise e_v)
    g11 = np.einsum("ij,ij->i", au, au)
    g12 = np.einsum("ij,ij->i", au, av)
    g22 = np.einsum("ij,ij->i", av, av)
    det = g11 * g22 - g12 * g12
    ok = det > 1e-12 * np.maximum(g11 * g22, 1e-300)
    dets = np.where(ok, det, 1.0)
    e_u = np.where(ok[:, None], (g22 / dets)[:, None] * au - (g12 / dets)[:, None] * av,
                   au / np.where(g11 > 0, g11, 1.0)[:, None])
    e_v = np.where(ok[:, None], (g11 / dets)[:, None] * av - (g12 / dets)[:, None] * au,
                   np.zeros((n, 3)))
    return uv, np.ascontiguousarray(e_u), np.ascontiguousarray(e_v)
