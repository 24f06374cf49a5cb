"""Volume ray marching: analytic alpha, step-size consistency, early termination, gating, shadows,
empty-space skipping (majorant grid), the numba kernels against the numpy oracle, shadow-ray steps."""

from collections import Counter

import numpy as np
import pytest

import renderer.volumes as V

from .helpers import film, scene_doc


def _volume_doc(density, step=0.01, radius=1.0, width=3, height=3, jitter=False, camera=None, **extra):
    vol = {"type": "volume", "shape": {"type": "sphere", "center": [0, 0, 0], "radius": radius},
           "density": density, "step": step, "emission": [1, 1, 1]}
    vol.update(extra)
    return scene_doc(image={"width": width, "height": height}, lights=[], background=[0, 0, 0],
                     camera=camera or {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 30},
                     sampling={"mode": "uniform", "spp": 1, "jitter": jitter}, objects=[vol])


@pytest.mark.parametrize("value,step", [(0.05, 0.0625), (0.2, 0.03125), (0.1, 0.01)])
def test_constant_density_gives_the_analytic_alpha_for_the_chord(value, step):
    f = film(_volume_doc({"type": "constant", "value": value}, step=step))
    centre = float(f.rgb[1, 1, 0])  # the centre pixel's ray passes through the centre: chord 2
    a_i = 1 - (1 - min(value * 0.06, 1)) ** (step / 0.01)
    expected = V.analytic_alpha(value, 0.06, 2.0, step)
    assert abs(centre - expected) <= a_i * (1 - expected) + 1e-6  # within one step of the chord
    assert f.stats["stage_volume"] > 0 and f.stats["volume_steps"] > 0


def test_alpha_is_consistent_across_step_sizes_for_constant_density():
    # the same chord at step 0.01 and 0.005 gives the same alpha (the exponent step/0.01 makes them compose)
    a = V.analytic_alpha(1.0, 0.06, 2.0, 0.01)
    b = V.analytic_alpha(1.0, 0.06, 2.0, 0.005)
    assert a == pytest.approx(b, rel=1e-12)


TURB = {"type": "turbulence", "frequency": 2.0, "octaves": 4}


def test_halving_the_step_changes_the_image_by_less_than_one_percent():
    coarse = film(_volume_doc(TURB, step=0.02, width=24, height=24, jitter=True, density_scale=0.03)).rgb
    fine = film(_volume_doc(TURB, step=0.01, width=24, height=24, jitter=True, density_scale=0.03)).rgb
    assert np.abs(coarse - fine).mean() < 0.01
    assert fine.max() > 0.2  # the volume is visible


def test_early_termination_changes_the_image_by_less_than_one_level(monkeypatch):
    doc = _volume_doc({"type": "constant", "value": 5.0}, width=16, height=16)
    stopped = film(doc)
    monkeypatch.setattr(V, "ALPHA_STOP", 2.0)  # never stop early
    full = film(doc)
    # in display values (what an 8-bit image stores) the difference stays under one level
    from renderer.imageio import linear_to_srgb

    assert np.abs(linear_to_srgb(stopped.rgb) - linear_to_srgb(full.rgb)).max() < 1 / 255
    assert stopped.stats["volume_steps"] < full.stats["volume_steps"]


def test_scene_without_volumes_never_enters_the_volume_stage():
    f = film(scene_doc())
    assert f.stats["stage_volume"] == 0 and f.stats["volume_steps"] == 0


def test_camera_inside_a_volume_sees_it():
    doc = _volume_doc({"type": "constant", "value": 1.0}, width=8, height=8,
                      camera={"position": [0, 0, 0], "look_at": [0, 0, -1], "fov": 60})
    f = film(doc)
    expected = V.analytic_alpha(1.0, 0.06, 1.0, 0.01)  # from the centre to the surface: radius 1
    assert np.isfinite(f.rgb).all()
    assert abs(float(f.rgb[4, 4, 0]) - expected) < 0.01


def test_volume_in_front_of_a_surface_ends_at_the_surface():
    doc = _volume_doc({"type": "constant", "value": 1.0}, width=3, height=3)
    doc["materials"] = {"wall": {"diffuse": 0, "emissive": [0, 0, 0]}}
    doc["objects"].append({"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "wall"})
    f = film(doc)
    assert float(f.rgb[1, 1, 0]) == pytest.approx(V.analytic_alpha(1.0, 0.06, 1.0, 0.01), abs=0.01)


def test_volume_shadows_attenuate_light():
    def doc(shadows):
        d = scene_doc(image={"width": 12, "height": 12}, volume_shadows=shadows,
                      camera={"position": [0, 5, 0.01], "look_at": [0, 0, 0], "fov": 20},
                      lights=[{"type": "point", "position": [0, 4, 0], "color": [1, 1, 1]}],
                      sampling={"mode": "uniform", "spp": 1, "jitter": False},
                      objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "white"},
                               {"type": "volume", "shape": {"type": "box", "min": [-3, 1.5, -3], "max": [3, 2.5, 3]},
                                "density": {"type": "constant", "value": 0.5}, "emission": [0, 0, 0]}])
        return film(d)
    lit = doc(False).rgb
    shaded = doc(True).rgb
    T = 1 - V.analytic_alpha(0.5, 0.06, 1.0, 0.01)  # the floor's light crosses 1 unit of medium
    # camera rays also cross the black medium: both images carry that factor, so the ratio is the shadow's
    ratio = shaded[6, 6, 0] / lit[6, 6, 0]
    assert ratio == pytest.approx(T, rel=0.02)


def test_tiny_step_through_a_huge_volume_takes_bounded_work():
    # 2e6 units of medium at step 1e-4 would be 2e10 steps per ray; the march caps it at MAX_STEPS
    doc = _volume_doc({"type": "constant", "value": 0.001}, step=1e-4, radius=1e6, width=2, height=2,
                      camera={"position": [0, 0, 0], "look_at": [0, 0, -1], "fov": 30})
    f = film(doc)
    assert f.stats["volume_steps"] <= f.stats["camera"] * V.MAX_STEPS
    # the alpha law is the same at the coarser step: the radius-1e6 chord from the centre is opaque
    assert np.isfinite(f.rgb).all() and f.rgb.min() > 0.99


# ----------------------------------------------------------------------------- empty-space skipping, kernels


from renderer.wavefront import RayQueue  # noqa: E402

from .helpers import compiled  # noqa: E402


def _vol(density, shape=None, **extra):
    """Return the CompiledVolume of a one-volume scene."""
    doc = _volume_doc(density, **extra)
    if shape is not None:
        doc["objects"][0]["shape"] = shape
    return compiled(doc).volumes[0]


BOX = {"type": "box", "min": [-0.7, -0.4, -0.9], "max": [0.8, 0.5, 0.6]}
ROT = {"rotate": [20, 35, -10], "scale": [1.3, 0.8, 1.1], "translate": [0.3, -0.2, 0.5]}
VOLUMES = [
    ({"type": "noise", "frequency": 2.0, "seed": 4}, None, {"density_offset": 0.6}),
    ({"type": "noise", "frequency": 3.0, "seed": 1, "transform": ROT}, BOX, {"density_offset": 0.55, "falloff": "smooth"}),
    ({"type": "turbulence", "frequency": 1.6, "octaves": 6, "seed": 3}, None, {"density_offset": 0.2, "falloff": "smooth"}),
    ({"type": "turbulence", "frequency": 1.2, "octaves": 2, "omega": 0.3, "seed": 7, "transform": ROT}, BOX,
     {"density_offset": 0.25}),
    ({"type": "constant", "value": 0.5}, None, {"density_offset": 0.5}),
    # coloured absorption: the kernel's three-power path (grey media take one power per sample)
    ({"type": "turbulence", "frequency": 1.6, "octaves": 3, "seed": 2}, None,
     {"density_offset": 0.1, "absorption": [1.0, 0.5, 0.2]}),
]


def _random_rays(rng, vol, n):
    """Return (o, d, seg, jitter): rays from a shell around the volume through random points of it."""
    target = vol.origin + rng.uniform(-1, 1, (n, 3)) * vol.half
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    o = target - dirs * (3.0 * vol.half.max())
    seg = V.segments(vol, o, dirs, rng.uniform(2.0, 6.0, n) * vol.half.max())
    return o, dirs, seg, rng.uniform(0, 1, n)


def _kernel(vol, o, d, seg, jitter, step0, even, skip):
    alpha = np.zeros((len(o), 3))
    counts = np.zeros(2, np.int64)
    V.march_kernel(np.ascontiguousarray(o), np.ascontiguousarray(d), np.ascontiguousarray(seg), jitter,
                   vol.origin, V.density_record(vol),
                   V.MarchSettings(step0, even, vol.absorption, V.ALPHA_STOP, float(V.MAX_STEPS), skip),
                   V.MajorantGrid(vol.grid, vol.grid_lo, vol.cell), V.line_table(vol), alpha, counts)
    return alpha, counts


def test_the_noise_bound_is_proven_and_above_every_sampled_value():
    from renderer.textures.noise import make_lattice, noise_numpy

    assert V.noise_global_bound(V.NOISE_BOUND_SUB) <= V.NOISE_BOUND  # the constant is the proven bound
    rng = np.random.default_rng(0)
    for seed in range(3):
        vals = noise_numpy(rng.uniform(-50, 50, (200_000, 3)), make_lattice(seed))
        assert np.abs(vals).max() <= V.NOISE_BOUND
        assert np.abs(vals).max() > 0.8  # the bound is not vacuous: noise comes near it


def test_noise_box_bounds_contain_the_noise_inside_random_boxes():
    from renderer.textures.noise import make_lattice, noise_numpy

    rng = np.random.default_rng(1)
    perm = make_lattice(5)
    tight = 0
    for _ in range(300):
        lo = rng.uniform(-20, 20, 3)
        hi = lo + rng.uniform(0.0, 1.5 if _ % 2 else 0.1, 3)
        blo, bhi = V.noise_box_bound(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2], perm, V.NOISE_BOUND)
        pts = lo + rng.uniform(0, 1, (400, 3)) * (hi - lo)
        vals = noise_numpy(np.vstack([pts, lo, hi]), perm)
        assert blo <= vals.min() and vals.max() <= bhi
        tight += bhi - blo < 0.75
    assert tight > 120  # the small boxes (half of them) get a useful bound, not just +-NOISE_BOUND
    assert V.noise_box_bound(np.nan, 1.0, 0.0, 1.0, 0.0, 1.0, perm, 2.0) == (-2.0, 2.0)


@pytest.mark.parametrize("density,shape,extra", VOLUMES)
def test_the_majorant_grid_bounds_the_density_in_every_cell(density, shape, extra):
    vol = _vol(density, shape, **extra)
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (200_000, 3)) * vol.half
    f = V.density_numpy(vol, x)
    idx = np.clip(np.floor((x - vol.grid_lo) / vol.cell).astype(int), 0, np.array(vol.grid.shape) - 1)
    bound = vol.grid[idx[:, 0], idx[:, 1], idx[:, 2]]
    assert (f <= bound + 1e-12).all()
    # the cells proven empty really are: no sampled point in them has density
    assert (f[bound <= 0] <= 0).all()


def test_high_offsets_leave_most_of_a_noise_volume_provably_empty():
    vol = _vol(*VOLUMES[0][:2], **VOLUMES[0][2])
    assert vol.grid.shape == (32, 32, 32)
    assert vol.empty_fraction > 0.3
    # a constant density at or below its offset is empty everywhere
    assert _vol(*VOLUMES[4][:2], **VOLUMES[4][2]).empty_fraction == 1.0


@pytest.mark.parametrize("density,shape,extra", VOLUMES)
@pytest.mark.parametrize("even", [False, True])
# 0.01: the seed's step, where alpha_i = s f exactly; 0.04: the 4x coarser shadow step, a whole exponent
@pytest.mark.parametrize("step0", [0.037, 0.01, 0.04])
def test_the_kernel_matches_the_numpy_oracle_on_random_rays(density, shape, extra, even, step0):
    vol = _vol(density, shape, **extra)
    rng = np.random.default_rng(3)
    o, d, seg, jitter = _random_rays(rng, vol, 400)
    want, samples = V.march_numpy(vol, o, d, seg, jitter, step0, even)
    full, (steps, evals) = _kernel(vol, o, d, seg, jitter, step0, even, False)
    np.testing.assert_allclose(full, want, rtol=0, atol=1e-9)
    assert steps == evals == samples
    skipped, (steps2, evals2) = _kernel(vol, o, d, seg, jitter, step0, even, True)
    np.testing.assert_array_equal(skipped, full)  # skipping drops only samples of zero density
    assert evals2 <= evals and abs(steps2 - steps) <= len(o)
    assert full.max() > 0.05 or vol.kind == 0


def test_skipping_saves_density_evaluations_when_the_grid_is_empty_in_places():
    vol = _vol(*VOLUMES[0][:2], **VOLUMES[0][2])
    o, d, seg, jitter = _random_rays(np.random.default_rng(4), vol, 500)
    _, (steps, evals) = _kernel(vol, o, d, seg, jitter, 0.01, False, False)
    _, (steps2, evals2) = _kernel(vol, o, d, seg, jitter, 0.01, False, True)
    assert evals2 < 0.8 * evals  # 39% of the cells are proven empty


def test_degenerate_rays_give_finite_alpha_in_range():
    vol = _vol(*VOLUMES[2][:2], **VOLUMES[2][2])
    n = 8
    o = np.zeros((n, 3))
    d = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1], [np.nan, 0, 0], [1e-300, 0, 0],
                  [0, 0, 1]], np.float64)
    seg = np.array([[0, 1], [0.5, 0.5], [1, 0], [np.nan, 1], [0, np.inf], [0, 1], [0, 1], [-1e300, 1e300]])
    jitter = np.array([0, 1 - 1e-16, 0.5, 0.5, 0.5, 0.5, 0, 0.3])
    for even in (False, True):
        for skip in (False, True):
            alpha, counts = _kernel(vol, o, d, seg, jitter, 0.01, even, skip)
            assert np.isfinite(alpha).all() and (alpha >= 0).all() and (alpha <= 1).all()
            assert counts.min() >= 0
        want, _ = V.march_numpy(vol, o[:7], d[:7], seg[:7], jitter[:7], 0.01, even)  # not the 1e5-step ray
        assert np.isfinite(want).all()


def test_skipping_renders_the_bit_identical_image(monkeypatch):
    for density, shape, extra in VOLUMES[:4]:
        doc = _volume_doc(density, width=20, height=20, jitter=True, **extra)
        if shape is not None:
            doc["objects"][0]["shape"] = shape
        doc["lights"] = [{"type": "point", "position": [2, 4, 3], "color": [1, 1, 1]}]
        doc["objects"].append({"type": "plane", "point": [0, -1.2, 0], "normal": [0, 1, 0], "material": "white"})
        monkeypatch.setattr(V, "SKIP_EMPTY", True)
        skip = film(doc)
        monkeypatch.setattr(V, "SKIP_EMPTY", False)
        full = film(doc)
        np.testing.assert_array_equal(skip.rgb, full.rgb)
        assert skip.stats["volume_density_evals"] <= full.stats["volume_density_evals"]
        assert full.stats["volume_density_evals"] == full.stats["volume_steps"]
        assert skip.rgb.max() > 0.05


@pytest.mark.parametrize("factor", [1.0, 4.0, 8.0])
def test_shadow_transmittance_is_exact_for_constant_density_at_any_shadow_step(monkeypatch, factor):
    monkeypatch.setattr(V, "SHADOW_STEP", factor)
    cs = compiled(_volume_doc({"type": "constant", "value": 0.1}))  # T > 0.3: no early stop
    rng = np.random.default_rng(5)
    n = 200
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = rng.uniform(-0.5, 0.5, (n, 3)) - 3 * d
    tmax = np.full(n, 1e9)
    stats = Counter()
    T = V.transmittance(cs, o, d, tmax, stats)
    seg = V.segments(cs.volumes[0], o, d, tmax)
    chord = np.maximum(seg[:, 1] - seg[:, 0], 0)
    np.testing.assert_allclose(T[:, 0], (1 - 0.1 * 0.06) ** (chord / 0.01), rtol=1e-9)
    assert stats["volume_shadow_steps"] <= (np.ceil(chord / (0.01 * factor)) + 1).sum()


def test_secondary_rays_march_at_the_secondary_step_and_camera_rays_at_the_volumes_step(monkeypatch):
    # the same rays as depth 0 and as depth 1: camera rays keep the seed's step exactly (the image of
    # SECONDARY_STEP 1), rays below the first hit take about 1/SECONDARY_STEP of the steps, and both
    # give an unbiased transmittance of a constant density (the alpha law is step-consistent)
    cs = compiled(_volume_doc({"type": "constant", "value": 0.1}))
    rng = np.random.default_rng(8)
    n = 300
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = rng.uniform(-0.5, 0.5, (n, 3)) - 3 * d
    seg = V.segments(cs.volumes[0], o, d, np.full(n, np.inf))
    chord = np.maximum(seg[:, 1] - seg[:, 0], 0)
    out = {}
    for factor in (1.0, 4.0):
        monkeypatch.setattr(V, "SECONDARY_STEP", factor)
        for depth in (0, 1):
            rays = RayQueue(o, d, np.ones((n, 3)), np.arange(n), np.arange(n, dtype=np.uint64) + 3,
                            np.full(n, depth, np.int64), np.zeros(n))
            stats = Counter()
            _, w = V.volume_stage(cs, rays, np.full(n, np.inf), stats)
            out[factor, depth] = (w, stats["volume_steps"])
            # the jittered lattice holds chord / step samples in expectation: the optical depth is unbiased
            depth_ratio = np.log(w[:, 0]) / (np.log(1 - 0.1 * 0.06) * chord / 0.01)
            assert abs(depth_ratio.mean() - 1.0) < 0.02, (factor, depth, depth_ratio.mean())
    np.testing.assert_array_equal(out[4.0, 0][0], out[1.0, 0][0])  # camera rays: unchanged
    assert out[4.0, 0][1] == out[1.0, 0][1] == out[1.0, 1][1]
    assert out[4.0, 1][1] < 0.3 * out[1.0, 1][1]


def test_shadow_jitter_is_deterministic_and_uniform():
    rng = np.random.default_rng(6)
    o, d = rng.normal(size=(20_000, 3)), rng.normal(size=(20_000, 3))
    u = V.ray_jitter(o, d, 0)
    np.testing.assert_array_equal(u, V.ray_jitter(o.copy(), d.copy(), 0))
    assert (u >= 0).all() and (u < 1).all()
    hist = np.histogram(u, bins=10, range=(0, 1))[0]
    assert hist.min() > 1800 and hist.max() < 2200
    assert not np.array_equal(u, V.ray_jitter(o, d, 1))  # another volume, other numbers


def test_volume_stage_returns_emission_times_throughput_and_the_attenuated_throughput():
    cs = compiled(_volume_doc({"type": "constant", "value": 1.0}))
    n = 3
    o = np.array([[0, 0, 5.0], [0, 0, 5.0], [0, 5.0, 5.0]])
    d = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, -1.0]])  # two through the centre, one misses
    w = np.array([[1.0, 1.0, 1.0], [0.5, 0.25, 2.0], [1.0, 1.0, 1.0]])
    rays = RayQueue(o, d, w, np.arange(n), np.arange(n, dtype=np.uint64) + 7, np.zeros(n, np.int64), np.zeros(n))
    stats = Counter()
    emitted, w2 = V.volume_stage(cs, rays, np.full(n, np.inf), stats)
    a = 1 - w2[0, 0]
    assert abs(a - V.analytic_alpha(1.0, 0.06, 2.0, 0.01)) < 0.06  # within a step of the chord
    np.testing.assert_allclose(emitted[:2], w[:2] * a)  # emission [1, 1, 1] times alpha times throughput
    np.testing.assert_allclose(w2[1], w[1] * (1 - a))
    np.testing.assert_array_equal(emitted[2], 0)
    np.testing.assert_array_equal(w2[2], w[2])
    assert stats["stage_volume"] == 1 and stats["volume_density_evals"] > 0


def test_volume_images_with_shadows_do_not_depend_on_the_tile_size():
    density, shape, extra = VOLUMES[2]
    doc = _volume_doc(density, width=24, height=20, jitter=True, **extra)
    doc["lights"] = [{"type": "point", "position": [2, 4, 3], "color": [1, 1, 1]}]
    doc["objects"].append({"type": "plane", "point": [0, -1.2, 0], "normal": [0, 1, 0], "material": "white"})
    a = film(doc, tile_size=8)
    b = film(doc, tile_size=64)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert a.stats["volume_shadow_evals"] > 0


def test_a_texture_density_marches_like_the_same_builtin_density():
    # the texture path (march_numpy, lock-step) and the kernel give the same image, shadows included
    docs = []
    for density in ({"type": "turbulence", "frequency": 2.0, "octaves": 3, "seed": 2}, "tt"):
        d = _volume_doc(density, width=12, height=12, jitter=True, density_offset=0.1)
        d["textures"] = {"tt": {"type": "turbulence", "frequency": 2.0, "octaves": 3, "seed": 2}}
        d["lights"] = [{"type": "point", "position": [2, 4, 3], "color": [1, 1, 1]}]
        d["objects"].append({"type": "plane", "point": [0, -1.2, 0], "normal": [0, 1, 0], "material": "white"})
        docs.append(d)
    builtin, texture = film(docs[0]), film(docs[1])
    np.testing.assert_allclose(texture.rgb, builtin.rgb, atol=1e-6)
    assert builtin.rgb.max() > 0.5
    for k in ("volume_steps", "volume_density_evals", "volume_shadow_steps"):
        assert texture.stats[k] == builtin.stats[k] > 0
