"""renderer/eta.py and service/etatrack.py on synthetic event streams: work leased and not yet stored, a batch at
the turn from pass 0 to pass 1, a change of pace, and how often a running job's estimate is made again."""

from __future__ import annotations

import numpy as np
import pytest

from renderer import eta
from service import etatrack
from renderer.eta import Batch
from service.queue.base import Event, JobRecord


def passes_history():
    # pass 0 over 10,000 pixels (two batches of 0.5 s), then refinement batches of 20,000 samples at 10 us each
    return [Batch(end=0.5, seconds=0.5, pixels=5000, first_samples=5000, worker="w"),
            Batch(end=1.0, seconds=0.5, pixels=5000, first_samples=5000, worker="w"),
            Batch(end=1.2, seconds=0.2, pixels=0, samples=20_000, worker="w"),
            Batch(end=1.4, seconds=0.2, pixels=0, samples=20_000, worker="w")]


def converging():
    # every pixel one doubling from the target (4 -> 8 samples at 1/sqrt(n) from 0.014 to 0.01): 40,000 samples
    return np.full(10_000, 4), np.full(10_000, 0.014)


def test_work_in_flight_keeps_a_running_jobs_estimate_above_zero():
    batches = passes_history()
    n, e = converging()
    decay = [(500, 0.5)] * 20
    fresh = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, decay, now=1.4)
    assert fresh.eta == pytest.approx(40_000 * 1e-5)  # two batches' worth
    # long after the work should have been done the job still runs: its batch in flight is overdue, and the
    # estimate says a share of a batch more, at every later read, fresh or counted down
    for later in (1.5, 2.0, 5.0, 60.0):
        est = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, decay, now=later)
        assert est.eta >= eta.OVERDUE_SHARE * 0.2 > 0
        assert est.low <= est.eta <= est.high
        assert fresh.shifted(later - 1.4).eta >= eta.OVERDUE_SHARE * 0.2
    # before it is overdue the batch in flight is what is left of it: the estimate does not count below that
    two = [Batch(end=1.4, seconds=1.4, pixels=0, samples=140_000, worker="a"), *batches]
    est = eta.progressive_job(two, 10_000, 10_000, n, e, 0.01, 1 << 16, decay, now=1.5)
    assert est.eta >= 0.2 - 0.1


def test_the_countdown_of_an_estimate_stops_at_what_its_batches_in_flight_take():
    # made with 1 s of work to go, and a batch in flight predicted to end 1.5 s from then (0.2 s the least it has
    # left while it runs), another 0.3 s from then
    est = eta.Estimate(1.0, 0.5, 2.0, pending=((1.5, 0.2), (0.3, 0.05)))
    assert est.shifted(0.2).eta == pytest.approx(1.3)  # the batch in flight ends after the work counted down
    assert est.shifted(1.0).eta == pytest.approx(0.5)
    assert est.shifted(10.0).eta == pytest.approx(0.2)  # overdue: still running
    for t in (0.2, 1.0, 10.0):
        late = est.shifted(t)
        assert late.low <= late.eta <= late.high
    assert eta.Estimate(1.0, 0.5, 2.0).shifted(10.0) == eta.DONE  # nothing in flight: it counts down to zero


def test_a_tile_job_with_tiles_in_flight_past_their_time_is_not_done():
    batches = [Batch(end=float(i + 1), seconds=1.0, pixels=1000, worker="w") for i in range(3)]
    # 100 pixels left (0.1 s of work) and the worker stored its last batch 5 s ago: still running, not zero
    est = eta.tile_job(batches, 3100, 3000, now=8.0)
    assert est.eta == pytest.approx(eta.OVERDUE_SHARE * 0.1)


def test_a_batch_mostly_of_first_passes_is_not_a_refinement_measurement():
    # the batch at the turn from pass 0 to pass 1: 5000 first passes (0.5 s at their measured 0.1 ms) and 2000
    # refinement samples, timed at 0.48 s on a busy machine: taking the first passes out leaves nothing for the
    # samples, which measured them at no cost and the estimate at zero with the whole refinement to go
    batches = [Batch(end=0.5, seconds=0.5, pixels=5000, first_samples=5000, worker="w"),
               Batch(end=1.0, seconds=0.48, pixels=5000, samples=2000, first_samples=5000, tiles=5, worker="w")]
    first_only = batches[:1]
    n, e = converging()
    decay = [(500, 0.5)] * 20
    est = eta.progressive_job(batches, 10_000, 10_000, n, e, 0.01, 1 << 16, decay, now=1.0)
    prior = eta.progressive_job(first_only + [Batch(1.0, 0.5, 5000, 0, 5000, worker="w")], 10_000, 10_000, n, e,
                                0.01, 1 << 16, decay, now=1.0)
    # refinement at the prior's cost: a share of a first-pass sample
    assert est.eta == pytest.approx(40_000 * 1e-4 * eta.REFINE_SAMPLE[0], rel=0.05)
    assert est.eta == pytest.approx(prior.eta, rel=0.05)
    # a batch mostly of refinement still measures it: 0.1 s of first passes out of 1.1 s, 100,000 samples
    mixed = [batches[0], Batch(1.6, 1.1, 1000, 100_000, 1000, tiles=5, worker="w"),
             Batch(2.2, 0.5, 0, 50_000, 0, tiles=5, worker="w")]
    est = eta.progressive_job(mixed, 10_000, 10_000, n, e, 0.01, 1 << 16, decay, now=2.2)
    assert est.eta == pytest.approx(40_000 * 1e-5, rel=0.05)


def test_a_progressive_jobs_range_widens_when_its_pace_changes():
    n, e = converging()
    decay = [(500, 0.5)] * 20
    steady = [Batch(end=0.25 * (i + 1), seconds=0.25, pixels=1250, first_samples=1250, worker="w") for i in range(8)]
    # the same work, the later half at half the pace (another process took half the core)
    t, slowing = 0.0, []
    for i in range(8):
        t += 0.25 if i < 4 else 0.5
        slowing.append(Batch(end=t, seconds=0.25 if i < 4 else 0.5, pixels=1250, first_samples=1250, worker="w"))
    a = eta.progressive_job(steady, 20_000, 10_000, n, e, 0.01, 1 << 16, decay, now=steady[-1].end)
    b = eta.progressive_job(slowing, 20_000, 10_000, n, e, 0.01, 1 << 16, decay, now=slowing[-1].end)
    assert (b.high - b.low) / b.eta > (a.high - a.low) / a.eta + 0.5


class _Events:
    """A queue that has only a job's tile events (Etas reads nothing else of a tile job)."""

    def __init__(self):
        self.evs: list[Event] = []

    def add_batch(self, key: str, end: float, seconds: float, tiles: list[tuple[int, int]], size: int = 16):
        for x0, y0 in tiles:
            self.evs.append(Event("j", len(self.evs) + 1, "tile",
                                  {"x0": x0, "y0": y0, "x1": x0 + size, "y1": y0 + size, "pass": 0, "samples": 256,
                                   "rays": 256, "render_seconds": seconds / len(tiles), "batch": key}, end))

    def events(self, job_id, after_seq=0, limit=100):
        return [e for e in self.evs if e.seq > after_seq][:limit]


def _job(done: int) -> JobRecord:
    return JobRecord(id="j", name=None, status="running", priority=0, seq=1, created_at=0.0, started_at=0.0,
                     finished_at=None, width=256, height=256, tile_size=16, tiles_total=256, tiles_done=done,
                     rays=0, samples=0, error=None, batch_id=None)


def test_a_running_jobs_estimate_is_made_again_once_its_measurements_have_grown():
    # a worker's first batches of a job are small and few; the estimate from them was counted down for a second
    # while the job's batches doubled: it is made again once they have grown by ETA_GROWTH
    q, etas = _Events(), etatrack.Etas()
    tiles = [(x, y) for y in range(0, 256, 16) for x in range(0, 256, 16)]
    # the first four batches: 4 tiles each at 10 ms a tile, then the pace drops to 40 ms a tile
    t = 0.0
    for k in range(4):
        t += 0.04
        q.add_batch(f"w:{k}", t, 0.04, tiles[4 * k:4 * k + 4])
    first = etas.estimate(q, _job(16), now=t)
    assert first is not None and first.eta == pytest.approx(240 * 0.01, rel=0.05)
    for k in range(4, 8):
        t += 0.16
        q.add_batch(f"w:{k}", t, 0.16, tiles[4 * k:4 * k + 4])
    again = etas.estimate(q, _job(32), now=t)
    assert t < etatrack.ETA_EVERY  # within a second of the first estimate
    assert again.eta > first.shifted(t - 0.16).eta + 1.0  # made from the slower batches, not the first counted down
    # one more batch (less than ETA_GROWTH more) within ETA_EVERY: the last estimate counted down
    t += 0.16
    q.add_batch("w:8", t, 0.16, tiles[32:36])
    assert etas.estimate(q, _job(36), now=t).eta == pytest.approx(again.shifted(0.16).eta)


class _Films:
    """The film of a job by passes as the API's service.results.Films gives the estimator: samples, estimates, the
    pixels that have had their first pass, and no decay measured."""

    def __init__(self, n, e, done):
        self.n, self.e, self.done = n, e, done

    def film_version(self, queue, job):
        return 1

    def eta_inputs(self, queue, job):
        return self.n, self.e, self.done, []


def test_the_api_measures_what_follows_the_top_up_on_the_tiles_that_have_had_theirs():
    # a 128x64 job of 32-pixel tiles by passes: pass 0 of its 8 tiles (each tile's event says its top-up takes 3072
    # samples), then the top-ups of the top row's 4; their estimates say each takes 4096 samples more after it
    q = _Events()
    top = [(x0, 0) for x0 in range(0, 128, 32)]
    bottom = [(x0, 32) for x0 in range(0, 128, 32)]
    t = 0.0
    for k, tiles in enumerate((top, bottom)):
        t += 0.4
        for x0, y0 in tiles:
            q.evs.append(Event("j", len(q.evs) + 1, "tile",
                               {"x0": x0, "y0": y0, "x1": x0 + 32, "y1": y0 + 32, "pass": 0, "samples": 1024,
                                "render_seconds": 0.1, "batch": f"w:{k}", "more": True, "next_samples": 3072}, t))
    for k, tiles in enumerate((top[:2], top[2:])):
        t += 0.06144
        for x0, y0 in tiles:
            q.evs.append(Event("j", len(q.evs) + 1, "tile",
                               {"x0": x0, "y0": y0, "x1": x0 + 32, "y1": y0 + 32, "pass": 1, "samples": 3072,
                                "render_seconds": 0.03072, "batch": f"w:{2 + k}", "more": True}, t))
    n = np.ones((64, 128), int)
    e = np.full((64, 128), 0.5)
    n[:32], e[:32] = 4, 0.015  # the top row after its top-up: one doubling from 4 samples each
    job = JobRecord(id="j", name=None, status="running", priority=0, seq=1, created_at=0.0, started_at=0.0,
                    finished_at=None, width=128, height=64, tile_size=32, tiles_total=8, tiles_done=0, rays=0,
                    samples=0, error=None, batch_id=None, meta={"passes": True, "target_error": 0.01, "max_spp": 64},
                    max_samples=64)
    est = etatrack.Etas().estimate(q, job, _Films(n, e, np.ones((64, 128), bool)), now=t)
    # the bottom row's top-ups and what follows them, as the top row's: 4 x (3072 + 4096), and the top row's 4 x 4096,
    # at the top-ups' 10 us a sample
    assert est.eta == pytest.approx((4 * 3072 + 8 * 4096) * 1e-5, rel=1e-6)
