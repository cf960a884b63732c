"""An outside plant or sensor written from `obsloop schema --run-id ID --json` alone (issue 27):
no obsloop module, no generated code. Every struct is built from the JSON's field types and
checked against its offsets and sizes; the tick grid, the system and the wake counter come from
its `run` and `rules`.

    python3 from_schema.py plant|sensor OBSLOOP RUN_ID RUN_DIR [--no-bump]
"""

import ctypes, json, math, mmap, os, platform, random, subprocess, sys, time

import iceoryx2 as iox2

role, obsloop, run_id, run_dir = sys.argv[1:5]
bump_wake = "--no-bump" not in sys.argv


def schema():
    """The contract with the run's parameters: the launcher writes run.json first."""
    deadline = time.monotonic() + 30
    while True:
        cmd = [obsloop, "schema", "--run-id", run_id, "--run-dir", run_dir, "--json"]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode == 0:
            return json.loads(p.stdout)
        if time.monotonic() > deadline:
            sys.exit(p.stderr)
        time.sleep(0.02)


C = schema()
RUN, RULES, K = C["run"], C["rules"], C["constants"]
TOPICS = {t["topic"]: t for t in C["topics"]}
PRIM = {"u8": ctypes.c_uint8, "u32": ctypes.c_uint32, "u64": ctypes.c_uint64, "f64": ctypes.c_double}
T = {}


def ctype(t):
    if isinstance(t, str):
        return PRIM[t]
    if "array" in t:
        return ctype(t["array"]["of"]) * t["array"]["len"]
    return T[t["struct"]]


for t in C["types"]:  # each after the structs it holds
    fields = [(f["name"], ctype(f["type"])) for f in t["fields"]]
    cls = type(t["name"], (ctypes.Structure,), {"_fields_": fields, "type_name": staticmethod(lambda n=t["type_name"]: n)})
    assert (ctypes.sizeof(cls), ctypes.alignment(cls)) == (t["size"], t["align"]), t["name"]
    assert [getattr(cls, f["name"]).offset for f in t["fields"]] == [f["offset"] for f in t["fields"]], t["name"]
    T[t["name"]] = cls

cfg = iox2.config.default()
cfg.global_cfg.prefix = iox2.FileName.new(C["config"]["prefix"])
cfg.global_cfg.root_path = iox2.Path.new(C["config"]["root_path"])
iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
node = iox2.NodeBuilder.new().name(iox2.NodeName.new(role)).config(cfg).create(iox2.ServiceType.Ipc)
services = {}


def topic(name):
    if name not in services:
        t, q = TOPICS[name], TOPICS[name]["qos"]
        b = node.service_builder(iox2.ServiceName.new(t["service_name"])).publish_subscribe(T[t["payload"]])
        services[name] = (
            b.enable_safe_overflow(q["safe_overflow"]).history_size(q["history"])
            .subscriber_max_buffer_size(q["subscriber_max_buffer_size"])
            .subscriber_max_borrowed_samples(q["subscriber_max_borrowed_samples"])
            .max_publishers(q["max_publishers"]).max_subscribers(q["max_subscribers"])
            .max_nodes(q["max_nodes"]).open_or_create()
        )
    return services[name]


class Wake:
    """rules.wake: a shared u32 futex word in a file the launcher created."""

    W = RULES["wake"]
    syscall = ctypes.CDLL(None).syscall

    def __init__(self, name):
        fd = os.open(TOPICS[name]["wake_file"], os.O_RDWR)
        self.map = mmap.mmap(fd, self.W["size_bytes"])
        os.close(fd)
        self.word = ctypes.c_uint32.from_buffer(self.map)
        self.nr = self.W["sys_futex"][platform.machine()]

    def futex(self, op, val, timeout=None):
        self.syscall(ctypes.c_long(self.nr), ctypes.c_void_p(ctypes.addressof(self.word)), ctypes.c_int(op), ctypes.c_uint32(val), timeout)

    def bump(self):
        self.word.value = (self.word.value + 1) & 0xFFFFFFFF
        self.futex(self.W["futex_wake_op"], self.W["wake_count"])

    def wait(self, seen, ns):
        ts = (ctypes.c_long * 2)(ns // 1_000_000_000, ns % 1_000_000_000)
        self.futex(self.W["futex_wait_op"], seen, ctypes.byref(ts))


def now():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def send(pub, msg, wake):
    msg.h.t_pub_ns = now()
    pub.loan_uninit().write_payload(msg).send()
    if wake and bump_wake:
        wake.bump()


def expm(m):
    """e^m by scaling and squaring a Taylor series (small matrices)."""
    n, s = len(m), 0
    while max(sum(map(abs, r)) for r in m) / 2**s > 0.5:
        s += 1
    a = [[v / 2**s for v in r] for r in m]
    mul = lambda x, y: [[sum(x[i][k] * y[k][j] for k in range(n)) for j in range(n)] for i in range(n)]
    e = [[float(i == j) for j in range(n)] for i in range(n)]
    term = [r[:] for r in e]
    for k in range(1, 20):
        term = [[v / k for v in r] for r in mul(term, a)]
        e = [[x + y for x, y in zip(r, q)] for r, q in zip(e, term)]
    for _ in range(s):
        e = mul(e, e)
    return e


def plant():
    n, p, period = RUN["n"], RUN["p"], RUN["period_ns"]
    # x_k = Φx_{k−1} + Γu: exp([[A, B], [0, 0]]·T) = [[Φ, Γ], [0, I]] (msg StateMsg.x's rule).
    m = [RUN["a"][i] + RUN["b"][i] for i in range(n)] + [[0.0] * (n + p) for _ in range(p)]
    e = expm([[v * period * 1e-9 for v in r] for r in m])
    phi, gamma = [r[:n] for r in e[:n]], [r[n:] for r in e[:n]]
    sub = topic("control").subscriber_builder().create()
    pub = topic("state").publisher_builder().create()
    wake = Wake("state") if RUN["wait"] == "event" else None
    # rules.tick0: the whole chain connected, then t0 on the shifted 1 ms grid.
    while any(topic(t).dynamic_config.number_of_publishers < w["publishers"] or topic(t).dynamic_config.number_of_subscribers < w["subscribers"] for t, w in RUN["wait_for"].items()):
        time.sleep(0.001)
    t0 = -(-(now() + 20_000_000) // 1_000_000) * 1_000_000 + math.gcd(period, 1_000_000) // 2
    x, u, applied = list(RUN["x0"]), [0.0] * p, None
    for k in range(RUN["ticks"]):
        tk = t0 + k * period
        while now() < tk:
            time.sleep(max(0, tk - now() - 200_000) * 1e-9)
        while (s := sub.receive()) is not None:
            c = s.payload().contents
            if c.h.seq < k and (applied is None or c.h.seq > applied) and c.u.len == p:
                u, applied = list(c.u.v[:p]), c.h.seq
            s.delete()
        stale = applied is None or k - applied > RUN["stale_after"]
        ua = [0.0] * p if stale else u
        if k > 0:
            x = [sum(phi[i][j] * x[j] for j in range(n)) + sum(gamma[i][j] * ua[j] for j in range(p)) for i in range(n)]
        msg = T["StateMsg"]()
        msg.h.seq, msg.h.t_tick_ns, msg.h.period_ns, msg.h.t_sample_ns = k, tk, period, now()
        msg.h.flags = K["flag_last"] if k == RUN["last_seq"] else 0
        msg.x.len, msg.u_applied.len = n, p
        msg.x.v[:n], msg.u_applied.v[:p] = x, ua
        send(pub, msg, wake)
    time.sleep(0.05)  # rules.end: the last control may still come


def measure(x):
    m = RUN["measurement"]
    if m["kind"] == "ratio":
        return None if any(abs(x[d]) < 1e-9 for d in m["den"]) else [x[a] / x[b] for a, b in zip(m["num"], m["den"])]
    if m["kind"] == "linear":
        return [sum(c * v for c, v in zip(r, x)) for r in m["c"]]
    if m["kind"] == "range":
        return [math.dist(x[: m["dim"]], b) for b in m["beacons"]]
    return [math.atan2(x[1] - b[1], x[0] - b[0]) for b in m["beacons"]]


def sensor():
    sub = topic("state").subscriber_builder().create()
    pub = topic("measurement").publisher_builder().create()
    event = RUN["wait"] == "event"
    wake_in, wake = (Wake("state"), Wake("measurement")) if event else (None, None)
    rng, done = random.Random(RUN["seed"]), False
    while not done:
        seen = wake_in.word.value if event else 0
        s = sub.receive()
        if s is None:
            wake_in.wait(seen, RUN["event_timeout_ns"]) if event else time.sleep(2e-5)
            continue
        st = s.payload().contents
        out = T["MeasurementMsg"]()
        out.h, out.u_applied = st.h, st.u_applied
        out.h.t_prev_pub_ns = st.h.t_pub_ns
        x = list(st.x.v[: st.x.len])
        y = measure(x) if st.x.len == RUN["n"] and all(map(math.isfinite, x)) else None
        if y is None:
            out.h.flags |= K["flag_invalid"]
        else:
            out.y.len = len(y)
            out.y.v[: len(y)] = [v + rng.gauss(0.0, sd) for v, sd in zip(y, RUN["noise_std"])]
        done = bool(st.h.flags & K["flag_last"])
        s.delete()
        send(pub, out, wake)


{"plant": plant, "sensor": sensor}[role]()
# The services before the node, now: iceoryx2 removes a port's shared memory when it is dropped,
# and the interpreter's exit does not promise to drop module globals.
services.clear()
del node
