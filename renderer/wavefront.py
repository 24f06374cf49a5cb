"""The wavefront's struct-of-array records: rays in flight, their hits, surface and shading records.

A leaf module (numpy only): every stage (``accel``, ``integrator``, ``surface``,
``volumes``) reads and returns these types, none imports another stage for them.

The records the kernels read are NamedTuples (`Rays`, `Hit`, `Surface`, `Shading`): numba
takes one as a single argument (a tuple of arrays, unboxed field by field, in the JIT and in
the compiled module alike), so a kernel's signature names records, not their arrays.
`RayQueue` stays a mutable dataclass (the integrator replaces its fields as a path goes
on); `RayQueue.record` is its kernel view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

# Primitive kinds of a hit record.
MISS, SPHERE, PLANE, BOX, TRIANGLE = -1, 0, 1, 2, 3
# First-hit AOVs the integrator can record, with the EXR channel names they are written under.
AOV_CHANNELS = {"albedo": ("albedo.R", "albedo.G", "albedo.B"), "N": ("N.X", "N.Y", "N.Z"), "Z": ("Z",), "id": ("id",)}


def miss_aovs(background, n: int) -> dict:
    """Return the first-hit AOVs of n camera rays that miss everything: the background colour (clipped to
    [0, 1]) as albedo, zero normals, infinite depth and object id -1."""
    return {"albedo": np.tile(np.clip(np.asarray(background, np.float64), 0.0, 1.0), (n, 1)),
            "N": np.zeros((n, 3)), "Z": np.full(n, np.inf), "id": np.full(n, -1, np.int64)}


@dataclass
class RayQueue:
    """n rays in flight.

    o, d : (n, 3) float64 origins and unit directions
    w : (n, 3) float64 throughput
    out : (n,) int64 index of the camera sample the radiance adds to
    key : (n,) uint64 RNG key
    depth : (n,) int64 bounces so far
    dist : (n,) float64 path length so far (texture footprints)
    li : (n,) int64 the ray's index in its pixel's low-discrepancy sequences below the first hit (its hit's
        light and lobe samples are points li of the pixel's Sobol sequences for that depth), or -1: none, its
        hit draws from the ray key's hash (a first hit takes its camera sample's index instead; None: all -1)
    fa, fn : None, or while AOVs are recorded (n, 3) and (n,) float64: the share of its camera sample's albedo
        and normal features the ray still carries (the reflect / transmit weights of the ideal mirror and glass
        bounces that led to it; 0 off such paths), see renderer.integrator.radiance
    """

    o: np.ndarray
    d: np.ndarray
    w: np.ndarray
    out: np.ndarray
    key: np.ndarray
    depth: np.ndarray
    dist: np.ndarray
    li: np.ndarray | None = None
    fa: np.ndarray | None = None
    fn: np.ndarray | None = None

    FIELDS = ("o", "d", "w", "out", "key", "depth", "dist", "li")
    OPTIONAL = ("fa", "fn")

    def __post_init__(self) -> None:
        if self.li is None:
            self.li = np.full(len(self.out), -1, np.int64)

    def __len__(self) -> int:
        return len(self.out)

    def record(self) -> "Rays":
        """Return the queue's arrays as the kernels take them (the optional feature shares left out)."""
        return Rays(self.o, self.d, self.w, self.out, self.key, self.depth, self.dist, self.li)

    @staticmethod
    def empty(n: int = 0) -> "RayQueue":
        """Return a queue with room for n rays (contents uninitialised)."""
        return RayQueue(np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty(n, np.int64),
                        np.empty(n, np.uint64), np.empty(n, np.int64), np.empty(n), np.empty(n, np.int64))

    def take(self, idx) -> "RayQueue":
        """Return the rays at `idx` (an index array, a boolean mask or a slice)."""
        return RayQueue(*(getattr(self, f)[idx] for f in self.FIELDS),
                        *(None if getattr(self, f) is None else getattr(self, f)[idx] for f in self.OPTIONAL))

    @staticmethod
    def concat(parts: list["RayQueue"]) -> "RayQueue":
        """Return one queue holding all rays of `parts`."""
        if not parts:
            return RayQueue.empty(0)
        if len(parts) == 1:
            return parts[0]
        extra = [None if any(getattr(p, f) is None for p in parts) else np.concatenate([getattr(p, f) for p in parts])
                 for f in RayQueue.OPTIONAL]
        return RayQueue(*(np.concatenate([getattr(p, f) for p in parts]) for f in RayQueue.FIELDS), *extra)


_NO_LI = np.full(0, -1, np.int64)


class Rays(NamedTuple):
    """The arrays of a RayQueue (see there) as one kernel argument (`li` may be left out by a caller whose
    kernel does not read it: the texture stage)."""

    o: np.ndarray
    d: np.ndarray
    w: np.ndarray
    out: np.ndarray
    key: np.ndarray
    depth: np.ndarray
    dist: np.ndarray
    li: np.ndarray = _NO_LI


class Hit(NamedTuple):
    """Closest hits of n rays.

    t : (n,) float64 distance (T_INF where missed)
    kind : (n,) int8 primitive kind (MISS, SPHERE, PLANE, BOX, TRIANGLE)
    prim : (n,) int64 index within its kind
    u, v : (n,) float64 triangle barycentrics
    face : (n,) int8 box face (axis * 2 + 1 on the max side)
    """

    t: np.ndarray
    kind: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    face: np.ndarray


class Surface(NamedTuple):
    """Hits of m rays.

    p : (m, 3) float64 point on the surface
    ng : (m, 3) unit geometric normal facing the incoming ray
    ns : (m, 3) unit shading normal on the same side
    front : (m,) bool, the ray arrived on the outside
    err : (m,) float64 absolute hit-point error bound (the offset policy's input)
    mat, obj : (m,) int64 material and object index
    kind, prim : (m,) primitive kind and index; u, v : (m,) float64 triangle barycentrics
    """

    p: np.ndarray
    ng: np.ndarray
    ns: np.ndarray
    front: np.ndarray
    err: np.ndarray
    mat: np.ndarray
    obj: np.ndarray
    kind: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray


class Shading(NamedTuple):
    """Material values at m hits, (m, 3) float64 each: diffuse, specular, emissive, reflect, transmit."""

    kd: np.ndarray
    ks: np.ndarray
    ke: np.ndarray
    kr: np.ndarray
    kt: np.ndarray
