//! The pass-through stages' message handling (`relay::run`, as `obsloop-sensor` and
//! `obsloop-ekf` run it: wait with the run's strategy, drain, run the stage, publish, record the
//! delay histogram, the settled RSS and staleness) allocates nothing after warm-up, over real
//! iceoryx2 shared memory and under every wait strategy.
//!
//! A feeder thread with its own node plays the upstream stage: it runs the in-process loop
//! (`obsloop::sim::Loop`, the stages built as the services build them) and publishes that loop's
//! plant states (sensor test) or measurements (EKF test) at 1 kHz for 2000 ticks, the last with
//! `FLAG_LAST`, and drains the relay's output. The relay runs in the test thread; the shared
//! allocator counts per thread, so only the relay's own allocations are seen. The window runs from
//! the stage closure's first input with `seq ≥ WARM_UP` to its last input, so the start-up before
//! the loop (ports, `announce_ready`) and the teardown after it stay outside.
//!
//! The relay's outputs must also be the in-process loop's, bit for bit and in order: the relay ran
//! the real stage once per input and forwarded every header.

#[path = "../services/common/mod.rs"]
mod common;
#[path = "common/counting_alloc.rs"]
mod counting_alloc;

use std::path::PathBuf;

use obsloop::scenario::{SizedScenario, WithDims};
use obsloop::sim::Loop;
use obsloop::transport::{
    EstimateMsg, FLAG_INVALID, FLAG_LAST, Header, MAX_DIM, MeasurementMsg, StateMsg, Topic, Vec8,
    open_event, open_topic,
};

use common::args::{ServiceArgs, Settings};
use common::clock::{now_ns, sleep_until_ns};
use common::layout::Role;
use common::passthrough::{EkfRelay, SensorRelay};
use common::relay::{RelayStats, Stamped};
use common::schedule::End;
use counting_alloc::allocations;

#[global_allocator]
static A: counting_alloc::Counting = counting_alloc::Counting;

/// Inputs before the counted window: the pooled sample references and every lazily set-up
/// piece of the ports are in place well before this.
const WARM_UP: u64 = 200;
/// How long the feeder waits for the relay to come up, or for its last output.
const PATIENCE_NS: u64 = 30_000_000_000;
/// Iterations with allocations listed in a failure message.
const LISTED: usize = 16;

/// The relay thread's allocation counter, read at the top of the stage closure.
#[derive(Debug, Default)]
struct Window {
    /// At the first input with `seq ≥ WARM_UP`.
    start: Option<u64>,
    /// At the last input.
    end: Option<u64>,
    prev: u64,
    /// `(seq, n)`: `n` allocations between the closure's previous input and `seq`.
    hits: [(u64, u64); LISTED],
    listed: usize,
    /// Inputs handled inside the window.
    inputs: u64,
}

impl Window {
    /// Called once per input, on the relay thread; allocates nothing itself.
    #[inline]
    fn see(&mut self, h: &Header) {
        let now = allocations();
        if self.start.is_none() {
            if h.seq >= WARM_UP {
                self.start = Some(now);
            }
        } else if self.end.is_none() {
            self.inputs += 1;
            if now > self.prev && self.listed < LISTED {
                self.hits[self.listed] = (h.seq, now - self.prev);
                self.listed += 1;
            }
            if h.is_last() {
                self.end = Some(now);
            }
        }
        self.prev = now;
    }

    fn allocations(&self) -> Option<u64> {
        Some(self.end? - self.start?)
    }
}

/// What one relay run produced.
struct Outcome<Out> {
    stats: RelayStats,
    window: Window,
    /// The relay's outputs, as the feeder received them.
    received: Vec<Out>,
    /// The in-process loop's outputs with the headers the relay must have forwarded
    /// (`t_pub_ns` aside).
    expected: Vec<Out>,
}

/// Runs `stage` under `relay::run` in this thread against a feeder thread that publishes
/// `source()`'s inputs (one per tick) and collects the outputs.
fn relay<In: Stamped + Send, Out: Stamped + Send>(
    s: &Settings,
    role: Role,
    input: Topic,
    output: Topic,
    source: impl FnMut() -> (In, Out) + Send,
    mut stage: impl FnMut(&In) -> Out,
) -> Outcome<Out> {
    std::thread::scope(|scope| {
        let feeder = scope.spawn(|| feed(s, role, input, output, source));
        let node = common::node::create(s.run_id(), role.name()).unwrap();
        // The counter must see this thread's allocations at all, or a zero proves nothing.
        let probe =
            counting_alloc::allocations_during(|| drop(std::hint::black_box(vec![1u8; 16])));
        assert!(probe > 0, "the counting allocator missed an allocation");
        let mut window = Window::default();
        let stats = common::relay::run(&node, s, role, input, output, "relay", |m: &In| {
            window.see(m.header());
            stage(m)
        });
        let (received, expected) = feeder.join().expect("feeder thread panicked");
        Outcome {
            stats: stats.unwrap_or_else(|e| panic!("relay::run failed: {e}")),
            window,
            received,
            expected,
        }
    })
}

/// The upstream stage: waits for the relay's `.ready`, then publishes one input per tick at
/// its tick time (notifying the input's event for `event`), draining the output as it goes.
fn feed<In: Stamped, Out: Stamped>(
    s: &Settings,
    role: Role,
    input: Topic,
    output: Topic,
    mut source: impl FnMut() -> (In, Out),
) -> (Vec<Out>, Vec<Out>) {
    let id = s.run_id();
    let node = common::node::create(id, "feeder").unwrap();
    // Opening after the relay has its ports avoids racing it to create the services.
    let ready = s.out.join(format!("{}.ready", role.name()));
    let give_up = now_ns() + PATIENCE_NS;
    while !ready.exists() {
        assert!(now_ns() < give_up, "the relay never announced itself ready");
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let publ = open_topic::<_, In>(&node, id, input)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let notifier = open_event(&node, id, input)
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();
    let sub = open_topic::<_, Out>(&node, id, output)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let drain = |into: &mut Vec<Out>| {
        while let Some(sample) = sub.receive().unwrap() {
            into.push(*sample.payload());
        }
    };
    let n = s.ticks as usize;
    let (mut received, mut expected) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let t0 = now_ns() + 2 * s.period_ns;
    for seq in 0..s.ticks {
        let (mut msg, mut out) = source();
        let t_tick_ns = t0 + seq * s.period_ns;
        sleep_until_ns(t_tick_ns);
        *msg.header_mut() = Header {
            seq,
            t_tick_ns,
            t_sample_ns: t_tick_ns,
            t_pub_ns: now_ns(),
            t_prev_pub_ns: 0,
            period_ns: s.period_ns,
            flags: if seq + 1 == s.ticks { FLAG_LAST } else { 0 },
            _pad: 0,
        };
        let h = *msg.header();
        publ.send_copy(msg).unwrap();
        let _ = notifier.notify();
        let oh = out.header_mut();
        *oh = Header {
            t_prev_pub_ns: h.t_pub_ns,
            flags: oh.flags | h.flags,
            ..h
        };
        expected.push(out);
        drain(&mut received);
    }
    let give_up = now_ns() + PATIENCE_NS;
    while received.last().is_none_or(|m| !m.header().is_last()) && now_ns() < give_up {
        std::thread::sleep(std::time::Duration::from_millis(1));
        drain(&mut received);
    }
    (received, expected)
}

/// A vector's length and bits (NaN-proof equality).
fn bits(v: &Vec8) -> (u32, [u64; MAX_DIM]) {
    (v.len, v.v.map(f64::to_bits))
}

/// Checks a run's counts, headers, payloads (`payload`: the bits that must match) and the
/// allocation window.
fn verify<Out: Stamped, K: PartialEq + core::fmt::Debug>(
    what: &str,
    o: &Outcome<Out>,
    ticks: u64,
    payload: impl Fn(&Out) -> K,
) {
    let st = &o.stats;
    eprintln!(
        "{what}: end {:?}, received {}, published {}, window {:?} allocations over {} inputs, \
         stale episodes {}",
        st.end,
        st.seq.received,
        st.published,
        o.window.allocations(),
        o.window.inputs,
        st.watch.episodes,
    );
    assert_eq!(st.end, End::LastTick, "{what}: the loop ended early");
    assert_eq!(st.seq.received, ticks, "{what}: inputs received");
    assert_eq!(st.published, ticks, "{what}: outputs published");
    assert_eq!((st.seq.lost, st.seq.out_of_order), (0, 0), "{what}: gaps");
    assert_eq!(st.last.seq, ticks - 1);
    assert!(st.last.is_last());
    assert_eq!(st.delay.h.len(), ticks, "{what}: delays recorded");

    assert_eq!(o.expected.len() as u64, ticks);
    assert_eq!(
        o.received.len(),
        o.expected.len(),
        "{what}: outputs the feeder received"
    );
    for (r, e) in o.received.iter().zip(&o.expected) {
        let (mut rh, mut eh) = (*r.header(), *e.header());
        assert!(
            rh.t_pub_ns >= rh.t_prev_pub_ns,
            "{what}: published before its input: {rh:?}"
        );
        rh.t_pub_ns = 0;
        eh.t_pub_ns = 0;
        assert_eq!(rh, eh, "{what}: header of tick {}", eh.seq);
        assert_eq!(payload(r), payload(e), "{what}: payload of tick {}", eh.seq);
    }

    let w = &o.window;
    assert_eq!(
        w.inputs,
        ticks - WARM_UP - 1,
        "{what}: inputs inside the window"
    );
    assert_eq!(
        w.allocations(),
        Some(0),
        "{what}: allocations after warm-up; (seq, allocations) where they appeared: {:?}",
        &w.hits[..w.listed]
    );
}

#[derive(Debug, Clone, Copy)]
enum Which {
    Sensor,
    Ekf,
}

struct Body<'a> {
    s: &'a Settings,
    which: Which,
}

impl WithDims for Body<'_> {
    type Output = ();
    fn run<const N: usize, const NU: usize, const M: usize>(self, f: &SizedScenario<N, NU, M>) {
        let s = self.s;
        let what = format!("{:?}/{:?}", self.which, s.wait);
        // The upstream: the in-process loop with the stages the services build.
        let mut lp = Loop::new(common::stage::stages(s, f), true);
        match self.which {
            Which::Sensor => {
                let source = move || {
                    lp.tick();
                    let mut input = StateMsg::default();
                    input.x.set(&lp.x);
                    input.u_applied.set(&lp.ekf_input.u);
                    let mut out = MeasurementMsg {
                        u_applied: input.u_applied,
                        ..MeasurementMsg::default()
                    };
                    out.y.set(&lp.reading.y);
                    if !lp.reading.valid {
                        out.h.flags |= FLAG_INVALID;
                    }
                    (input, out)
                };
                // What services/sensor.rs runs.
                let mut r = SensorRelay::new(common::stage::stages(s, f).sensor);
                let stage = |m: &StateMsg| r.on_state(m);
                let o = relay(
                    s,
                    Role::Sensor,
                    Topic::State,
                    Topic::Measurement,
                    source,
                    stage,
                );
                verify(&what, &o, s.ticks, |m: &MeasurementMsg| {
                    (bits(&m.y), bits(&m.u_applied))
                });
            }
            Which::Ekf => {
                let source = move || {
                    lp.tick();
                    let mut input = MeasurementMsg::default();
                    input.y.set(&lp.reading.y);
                    input.u_applied.set(&lp.ekf_input.u);
                    if !lp.reading.valid {
                        input.h.flags |= FLAG_INVALID;
                    }
                    let mut out = EstimateMsg::default();
                    out.x_hat.set(&lp.estimate.x_hat);
                    out.sigma.set(&lp.estimate.sigma);
                    (input, out)
                };
                // What services/ekf.rs runs (its gap prediction and time series included).
                let mut r = EkfRelay::new(common::stage::stages(s, f).ekf, s.ticks);
                let mut gap_predictions = 0;
                let stage = |m: &MeasurementMsg| {
                    let out = r.on_measurement(m);
                    gap_predictions = r.gap_predictions;
                    out
                };
                let o = relay(
                    s,
                    Role::Ekf,
                    Topic::Measurement,
                    Topic::Estimate,
                    source,
                    stage,
                );
                assert_eq!(gap_predictions, 0);
                verify(&what, &o, s.ticks, |m: &EstimateMsg| {
                    (bits(&m.x_hat), bits(&m.sigma))
                });
            }
        }
    }
}

/// Removes the run's shared-memory files and telemetry directory, also after a failed
/// assertion (the nodes are gone by then: they live inside `Body::run`).
struct Cleanup {
    run_id: String,
    out: PathBuf,
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        obsloop::transport::remove_run_files(std::path::Path::new("/dev/shm"), &self.run_id);
        let _ = std::fs::remove_dir_all(&self.out);
    }
}

fn check(which: Which, wait: &str) {
    let run_id = format!("relayalloc-{}-{which:?}-{wait}", std::process::id()).to_lowercase();
    let out = std::env::temp_dir().join(&run_id);
    let _cleanup = Cleanup {
        run_id: run_id.clone(),
        out: out.clone(),
    };
    let s = Settings::resolve(ServiceArgs {
        scenario: "holonomic".into(),
        run_id,
        rate_hz: Some(1000.0),
        duration: Some(2.0),
        wait: Some(wait.parse().unwrap()),
        out: Some(out),
        pin: false,
        rt: false,
        seed: 1,
        gain_delay: None,
    })
    .unwrap();
    assert_eq!(s.ticks, 2000);
    s.scenario.with_dims(Body { s: &s, which }).unwrap();
}

#[test]
fn sensor_relay_spin_allocates_nothing_after_warm_up() {
    check(Which::Sensor, "spin");
}

#[test]
fn sensor_relay_event_allocates_nothing_after_warm_up() {
    check(Which::Sensor, "event");
}

#[test]
fn sensor_relay_hybrid_allocates_nothing_after_warm_up() {
    check(Which::Sensor, "hybrid");
}

#[test]
fn ekf_relay_spin_allocates_nothing_after_warm_up() {
    check(Which::Ekf, "spin");
}

#[test]
fn ekf_relay_event_allocates_nothing_after_warm_up() {
    check(Which::Ekf, "event");
}

#[test]
fn ekf_relay_hybrid_allocates_nothing_after_warm_up() {
    check(Which::Ekf, "hybrid");
}
