"""bench/procs.py: the CPU time the service benchmarks charge to a job, read from /proc."""

import os
import threading

from bench.procs import cpu_ns_between, session_thread_ns


def test_cpu_between_two_readings_counts_growth_and_new_threads_and_never_subtracts_an_ended_one():
    before = {(1, 1): 5_000, (1, 2): 9_000_000}  # (1, 2) ends before the second reading: a pool drops idle threads
    after = {(1, 1): 7_500, (1, 3): 1_000}  # (1, 3) started in between
    assert cpu_ns_between(before, after) == 2_500 + 1_000


def test_a_busy_thread_of_this_session_shows_in_the_reading():
    session = os.getsid(0)
    stop = threading.Event()
    ready = threading.Event()

    def spin():
        ready.set()
        x = 0
        while not stop.is_set():
            x += 1

    before = session_thread_ns(session)
    t = threading.Thread(target=spin)
    t.start()
    ready.wait()
    try:
        mine = [k for k in session_thread_ns(session) if k[0] == os.getpid()]
        assert len(mine) >= 2  # this process's threads, each read on its own
        used, reads = 0, 0
        while used <= 1_000_000 and reads < 100_000:  # the spinning thread's time appears, to the nanosecond
            used, reads = cpu_ns_between(before, session_thread_ns(session)), reads + 1
        assert used > 1_000_000
    finally:
        stop.set()
        t.join()


def test_the_stage_breakdown_counts_a_workers_idle_time_once_whatever_its_stages_hold():
    # bench/service_paths.py: from the job's first lease to its last store, the time each worker spent in none of
    # its stages, summed; a pass that gives tiles away stores them inside its trace, which must not count twice
    from bench.service_paths import breakdown

    def row(pid, stage, t0, t1):
        return {"job": "j", "pid": pid, "stage": stage, "t0": t0, "t1": t1}

    rows = [row(1, "lease", 0.0, 0.1), row(1, "trace", 0.1, 0.9), row(1, "store", 0.9, 1.0),
            row(2, "lease", 0.0, 0.1), row(2, "trace", 0.1, 0.4), row(2, "store", 0.3, 0.35), row(2, "store", 0.4, 0.5),
            row(9, "admit.store", 0.0, 1.0)]  # the API's rows are no worker's
    got = breakdown(rows, 0.0)
    assert abs(got["idle"] - 500.0) < 1e-6 and got["last store"] == 1000.0 and got["batches"] == 2
