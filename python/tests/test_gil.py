"""The GIL is released while Rust computes."""

import os
import threading
import time

import pytest

import obsloop

# One call that takes long enough (tens of milliseconds) for thread start-up to be noise.
SCENARIO = "holonomic"


def work():
    obsloop.optimise(SCENARIO, threads=1, restarts=1)


def test_python_runs_while_rust_computes():
    # The main thread keeps stamping the time while a worker is inside one call; had the call
    # held the GIL, no stamp could fall strictly inside it.
    span = []

    def worker():
        t0 = time.perf_counter()
        work()
        span.extend([t0, time.perf_counter()])

    w = threading.Thread(target=worker)
    stamps = []
    w.start()
    while w.is_alive():
        stamps.append(time.perf_counter())
        time.sleep(0)
    w.join()
    t0, t1 = span
    inside = sum(t0 < s < t1 for s in stamps)
    assert inside >= 10, (inside, t1 - t0)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_two_threads_finish_clearly_faster_than_two_calls_in_a_row():
    def serial():
        t0 = time.perf_counter()
        work()
        work()
        return time.perf_counter() - t0

    def parallel():
        threads = [threading.Thread(target=work) for _ in range(2)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return time.perf_counter() - t0

    work()  # warm caches and the allocator
    # Best of several rounds, interleaved, so a burst of load on a shared host hits both alike.
    s, p = [], []
    for _ in range(7):
        s.append(serial())
        p.append(parallel())
    # Held GIL: parallel ≈ serial (ratio ≈ 1). Released on 2 cores: ratio ≈ 0.5.
    ratio = min(p) / min(s)
    assert ratio < 0.8, (ratio, s, p)
