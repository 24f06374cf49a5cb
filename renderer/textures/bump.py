"""Bump mapping: triangle dP/du, dP/dv (Mogenet) and Blinn's (1978) perturbed normal.

All functions are vectorised over n hits ((n, 3) / (n, 2) / (n,) float64 arrays)
and never return NaN or inf, whatever the input (zero-length vectors,
degenerate triangles, non-finite heights).

Triangle derivatives (Emmanuel Mogenet, comp.graphics.algorithms): with edges
``e1 = p1 - p0``, ``e2 = p2 - p0`` and uv deltas ``(du1, dv1) = uv1 - uv0``,
``(du2, dv2) = uv2 - uv0``, the plane P(u, v) through the triangle satisfies
``e1 = du1 Pu + dv1 Pv`` and ``e2 = du2 Pu + dv2 Pv``; solving the 2x2 system::

    Pu = ( dv2 e1 - dv1 e2) / det,   Pv = (-du2 e1 + du1 e2) / det,   det = du1 dv2 - dv1 du2

When the uv triangle is degenerate (|det| tiny relative to the uv edge lengths,
or non-finite) an orthonormal tangent frame (t, b) around the geometric normal
with ``t x b = normalize(e1 x e2)`` is returned instead (Duff et al. 2017; for a
zero-area triangle the normal is +z).

Blinn's normal (exactly the classic formulation, docs/origins.md): with N = Pu x Pv::

    N' = N + (h_u (N x Pv) - h_v (N x Pu)) / |N|,  normalised, oriented to the side of n

where h_u, h_v are the height derivatives times `scale`.  Two documented
refinements, both no-ops for a flat triangle whose n is its geometric normal:

* ``project=True`` (default) first projects Pu and Pv onto the plane
  perpendicular to n, so on a smooth-shaded mesh the bump perturbs the
  interpolated normal instead of snapping back to the facet normal.
* If Pu x Pv points away from n (mirrored uvs) the heights are negated, so a
  brighter texel is always a bump *towards* n, never a dent.

If N is zero (a sphere's pole, zero derivatives) the normalised n is returned; if
n is zero too, +z.
"""

from __future__ import annotations

import numpy as np


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def _finite(a):
    return np.where(np.isfinite(a), a, 0.0)


def _normalize(v, fallback):
    ln = np.linalg.norm(v, axis=1)
    ok = (ln > 1e-300) & np.isfinite(ln)
    out = v / np.where(ok, ln, 1.0)[:, None]
    return np.where(ok[:, None], out, fallback), ok


def orthonormal_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return unit (t, b) with t x b = n for unit normals n (n, 3) (Duff et al. 2017, branchless)."""
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    sign = np.where(nz >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    t = np.stack([1.0 + sign * nx * nx * a, sign * b, -sign * nx], axis=1)
    bb = np.stack([b, sign + ny * ny * a, -ny], axis=1)
    return t, bb


def triangle_derivatives(p0, p1, p2, uv0, uv1, uv2) -> tuple[np.ndarray, np.ndarray]:
    """Return (dpdu, dpdv), each (n, 3), of triangles (p (n,3), uv (n,2)) by Mogenet's 2x2 solve."""
    p0, p1, p2 = (_finite(np.asarray(a, dtype=np.float64).reshape(-1, 3)) for a in (p0, p1, p2))
    uv0, uv1, uv2 = (_finite(np.asarray(a, dtype=np.float64).reshape(-1, 2)) for a in (uv0, uv1, uv2))
    e1 = p1 - p0
    e2 = p2 - p0
    d1 = uv1 - uv0
    d2 = uv2 - uv0
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    scale = np.einsum("ij,ij->i", d1, d1) + np.einsum("ij,ij->i", d2, d2)
    ok = np.isfinite(det) & (np.abs(det) > 1e-10 * scale) & (scale > 0)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    dpdu = (d2[:, 1:2] * e1 - d1[:, 1:2] * e2) * inv[:, None]
    dpdv = (-d2[:, 0:1] * e1 + d1[:, 0:1] * e2) * inv[:, None]
    ok &= np.all(np.isfinite(dpdu), axis=1) & np.all(np.isfinite(dpdv), axis=1)
    if not np.all(ok):
        ng, _ = _normalize(np.cross(e1, e2), np.array([0.0, 0.0, 1.0]))
        t, b = orthonormal_frame(ng)
        dpdu = np.where(ok[:, None], dpdu, t)
        dpdv = np.where(ok[:, None], dpdv, b)
    return dpdu, dpdv


def blinn_normal(n, dpdu, dpdv, h_u, h_v, scale=1.0, project: bool = True) -> np.ndarray:
    """Return the unit bump-mapped normal (n, 3) by Blinn (1978); see the module docstring."""
    nrm = _finite(np.asarray(n, dtype=np.float64).reshape(-1, 3))
    k = nrm.shape[0]
    pu = _finite(np.broadcast_to(np.asarray(dpdu, dtype=np.float64), (k, 3)))
    pv = _finite(np.broadcast_to(np.asarray(dpdv, dtype=np.float64), (k, 3)))
    s = _finite(np.broadcast_to(np.asarray(scale, dtype=np.float64), (k,)))
    # |slope| is capped at 1e100 (a 90-degree tilt in double precision) so nothing overflows
    hu = np.clip(_finite(np.broadcast_to(np.asarray(h_u, dtype=np.float64), (k,))), -1e100, 1e100) * np.clip(s, -1e3, 1e3)
    hv = np.clip(_finite(np.broadcast_to(np.asarray(h_v, dtype=np.float64), (k,))), -1e100, 1e100) * np.clip(s, -1e3, 1e3)
    zplus = np.array([0.0, 0.0, 1.0])
    n_hat, n_ok = _normalize(nrm, zplus)
    if project:
        pu = np.where(n_ok[:, None], pu - _dot(pu, n_hat)[:, None] * n_hat, pu)
        pv = np.where(n_ok[:, None], pv - _dot(pv, n_hat)[:, None] * n_hat, pv)
    big_n = np.cross(pu, pv)
    ln = np.linalg.norm(big_n, axis=1)
    n_good = (ln > 1e-300) & np.isfinite(ln)
    side = np.where(n_ok & (_dot(big_n, n_hat) < 0.0), -1.0, 1.0)
    lns = np.where(n_good, ln, 1.0)
    d = (hu[:, None] * np.cross(big_n, pv) - hv[:, None] * np.cross(big_n, pu)) / lns[:, None]
    # normalise N first (N' / |N| has the same direction) so large |N| cannot overflow
    nprime = big_n / lns[:, None] + side[:, None] * d / lns[:, None]
    out, ok = _normalize(nprime, zplus)
    # unit result; orient to n's side
    flip = n_ok & (_dot(out, n_hat) < 0.0)
    out = np.where(flip[:, None], -out, out)
    good = n_good & ok
    if not np.all(good):
        fallback, _ = _normalize(np.where(n_ok[:, None], n_hat, big_n), zplus)
        out = np.where(good[:, None], out, fallback)
    return out


def bound_shading_normal(ns, ng, wo, cos_min: float = 0.01) -> np.ndarray:
    """Bend shading normals so the mirror reflection of the view direction stays above the surface.

    ns: shading (bumped / interpolated) normals, ng: geometric normals, wo: unit
    directions from the hit towards the viewer (minus the ray direction), all (n, 3).
    Iray-style (Keller et al. 2017).  Guarantees, per hit, for the returned unit ns':

    * ns' is on the viewer's side of the geometric surface: ``ns' . ng_f > 0`` where
      ng_f is ng flipped towards wo;
    * the mirror direction ``reflect(wo, ns')`` leaves the surface:
      ``reflect(wo, ns') . ng_f >= cos_min`` (up to rounding), so no reflected or
      glossy-centre ray starts into the object and the ``N.V`` side is consistent;
    * ns' = normalize(ns) wherever ns already satisfies both;
    * finite for zero / non-finite inputs (falls back to ng_f, then +z).
    """
    zplus = np.array([0.0, 0.0, 1.0])
    ns = _finite(np.asarray(ns, dtype=np.float64).reshape(-1, 3))
    k = ns.shape[0]
    ng = _finite(np.broadcast_to(np.asarray(ng, dtype=np.float64), (k, 3)))
    wo = _finite(np.broadcast_to(np.asarray(wo, dtype=np.float64), (k, 3)))
    g, _ = _normalize(ng, zplus)
    w, w_ok = _normalize(wo, g)
    g = np.where((_dot(g, w) < 0.0)[:, None], -g, g)
    s, _ = _normalize(ns, g)
    s = np.where((_dot(s, g) < 0.0)[:, None], -s, s)
    r = 2.0 * _dot(w, s)[:, None] * s - w
    bad = _dot(r, g) < cos_min
    if not np.any(bad):
        return s
    # target reflection r' = tangent part of r, raised to elevation cos_min; ns' = half vector of (wo, r')
    rt = r - _dot(r, g)[:, None] * g
    wt = w - _dot(w, g)[:, None] * g
    t_dir, t_ok = _normalize(rt, np.zeros(3))
    t_alt, _ = _normalize(-wt, np.zeros(3))
    t_dir = np.where(t_ok[:, None], t_dir, t_alt)
    c = float(np.clip(cos_min, 0.0, 1.0))
    r2 = t_dir * np.sqrt(1.0 - c * c) + c * g
    h, h_ok = _normalize(w + r2, g)
    fixed = np.where(h_ok[:, None], h, g)
    return np.where(bad[:, None], fixed, s)


def terminator_factor(ns, ng, wi) -> np.ndarray:
    """Return the shadowing factor (n,) in [0, 1] of Chiang et al. 2019 ("Taming the Shadow Terminator").

    Multiply a light's contribution at a bump-mapped hit by it: with ns the bumped
    normal, ng the geometric normal (flipped to ns's side) and wi the unit direction
    towards the light, ``G = min(1, (ng.wi) / ((ns.wi)(ns.ng)))`` smoothed to
    ``-G^3 + G^2 + G``.  It is 1 when ns = ng, 0 when the light is below the
    geometric surface or behind ns, and fades the hard terminator line that a
    bumped normal produces where the true surface turns away from the light.
    """
    zplus = np.array([0.0, 0.0, 1.0])
    ns = _finite(np.asarray(ns, dtype=np.float64).reshape(-1, 3))
    k = ns.shape[0]
    s, _ = _normalize(ns, zplus)
    g, _ = _normalize(_finite(np.broadcast_to(np.asarray(ng, dtype=np.float64), (k, 3))), s)
    g = np.where((_dot(g, s) < 0.0)[:, None], -g, g)
    w, _ = _normalize(_finite(np.broadcast_to(np.asarray(wi, dtype=np.float64), (k, 3))), np.zeros(3))
    cg = _dot(g, w)
    cs = _dot(s, w)
    csg = _dot(s, g)
    denom = cs * csg
    ok = (cg > 0.0) & (cs > 0.0) & (denom > 1e-300)
    big = np.where(ok, np.minimum(1.0, cg / np.where(ok, denom, 1.0)), 0.0)
    return np.clip(-big ** 3 + big ** 2 + big, 0.0, 1.0)
