"""Noise lattice, turbulence, wood and marble kernels."""

import numpy as np
import pytest
from renderer.jit import njit

from renderer.textures import noise as nz


@pytest.fixture(scope="module")
def perm():
    return nz.make_lattice(7)


def test_lattice_is_a_repeated_permutation():
    p = nz.make_lattice(3)
    assert p.shape == (512,) and p.dtype == np.uint8
    assert sorted(p[:256].tolist()) == list(range(256))
    assert np.array_equal(p[:256], p[256:])


def test_deterministic_for_a_seed_and_seeds_differ():
    pts = np.random.default_rng(0).uniform(-10, 10, (1000, 3))
    a = nz.noise(pts, nz.make_lattice(5))
    b = nz.noise(pts, nz.make_lattice(5))
    c = nz.noise(pts, nz.make_lattice(6))
    assert np.array_equal(a, b)
    assert np.abs(a - c).mean() > 0.05


def test_mean_near_zero_and_bounded(perm):
    pts = np.random.default_rng(1).uniform(-100, 100, (200_000, 3))
    v = nz.noise(pts, perm)
    assert abs(v.mean()) < 0.01
    assert v.min() >= -1.05 and v.max() <= 1.05
    assert v.std() > 0.15  # not degenerate
    assert abs(np.abs(v).mean() - nz.MEAN_ABS_NOISE) < 0.01


def test_zero_on_lattice_points(perm):
    pts = np.random.default_rng(2).integers(-300, 300, (100, 3)).astype(np.float64)
    assert np.abs(nz.noise(pts, perm)).max() < 1e-12


def test_continuous(perm):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, (20_000, 3))
    step = rng.normal(size=(20_000, 3))
    step *= 1e-6 / np.linalg.norm(step, axis=1, keepdims=True)
    d = np.abs(nz.noise(pts + step, perm) - nz.noise(pts, perm))
    # the gradient of improved noise is bounded (well under 10), so a 1e-6 step moves it < 1e-5
    assert d.max() < 1e-5


def test_numba_matches_numpy_twin(perm):
    pts = np.random.default_rng(4).uniform(-1e3, 1e3, (50_000, 3))
    pts[:10] = [[1e15, -1e12, 3.0]] * 10  # huge coordinates: no overflow, same answer
    pts[10:20] = [[1e25, -3e30, 0.5]] * 10
    assert np.abs(nz.noise(pts, perm) - nz.noise_numpy(pts, perm)).max() < 1e-12
    t1 = nz.turbulence(pts[:5000], perm, 6, 2.0, 0.5)
    t2 = nz.turbulence_numpy(pts[:5000], perm, 6, 2.0, 0.5)
    assert np.abs(t1 - t2).max() < 1e-12


def test_non_finite_points_give_zero(perm):
    pts = np.array([[np.nan, 0, 0], [np.inf, 1, 2], [0.3, -np.inf, 0.1]])
    assert np.array_equal(nz.noise(pts, perm), np.zeros(3))
    assert np.array_equal(nz.noise_numpy(pts, perm), np.zeros(3))


def test_scalar_kernels_callable_from_other_njit_code(perm):
    @njit
    def march(perm):
        s = 0.0
        for i in range(100):
            s += nz.turbulence3(0.01 * i, 0.3, 0.7, perm, 4, 2.0, 0.5)
        return s

    pts = np.stack([0.01 * np.arange(100), np.full(100, 0.3), np.full(100, 0.7)], axis=1)
    assert march(perm) == pytest.approx(nz.turbulence(pts, perm, 4, 2.0, 0.5).sum(), rel=1e-12)
    assert nz.noise3(0.25, 0.5, 0.75, perm) == pytest.approx(nz.noise(np.array([[0.25, 0.5, 0.75]]), perm)[0])


def test_turbulence_checks_the_range_once_and_keeps_every_octaves_value(perm):
    # turbulence3 decides once per point whether every octave's point is finite and in int64
    # range; near the limit some octaves are and some are not, and each must still give noise3's value
    pts = np.random.default_rng(8).uniform(-1e3, 1e3, (2000, 3))
    edge = [1e13, 3e13, 4.9e14, 5e14, 9.99e14, 1e15, -1e15, 2e15, 1e300, 1.5e308, np.nan, np.inf, -np.inf]
    pts[:len(edge), 0] = edge
    pts[len(edge):2 * len(edge), 2] = edge
    for octaves in (1, 6, 8):
        with np.errstate(over="ignore"):  # 1.5e308 * 2 is inf: that octave's noise is 0
            expect = sum(np.abs(nz.noise(pts * 2.0 ** i, perm)) * 0.5 ** i for i in range(octaves))
        assert np.array_equal(nz.turbulence(pts, perm, octaves, 2.0, 0.5), expect)
        # a filter too narrow to fade any octave: the anti-aliased variant gives the same values
        assert np.array_equal(nz.turbulence(pts, perm, octaves, 2.0, 0.5, fw=1e-30), expect)


def test_turbulence_definition(perm):
    pts = np.random.default_rng(5).uniform(-5, 5, (1000, 3))
    expect = sum(np.abs(nz.noise(pts * 3.0 ** i, perm)) * 0.6 ** i for i in range(4))
    assert np.allclose(nz.turbulence(pts, perm, 4, 3.0, 0.6), expect, atol=1e-12)


def _high_frequency_fraction(signal, cutoff_bin):
    spec = np.abs(np.fft.rfft(signal - signal.mean())) ** 2
    return spec[cutoff_bin:].sum() / spec.sum()


def test_more_octaves_more_high_frequency_energy(perm):
    # a 1-D slice, 64 units long, 16 samples per unit: bins above 2 cycles/unit are "high"
    s = np.linspace(0, 64, 1024, endpoint=False)
    pts = np.stack([s, np.full_like(s, 0.37), np.full_like(s, 0.71)], axis=1)
    cutoff = 2 * 64
    fracs = [_high_frequency_fraction(nz.turbulence(pts, perm, k, 2.0, 0.5), cutoff) for k in (1, 3, 6)]
    assert fracs[0] < fracs[1] < fracs[2]
    assert fracs[2] > 2 * fracs[0]


def test_wood_ring_spacing_matches_ring_frequency(perm):
    # along a ray from the grain axis, with no turbulence, there are ring_frequency rings per unit
    for f in (3.0, 6.0, 11.5):
        r = np.linspace(0.0, 4.0, 40_001)
        d = np.array([0.6, 0.0, 0.8])
        pts = r[:, None] * d[None, :] + np.array([0.0, 1.7, 0.0])
        v = nz.wood(pts, perm, ring_frequency=f, turbulence_amount=0.0, frequency=2.0, octaves=5)
        assert v.min() >= 0.0 and v.max() <= 1.0
        peaks = np.flatnonzero((v[1:-1] > v[:-2]) & (v[1:-1] >= v[2:])) + 1
        assert len(peaks) == pytest.approx(4.0 * f, abs=1)
        assert np.diff(r[peaks]).mean() == pytest.approx(1.0 / f, rel=1e-3)


def test_wood_turbulence_perturbs_rings(perm):
    pts = np.random.default_rng(6).uniform(-1, 1, (2000, 3))
    a = nz.wood(pts, perm, 6.0, 0.0, 2.0, 5)
    b = nz.wood(pts, perm, 6.0, 0.8, 2.0, 5)
    assert np.abs(a - b).mean() > 0.1
    assert 0.0 <= b.min() and b.max() <= 1.0


def test_marble_is_a_sine_of_x_without_turbulence(perm):
    pts = np.random.default_rng(7).uniform(-2, 2, (500, 3))
    v = nz.marble(pts, perm, vein_frequency=4.0, turbulence_amount=0.0, frequency=1.0, octaves=6)
    assert np.allclose(v, 0.5 + 0.5 * np.sin(2 * np.pi * 4.0 * pts[:, 0]), atol=1e-12)


def test_filtered_wood_converges_to_the_mean(perm):
    pts = np.random.default_rng(8).uniform(-1, 1, (4000, 3))
    far = nz.wood(pts, perm, 6.0, 0.8, 2.0, 5, fw=np.full(4000, 50.0))
    assert np.abs(far - 0.5).max() < 0.02
    near = nz.wood(pts, perm, 6.0, 0.8, 2.0, 5, fw=np.zeros(4000))
    assert np.array_equal(near, nz.wood(pts, perm, 6.0, 0.8, 2.0, 5))


def test_filtered_turbulence_keeps_the_mean(perm):
    pts = np.random.default_rng(9).uniform(-20, 20, (50_000, 3))
    sharp = nz.turbulence(pts, perm, 6, 2.0, 0.5)
    blurred = nz.turbulence(pts, perm, 6, 2.0, 0.5, fw=np.full(len(pts), 0.2))
    assert abs(sharp.mean() - blurred.mean()) < 0.02
    assert blurred.std() < sharp.std()
