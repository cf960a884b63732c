"""Two threads each evaluating at once against two calls in a row: the wall-time ratio is about
0.5 when the GIL is released on two free cores, about 1 if the calls serialise. A timing, so a
bench and not a test (python/tests/test_gil.py proves the release without timing).

    python python/bench/gil.py [--rounds 5]

Prints one JSON object: the ratio for obsloop.optimise and for a GIL-free reference (hashing a
large buffer), which tells whether the host had two free cores at the time.
"""

import argparse
import hashlib
import json
import threading
import time

import obsloop


def work():
    obsloop.optimise("holonomic", threads=1, restarts=1)


def pair_ratios(calls, rounds):
    """For each call: best two-thread wall time over best two-calls-in-a-row wall time. The
    calls' rounds are interleaved, so a burst of load elsewhere hits them all alike."""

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
        call()
    s = [[] for _ in calls]
    p = [[] for _ in calls]
    for _ in range(rounds):
        for i, call in enumerate(calls):
            s[i].append(serial(call))
            p[i].append(parallel(call))
    return [min(pi) / min(si) for si, pi in zip(s, p)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    rounds = ap.parse_args().rounds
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

    ref, ratio = pair_ratios([reference, work], rounds)
    print(json.dumps({"one_call_s": one, "optimise_ratio": ratio, "reference_ratio": ref}))


if __name__ == "__main__":
    main()
