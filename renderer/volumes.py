"""Volume rendering by ray marching with OVER compositing (after Levoy; docs/origins.md).

A volume is a density field f(X) inside a bounding sphere or box.  A ray crossing
it is marched from where it enters to where it leaves (or to the first surface
it hits, or from the camera when it starts inside), in steps of `step` world
units on the lattice t_k = t0 + (jitter + k) * step (a per-ray jittered offset:
no banding).  At each step

    alpha_i = 1 - (1 - clamp(density_scale * f'(X) * absorption))^(step / 0.01)

with f'(X) = max(f(X) - density_offset, 0), times 1 - (r/R)^2 with ``falloff: smooth``,

which is the classic alpha (density * 0.06, density_scale's default) at step 0.01 and composes
consistently at other step sizes.  Samples are composited front to back with the
OVER operator; since the medium's colour (its `emission`, or its material's
emissive colour, the classic tracer's choice) is constant, the accumulated
colour is ``emission * A`` with A the accumulated alpha.  Marching stops early
once A exceeds 0.995 in every channel.  What lies behind is seen with
transmittance ``1 - A`` (the classic ktrans).  Several volumes along a ray are
composited in the order the ray enters them.  Shadow rays are attenuated by the
same transmittance when the scene's `volume_shadows` is on.

A ray never takes more than MAX_STEPS steps through one volume: a chord longer
than MAX_STEPS * step is marched at chord / MAX_STEPS (same alpha law), so a
tiny step through a huge volume costs bounded time.

Empty-space skipping.  compile_volume builds a majorant grid (at most
GRID_CELLS cells per axis over the bounding box): each cell holds an upper bound
of density_scale * f' over the cell, from an interval bound of the gradient
noise on every lattice cell the (padded) cell covers in each octave's noise
space (``noise_box_bound``; octaves too fine for that use the global bound
``NOISE_BOUND``), and the largest falloff in the cell.  A cell whose bound is
0 provably contributes nothing, so the march jumps from a sample in such a
cell to the first lattice sample past the cell's exit without evaluating the
density: the image is bit-identical to the full march (same lattice, same
samples composited).  Texture-named densities are never skipped (no bound).

Shadow rays.  The transmittance toward a light is marched at SHADOW_STEP times
the volume's step, the chord divided evenly into ceil(chord / (SHADOW_STEP *
step)) steps with a per-ray jitter hashed from the ray (deterministic for any
tiling): the optical depth is then an unbiased estimate for any density and
exact for a constant one; bench/suite_volumes.py measures the error this adds
against the sampling noise (see bench/RESULTS.md, section volumes).

Secondary rays.  Rays below the first hit (reflections, refractions, lobe rays) march on their
jittered lattice at SECONDARY_STEP times the volume's step; camera rays keep the volume's step
exactly.  What a secondary ray sees of a medium is blurred by the lobe it was drawn from and
weighted by the surface's reflectance; on ``object.json`` the factor 4 halves the density
evaluations of camera and secondary rays and adds a small fraction of the sampling noise (RMSE;
bench/suite_volumes.py, bench/RESULTS.md section volumes).

Counters: ``volume_steps`` counts the lattice samples along the marched chords
(skipped ones included, so it is the work of the full march), and
``volume_density_evals`` the samples at which the density was evaluated;
``volume_shadow_steps`` / ``volume_shadow_evals`` are the shadow rays' share.

Built-in densities (constant, noise, turbulence) are marched by one numba
kernel per wavefront; a density that names a texture is marched in lock-step
over all rays with the texture's vectorised `value` (``march_numpy``, which
with the numpy noise twin is also the kernels' test oracle).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .accel import T_INF, box_interval, sphere_interval
from .jit import njit
from .powers import power, whole_exponent
from .sampling import Dim, uniform
from .textures.noise import (_GX, _GY, _GZ, LINE_COLUMNS, NEAR_LIMIT, cell_hashes, line_octave_noise, line_octave_start,
                             noise3, turbulence3)

ALPHA_STOP = 0.995  # early termination: stop marching once every channel's alpha passes this
MAX_STEPS = 100_000  # per ray and volume: a longer chord is marched in chord / MAX_STEPS steps (no hung worker)
SEED_STEP = 0.01  # the classic march step: alpha = density * 0.06 per step of this length
GRID_CELLS = 32  # most majorant-grid cells per axis (cells are at least GRID_MIN_STEPS steps wide)
GRID_MIN_STEPS = 4.0
SKIP_EMPTY = True  # jump over majorant-grid cells of zero density (False: the full march, for tests and the bench)
SHADOW_STEP = 4.0  # shadow rays march at SHADOW_STEP * step (chosen by bench/suite_volumes.py)
SECONDARY_STEP = 4.0  # rays below the first hit march at SECONDARY_STEP * step (chosen by bench/suite_volumes.py)
# Density kinds for the kernel
_CONST, _NOISE, _TURB, _TEXTURE = 0, 1, 2, 3


@dataclass
class CompiledVolume:
    """A volume ready to march.  shape: 'sphere' (center, radius) or 'box' (lo, hi).

    ``grid`` (nx, ny, nz) float64 holds an upper bound of density_scale * f' over each cell of
    the box [grid_lo, -grid_lo] (coordinates relative to ``origin``), cells of size ``cell`` (3,).
    """

    index: int
    shape: str
    center: np.ndarray
    radius: float
    lo: np.ndarray
    hi: np.ndarray
    origin: np.ndarray  # object-space origin (the shape's centre)
    emission: np.ndarray
    absorption: np.ndarray
    density_scale: float
    density_offset: float
    falloff: int
    half: np.ndarray
    step: float
    kind: int
    const: float
    perm: np.ndarray
    A: np.ndarray
    b: np.ndarray
    frequency: float
    octaves: int
    lam: float
    omega: float
    texture: Any = None
    grid: np.ndarray | None = None
    grid_lo: np.ndarray | None = None
    cell: np.ndarray | None = None

    @property
    def empty_fraction(self) -> float:
        """Return the fraction of majorant-grid cells proven empty (0 for texture densities)."""
        return float((self.grid <= 0.0).mean()) if self.grid is not None else 0.0


class VolumeDensity(NamedTuple):
    """A volume's density as the kernels take it: kind (_CONST, _NOISE, _TURB), const, the noise lattice perm,
    its transform A (3, 3), b (3,) and frequency, octaves, lam, omega (turbulence), then scale and offset
    (density_scale * (f - offset)), falloff, sphere (the falloff's shape) and half (3,) the shape's half-extent."""

    kind: int
    const: float
    perm: np.ndarray
    A: np.ndarray
    b: np.ndarray
    freq: float
    octaves: int
    lam: float
    omega: float
    scale: float
    offset: float
    falloff: int
    sphere: bool
    half: np.ndarray


class MajorantGrid(NamedTuple):
    """A volume's majorant grid (CompiledVolume.grid, grid_lo, cell) as march_kernel takes it."""

    grid: np.ndarray
    lo: np.ndarray
    cell: np.ndarray


class MarchSettings(NamedTuple):
    """How march_kernel marches: step0 the step, even (divide each chord in equal steps: shadow rays),
    absorb (3,) the absorption, alpha_stop, max_steps (per ray, float), skip (jump over empty grid cells)."""

    step0: float
    even: bool
    absorb: np.ndarray
    alpha_stop: float
    max_steps: float
    skip: bool


def density_record(vol: CompiledVolume) -> VolumeDensity:
    """Return the density of `vol` (not a texture density) as the kernels take it."""
    return VolumeDensity(vol.kind, vol.const, vol.perm, vol.A, vol.b, vol.frequency, vol.octaves, vol.lam, vol.omega,
                         vol.density_scale, vol.density_offset, vol.falloff, vol.shape == "sphere", vol.half)


def compile_volume(obj, index: int, scene, textures: list, tex_index: dict) -> CompiledVolume:
    """Return the CompiledVolume of a scene Volume model (object `index`), with its majorant grid."""
    from .textures import compile_density

    shp = obj.shape
    if shp.type == "sphere":
        center = np.array(shp.center, np.float64)
        radius = float(shp.radius)
        lo, hi = center - radius, center + radius
    else:
        lo, hi = np.array(shp.min, np.float64), np.array(shp.max, np.float64)
        center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    if obj.emission is not None:
        emission = np.array(obj.emission, np.float64)
    elif obj.material is not None:
        em = scene.materials[obj.material].emissive
        emission = np.array(em if not isinstance(em, str) else (1.0, 1.0, 1.0), np.float64)
    else:
        emission = np.ones(3)
    absorption = np.array(obj.absorption if obj.absorption is not None else (1.0, 1.0, 1.0), np.float64)
    perm = np.zeros(512, np.uint8)
    A, b = np.eye(3), np.zeros(3)
    freq, octaves, lam, omega, const = 1.0, 1, 2.0, 0.5, 0.0
    texture = None
    if isinstance(obj.density, str):
        kind = _TEXTURE
        texture = textures[tex_index[obj.density]]
    else:
        dens = compile_density(obj.density)
        if obj.density.type == "constant":
            kind, const = _CONST, float(obj.density.value)
        else:
            kind = _NOISE if obj.density.type == "noise" else _TURB
            perm, A, b, freq = dens.perm, dens.A, dens.b, dens.frequency
            if kind == _TURB:
                octaves, lam, omega = dens.octaves, dens.lam, dens.omega
    vol = CompiledVolume(index, shp.type, center, radius, lo, hi, center, emission, absorption,
                         float(obj.density_scale), float(obj.density_offset), int(obj.falloff == "smooth"),
                         np.ascontiguousarray((hi - lo) / 2 if shp.type == "box" else np.full(3, radius)),
                         float(obj.step), kind, const,
                         np.ascontiguousarray(perm, np.uint8), np.ascontiguousarray(A, np.float64),
                         np.ascontiguousarray(b, np.float64), float(freq), int(octaves), float(lam), float(omega),
                         texture)
    if kind != _TEXTURE:
        build_grid(vol)
    return vol


# --------------------------------------------------------------------------- conservative density bounds


@njit(cache=True, inline="always")
def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


@njit(cache=True, inline="always")
def _term_bounds(h, lx0, lx1, ly0, ly1, lz0, lz1, ci, cj, ck):
    # (lo, hi) of w * g.(p - corner) over the local box, for the corner (ci, cj, ck) with gradient h
    fx0, fx1 = _fade(lx0), _fade(lx1)
    fy0, fy1 = _fade(ly0), _fade(ly1)
    fz0, fz1 = _fade(lz0), _fade(lz1)
    wx0, wx1 = (fx0, fx1) if ci else (1.0 - fx1, 1.0 - fx0)  # fade is increasing on [0, 1]
    wy0, wy1 = (fy0, fy1) if cj else (1.0 - fy1, 1.0 - fy0)
    wz0, wz1 = (fz0, fz1) if ck else (1.0 - fz1, 1.0 - fz0)
    wlo = max(wx0, 0.0) * max(wy0, 0.0) * max(wz0, 0.0)
    whi = wx1 * wy1 * wz1
    h = h & 15
    gx, gy, gz = _GX[h], _GY[h], _GZ[h]
    # g.(p - corner) is linear: its range over the box is the sum of each axis' range
    dlo = min(gx * (lx0 - ci), gx * (lx1 - ci)) + min(gy * (ly0 - cj), gy * (ly1 - cj)) \
        + min(gz * (lz0 - ck), gz * (lz1 - ck))
    dhi = max(gx * (lx0 - ci), gx * (lx1 - ci)) + max(gy * (ly0 - cj), gy * (ly1 - cj)) \
        + max(gz * (lz0 - ck), gz * (lz1 - ck))
    thi = whi * dhi if dhi > 0.0 else wlo * dhi
    tlo = wlo * dlo if dlo > 0.0 else whi * dlo
    return tlo, thi


@njit(cache=True)
def noise_global_bound(sub):
    """Return a proven upper bound of |noise3| for any permutation table (the test of NOISE_BOUND).

    At a point the worst gradients give sum_i w_i max_g g.(p - corner_i); this bounds that over
    the half cell [0, 1/2]^3 (the rest follows by the gradient set's mirror symmetry) cut into
    sub^3 boxes, with every corner's worst gradient per box.
    """
    best = 0.0
    inv = 0.5 / sub
    for ix in range(sub):
        for iy in range(sub):
            for iz in range(sub):
                total = 0.0
                for c in range(8):
                    ci, cj, ck = c & 1, (c >> 1) & 1, (c >> 2) & 1
                    worst = -1e300
                    for h in range(16):
                        _, thi = _term_bounds(h, ix * inv, (ix + 1) * inv, iy * inv, (iy + 1) * inv,
                                              iz * inv, (iz + 1) * inv, ci, cj, ck)
                        worst = max(worst, thi)
                    total += worst
                best = max(best, total)
    return best


# >= noise_global_bound(NOISE_BOUND_SUB) (tests/renderer/test_volumes.py checks it); measured extremes are 1.04
NOISE_BOUND_SUB = 48
NOISE_BOUND = 1.11


@njit(cache=True)
def noise_box_bound(x0, x1, y0, y1, z0, z1, perm, nmax):
    """Return (lo, hi) bounds of noise3 over the box [x0,x1]x[y0,y1]x[z0,z1] (noise space), clipped to +-nmax.

    Boxes spanning more than two lattice cells along an axis (or non-finite) get (-nmax, nmax).
    """
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(y0) and math.isfinite(y1)
            and math.isfinite(z0) and math.isfinite(z1)):
        return -nmax, nmax
    cx0, cx1 = np.floor(x0), np.floor(x1)
    cy0, cy1 = np.floor(y0), np.floor(y1)
    cz0, cz1 = np.floor(z0), np.floor(z1)
    if cx1 - cx0 > 1.0 or cy1 - cy0 > 1.0 or cz1 - cz0 > 1.0:
        return -nmax, nmax
    lo = 1e300
    hi = -1e300
    for sx in range(int(cx1 - cx0) + 1):
        fx = cx0 + sx
        xi = int(fx - 256.0 * np.floor(fx / 256.0)) & 255
        lx0, lx1 = max(x0 - fx, 0.0), min(x1 - fx, 1.0)
        for sy in range(int(cy1 - cy0) + 1):
            fy = cy0 + sy
            yi = int(fy - 256.0 * np.floor(fy / 256.0)) & 255
            ly0, ly1 = max(y0 - fy, 0.0), min(y1 - fy, 1.0)
            for sz in range(int(cz1 - cz0) + 1):
                fz = cz0 + sz
                zi = int(fz - 256.0 * np.floor(fz / 256.0)) & 255
                lz0, lz1 = max(z0 - fz, 0.0), min(z1 - fz, 1.0)
                hashes = cell_hashes(xi, yi, zi, perm)
                s_lo = 0.0
                s_hi = 0.0
                for c in range(8):
                    ci, cj, ck = c & 1, (c >> 1) & 1, (c >> 2) & 1
                    tlo, thi = _term_bounds(hashes[c], lx0, lx1, ly0, ly1, lz0, lz1, ci, cj, ck)
                    s_lo += tlo
                    s_hi += thi
                lo = min(lo, s_lo)
                hi = max(hi, s_hi)
    return max(lo, -nmax) - 1e-12, min(hi, nmax) + 1e-12


@njit(cache=True, nrt=True)
def _grid_kernel(dens, glo, cell, nmax, out):
    # fills out (nx, ny, nz) with upper bounds of dscale * f' over each (padded) cell of the VolumeDensity `dens`
    kind, const, perm, A, b, freq, octaves, lam, omega, dscale, offset, falloff, sphere, half = dens
    nx, ny, nz = out.shape
    pad = 1e-7 * max(cell[0], cell[1], cell[2]) + 1e-12 * (abs(half[0]) + abs(half[1]) + abs(half[2]))
    q = np.empty(3)  # a cell's centre and half-extent in noise space
    qh = np.empty(3)
    for ix in range(nx):
        for iy in range(ny):
            for iz in range(nz):
                x0 = glo[0] + ix * cell[0] - pad
                x1 = glo[0] + (ix + 1) * cell[0] + pad
                y0 = glo[1] + iy * cell[1] - pad
                y1 = glo[1] + (iy + 1) * cell[1] + pad
                z0 = glo[2] + iz * cell[2] - pad
                z1 = glo[2] + (iz + 1) * cell[2] + pad
                fall = 1.0
                if falloff:
                    # the falloff is largest at the cell's point nearest the centre
                    nxp = 0.0 if x0 <= 0.0 <= x1 else min(abs(x0), abs(x1))
                    nyp = 0.0 if y0 <= 0.0 <= y1 else min(abs(y0), abs(y1))
                    nzp = 0.0 if z0 <= 0.0 <= z1 else min(abs(z0), abs(z1))
                    if sphere:
                        r2 = (nxp * nxp + nyp * nyp + nzp * nzp) / (half[0] * half[0])
                    else:
                        r2 = max(nxp / half[0], nyp / half[1], nzp / half[2]) ** 2
                    fall = max(0.0, 1.0 - r2)
                if fall == 0.0:  # the whole cell is outside the falloff: its bound is 0 whatever the noise
                    out[ix, iy, iz] = 0.0
                    continue
                if kind == 0:
                    v = const
                else:
                    cx, cy, cz = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (z0 + z1)
                    hx, hy, hz = 0.5 * (x1 - x0), 0.5 * (y1 - y0), 0.5 * (z1 - z0)
                    for r in range(3):
                        q[r] = (A[r, 0] * cx + A[r, 1] * cy + A[r, 2] * cz + b[r]) * freq
                        qh[r] = (abs(A[r, 0]) * hx + abs(A[r, 1]) * hy + abs(A[r, 2]) * hz) * freq
                        qh[r] += 1e-9 * (abs(q[r]) + qh[r] + 1.0)
                    if kind == 1:
                        _, nhi = noise_box_bound(q[0] - qh[0], q[0] + qh[0], q[1] - qh[1], q[1] + qh[1],
                                                 q[2] - qh[2], q[2] + qh[2], perm, nmax)
                        v = 0.5 * (nhi + 1.0)
                    else:
                        v = 0.0
                        f = 1.0
                        amp = 1.0
                        for _ in range(octaves):
                            nlo, nhi = noise_box_bound((q[0] - qh[0]) * f, (q[0] + qh[0]) * f,
                                                       (q[1] - qh[1]) * f, (q[1] + qh[1]) * f,
                                                       (q[2] - qh[2]) * f, (q[2] + qh[2]) * f, perm, nmax)
                            v += max(abs(nlo), abs(nhi)) * amp * (1.0 + 1e-12)
                            if v >= 1.0:  # the density is clamped to 1: more octaves cannot change the bound
                                break
                            f *= lam
                            amp *= omega
                    v = min(max(v, 0.0), 1.0)
                out[ix, iy, iz] = max(v - offset, 0.0) * fall * dscale


def build_grid(vol: CompiledVolume) -> None:
    """Set vol.grid (majorants of density_scale * f' per cell), vol.grid_lo and vol.cell."""
    ext = 2.0 * vol.half
    if vol.kind == _CONST:
        dims = (1, 1, 1)
    else:
        dims = tuple(int(min(GRID_CELLS, max(1, ext[a] // (GRID_MIN_STEPS * vol.step)))) for a in range(3))
    vol.grid_lo = np.ascontiguousarray(-vol.half, np.float64)
    vol.cell = np.ascontiguousarray(ext / np.array(dims), np.float64)
    args = (vol.kind, vol.const, vol.perm, vol.A, vol.b, vol.frequency, vol.octaves, vol.lam, vol.omega,
            vol.density_scale, vol.density_offset, vol.falloff, vol.shape == "sphere", vol.half, vol.grid_lo,
            vol.cell, NOISE_BOUND)

    def build() -> dict[str, np.ndarray]:
        grid = np.zeros(dims, np.float64)
        _grid_kernel(VolumeDensity(*args[:14]), vol.grid_lo, vol.cell, NOISE_BOUND, grid)
        return {"grid": grid}

    # the grid depends only on the volume's density and shape: kept between compiles (renderer/compilecache.py)
    from . import compilecache

    vol.grid = compilecache.get(compilecache.key("majorants", dims, *args), build)["grid"]


@njit(cache=True, inline="always")
def _noise_point(A, b, freq, x, y, z):
    # returns the density's octave-0 noise-space point (A x + b) * freq of object point (x, y, z)
    return ((A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + b[0]) * freq,
            (A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + b[1]) * freq,
            (A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + b[2]) * freq)


@njit(cache=True, inline="always")
def _density(kind, x, y, z, const, perm, A, b, freq, octaves, lam, omega):
    # returns the density f(X) in [0, 1] at object point (x, y, z), evaluated point by point
    if kind == 0:
        return const
    qx, qy, qz = _noise_point(A, b, freq, x, y, z)
    if kind == 1:
        v = 0.5 * (noise3(qx, qy, qz, perm) + 1.0)
    else:
        v = turbulence3(qx, qy, qz, perm, octaves, lam, omega)
    return min(max(v, 0.0), 1.0)


@njit(cache=True, inline="always")
def _line_density(kind, lines, k, perm, octaves, omega):
    # returns the noise density (kind 1 or 2) in [0, 1] at sample k of the ray set up in `lines`
    if kind == 1:
        v = 0.5 * (line_octave_noise(lines, 0, k, perm) + 1.0)
    else:
        v = 0.0
        a = 1.0
        for j in range(octaves):
            v += abs(line_octave_noise(lines, j, k, perm)) * a
            a *= omega
    return min(max(v, 0.0), 1.0)


@njit(cache=True, inline="always")
def _falloff(x, y, z, sphere, half):
    # 1 at the centre, 0 at the bounding shape: 1 - (r/R)^2 (box: the largest normalised axis)
    if sphere:
        r2 = (x * x + y * y + z * z) / (half[0] * half[0])
    else:
        r2 = max(abs(x) / half[0], abs(y) / half[1], abs(z) / half[2]) ** 2
    return max(0.0, 1.0 - r2)


@njit(cache=True, inline="always")
def _line_setup(dens, lines, o, d, i, base, step, m, origin):
    # Start the noise lines of ray i (renderer/textures/noise.py, "noise along a line"): the noise's octave-0
    # point at sample k is p0 + k * dp.  Return whether the ray takes them (False: the pointwise path, for
    # constant densities and for lines reaching too far from the origin, NaN included).
    if not (dens.kind == 1 or dens.kind == 2):
        return False
    A, freq, lam = dens.A, dens.freq, dens.lam
    p0x, p0y, p0z = _noise_point(A, dens.b, freq, o[i, 0] + base * d[i, 0] - origin[0],
                                 o[i, 1] + base * d[i, 1] - origin[1], o[i, 2] + base * d[i, 2] - origin[2])
    dpx = (A[0, 0] * d[i, 0] + A[0, 1] * d[i, 1] + A[0, 2] * d[i, 2]) * freq * step
    dpy = (A[1, 0] * d[i, 0] + A[1, 1] * d[i, 1] + A[1, 2] * d[i, 2]) * freq * step
    dpz = (A[2, 0] * d[i, 0] + A[2, 1] * d[i, 1] + A[2, 2] * d[i, 2]) * freq * step
    n_oct = dens.octaves if dens.kind == 2 else 1
    fmax = 1.0
    for _ in range(n_oct - 1):
        fmax *= lam
    reach = max(abs(p0x), abs(p0y), abs(p0z), abs(p0x + m * dpx), abs(p0y + m * dpy),
                abs(p0z + m * dpz)) * fmax
    line = reach < NEAR_LIMIT
    if line:
        f_oct = 1.0
        for j in range(n_oct):
            line_octave_start(lines, j, p0x * f_oct, p0y * f_oct, p0z * f_oct, dpx * f_oct,
                              dpy * f_oct, dpz * f_oct)
            f_oct *= lam
    return line


@njit(cache=True, inline="always")
def _grid_step(grid, x, y, z, t, dx, dy, dz, ray, k, t_check):
    # Look at the majorant-grid cell of the sample at t (point x, y, z; direction dx, dy, dz; ray = (base, step,
    # m)).  Return (jump, k, t_check): jump to sample k when the cell is empty, else evaluate this sample and
    # look at the grid again at or past t_check.
    base, step, m = ray
    glo, cell = grid.lo, grid.cell
    nx, ny, nz = grid.grid.shape
    gx = (x - glo[0]) / cell[0]
    gy = (y - glo[1]) / cell[1]
    gz = (z - glo[2]) / cell[2]
    if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)):
        return False, k, t_check
    ix = int(min(max(np.floor(gx), 0.0), nx - 1.0))
    iy = int(min(max(np.floor(gy), 0.0), ny - 1.0))
    iz = int(min(max(np.floor(gz), 0.0), nz - 1.0))
    # where the ray leaves this cell
    texit = math.inf
    if dx != 0.0:
        bx = glo[0] + (ix + (1 if dx > 0.0 else 0)) * cell[0]
        texit = min(texit, t + (bx - x) / dx)
    if dy != 0.0:
        by = glo[1] + (iy + (1 if dy > 0.0 else 0)) * cell[1]
        texit = min(texit, t + (by - y) / dy)
    if dz != 0.0:
        bz = glo[2] + (iz + (1 if dz > 0.0 else 0)) * cell[2]
        texit = min(texit, t + (bz - z) / dz)
    if grid.grid[ix, iy, iz] > 0.0:
        # the cell may hold density: look at the grid again once past its exit (a sample that rounding puts
        # in the next cell before then is evaluated, and if that cell is empty its density is <= 0: the same
        # alpha either way)
        return False, k, texit
    # jump to the first sample at or past where the ray leaves this empty cell
    knext = np.ceil((texit - base) / step - 1e-6)  # -1e-6: never past a sample of the next cell
    if not knext > k:  # also NaN; the ray stays in this cell forever: nothing left to add
        knext = k + 1.0 if math.isfinite(texit) else m
    return True, knext, t_check


@njit(cache=True, inline="always")
def _sample_density(dens, lines, line, k, x, y, z):
    # Return density_scale * f' at sample k (point x, y, z relative to the origin) of a ray whose noise lines
    # are set up (`line`) or not.
    kind = dens.kind
    if line:
        f = _line_density(kind, lines, k, dens.perm, dens.octaves, dens.omega) - dens.offset
    else:
        f = _density(kind, x, y, z, dens.const, dens.perm, dens.A, dens.b, dens.freq, dens.octaves, dens.lam,
                     dens.omega) - dens.offset
    if dens.falloff:
        f *= _falloff(x, y, z, dens.sphere, dens.half)
    return f * dens.scale


@njit(cache=True)
def march_kernel(o, d, seg, jitter, origin, dens, march, grid, lines, alpha_out, counts):
    """March every ray through its segment seg[i] = (t0, t1); write accumulated alpha (n,3).

    `dens`: the VolumeDensity, `march`: MarchSettings, `grid`: the MajorantGrid, `origin` (3,) the volume's
    object-space origin.  The samples are t0 + (jitter[i] + k) * step for k = 0, 1, ... while below t1
    (``even``: the chord in ceil(chord / step0) equal steps, k < that count).  With ``skip``, samples in
    majorant-grid cells of bound 0 are jumped over without evaluating the density.  Noise densities are
    evaluated along the ray's line, one row of ``lines`` (max(octaves, 1), LINE_COLUMNS) float64 scratch per
    octave (renderer/textures/noise.py, "noise along a line").  Adds (lattice samples, density evaluations) to
    counts (2,) int64; returns nothing.
    """
    step0, even, absorb, alpha_stop, max_steps, skip = march
    steps = 0
    evals = 0
    grey = absorb[0] == absorb[1] and absorb[1] == absorb[2]  # one power per sample, not three
    for i in range(o.shape[0]):
        t0 = seg[i, 0]
        t1 = seg[i, 1]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        chord = t1 - t0
        if chord > 0.0 and math.isfinite(chord):
            if even:
                m = min(max(np.ceil(chord / step0), 1.0), max_steps)
                step = chord / m
            else:
                step = max(step0, chord / max_steps)  # bounded work per ray, same alpha law at the longer step
                m = np.ceil(chord / step) + 1.0  # a bound: the loop ends at t >= t1
            expo = step / 0.01
            n_expo = whole_exponent(expo)  # a step that is a multiple of the seed's: no pow (renderer/powers.py)
            base = t0 + jitter[i] * step
            line = _line_setup(dens, lines, o, d, i, base, step, m, origin)
            k = 0.0
            t_check = -math.inf  # the march looks at the majorant grid again at or past this t
            while k < m:
                t = base + k * step
                if not even and t >= t1:
                    break
                x = o[i, 0] + t * d[i, 0] - origin[0]
                y = o[i, 1] + t * d[i, 1] - origin[1]
                z = o[i, 2] + t * d[i, 2] - origin[2]
                if skip and not t < t_check:
                    jump, k, t_check = _grid_step(grid, x, y, z, t, d[i, 0], d[i, 1], d[i, 2], (base, step, m), k,
                                                  t_check)
                    if jump:
                        continue
                f = _sample_density(dens, lines, line, k, x, y, z)
                evals += 1
                k += 1.0
                if f > 0.0:
                    ai0 = 1.0 - power(1.0 - min(f * absorb[0], 1.0), expo, n_expo)
                    if grey:
                        ai1 = ai2 = ai0
                    else:
                        ai1 = 1.0 - power(1.0 - min(f * absorb[1], 1.0), expo, n_expo)
                        ai2 = 1.0 - power(1.0 - min(f * absorb[2], 1.0), expo, n_expo)
                    a0 += (1.0 - a0) * ai0  # OVER, front to back
                    a1 += (1.0 - a1) * ai1
                    a2 += (1.0 - a2) * ai2
                    if a0 > alpha_stop and a1 > alpha_stop and a2 > alpha_stop:
                        break
            # lattice samples covered (a jump may overshoot the chord's end)
            if even:
                steps += int(min(k, m))
            else:
                steps += int(min(k, max(np.ceil((t1 - base) / step), 0.0)))
        alpha_out[i, 0] = a0
        alpha_out[i, 1] = a1
        alpha_out[i, 2] = a2
    counts[0] += steps
    counts[1] += evals


def segments(vol: CompiledVolume, o: np.ndarray, d: np.ndarray, t_hi: np.ndarray) -> np.ndarray:
    """Return (n,2) [enter, exit] of rays through the volume's bounding shape, within [0, t_hi]."""
    lo = np.zeros(len(o))
    hi = np.minimum(t_hi, T_INF)
    if vol.shape == "sphere":
        return sphere_interval(np.ascontiguousarray(o), np.ascontiguousarray(d), vol.center, vol.radius, lo, hi)
    return box_interval(np.ascontiguousarray(o), np.ascontiguousarray(d), vol.lo, vol.hi, lo, hi)


def density_numpy(vol: CompiledVolume, x: np.ndarray) -> np.ndarray:
    """Return (n,) density_scale * f' at (n, 3) points relative to the volume's origin, in numpy.

    The numpy twin of the kernel's density (noise from renderer.textures.noise.noise_numpy); a
    texture density is its texture's vectorised value.  Values <= 0 contribute nothing.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return _density_numpy(vol, x)


def _density_numpy(vol: CompiledVolume, x: np.ndarray) -> np.ndarray:
    # density_numpy without the floating-point warnings of degenerate points
    from .textures.noise import noise_numpy, turbulence_numpy

    if vol.kind == _TEXTURE:
        from .textures import TextureContext

        v = np.asarray(vol.texture.value(TextureContext.from_points(x)), np.float64)
    elif vol.kind == _CONST:
        v = np.full(len(x), vol.const)
    else:
        q = (x @ vol.A.T + vol.b) * vol.frequency
        if vol.kind == _NOISE:
            v = 0.5 * (noise_numpy(q, vol.perm) + 1.0)
        else:
            v = turbulence_numpy(q, vol.perm, vol.octaves, vol.lam, vol.omega)
        v = np.clip(v, 0.0, 1.0)
    f = v - vol.density_offset
    if vol.falloff:
        if vol.shape == "sphere":
            r2 = (x * x).sum(axis=1) / vol.radius ** 2
        else:
            r2 = (np.abs(x) / vol.half).max(axis=1) ** 2
        f = f * np.maximum(0.0, 1.0 - r2)
    return f * vol.density_scale


def march_numpy(vol: CompiledVolume, o: np.ndarray, d: np.ndarray, seg: np.ndarray, jitter: np.ndarray,
                step0: float, even: bool = False) -> tuple[np.ndarray, int]:
    """Return ((n,3) alpha, samples) of the full march (no skipping), all rays in lock-step in numpy.

    The same lattice and compositing as march_kernel; it marches texture densities and is the
    kernel's test oracle.
    """
    n = len(o)
    alpha = np.zeros((n, 3))
    t0, t1 = seg[:, 0], seg[:, 1]
    chord = t1 - t0
    ok = (chord > 0) & np.isfinite(chord)
    chord = np.where(ok, chord, 1.0)
    if even:
        m = np.clip(np.ceil(chord / step0), 1.0, float(MAX_STEPS))
        step = chord / m
    else:
        step = np.maximum(step0, chord / MAX_STEPS)
        m = np.full(n, np.inf)
    expo = (step / SEED_STEP)[:, None]
    base = t0 + jitter * step
    k = np.zeros(n)
    live = np.nonzero(ok)[0]
    samples = 0
    while len(live):
        t = base[live] + k[live] * step[live]
        inside = k[live] < m[live]
        if not even:
            inside &= t < t1[live]
        live, t = live[inside], t[inside]
        if not len(live):
            break
        x = o[live] + t[:, None] * d[live] - vol.origin
        f = density_numpy(vol, x)
        samples += len(live)
        k[live] += 1.0
        pos = f > 0.0
        a_i = np.where(pos[:, None], 1.0 - np.power(1.0 - np.minimum(np.maximum(f, 0.0)[:, None] * vol.absorption,
                                                                       1.0), expo[live]), 0.0)
        alpha[live] += (1.0 - alpha[live]) * a_i
        live = live[~(alpha[live] > ALPHA_STOP).all(axis=1)]
    return alpha, samples


def line_table(vol: CompiledVolume) -> np.ndarray:
    """Return march_kernel's scratch table for `vol`'s noise octaves, (max(octaves, 1), LINE_COLUMNS) float64."""
    return np.empty((max(int(vol.octaves), 1), LINE_COLUMNS))


def march(vol: CompiledVolume, o: np.ndarray, d: np.ndarray, seg: np.ndarray, jitter: np.ndarray,
          stats: Counter, shadow: bool = False, factor: float = 1.0) -> np.ndarray:
    """Return (n,3) accumulated alpha of rays marched through `vol` along their segments.

    Camera rays march at the volume's step, secondary rays at `factor` times it (on the same jittered
    lattice); shadow rays (``shadow``) at SHADOW_STEP times it, the chord divided evenly.
    """
    n = len(o)
    step0 = vol.step * (SHADOW_STEP if shadow else factor)
    if vol.kind == _TEXTURE:
        alpha, samples = march_numpy(vol, o, d, seg, jitter, step0, even=shadow)
        counts = np.array([samples, samples], np.int64)
    else:
        alpha = np.zeros((n, 3))
        counts = np.zeros(2, np.int64)
        march_kernel(np.ascontiguousarray(o), np.ascontiguousarray(d), np.ascontiguousarray(seg),
                     np.ascontiguousarray(jitter, np.float64), vol.origin, density_record(vol),
                     MarchSettings(step0, shadow, vol.absorption, ALPHA_STOP, float(MAX_STEPS), SKIP_EMPTY),
                     MajorantGrid(vol.grid, vol.grid_lo, vol.cell), line_table(vol), alpha, counts)
    stats["volume_steps"] += int(counts[0])
    stats["volume_density_evals"] += int(counts[1])
    if shadow:
        stats["volume_shadow_steps"] += int(counts[0])
        stats["volume_shadow_evals"] += int(counts[1])
    return alpha


def ray_jitter(o: np.ndarray, d: np.ndarray, k: int) -> np.ndarray:
    """Return (n,) uniform [0, 1) numbers hashed from the bits of rays (o, d) (n, 3) and volume `k`."""
    bits = np.ascontiguousarray(np.concatenate([o, d], axis=1), np.float64).view(np.uint64)
    with np.errstate(over="ignore"):
        h = np.full(len(o), np.uint64(0x9E3779B97F4A7C15) * np.uint64(k + 1), np.uint64)
        for c in range(6):
            h = (h ^ bits[:, c]) * np.uint64(0xBF58476D1CE4E5B9)  # splitmix64-style mixing
            h ^= h >> np.uint64(31)
        h = (h ^ (h >> np.uint64(30))) * np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(27)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _composite(cs, o, d, t_hi, key, stats, want_color: bool, depth: np.ndarray | None = None):
    """Return (colour (n,3) or None, transmittance (n,3)) of all volumes along the rays, in entry order.

    key None: shadow rays (coarser step, hashed jitter); `depth` (n,): rays below the first hit
    march at SECONDARY_STEP times the volume's step.
    """
    n = len(o)
    vols = cs.volumes
    nv = len(vols)
    alphas = np.zeros((nv, n, 3))
    enter = np.full((n, nv), np.inf)
    shadow = key is None
    for k, vol in enumerate(vols):
        seg = segments(vol, o, d, t_hi)
        has = np.nonzero(seg[:, 1] > seg[:, 0])[0]
        if not len(has):
            continue
        if shadow:
            jitter = ray_jitter(o[has], d[has], k)
        else:
            jitter = uniform(key[has], Dim.VOLUME + 16 * k)
        if shadow or depth is None or SECONDARY_STEP == 1.0:
            alphas[k, has] = march(vol, o[has], d[has], seg[has], jitter, stats, shadow)
        else:
            for part, factor in ((depth[has] == 0, 1.0), (depth[has] > 0, SECONDARY_STEP)):
                rows_k = has[part]
                if len(rows_k):
                    alphas[k, rows_k] = march(vol, o[rows_k], d[rows_k], seg[rows_k], jitter[part], stats,
                                              False, factor)
        enter[has, k] = seg[has, 0]
    T = np.ones((n, 3))
    C = np.zeros((n, 3)) if want_color else None
    order = np.argsort(enter, axis=1) if nv > 1 else np.zeros((n, 1), np.int64)
    rows = np.arange(n)
    emission = np.stack([v.emission for v in vols])
    for j in range(nv):
        k = order[:, j]
        a = alphas[k, rows]
        if want_color:
            C += T * a * emission[k]
        T *= 1.0 - a
    return C, T


def volume_stage(cs, rays, t_hit: np.ndarray, stats: Counter) -> tuple[np.ndarray, np.ndarray]:
    """Return (emitted, w): (n,3) radiance of the media in front of each ray's hit, already times the
    rays' throughput, and (n,3) the throughput attenuated by them."""
    stats["stage_volume"] += 1
    C, T = _composite(cs, rays.o, rays.d, t_hit, rays.key, stats, True, rays.depth)
    return rays.w * C, rays.w * T


def transmittance(cs, o: np.ndarray, d: np.ndarray, tmax: np.ndarray, stats: Counter) -> np.ndarray:
    """Return (n,3) transmittance of the volumes along shadow rays (o, d) (n, 3) up to tmax (n,)."""
    stats["volume_shadow_rays"] += len(o)
    _, T = _composite(cs, o, d, tmax, None, stats, False)
    return T


def analytic_alpha(density: float, density_scale: float, length: float, step: float) -> float:
    """Return the accumulated alpha of a constant density over `length` marched at `step` (the test oracle)."""
    a_i = 1.0 - (1.0 - min(density * density_scale, 1.0)) ** (step / SEED_STEP)
    return 1.0 - (1.0 - a_i) ** (length / step)
