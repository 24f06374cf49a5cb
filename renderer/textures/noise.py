"""Seeded gradient noise, turbulence, wood and marble.

The lattice is Perlin's *improved* noise (Perlin 2002): a permutation table of
0..255 drawn with ``numpy.random.default_rng(seed)`` and repeated once (512
entries, so ``perm[perm[x] + y]`` never needs a wrap), the quintic fade curve
``6t^5 - 15t^4 + 10t^3`` and the 12 edge-midpoint gradients.  ``noise3`` is
continuous with continuous first derivatives, zero at every integer lattice
point and lies in about [-1, 1] (measured extremes are within +-1.04).

Scalar kernels (``noise3``, ``turbulence3``) are numba ``@njit(cache=True)``
functions of plain scalars plus the 1-D uint8 ``perm`` array, so other njit
kernels (the volume ray-marcher) can call them inside their own loops.  The
vectorised wrappers (``noise``, ``turbulence``, ``wood``, ``marble``) take
``(n, 3)`` float64 points and loop in numba, one thread.

``noise_numpy`` is a pure-numpy twin of ``noise`` (same values to ~1e-12); the
tests use it as an independent check and the benchmark to compare speed.

Turbulence follows POV-Ray's lambda/omega convention::

    turbulence(p) = sum_{i=0}^{octaves-1} |noise(lam^i p)| * omega^i

Wood (grain axis = the object y axis)::

    wood(p) = 0.5 + 0.5 sin(2 pi (ring_frequency * r + turbulence_amount * T(frequency p)))
    r = sqrt(x^2 + z^2),  T = turbulence(octaves, lam=2, omega=0.5)

so with ``turbulence_amount = 0`` there are exactly ``ring_frequency`` rings
per unit of distance from the axis (peaks at r = (k + 1/4) / ring_frequency).

Marble::

    marble(p) = 0.5 + 0.5 sin(2 pi (vein_frequency * x + turbulence_amount * T(frequency p)))

Anti-aliasing: the ``*_aa`` variants take a per-point filter width ``fw`` (in
the same units as the points) and (a) fade out turbulence octaves whose
frequency exceeds ~1/(2 fw) (the missing octaves are replaced by their mean
``MEAN_ABS_NOISE * omega^i`` so the average brightness is kept), and (b) box-
filter the ring / vein sine analytically (its amplitude is multiplied by
``sinc(f * fw)``), so a far-away wood block converges to its mean colour
instead of aliasing.
"""

from __future__ import annotations

import math

import numpy as np

from ..jit import njit

# E|noise3| over space, measured once with 2e6 random points per seed (seeds 0..2: 0.217-0.221).
MEAN_ABS_NOISE = 0.219


def make_lattice(seed: int) -> np.ndarray:
    """Return the noise lattice for `seed`: a permutation of 0..255 repeated twice, (512,) uint8.

    uint8, not int32: the compiler then knows every lattice index is non-negative and drops
    numba's negative-index wrap from the twelve lookups of a noise value (bench/HISTORY.md, section
    kernels, "noise lattice").
    """
    rng = np.random.default_rng(int(seed))
    p = rng.permutation(256).astype(np.uint8)
    return np.ascontiguousarray(np.concatenate([p, p]))


# --------------------------------------------------------------------------- scalar kernels


@njit(cache=True, inline="always")
def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


# The 16 gradients of improved noise (12 cube-edge midpoints, 4 repeated), as a table: a
# branchless dot product beats Perlin's bit-twiddling, whose random branches mispredict.
_GX = np.array([1, -1, 1, -1, 1, -1, 1, -1, 0, 0, 0, 0, 1, 0, -1, 0], dtype=np.float64)
_GY = np.array([1, 1, -1, -1, 0, 0, 0, 0, 1, -1, 1, -1, 1, -1, 1, -1], dtype=np.float64)
_GZ = np.array([0, 0, 0, 0, 1, 1, -1, -1, 1, 1, -1, -1, 0, 1, 0, -1], dtype=np.float64)


@njit(cache=True, inline="always")
def _grad(h, x, y, z):
    h = h & 15
    return _GX[h] * x + _GY[h] * y + _GZ[h] * z


@njit(cache=True, inline="always")
def cell_hashes(xi, yi, zi, perm):
    """Return the lattice hashes of cell (xi, yi, zi)'s corners, corner c = i + 2 j + 4 k in order (h000, h100, ...)."""
    a = perm[xi] + yi
    aa = perm[a] + zi
    ab = perm[a + 1] + zi
    b = perm[xi + 1] + yi
    ba = perm[b] + zi
    bb = perm[b + 1] + zi
    return perm[aa], perm[ba], perm[ab], perm[bb], perm[aa + 1], perm[ba + 1], perm[ab + 1], perm[bb + 1]


@njit(cache=True, inline="always")
def _blend(u, v, w, g000, g100, g010, g110, g001, g101, g011, g111):
    # the corner terms blended with the fade weights (u, v, w): x first, then y, then z
    l00 = g000 + u * (g100 - g000)
    l10 = g010 + u * (g110 - g010)
    l01 = g001 + u * (g101 - g001)
    l11 = g011 + u * (g111 - g011)
    l0 = l00 + v * (l10 - l00)
    l1 = l01 + v * (l11 - l01)
    return l0 + w * (l1 - l0)


@njit(cache=True, inline="always")
def _lattice_noise(x, y, z, xi, yi, zi, perm):
    # noise at offset (x, y, z) in [0, 1)^3 inside lattice cell (xi, yi, zi) in [0, 255]^3
    h000, h100, h010, h110, h001, h101, h011, h111 = cell_hashes(xi, yi, zi, perm)
    x1 = x - 1.0
    y1 = y - 1.0
    z1 = z - 1.0
    return _blend(_fade(x), _fade(y), _fade(z),
                  _grad(h000, x, y, z), _grad(h100, x1, y, z), _grad(h010, x, y1, z), _grad(h110, x1, y1, z),
                  _grad(h001, x, y, z1), _grad(h101, x1, y, z1), _grad(h011, x, y1, z1), _grad(h111, x1, y1, z1))


@njit(cache=True, inline="always")
def _noise_near(x, y, z, perm):
    # noise3 of a finite point whose coordinates are below NEAR_LIMIT in magnitude (no checks)
    fx = np.floor(x)
    fy = np.floor(y)
    fz = np.floor(z)
    return _lattice_noise(x - fx, y - fy, z - fz, int(fx) & 255, int(fy) & 255, int(fz) & 255, perm)


# Below this magnitude a coordinate's cell index fits an int64 (& 255 wraps negatives); beyond it
# the index is reduced modulo 256 in float first.  Both give the same cell wherever both apply.
NEAR_LIMIT = 1e15


@njit(cache=True)
def noise3(x, y, z, perm):
    """Improved Perlin gradient noise at (x, y, z); about [-1, 1]; 0 at integer points; 0 for non-finite input."""
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return 0.0
    if abs(x) < NEAR_LIMIT and abs(y) < NEAR_LIMIT and abs(z) < NEAR_LIMIT:
        return _noise_near(x, y, z, perm)
    fx = np.floor(x)
    fy = np.floor(y)
    fz = np.floor(z)
    xi = int(fx - 256.0 * np.floor(fx / 256.0)) & 255
    yi = int(fy - 256.0 * np.floor(fy / 256.0)) & 255
    zi = int(fz - 256.0 * np.floor(fz / 256.0)) & 255
    return _lattice_noise(x - fx, y - fy, z - fz, xi, yi, zi, perm)


@njit(cache=True, inline="always")
def _octaves_near(x, y, z, octaves, lam):
    # True when every octave's point (x, y, z) * lam^i, i < octaves, is finite and below NEAR_LIMIT
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return False
    m = max(abs(x), abs(y), abs(z))
    f = 1.0
    for _ in range(octaves):
        if not m * f < NEAR_LIMIT:
            return False
        f *= lam
    return True


@njit(cache=True)
def turbulence3(x, y, z, perm, octaves, lam, omega):
    """sum_{i<octaves} |noise3(lam^i p)| * omega^i (POV-style lambda/omega)."""
    # The range checks once per point, not per octave (the same values, fewer branches per octave).
    near = _octaves_near(x, y, z, octaves, lam)
    total = 0.0
    f = 1.0
    a = 1.0
    for _ in range(octaves):
        n = _noise_near(x * f, y * f, z * f, perm) if near else noise3(x * f, y * f, z * f, perm)
        total += abs(n) * a
        f *= lam
        a *= omega
    return total


@njit(cache=True)
def turbulence3_aa(x, y, z, perm, octaves, lam, omega, fw):
    """turbulence3 with octaves above the Nyquist rate of filter width `fw` faded to their mean."""
    near = _octaves_near(x, y, z, octaves, lam)
    total = 0.0
    f = 1.0
    a = 1.0
    for _ in range(octaves):
        # fade: 1 while f*fw <= 0.25, 0 once f*fw >= 0.5
        t = f * fw
        k = 1.0
        if t > 0.25:
            k = 2.0 - 4.0 * t
            if k < 0.0:
                k = 0.0
        if k > 0.0:
            n = _noise_near(x * f, y * f, z * f, perm) if near else noise3(x * f, y * f, z * f, perm)
            total += (k * abs(n) + (1.0 - k) * MEAN_ABS_NOISE) * a
        else:
            total += MEAN_ABS_NOISE * a
        f *= lam
        a *= omega
    return total


# --------------------------------------------------------------------------- noise along a line
#
# A ray marcher samples the noise of one octave at q(k) = q0 + k * dq, k = 0, 1, 2, ... (evenly
# spaced points of a line), and at the coarse octaves many consecutive samples fall in the same
# lattice cell.  Inside a cell, each corner's gradient term g . (q(k) - corner) is linear in k:
# g . (q0 - corner) + k (g . dq).  `line_octave_start` sets up one octave's row of a scratch table
# (n_octaves, LINE_COLUMNS) float64; `line_octave_noise` then returns noise3(q(k)) for any k,
# re-reading the permutation and gradient tables only when the sample enters another cell and
# otherwise paying one multiply-add per corner (plus the fade curves and the blend).
#
# Every value depends only on (q0, dq, k): the same whichever samples were evaluated before, so a
# marcher that skips samples gets the same numbers.  They differ from noise3(q(k)) by rounding
# (about 1e-13 relative; the corner terms are formed at q0 rather than at q(k)).  The table is
# worth it only while a sample rarely leaves its cell: `line_octave_start` marks a row direct
# (plain noise3 per sample) when the step crosses more than LINE_MAX_CROSSINGS cell faces per
# sample on average.  bench/HISTORY.md (section kernels, "noise along a ray's line") has the measurements.

LINE_COLUMNS = 26  # q0 (3), dq (3), cached cell (3), corner intercepts (8), corner slopes (8), use-table flag
LINE_MAX_CROSSINGS = 0.25


@njit(cache=True, inline="always")
def line_octave_start(table, j, q0x, q0y, q0z, dqx, dqy, dqz):
    """Set up row j of `table` (n, LINE_COLUMNS) for the line q0 + k dq; returns nothing."""
    table[j, 0] = q0x
    table[j, 1] = q0y
    table[j, 2] = q0z
    table[j, 3] = dqx
    table[j, 4] = dqy
    table[j, 5] = dqz
    table[j, 6] = math.nan  # no cell cached yet
    table[j, 25] = 1.0 if abs(dqx) + abs(dqy) + abs(dqz) <= LINE_MAX_CROSSINGS else 0.0


@njit(cache=True, inline="always")
def _corner_terms(table, j, col, gi, cx, cy, cz):
    # store corner gradient gi's intercept g . (q0 - c) at `col` and slope g . dq at `col + 8`
    gx = _GX[gi & 15]
    gy = _GY[gi & 15]
    gz = _GZ[gi & 15]
    table[j, col] = gx * (table[j, 0] - cx) + gy * (table[j, 1] - cy) + gz * (table[j, 2] - cz)
    table[j, col + 8] = gx * table[j, 3] + gy * table[j, 4] + gz * table[j, 5]


@njit(cache=True, inline="always")
def line_octave_noise(table, j, k, perm):
    """Return the noise of row j's line at sample k (a finite point below NEAR_LIMIT: no checks)."""
    x = table[j, 0] + k * table[j, 3]
    y = table[j, 1] + k * table[j, 4]
    z = table[j, 2] + k * table[j, 5]
    fx = np.floor(x)
    fy = np.floor(y)
    fz = np.floor(z)
    if table[j, 25] == 0.0:
        return _lattice_noise(x - fx, y - fy, z - fz, int(fx) & 255, int(fy) & 255, int(fz) & 255, perm)
    if not (fx == table[j, 6] and fy == table[j, 7] and fz == table[j, 8]):
        table[j, 6] = fx
        table[j, 7] = fy
        table[j, 8] = fz
        h000, h100, h010, h110, h001, h101, h011, h111 = cell_hashes(int(fx) & 255, int(fy) & 255, int(fz) & 255, perm)
        x1 = fx + 1.0
        y1 = fy + 1.0
        z1 = fz + 1.0
        _corner_terms(table, j, 9, h000, fx, fy, fz)
        _corner_terms(table, j, 10, h100, x1, fy, fz)
        _corner_terms(table, j, 11, h010, fx, y1, fz)
        _corner_terms(table, j, 12, h110, x1, y1, fz)
        _corner_terms(table, j, 13, h001, fx, fy, z1)
        _corner_terms(table, j, 14, h101, x1, fy, z1)
        _corner_terms(table, j, 15, h011, fx, y1, z1)
        _corner_terms(table, j, 16, h111, x1, y1, z1)
    return _blend(_fade(x - fx), _fade(y - fy), _fade(z - fz),
                  table[j, 9] + k * table[j, 17], table[j, 10] + k * table[j, 18],
                  table[j, 11] + k * table[j, 19], table[j, 12] + k * table[j, 20],
                  table[j, 13] + k * table[j, 21], table[j, 14] + k * table[j, 22],
                  table[j, 15] + k * table[j, 23], table[j, 16] + k * table[j, 24])


@njit(cache=True, inline="always")
def _sinc_box(f, fw):
    # mean of sin(2 pi f s) over a box of width fw centred at s = sin(2 pi f s) * sinc(f fw)
    t = math.pi * f * fw
    if t < 1e-6:
        return 1.0
    return math.sin(t) / t


@njit(cache=True)
def wood3(x, y, z, perm, ring_frequency, turbulence_amount, frequency, octaves, fw):
    """Wood value in [0, 1] at object point (x, y, z); `fw` = filter width (0 = none)."""
    r = math.sqrt(x * x + z * z)
    phase = ring_frequency * r
    if turbulence_amount != 0.0:
        if fw > 0.0:
            t = turbulence3_aa(x * frequency, y * frequency, z * frequency, perm, octaves, 2.0, 0.5, fw * frequency)
        else:
            t = turbulence3(x * frequency, y * frequency, z * frequency, perm, octaves, 2.0, 0.5)
        phase += turbulence_amount * t
    s = math.sin(2.0 * math.pi * phase)
    if fw > 0.0:
        s *= _sinc_box(ring_frequency, fw)
    return 0.5 + 0.5 * s


@njit(cache=True)
def marble3(x, y, z, perm, vein_frequency, turbulence_amount, frequency, octaves, fw):
    """Marble value in [0, 1] at object point (x, y, z); `fw` = filter width (0 = none)."""
    phase = vein_frequency * x
    if turbulence_amount != 0.0:
        if fw > 0.0:
            t = turbulence3_aa(x * frequency, y * frequency, z * frequency, perm, octaves, 2.0, 0.5, fw * frequency)
        else:
            t = turbulence3(x * frequency, y * frequency, z * frequency, perm, octaves, 2.0, 0.5)
        phase += turbulence_amount * t
    s = math.sin(2.0 * math.pi * phase)
    if fw > 0.0:
        s *= _sinc_box(vein_frequency, fw)
    return 0.5 + 0.5 * s


# --------------------------------------------------------------------------- vectorised loops


@njit(cache=True)
def _noise_loop(pts, perm, out):
    for i in range(pts.shape[0]):
        out[i] = noise3(pts[i, 0], pts[i, 1], pts[i, 2], perm)


@njit(cache=True)
def _noise_aa_loop(pts, perm, fw, out):
    for i in range(pts.shape[0]):
        # a single octave at frequency 1: fade towards the mean 0 past Nyquist
        t = fw[i]
        k = 1.0
        if t > 0.25:
            k = max(0.0, 2.0 - 4.0 * t)
        out[i] = k * noise3(pts[i, 0], pts[i, 1], pts[i, 2], perm) if k > 0.0 else 0.0


@njit(cache=True)
def _turbulence_loop(pts, perm, octaves, lam, omega, out):
    for i in range(pts.shape[0]):
        out[i] = turbulence3(pts[i, 0], pts[i, 1], pts[i, 2], perm, octaves, lam, omega)


@njit(cache=True)
def _turbulence_aa_loop(pts, perm, octaves, lam, omega, fw, out):
    for i in range(pts.shape[0]):
        out[i] = turbulence3_aa(pts[i, 0], pts[i, 1], pts[i, 2], perm, octaves, lam, omega, fw[i])


@njit(cache=True)
def _wood_loop(pts, perm, ring_frequency, amount, frequency, octaves, fw, out):
    for i in range(pts.shape[0]):
        out[i] = wood3(pts[i, 0], pts[i, 1], pts[i, 2], perm, ring_frequency, amount, frequency, octaves, fw[i])


@njit(cache=True)
def _marble_loop(pts, perm, vein_frequency, amount, frequency, octaves, fw, out):
    for i in range(pts.shape[0]):
        out[i] = marble3(pts[i, 0], pts[i, 1], pts[i, 2], perm, vein_frequency, amount, frequency, octaves, fw[i])


def _points(points) -> np.ndarray:
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {p.shape}")
    return p


def _perm(perm) -> np.ndarray:
    p = np.ascontiguousarray(np.asarray(perm, dtype=np.uint8))
    if p.shape != (512,):
        raise ValueError("perm must be the (512,) lattice from make_lattice()")
    return p


def _widths(fw, n: int) -> np.ndarray:
    if fw is None:
        return np.zeros(n)
    w = np.broadcast_to(np.asarray(fw, dtype=np.float64), (n,))
    return np.ascontiguousarray(np.where(np.isfinite(w), np.maximum(w, 0.0), 1e30))


def noise(points, perm, fw=None) -> np.ndarray:
    """Return noise3 at each of the (n, 3) points, (n,) float64; `fw` (n,) fades it to 0 past Nyquist."""
    p = _points(points)
    out = np.empty(p.shape[0])
    if fw is None:
        _noise_loop(p, _perm(perm), out)
    else:
        _noise_aa_loop(p, _perm(perm), _widths(fw, p.shape[0]), out)
    return out


def turbulence(points, perm, octaves: int = 6, lam: float = 2.0, omega: float = 0.5, fw=None) -> np.ndarray:
    """Return turbulence3 at each of the (n, 3) points, (n,) float64 (>= 0)."""
    p = _points(points)
    out = np.empty(p.shape[0])
    if fw is None:
        _turbulence_loop(p, _perm(perm), int(octaves), float(lam), float(omega), out)
    else:
        _turbulence_aa_loop(p, _perm(perm), int(octaves), float(lam), float(omega), _widths(fw, p.shape[0]), out)
    return out


def wood(points, perm, ring_frequency: float = 6.0, turbulence_amount: float = 0.8, frequency: float = 2.0,
         octaves: int = 5, fw=None) -> np.ndarray:
    """Return the wood value in [0, 1] at each (n, 3) object-space point (grain axis = y)."""
    p = _points(points)
    out = np.empty(p.shape[0])
    _wood_loop(p, _perm(perm), float(ring_frequency), float(turbulence_amount), float(frequency), int(octaves),
               _widths(fw, p.shape[0]), out)
    return out


def marble(points, perm, vein_frequency: float = 4.0, turbulence_amount: float = 4.0, frequency: float = 1.0,
           octaves: int = 6, fw=None) -> np.ndarray:
    """Return the marble value in [0, 1] at each (n, 3) object-space point (veins across x)."""
    p = _points(points)
    out = np.empty(p.shape[0])
    _marble_loop(p, _perm(perm), float(vein_frequency), float(turbulence_amount), float(frequency), int(octaves),
                 _widths(fw, p.shape[0]), out)
    return out


# --------------------------------------------------------------------------- numpy twin


def _fade_np(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def _grad_np(h, x, y, z):
    # Perlin's bit logic, written independently of the kernel's gradient table
    h = h & 15
    u = np.where(h < 8, x, y)
    v = np.where(h < 4, y, np.where((h == 12) | (h == 14), x, z))
    return np.where((h & 1) == 0, u, -u) + np.where((h & 2) == 0, v, -v)


def noise_numpy(points, perm) -> np.ndarray:
    """Pure-numpy twin of :func:`noise` (same values to ~1e-12)."""
    p = _points(points)
    perm = _perm(perm).astype(np.int64)
    ok = np.all(np.isfinite(p), axis=1)
    p = np.where(ok[:, None], p, 0.0)
    f = np.floor(p)
    cell = (f - 256.0 * np.floor(f / 256.0)).astype(np.int64) & 255
    x, y, z = (p - f).T
    xi, yi, zi = cell.T
    u, v, w = _fade_np(x), _fade_np(y), _fade_np(z)
    a = perm[xi] + yi
    aa = perm[a] + zi
    ab = perm[a + 1] + zi
    b = perm[xi + 1] + yi
    ba = perm[b] + zi
    bb = perm[b + 1] + zi
    x1, y1, z1 = x - 1.0, y - 1.0, z - 1.0
    g000 = _grad_np(perm[aa], x, y, z)
    g100 = _grad_np(perm[ba], x1, y, z)
    g010 = _grad_np(perm[ab], x, y1, z)
    g110 = _grad_np(perm[bb], x1, y1, z)
    g001 = _grad_np(perm[aa + 1], x, y, z1)
    g101 = _grad_np(perm[ba + 1], x1, y, z1)
    g011 = _grad_np(perm[ab + 1], x, y1, z1)
    g111 = _grad_np(perm[bb + 1], x1, y1, z1)
    l00 = g000 + u * (g100 - g000)
    l10 = g010 + u * (g110 - g010)
    l01 = g001 + u * (g101 - g001)
    l11 = g011 + u * (g111 - g011)
    l0 = l00 + v * (l10 - l00)
    l1 = l01 + v * (l11 - l01)
    return np.where(ok, l0 + w * (l1 - l0), 0.0)


def turbulence_numpy(points, perm, octaves: int = 6, lam: float = 2.0, omega: float = 0.5) -> np.ndarray:
    """Pure-numpy twin of :func:`turbulence`."""
    p = _points(points)
    total = np.zeros(p.shape[0])
    f, a = 1.0, 1.0
    for _ in range(int(octaves)):
        total += np.abs(noise_numpy(p * f, perm)) * a
        f *= lam
        a *= omega
    return total
