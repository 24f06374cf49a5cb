"""The `sampling` bench suite's helpers (bench/suite_sampling.py) on a tiny scene: every strategy is
measured and scored, the early-stopping ladders stop where they say, the first-pass-only setting
really refines nothing, and references never share samples with the ladders."""

import numpy as np
import pytest

from bench import common as C
from bench import suite_sampling as S

TINY = S.Plan(uniform=[1, 4], uniform_random=[1, 2], adaptive=[(0.4, 1)], first_pass=[0.4, 0.1], denoise_random=[1],
              progressive=[0.05, 0.02], denoise_uniform=[1], denoise_adaptive=[(0.4, 1)],
              denoise_first_pass=[0.4], denoise_progressive=[0.05])


@pytest.fixture(scope="module")
def tiny():
    sd = C.demo_scene("classic").scaled(32)
    ref = C.render_film(C.reference_doc(sd).uniform(16))[0].rgb
    return sd, ref


def test_every_family_is_measured_and_ladders_stop_at_their_target(tiny):
    sd, ref = tiny
    from renderer.denoise import available

    pts, _ = S.scene_points(sd, C.to_srgb(ref), TINY, with_adaptive_aovs=False, denoise_ok=available())
    fams = S.by_family(pts)
    raw = {"uniform (sobol)", "uniform (random)", "adaptive", "progressive first pass", "progressive"}
    assert raw <= set(fams)
    assert "adaptive + denoise" not in fams  # skipped when adaptive sampling has no AOVs
    if available():
        assert "uniform (sobol) + denoise" in fams
        assert all(p.denoise_s > 0 for p in fams["uniform (sobol) + denoise"])
    assert [p.label for p in fams["uniform (sobol)"]] == ["1 spp", "4 spp"]  # never cut short
    u_best = fams["uniform (sobol)"][-1].flip
    for name, fp in fams.items():
        assert all(0 <= p.flip < 1 and p.seconds > 0 for p in fp)
        if name == "uniform (sobol)":
            continue
        stop = min(min(S.TARGETS), u_best) if name in ("adaptive", "progressive first pass", "progressive") \
            else min(S.TARGETS)
        assert all(p.flip > stop for p in fp[:-1]), name  # only the last may be at or below the stop
    assert fams["uniform (random)"][0].spp == 1.0


def test_first_pass_setting_refines_nothing_after_the_contrast_pass(tiny):
    sd, _ = tiny
    film, _ = C.render_film(S.first_pass(sd, 0.1))
    assert set(np.unique(film.samples)) <= {1, 4}
    assert film.stats.get("progressive_rounds", 0) == 0
    refined, _ = C.render_film(sd.progressive(0.005, 64))
    assert refined.samples.max() > 4  # the same scene does refine with a tight target


def test_reference_uses_another_seed_and_reach_reads_the_front():
    sd = C.demo_scene("classic")
    assert C.reference_doc(sd).parsed().sampling.seed != sd.parsed().sampling.seed
    pts = [S.Point("f", "a", 1.0, 1, 0.06), S.Point("f", "b", 2.0, 2, 0.03), S.Point("f", "c", 4.0, 4, 0.015)]
    t05, b05 = S.reach(pts, 0.05)
    t02, b02 = S.reach(pts, 0.02)
    assert 1.0 < t05 < 2.0 and not b05
    assert 2.0 < t02 < 4.0 and t05 < t02
    assert S.reach(pts, 0.07) == (1.0, True)  # the cheapest point already meets it: an upper bound
    assert np.isnan(S.reach(pts, 0.01)[0]) and S.cell(*S.reach(pts, 0.01)) == "–"


def test_distribution_effects_are_read_from_the_scene():
    assert "glossy" in S.effects(C.demo_scene("dist1").doc)
    assert "area light" in S.effects(C.demo_scene("translucency").doc)
    assert S.effects(C.demo_scene("volume").doc) == []


def test_the_suite_sees_that_adaptive_sampling_has_aovs():
    # the check renders a valid scene: an invalid one once made every run skip `adaptive + denoise`
    assert S.adaptive_has_aovs()
