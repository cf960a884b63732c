"""The GIL is released while Rust computes."""

import threading
import time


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
