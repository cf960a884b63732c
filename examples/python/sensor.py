"""An external sensor for `obsloop run --external sensor`: for each state the plant publishes it
computes y = h(x) + v (v Gaussian, the scenario's noise_std) and publishes the measurement with
the state's header and control forwarded.

    obsloop schema --run-id demo --python > obsloop_contract.py
    obsloop run --run-id demo --external sensor &
    python3 examples/python/sensor.py --contract obsloop_contract.py --run-dir runs/demo
"""

import argparse
import math
import random

import iceoryx2 as iox2

from obsloop_ext import load_contract, now_ns, read_run, sleep_until_ns, wake_for


def model(m):
    """h(x) for the scenario's measurement (None where it is undefined)."""
    kind = m["kind"]
    if kind == "ratio":
        def h(x):
            if any(abs(x[d]) < 1e-9 for d in m["den"]):
                return None
            return [x[a] / x[b] for a, b in zip(m["num"], m["den"])]
    elif kind == "bearing":
        def h(x):
            return [math.atan2(x[1] - b[1], x[0] - b[0]) for b in m["beacons"]]
    elif kind == "range":
        def h(x):
            return [math.sqrt(sum((x[d] - b[d]) ** 2 for d in range(m["dim"]))) for b in m["beacons"]]
    elif kind == "linear":
        def h(x):
            return [sum(c * v for c, v in zip(row, x)) for row in m["c"]]
    else:
        raise SystemExit(f"measurement kind {kind!r} is not implemented here")
    return h


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--contract", required=True, help="the module `obsloop schema --python` wrote")
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--corrupt-every", type=int, default=0, help="fault injection: a NaN reading every N-th tick")
    args = ap.parse_args()
    c = load_contract(args.contract)
    run = read_run(args.run_dir)
    h, noise = model(run["measurement"]), run["noise_std"]
    rng = random.Random(run["seed"])

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = c.node(iox2, "sensor")
    sub = c.open_topic(iox2, node, "state").subscriber_builder().create()
    pub = c.open_topic(iox2, node, "measurement").publisher_builder().create()
    wake = wake_for(c, run, "measurement")

    done = False
    while not done:
        sample = sub.receive()
        if sample is None:
            sleep_until_ns(now_ns() + 20_000, spin_ns=20_000)
            continue
        s = sample.payload().contents
        x = [s.x.v[i] for i in range(s.x.len)]
        out = c.MeasurementMsg()
        out.h = s.h
        out.h.t_prev_pub_ns = s.h.t_pub_ns
        out.u_applied = s.u_applied
        y = h(x) if all(math.isfinite(v) for v in x) else None
        if y is None or not all(math.isfinite(v) for v in y):
            out.h.flags |= c.FLAG_INVALID
            y = []
        out.y.len = len(y)
        for j, v in enumerate(y):
            out.y.v[j] = v + rng.gauss(0.0, noise[j])
        if args.corrupt_every and s.h.seq % args.corrupt_every == args.corrupt_every - 1:
            out.y.v[0] = float("nan")
        done = bool(s.h.flags & c.FLAG_LAST)
        sample.delete()
        out.h.t_pub_ns = now_ns()
        pub.loan_uninit().write_payload(out).send()
        if wake:
            wake.notify()


if __name__ == "__main__":
    main()
