"""renderer/eta.py on synthetic job histories whose remaining time is known."""

from __future__ import annotations

import numpy as np
import pytest

from renderer import eta
from renderer.eta import Batch


def sequential(costs, pixels, start=0.0):
    """Batches run one after another by one worker: (end, seconds, pixels) each."""
    out, t = [], start
    for c, p in zip(costs, pixels):
        t += c
        out.append(Batch(end=t, seconds=c, pixels=p))
    return out


def test_constant_cost_per_pixel_predicts_the_rest_exactly():
    batches = sequential([1.0, 1.0, 1.0], [1000, 1000, 1000])
    est = eta.tile_job(batches, total_pixels=10_000, done_pixels=3000, now=3.0)
    assert est.eta == pytest.approx(7.0)
    assert est.low == pytest.approx(7.0) and est.high == pytest.approx(7.0)


def test_two_workers_side_by_side_halve_the_wall_time():
    # two workers, each a batch of 1000 px at 1 ms/px, both started at 0: 2 worker seconds in 1 wall second
    batches = [Batch(1.0, 1.0, 1000, worker="a"), Batch(1.0, 1.0, 1000, worker="b"),
               Batch(2.0, 1.0, 1000, worker="a"), Batch(2.0, 1.0, 1000, worker="b")]
    est = eta.tile_job(batches, total_pixels=10_000, done_pixels=4000, now=2.0)
    assert est.eta == pytest.approx(3.0)


def test_time_since_the_last_batch_counts_as_work_in_flight():
    batches = sequential([1.0, 1.0], [1000, 1000])
    assert eta.tile_job(batches, 10_000, 2000, now=2.5).eta == pytest.approx(8.0 - 0.5)
    # ... up to one batch: a worker that has not stored for longer is not assumed further along than that
    assert eta.tile_job(batches, 10_000, 2000, now=3.5).eta == pytest.approx(8.0 - 1.0)


def test_time_between_a_workers_stores_beyond_the_render_is_overhead_per_tile():
    # batches of 4 tiles, 1 s of render each, stored every 1.4 s: 0.1 s per tile outside the render
    batches = [Batch(end=1.4 * (i + 1), seconds=1.0, pixels=4000, tiles=4) for i in range(3)]
    assert eta.overhead_per_tile(batches) == pytest.approx(0.1)
    # 7000 pixels left: 7 s of render and 7 tiles' overhead, at the worker's full rate
    assert eta.tile_job(batches, 10_000, 3000, now=4.2).eta == pytest.approx(1.4 * 7000 / 4000)


def test_nothing_measured_is_no_estimate_and_all_done_is_zero():
    assert eta.tile_job([], 1000, 0, now=1.0) is None
    assert eta.tile_job(sequential([1.0], [100]), 1000, 100, now=1.0) is None  # one batch: no spread, no range
    assert eta.tile_job(sequential([1.0], [1000]), 1000, 1000, now=1.0) == eta.DONE


def test_range_holds_the_truth_for_most_jobs_whose_tiles_differ():
    # a job of 200 tiles whose costs differ 10x (a glass object over a sky), taken in a random (stratified-like)
    # order; at 30% of the tiles, in batches of 5, the range must hold the actual remaining time in most trials
    # and not be uselessly wide
    rng = np.random.default_rng(7)
    inside, widths = 0, []
    trials = 300
    for _ in range(trials):
        cost = np.where(rng.random(200) < 0.3, 10.0, 1.0) * rng.lognormal(0, 0.3, 200) * 1e-3
        order = rng.permutation(200)
        px = 1024
        done = 60
        per_batch = [cost[order[i:i + 5]].sum() * px for i in range(0, done, 5)]
        batches = sequential(per_batch, [5 * px] * len(per_batch))
        now = batches[-1].end
        truth = cost[order[done:]].sum() * px
        est = eta.tile_job(batches, 200 * px, done * px, now)
        inside += est.low <= truth <= est.high
        widths.append((est.high - est.low) / truth)
    assert inside / trials >= 0.85
    assert np.median(widths) < 1.0


def test_power_law_error_decay_gives_the_samples_to_target():
    # every pixel at 4 samples with estimate 0.08, target 0.01, estimates falling as 1/sqrt(n): (0.08/0.01)^2 = 64x
    # more samples -> 256 (six doublings), 252 more per pixel
    n = np.full(1000, 4)
    e = np.full(1000, 0.08)
    assert eta.remaining_samples(n, e, 0.01, 1 << 16, 0.5) == pytest.approx(252 * 1000)
    # a faster decay (1/n) needs three doublings: 32 - 4 = 28 more per pixel
    assert eta.remaining_samples(n, e, 0.01, 1 << 16, 1.0) == pytest.approx(28 * 1000)
    # max_spp caps it
    assert eta.remaining_samples(n, e, 0.01, 64, 0.5) == pytest.approx(60 * 1000)
    # pixels at target need nothing
    assert eta.remaining_samples(n, np.full(1000, 0.01), 0.01, 1 << 16, 0.5) == 0


def progressive_history(per_sample=1e-5, first_cost=1e-4):
    # pass 0 over 10,000 pixels in two batches (1 sample each), then one refinement batch of 40,000 samples
    b = [Batch(end=0.5, seconds=0.5, pixels=5000, first_samples=5000),
         Batch(end=1.0, seconds=0.5, pixels=5000, first_samples=5000),
         Batch(end=1.4, seconds=40_000 * per_sample, pixels=0, samples=40_000)]
    return b


def test_progressive_job_time_to_target_from_the_measured_decay_and_cost():
    batches = progressive_history()
    n = np.full(10_000, 4)
    e = np.full(10_000, 0.08)
    decay = [(500, 0.5)] * 20  # every tile measured 1/sqrt(n)
    est = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, decay, now=1.4)
    # 252 samples x 10,000 pixels at 10 us each, one worker
    assert est.eta == pytest.approx(252 * 10_000 * 1e-5)
    assert est.low <= est.eta <= est.high


def test_progressive_range_widens_with_the_spread_of_the_decay():
    batches = progressive_history()
    n, e = np.full(10_000, 4), np.full(10_000, 0.08)
    rng = np.random.default_rng(3)
    tight = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20, now=1.4)
    loose = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16,
                                [(500, a) for a in rng.normal(0.5, 0.2, 20)], now=1.4)
    assert loose.high - loose.low > tight.high - tight.low
    assert loose.low < 25.2 < loose.high


def test_progressive_pixels_without_their_first_pass_need_what_the_others_do():
    batches = [Batch(end=0.5, seconds=0.5, pixels=5000, first_samples=5000),
               Batch(end=0.9, seconds=0.4, pixels=0, samples=40_000)]
    n, e = np.full(5000, 4), np.full(5000, 0.08)
    est = eta.progressive_job(batches, 10_000, 5000, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20, now=0.9)
    # 5000 first passes at 0.1 ms + 252 x 10,000 refinement samples at 10 us
    assert est.eta == pytest.approx(5000 * 1e-4 + 252 * 10_000 * 1e-5)


def test_time_limit_caps_the_progressive_estimate():
    batches = progressive_history()
    n, e = np.full(10_000, 4), np.full(10_000, 0.08)
    est = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20, now=1.4,
                              limit_end=1.4 + 3.0)
    # no refinement starts after 3 s; the passes in flight (at most the longest recent batch, 0.5 s) then end
    assert 3.0 <= est.eta <= 3.5 and est.low <= 3.0 and est.high <= 3.5 + 1e-9
    # a limit that has run out: only the batches in flight are left
    over = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20, now=1.4,
                               limit_end=1.0)
    assert over.eta <= 0.5


def test_decay_exponent_is_the_weighted_mean_with_its_standard_error():
    a, se = eta.decay_exponent([(100, 0.4), (100, 0.6), (100, 0.5), (100, 0.5)])
    assert a == pytest.approx(0.5)
    assert 0 < se < 0.1
    assert eta.decay_exponent([]) == (eta.PRIOR_DECAY, eta.PRIOR_DECAY_SE)


def test_batch_of_jobs_adds_the_queued_jobs_mean_run():
    running = [eta.Estimate(2.0, 1.5, 3.0)]
    est = eta.batch_of_jobs(running, durations=[4.0, 6.0, 5.0], queued=2)
    assert est.eta == pytest.approx(2.0 + 2 * 5.0)
    assert est.low < est.eta < est.high
    assert eta.batch_of_jobs([None], [4.0], 0) is None
    assert eta.batch_of_jobs([], [], 3) is None


def test_a_tile_takes_passes_while_any_of_its_pixels_refines():
    # a 32x32 film of 16-pixel tiles: one pixel of one tile needs three doublings, one of another tile one
    d = np.zeros((32, 32), np.int32)
    d[3, 5] = 3
    d[20, 30] = 1
    assert eta.tile_passes(d, 16) == 4
    n = np.full((32, 32), 4)
    e = np.full((32, 32), 0.005)
    e[3, 5] = 0.04  # (0.04 / 0.01) ** 2 = 16x the samples at 1/sqrt(n): four doublings
    assert eta.doublings(n, e, 0.01, 1 << 16, 0.5)[3, 5] == 4
    assert eta.doublings(n, e, 0.01, 16, 0.5)[3, 5] == 2  # max_spp 16 stops it after two


def test_progressive_passes_left_cost_their_fixed_share():
    # refinement batches whose render is 1 us per sample plus 2 ms per tile pass; one tile of four still needs
    # four passes of one pixel: 4 + 8 + 16 + 32 = 60 samples and 4 tile passes
    batches = [Batch(end=0.1, seconds=0.1, pixels=1024, first_samples=1024, tiles=4, worker="w")]
    t = 0.1
    for smp, tiles in ((2000, 4), (500, 4), (3000, 2)):
        sec = smp * 1e-6 + tiles * 2e-3
        t += sec
        batches.append(Batch(end=t, seconds=sec, pixels=0, samples=smp, tiles=tiles, worker="w"))
    n = np.full((32, 32), 4)
    e = np.full((32, 32), 0.005)
    e[3, 5] = 0.04
    done = np.ones((32, 32), bool)
    est = eta.progressive_job(batches, 1024, done, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20, now=t, tile_size=16)
    assert est.eta == pytest.approx(60 * 1e-6 + 4 * 2e-3)


def test_tiles_left_cost_what_their_finished_neighbours_cost():
    # the finished tiles are the image's edges (cheap sky, 1 s per 1000 px) and one tile of the centre (glass,
    # 10 s per 1000 px); the tiles left are all next to the centre one: they cost ~10x the finished mean less
    # its edge share
    done = [(x, y, 1000, 1.0) for x, y in ((0, 0), (4, 0), (0, 4), (4, 4))] + [(2, 2, 1000, 10.0)]
    todo = [(2, 1, 1000), (1, 2, 1000), (3, 2, 1000), (2, 3, 1000)]
    share = eta.spatial_share(done, todo)
    mean = 14.0 / 5000
    assert 5.0 * 1e-3 / mean < share * 1 < 10.0 * 1e-3 / mean
    # cost spread evenly: no correction
    even = [(x, y, 1000, 1.0) for x, y, _, _ in done]
    assert eta.spatial_share(even, todo) == pytest.approx(1.0)


def test_before_a_refinement_pass_a_refinement_sample_costs_a_share_of_a_first_pass_sample():
    batches = progressive_history()[:2]  # first passes only: 0.1 ms per pixel of one sample
    n, e = np.full(10_000, 1), np.full(10_000, 0.02)  # half the error at 1/sqrt(n): 4 samples, 3 more each
    est = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, [], now=1.0)
    mid, lo, hi = eta.REFINE_SAMPLE
    assert est.eta == pytest.approx(3 * 10_000 * 1e-4 * mid)
    # the cost is a guess until measured: the range holds the share's ends
    assert est.low <= 3 * 10_000 * 1e-4 * lo and est.high >= 3 * 10_000 * 1e-4 * hi


def test_a_running_jobs_range_reaches_past_the_batches_in_flight():
    batches = sequential([1.0, 1.0, 1.0], [1000, 1000, 1000])
    est = eta.tile_job(batches, 3100, 3000, now=3.0)  # 0.1 s of work left, but a batch takes 1 s
    assert est.eta == pytest.approx(0.1) and est.high >= 1.0


def test_a_job_of_many_tiles_is_pooled_into_cells_and_keeps_its_share():
    # 128 x 128 tiles half done (a 4096x4096 job at 32 px): an exact distance table would hold 8192 x 8192
    # distances; pooled into cells the share still follows the cost: the left half costs 10x the right, and
    # the tiles left are the left half's odd columns, so they cost ~10x the finished mean's share
    done, todo = [], []
    for y in range(128):
        for x in range(128):
            cost = 10.0 if x < 64 else 1.0
            if x >= 64 or x % 2 == 0:
                done.append((x * 32 + 16, y * 32 + 16, 1024, cost))
            else:
                todo.append((x * 32 + 16, y * 32 + 16, 1024))
    import tracemalloc

    tracemalloc.start()
    share = eta.spatial_share(done, todo)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    mean = sum(c for *_, c in done) / (len(done) * 1024)
    assert 8.0 * (1 / 1024) / mean < share < 10.5 * (1 / 1024) / mean
    assert peak < 64 << 20, f"spatial_share took {peak / 2**20:.0f} MiB"
    # the pooled share of an even cost is the even share
    even = [(x, y, p, 1.0) for x, y, p, _ in done]
    assert eta.spatial_share(even, todo) == pytest.approx(1.0)


def test_a_large_film_is_simulated_at_a_stride_and_predicts_what_the_whole_film_does():
    # the API re-takes a running job's estimate about every second on the cores the workers use: a 1024x1024
    # film is read at stride 4 (a stratified sample of 65,536 pixels, the tiles still whole) and must predict
    # what simulating every pixel predicts
    batches = [Batch(end=0.1, seconds=0.1, pixels=1 << 20, first_samples=1 << 20, tiles=256, worker="w")]
    t = 0.1
    for smp, tiles in ((200_000, 256), (50_000, 200), (300_000, 120)):
        sec = smp * 1e-6 + tiles * 2e-3
        t += sec
        batches.append(Batch(end=t, seconds=sec, pixels=0, samples=smp, tiles=tiles, worker="w"))
    rng = np.random.default_rng(11)
    n = rng.choice([1, 2, 4, 8], size=(1024, 1024))
    e = rng.lognormal(np.log(0.01), 1.0, size=(1024, 1024))
    e[:, :300] *= 0.2  # a converged band: whole tiles take no more passes
    done = np.ones((1024, 1024), bool)
    done[768:, :] = False  # a quarter still without its first pass
    assert eta.film_stride(done.shape, 64) == 4 and eta.film_stride((256, 256), 64) == 1
    assert eta.film_stride((4096, 4096), 8) == 8  # a stride divides the tile size
    args = (batches, 1 << 20, done, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20)
    strided = eta.progressive_job(*args, now=t, tile_size=64)
    old = eta.ETA_PIXELS
    try:
        eta.ETA_PIXELS = 1 << 22
        whole = eta.progressive_job(*args, now=t, tile_size=64)
    finally:
        eta.ETA_PIXELS = old
    assert strided.eta == pytest.approx(whole.eta, rel=0.02)
    assert strided.low == pytest.approx(whole.low, rel=0.05) and strided.high == pytest.approx(whole.high, rel=0.05)


def test_tiles_awaiting_their_top_up_are_predicted_from_its_exact_samples():
    # after pass 0 a tile holds one sample a pixel, whose neighbourhood estimate says little of how many samples
    # it will take; its tile event says exactly what its top-up (pass 1) takes, and AFTER_TOPUP what follows it
    batches = progressive_history()
    n = np.ones((100, 100), int)
    e = np.full((100, 100), 0.5)  # one-sample estimates far above the target: the doubling model would say 64 spp
    e[:, 50:] = 0.001
    n[:, 50:] = 4  # the right half has had its top-up and is converged
    done = np.ones((100, 100), bool)
    topup = [(0, y0, 50, y0 + 10, 7_000) for y0 in range(0, 100, 10)]  # the left half: 10 tiles, 70,000 samples
    est = eta.progressive_job(batches, 10_000, done, n, e, 0.01, 64, [(500, 0.5)] * 20, now=1.4,
                              topups=eta.TopUps(topup))
    mid, lo, hi = eta.AFTER_TOPUP
    assert est.eta == pytest.approx(70_000 * (1 + mid) * 1e-5)
    assert est.low <= 70_000 * (1 + lo) * 1e-5 * 1.001 and est.high >= 70_000 * (1 + hi) * 1e-5 * 0.999
    without = eta.progressive_job(batches, 10_000, done, n, e, 0.01, 64, [(500, 0.5)] * 20, now=1.4)
    assert without.eta > 2 * est.eta  # what the one-sample estimates alone predict: 63 samples a pixel


def translucent_history():
    # a 128x64 job of 32-pixel tiles by passes, one worker: pass 0 of all 8 tiles (0.4 s a batch of 4), then the top-up
    # of the top row's 4 tiles in two batches (1->4 samples a pixel, 10 us a sample)
    return [Batch(end=0.4, seconds=0.4, pixels=4096, first_samples=4096, tiles=4, worker="w"),
            Batch(end=0.8, seconds=0.4, pixels=4096, first_samples=4096, tiles=4, worker="w"),
            Batch(end=0.8 + 0.06144, seconds=0.06144, pixels=0, samples=6144, tiles=2, worker="w"),
            Batch(end=0.8 + 2 * 0.06144, seconds=0.06144, pixels=0, samples=6144, tiles=2, worker="w")]


def translucent_film():
    # the top row has had its top-up (4 samples a pixel) and every pixel's estimate is 1.5 times the target; the bottom
    # row awaits its top-up (one sample a pixel, 3 samples a pixel to come)
    n = np.ones((64, 128), int)
    e = np.full((64, 128), 0.5)
    n[:32] = 4
    e[:32] = 0.015
    topup = [(x0, 32, x0 + 32, 64, 3072) for x0 in range(0, 128, 32)]
    topped = [(x0, 0, x0 + 32, 32, 3072) for x0 in range(0, 128, 32)]
    return n, e, np.ones((64, 128), bool), topup, topped


def test_tiles_awaiting_their_top_up_take_after_it_what_the_jobs_topped_up_tiles_take():
    # a translucent scene: its tiles take after their top-up 4/3 of the top-up's samples (each pixel one doubling from
    # 4 samples), where AFTER_TOPUP's prior says a half.  The bottom row refines as the top row does: 4 x 3072 top-up
    # samples, then 4 x 4096, and the top row's 4 x 4096
    batches = translucent_history()
    n, e, done, topup, topped = translucent_film()
    t = batches[-1].end
    est = eta.progressive_job(batches, 8192, done, n, e, 0.01, 64, [], now=t, tile_size=32,
                              topups=eta.TopUps(topup, topped))
    truth = (4 * 3072 + 4 * 4096 + 4 * 4096) * 1e-5
    assert est.eta == pytest.approx(truth)
    assert est.low <= truth <= est.high
    # without the tiles that have had their top-up the prior stands in, a guess whose range holds it
    guess = eta.progressive_job(batches, 8192, done, n, e, 0.01, 64, [], now=t, tile_size=32,
                                topups=eta.TopUps(topup))
    assert guess.eta < 0.8 * truth and guess.low <= truth <= guess.high


def test_too_few_topped_up_tiles_leave_the_prior_and_their_spread_widens_the_range():
    batches = translucent_history()
    n, e, done, topup, topped = translucent_film()
    t = batches[-1].end
    one = eta.progressive_job(batches, 8192, done, n, e, 0.01, 64, [], now=t, tile_size=32,
                              topups=eta.TopUps(topup, topped[:eta.MIN_TOPPED - 1]))
    prior = eta.progressive_job(batches, 8192, done, n, e, 0.01, 64, [], now=t, tile_size=32,
                                topups=eta.TopUps(topup))
    assert one.eta == pytest.approx(prior.eta)
    # the topped-up tiles differ: one refines three times as long, another not at all
    e2 = e.copy()
    e2[:32, 32:64] = 0.03
    e2[:32, 64:96] = 0.005
    even = eta.progressive_job(batches, 8192, done, n, e, 0.01, 64, [], now=t, tile_size=32,
                               topups=eta.TopUps(topup, topped))
    uneven = eta.progressive_job(batches, 8192, done, n, e2, 0.01, 64, [], now=t, tile_size=32,
                                 topups=eta.TopUps(topup, topped))
    assert (uneven.high - uneven.low) / uneven.eta > (even.high - even.low) / even.eta


def test_an_exponent_measured_at_the_floors_pace_does_not_cut_the_doublings_left():
    # refined pixels measure their estimates falling as n ** -1.1: the pace at which renderer/progressive.py's floor
    # lets a refined pixel's estimate fall, not its error's.  The doublings left are taken at PRIOR_DECAY (0.8):
    # four times the target at 4 samples is three doublings (28 samples more), not two (12 more)
    batches = progressive_history()
    n, e = np.full(10_000, 4), np.full(10_000, 0.04)
    fast = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, [(500, 1.1)] * 20, now=1.4)
    assert fast.eta == pytest.approx(28 * 10_000 * 1e-5)
    # a slower exponent measured is the one taken: at n ** -0.5 four doublings, 60 samples more
    slow = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, [(500, 0.5)] * 20, now=1.4)
    assert slow.eta == pytest.approx(60 * 10_000 * 1e-5)


def test_before_any_refinement_is_measured_the_range_holds_both_priors_at_their_ends():
    # pass 0 done and every tile awaiting its top-up: neither what a refinement sample costs nor how many follow the
    # top-up is measured; a scene at the dear end of both (the seed scenes' translucency) is inside the range
    batches = translucent_history()[:2]
    n, e, done = np.ones((64, 128), int), np.full((64, 128), 0.5), np.ones((64, 128), bool)
    topup = [(x0, y0, x0 + 32, y0 + 32, 3072) for y0 in (0, 32) for x0 in range(0, 128, 32)]
    est = eta.progressive_job(batches, 8192, done, n, e, 0.01, 64, [], now=0.8, tile_size=32,
                              topups=eta.TopUps(topup))
    per_sample = 0.4 / 4096  # a first-pass sample's render
    mid = 8 * 3072 * (1 + eta.AFTER_TOPUP[0]) * eta.REFINE_SAMPLE[0] * per_sample
    dear = 8 * 3072 * (1 + eta.AFTER_TOPUP[2]) * eta.REFINE_SAMPLE[2] * per_sample
    cheap = 8 * 3072 * (1 + eta.AFTER_TOPUP[1]) * eta.REFINE_SAMPLE[1] * per_sample
    assert est.eta == pytest.approx(mid)
    assert est.high >= dear * (1 - 1e-9) and est.low <= cheap * (1 + 1e-9)
