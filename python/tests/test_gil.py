"""The GIL is released while Rust computes."""

import hashlib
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


def pair_ratios(calls, rounds=5):
    """For each call: best two-thread wall time over best two-calls-in-a-row wall time (≈ 1 if
    the calls serialise, ≈ 0.5 if they run on two cores). The calls' rounds are interleaved, so a
    burst of load elsewhere on a shared host hits them all alike."""

    def serial(call):
        t0 = time.perf_counter()
        call()
        call()
        return time.perf_counter() - t0

    def parallel(call):
        threads = [threading.Thread(target=call) for _ in range(2)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return time.perf_counter() - t0

    for call in calls:
        call()  # warm caches and the allocator
    s = [[] for _ in calls]
    p = [[] for _ in calls]
    for _ in range(rounds):
        for i, call in enumerate(calls):
            s[i].append(serial(call))
            p[i].append(parallel(call))
    return [min(pi) / min(si) for si, pi in zip(s, p)]


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_two_threads_finish_clearly_faster_than_two_calls_in_a_row():
    # The reference: hashing a large buffer, which CPython does with the GIL released. It tells
    # whether this host has two free cores right now (other builds may be using them).
    t0 = time.perf_counter()
    work()
    one = time.perf_counter() - t0
    block = b"\0" * (8 << 20)
    t0 = time.perf_counter()
    hashlib.sha256(block).digest()
    reps = max(1, round(one / max(time.perf_counter() - t0, 1e-6)))

    def reference():
        for _ in range(reps):
            hashlib.sha256(block).digest()

    ref, ratio = pair_ratios([reference, work])
    if ref >= 0.75:
        pytest.skip(f"no two free cores: the GIL-free reference ran {ref:.2f}x the serial time")
    # Held GIL: ratio ≈ 1 while the reference is ≈ 0.5.
    assert ratio < max(0.8, ref + 0.15), (ratio, ref)
