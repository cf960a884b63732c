"""An external plant for `obsloop run --external plant`: x' = Ax + Bu integrated exactly with a
zero-order hold at the loop rate; each tick it applies the newest control computed for an
earlier tick and publishes the state.

    obsloop schema --run-id demo --python > obsloop_contract.py
    obsloop run --run-id demo --external plant &
    python3 examples/python/plant.py --contract obsloop_contract.py --run-dir runs/demo
"""

import argparse
import math

import iceoryx2 as iox2

from obsloop_ext import load_contract, now_ns, read_run, sleep_until_ns, wake_for


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))] for i in range(len(a))]


def expm(m):
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices)."""
    n = len(m)
    norm = max(sum(abs(v) for v in row) for row in m)
    s = 0
    while norm > 0.5:
        norm /= 2
        s += 1
    a = [[v / 2**s for v in row] for row in m]
    result = [[float(i == j) for j in range(n)] for i in range(n)]
    term = [row[:] for row in result]
    for k in range(1, 20):
        term = [[v / k for v in row] for row in matmul(term, a)]
        result = [[r + t for r, t in zip(rr, tr)] for rr, tr in zip(result, term)]
    for _ in range(s):
        result = matmul(result, result)
    return result


def zoh(a, b, t):
    """Exact discretisation: exp([[A, B], [0, 0]] t) = [[Φ, Γ], [0, I]]."""
    n, p = len(a), len(b[0])
    m = [[0.0] * (n + p) for _ in range(n + p)]
    for i in range(n):
        for j in range(n):
            m[i][j] = a[i][j] * t
        for j in range(p):
            m[i][n + j] = b[i][j] * t
    e = expm(m)
    return [row[:n] for row in e[:n]], [row[n:] for row in e[:n]]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--contract", required=True, help="the module `obsloop schema --python` wrote")
    ap.add_argument("--run-dir", required=True)
    args = ap.parse_args()
    c = load_contract(args.contract)
    run = read_run(args.run_dir)
    if run["contract_version"] != c.CONTRACT_VERSION:
        raise SystemExit(f"contract v{c.CONTRACT_VERSION} module, run is v{run['contract_version']}")
    period, ticks = run["period_ns"], run["ticks"]
    phi, gamma = zoh(run["a"], run["b"], period * 1e-9)
    n, p = len(phi), len(gamma[0])

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = c.node(iox2, "plant")
    state_svc = c.open_topic(iox2, node, "state")
    control_svc = c.open_topic(iox2, node, "control")
    pub = state_svc.publisher_builder().create()
    sub = control_svc.subscriber_builder().create()
    wake = wake_for(c, run, "state")

    # Start once the whole chain is up, so no tick is lost: every stage subscribes to its input
    # before it creates its publisher, so a publisher on each topic means all are listening.
    # `state` also has the launcher's subscriber, and the recorder's when recording.
    listeners = 2 + (1 if run["record"] else 0)
    chain = [c.open_topic(iox2, node, t) for t in ("measurement", "estimate")] + [control_svc]
    while state_svc.dynamic_config.number_of_subscribers < listeners or any(
        t.dynamic_config.number_of_publishers < 1 for t in chain
    ):
        sleep_until_ns(now_ns() + 1_000_000)

    x, u, applied = list(run["x0"]), [0.0] * p, None
    # Tick 0 on the millisecond grid shifted by half of gcd(period, 1 ms), as obsloop's plant
    # does (runtime::schedule::first_tick_ns): no tick meets the kernel's scheduler tick.
    t0 = -(-(now_ns() + 20_000_000) // 1_000_000) * 1_000_000 + math.gcd(period, 1_000_000) // 2
    for k in range(ticks):
        tk = t0 + k * period
        sleep_until_ns(tk)
        while True:
            sample = sub.receive()
            if sample is None:
                break
            m = sample.payload().contents
            if m.h.seq < k and (applied is None or m.h.seq > applied):
                u = [m.u.v[i] for i in range(min(m.u.len, p))]
                applied = m.h.seq
            sample.delete()
        if k > 0:
            x = [sum(phi[i][j] * x[j] for j in range(n)) + sum(gamma[i][j] * u[j] for j in range(p)) for i in range(n)]
        msg = c.StateMsg()
        msg.h.seq, msg.h.t_tick_ns, msg.h.period_ns = k, tk, period
        msg.h.t_sample_ns = now_ns()
        msg.h.flags = c.FLAG_LAST if k + 1 == ticks else 0
        msg.x.len, msg.u_applied.len = n, p
        for i in range(n):
            msg.x.v[i] = x[i]
        for i in range(p):
            msg.u_applied.v[i] = u[i] if k > 0 else 0.0
        msg.h.t_pub_ns = now_ns()
        pub.loan_uninit().write_payload(msg).send()
        if wake:
            wake.notify()
    # The last state's control has no next tick; give the chain a moment to answer it.
    sleep_until_ns(now_ns() + 20_000_000)


if __name__ == "__main__":
    main()
