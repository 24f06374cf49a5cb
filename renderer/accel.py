"""Ray-scene intersection: Embree for triangles, analytic float64 spheres, planes and boxes.

One closest-hit answer for a batch of rays (`Accelerator.intersect`) and one
any-hit answer for shadow rays (`Accelerator.occluded`).  Analytic primitives
are intersected by numba kernels in float64 (the stable sphere test of Ray
Tracing Gems ch. 7); triangles go to Embree in float32 *relative to the centre
of the triangles' bounding box*, so precision depends on the mesh's size and not
on its distance from the origin.  Triangle hit points are recomputed in float64
from Embree's barycentrics.

A scene with at most ``SMALL_MESH`` triangles (a quad, a ground triangle, a cube)
skips Embree: a numba kernel tests every triangle in float64 (Moller-Trumbore,
:func:`renderer.accel_kernels.intersect_triangles`), with the same barycentric
margin and float64 distance as the Embree path.  Each embreex call costs a fixed
amount per ray (float32 copies of the rays, its own ray loop, the result arrays),
as much as brute force over about 16 triangles of coherent camera and shadow
rays, so below that the brute-force kernel is the faster path (the seed scenes
`classic` and `demo` have one and four triangles).

Every hit carries an absolute error bound `err` for its hit point; the single
ray-offset policy (`spawn_origin`) moves a new ray's origin by that bound along
the geometric normal, to the side the new ray leaves on.

The numba kernels live in :mod:`renderer.accel_kernels`, imported on the first
analytic query: a scene with nothing to intersect never imports numba.  The
kernels stay importable from here (``from renderer.accel import sphere_interval``).
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np

from .wavefront import BOX, MISS, PLANE, SPHERE, TRIANGLE, Hit  # noqa: F401  (kinds re-exported)

# Relative hit-point error bounds of the float64 analytic intersectors (about 10^4 ulps).
ANALYTIC_REL_ERR = 1e-12
# Relative error bound of triangle hits (float32 geometry in Embree, ~16 ulps of float32).
TRIANGLE_REL_ERR = 1e-6
# Largest distance a ray can travel.
T_INF = 1e300
# Most triangles intersected by brute force in numba instead of Embree (see the module docstring).
SMALL_MESH = 16

_EMBREE_STARTED = False  # has this process built an Embree scene (started Embree's TBB threads)?


def embree_started() -> bool:
    """Return whether this process has built an Embree scene (then forking it is not safe for Embree)."""
    return _EMBREE_STARTED


_KERNELS = ("intersect_analytic", "occluded_analytic", "intersect_triangles", "occluded_triangles",
            "sphere_interval", "box_interval")


def __getattr__(name: str):
    # Return a numba kernel of renderer.accel_kernels, importing (and so loading numba) on first use.
    if name in _KERNELS:
        from . import accel_kernels

        return getattr(accel_kernels, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")



# --------------------------------------------------------------------------- the accelerator


class AnalyticTable(NamedTuple):
    """The analytic primitives as the intersection kernels take them (float64): sph_c (ns, 3), sph_r (ns,),
    pl_p, pl_n (np, 3) point and unit normal, box_min, box_max (nb, 3)."""

    sph_c: np.ndarray
    sph_r: np.ndarray
    pl_p: np.ndarray
    pl_n: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray


class MeshTable(NamedTuple):
    """The triangles as `accel_kernels.embree_hits` takes them: vertices (nv, 3) float64, triangles (nt, 3)
    int64, margin (nt,) float64 (the barycentric margin of each triangle)."""

    vertices: np.ndarray
    triangles: np.ndarray
    margin: np.ndarray


class Accelerator:
    """Closest-hit and any-hit queries over a compiled scene's primitives.

    Parameters
    ----------
    spheres_c : (ns, 3) float64, spheres_r : (ns,) float64
    planes_p : (np, 3) float64, planes_n : (np, 3) float64 unit normals
    boxes_min, boxes_max : (nb, 3) float64
    tri_vertices : (nv, 3) float64, tri_indices : (nt, 3) int64
    """

    def __init__(self, spheres_c, spheres_r, planes_p, planes_n, boxes_min, boxes_max, tri_vertices, tri_indices):
        self.sph_c = np.ascontiguousarray(spheres_c, np.float64).reshape(-1, 3)
        self.sph_r = np.ascontiguousarray(spheres_r, np.float64).reshape(-1)
        self.pl_p = np.ascontiguousarray(planes_p, np.float64).reshape(-1, 3)
        self.pl_n = np.ascontiguousarray(planes_n, np.float64).reshape(-1, 3)
        self.box_min = np.ascontiguousarray(boxes_min, np.float64).reshape(-1, 3)
        self.box_max = np.ascontiguousarray(boxes_max, np.float64).reshape(-1, 3)
        self.vertices = np.ascontiguousarray(tri_vertices, np.float64).reshape(-1, 3)
        self.triangles = np.ascontiguousarray(tri_indices, np.int64).reshape(-1, 3)
        self.has_analytic = bool(len(self.sph_r) or len(self.pl_n) or len(self.box_min))
        self.has_triangles = len(self.triangles) > 0
        self._embree = None
        self.embree_builds = 0
        # brute force in numba instead of Embree (a setting per accelerator, so tests can compare both paths)
        self.small_mesh = 0 < len(self.triangles) <= SMALL_MESH
        if self.has_triangles:
            lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
            self.centre = (lo + hi) * 0.5
            self.tri_err, self.tri_margin = _triangle_bounds(self.vertices, self.triangles, self.centre)
        else:
            self.centre = np.zeros(3)
            self.tri_err = np.zeros(0)
            self.tri_margin = np.zeros(0)
        self._tri_corners = None

    @property
    def tri_corners(self) -> np.ndarray:
        """(nt, 9) float64: corner 0, edge 0->1, edge 0->2 of each triangle, the brute-force kernels' input; made on
        first use (Embree's path never reads it: 72 bytes a triangle a large mesh does not hold)."""
        if self._tri_corners is None:
            V = self.vertices[self.triangles]
            self._tri_corners = np.ascontiguousarray(np.concatenate([V[:, 0], V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]],
                                                                    1)).reshape(-1, 9)
        return self._tri_corners

    @property
    def analytic(self) -> AnalyticTable:
        """The analytic primitives as the kernels take them."""
        return AnalyticTable(self.sph_c, self.sph_r, self.pl_p, self.pl_n, self.box_min, self.box_max)

    @property
    def uses_embree(self) -> bool:
        """Whether triangle queries go to Embree (a mesh too big for the brute-force kernels)."""
        return self.has_triangles and not self.small_mesh

    # Embree scenes cannot be pickled: build lazily, once per process.
    def embree(self):
        """Return the Embree scene, building it on first use."""
        global _EMBREE_STARTED
        if self._embree is None:
            _EMBREE_STARTED = True
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            scene = rtcore_scene.EmbreeScene()
            v32 = np.ascontiguousarray(self.vertices - self.centre, dtype=np.float32)
            TriangleMesh(scene, v32, np.ascontiguousarray(self.triangles, dtype=np.int32))
            self._embree = scene
            self.embree_builds += 1
        return self._embree

    def forget_embree(self) -> None:
        """Drop the Embree scene (one inherited from a parent process), so the next query builds its own."""
        self._embree = None

    def without_triangles(self) -> "Accelerator":
        """Return a shallow copy that ignores the triangles (queries never reach Embree)."""
        acc = copy.copy(self)
        acc.has_triangles = False
        acc._embree = None
        return acc

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_embree"] = None
        return state

    def intersect(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray | None = None) -> Hit:
        """Return the closest hits of rays (o (n,3), unit d (n,3)) with 0 < t < tmax."""
        n = len(o)
        t = np.full(n, T_INF) if tmax is None else np.array(tmax, np.float64, copy=True)
        kind = np.full(n, MISS, np.int8)
        prim = np.full(n, -1, np.int64)
        face = np.full(n, -1, np.int8)
        u = np.zeros(n)
        v = np.zeros(n)
        hit = Hit(t, kind, prim, u, v, face)
        if n == 0:
            return hit
        if self.small_mesh:  # (implies triangles)
            from .accel_kernels import intersect_triangles

            intersect_triangles(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64),
                                self.tri_corners, self.tri_margin, t, kind, prim, u, v)
        elif self.has_triangles:
            from .accel_kernels import embree_hits

            o = np.ascontiguousarray(o, np.float64)
            d = np.ascontiguousarray(d, np.float64)
            res = self.embree().run(*self._embree_rays(o, d, t), output=1)
            embree_hits(np.ascontiguousarray(res["primID"], np.int32), np.ascontiguousarray(res["u"], np.float32),
                        np.ascontiguousarray(res["v"], np.float32), o, d,
                        MeshTable(self.vertices, self.triangles, self.tri_margin), hit)
        if self.has_analytic:
            from .accel_kernels import intersect_analytic

            intersect_analytic(np.ascontiguousarray(o), np.ascontiguousarray(d), self.analytic, hit)
        return hit

    def occluded(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """Return (n,) bool: does anything lie on the ray with 0 < t < tmax?"""
        n = len(o)
        out = np.zeros(n, bool)
        if n == 0:
            return out
        if self.small_mesh:  # (implies triangles)
            from .accel_kernels import occluded_triangles

            occluded_triangles(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64),
                               np.ascontiguousarray(tmax, np.float64), self.tri_corners, self.tri_margin, out)
        elif self.has_triangles:
            o32, d32, dists = self._embree_rays(o, d, tmax)
            out |= self.embree().run(o32, d32, dists=dists, query="OCCLUDED") >= 0
        if self.has_analytic:
            from .accel_kernels import occluded_analytic

            occluded_analytic(np.ascontiguousarray(o), np.ascontiguousarray(d), np.ascontiguousarray(tmax, np.float64),
                              self.analytic, out)
        return out

    def _embree_rays(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray):
        # Return Embree's float32 rays (origins relative to the meshes' centre, directions, distances <= 3e37).
        from .accel_kernels import embree_rays

        n = len(o)
        o32, d32, t32 = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.float32)
        embree_rays(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64),
                    np.ascontiguousarray(tmax, np.float64), self.centre, o32, d32, t32)
        return o32, d32, t32

    def triangle_point(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return (n,3) float64 points at barycentrics (u, v) of triangles `tri`."""
        idx = self.triangles[tri]
        v0, v1, v2 = self.vertices[idx[:, 0]], self.vertices[idx[:, 1]], self.vertices[idx[:, 2]]
        w = 1.0 - u - v
        return v0 * w[:, None] + v1 * u[:, None] + v2 * v[:, None]


def _triangle_bounds(vertices: np.ndarray, triangles: np.ndarray, centre: np.ndarray,
                     chunk: int = 1 << 18) -> tuple[np.ndarray, np.ndarray]:
    """Return (tri_err, tri_margin), (nt,) float64 each: every triangle's hit-point error bound and barycentric
    margin, computed a chunk of triangles at a time (the corners of all of them at once are 72 bytes a triangle)."""
    nt = len(triangles)
    err, margin = np.empty(nt), np.empty(nt)
    rel = np.abs(vertices - centre).max(axis=1)
    for at in range(0, nt, chunk):
        t = triangles[at:at + chunk]
        e = TRIANGLE_REL_ERR * rel[t].max(axis=1) + 1e-300
        # Barycentric margin worth tri_err in world space (tri_err / smallest altitude).  For slivers thinner than
        # 1/16 of their longest edge it is capped at 16 tri_err / longest, so clamping moves a hit by at most ~50
        # tri_err along its triangle (never off its plane); zero-area triangles get 1/3.
        V = vertices[t]
        area2 = np.linalg.norm(np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]), axis=1)
        longest = np.linalg.norm(V - np.roll(V, 1, axis=1), axis=2).max(axis=1)
        with np.errstate(over="ignore"):
            m = np.minimum(e * longest / np.maximum(area2, 1e-300), 16.0 * e / np.maximum(longest, 1e-300))
        err[at:at + chunk] = e
        margin[at:at + chunk] = np.minimum(m, 1.0 / 3.0)
    return err, margin


def spawn_origin(p: np.ndarray, ng: np.ndarray, err: np.ndarray, d_new: np.ndarray) -> np.ndarray:
    """Return ray origins moved off the surface: p + ng * err * sign(ng . d_new)  (the one offset policy)."""
    side = np.where(np.einsum("ij,ij->i", ng, d_new) >= 0.0, 1.0, -1.0)
    return p + ng * (err * side)[:, None]


def warm_kernels() -> None:
    """Compile (or load from cache) the analytic numba kernels so a first tile pays no compile time."""
    from .accel_kernels import box_interval, sphere_interval

    acc = Accelerator(np.zeros((1, 3)), np.ones(1), np.zeros((1, 3)), np.array([[0, 1.0, 0]]),
                      np.zeros((1, 3)) - 3, np.zeros((1, 3)) - 2, np.zeros((0, 3)), np.zeros((0, 3)))
    o = np.array([[0.0, 0.0, 5.0]])
    d = np.array([[0.0, 0.0, -1.0]])
    acc.intersect(o, d)
    acc.occluded(o, d, np.array([10.0]))
    tri = Accelerator(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)),
                      np.zeros((0, 3)), np.array([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    tri.intersect(o, d)
    tri.occluded(o, d, np.array([10.0]))
    sphere_interval(o, d, np.zeros(3), 1.0, np.zeros(1), np.ones(1) * 10)
    box_interval(o, d, np.zeros(3) - 1, np.ones(3), np.zeros(1), np.ones(1) * 10)
