"""Volume ray marching: analytic alpha, step-size consistency, early termination, gating, shadows."""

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
