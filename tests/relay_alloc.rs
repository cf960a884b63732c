//! The pass-through stages' message handling, as `obsloop-sensor` and `obsloop-ekf` run it (the
//! stage runner, `obsloop::runtime::runner::Runner`, with the `SensorTask` or `EkfTask`: wait
//! with the run's strategy, drain, run the stage, publish, record the delay histogram, the
//! settled RSS and staleness) allocates nothing after warm-up, over real iceoryx2 shared memory
//! and under every wait strategy.
//!
//! A feeder thread with its own node plays the upstream stage: it runs the in-process loop
//! (`obsloop::sim::Loop`, the stages built as the services build them) and publishes that loop's
//! plant states (sensor test) or measurements (EKF test) at 1 kHz for 2000 ticks, the last with
//! `FLAG_LAST`, and drains the runner's output. The EKF test loses one measurement on the way
//! (tick `DROPPED`), as the in-process loop does with `Loop::tick_dropping`: the EKF predicts
//! through the gap in both. The runner runs in the test thread; the shared allocator counts per
//! thread, so only the runner's own allocations are seen. The window runs from the task's first
//! input with `seq ≥ WARM_UP` to its last input, so the start-up before the loop (ports,
//! `announce_ready`) and the teardown after it stay outside.
//!
//! The runner's outputs must also be the in-process loop's, bit for bit and in order: it ran
//! the real stage once per input and forwarded every header.

#[path = "common/alloc_count.rs"]
mod alloc_count;

use nalgebra::{DefaultAllocator, Dim, Dyn, U1, U2};
use obsloop::dims::{Alloc, InputDim};
use obsloop::runtime::StageTopics;
use std::path::PathBuf;

use alloc_count::allocations;
use obsloop::runtime::clock::{now_ns, sleep_until_ns};
use obsloop::runtime::message::Stamped;
use obsloop::runtime::msg::{
    EstimateMsg, FLAG_INVALID, FLAG_LAST, Header, MAX_DIM, MeasurementMsg, StateMsg, Values,
};
use obsloop::runtime::ports::{Input, open_topic};
use obsloop::runtime::report::{Detail, End};
use obsloop::runtime::runner::{At, Emit, Runner, Task};
use obsloop::runtime::service::stages;
use obsloop::runtime::settings::{LoopArgs, Settings};
use obsloop::runtime::tasks::{EkfTask, SensorTask};
use obsloop::runtime::wake::Wake;
use obsloop::runtime::{Process, node, shm};
use obsloop::scenario::{SizedScenario, WaitStrategy};
use obsloop::sim::Loop;

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

/// Inputs before the counted window: the pooled sample references and every lazily set-up
/// piece of the ports are in place well before this.
const WARM_UP: u64 = 200;
/// The tick whose measurement the EKF test loses (inside the counted window).
const DROPPED: u64 = 700;
/// How long the feeder waits for the runner to come up, or for its last output.
const PATIENCE_NS: u64 = 30_000_000_000;
/// Iterations with allocations listed in a failure message.
const LISTED: usize = 16;

/// The runner thread's allocation counter, read at the top of the task's `process`.
#[derive(Debug, Default)]
struct Window {
    /// At the first input with `seq ≥ WARM_UP`.
    start: Option<u64>,
    /// At the last input.
    end: Option<u64>,
    prev: u64,
    /// `(seq, n)`: `n` allocations between the task's previous input and `seq`.
    hits: [(u64, u64); LISTED],
    listed: usize,
    /// Inputs handled inside the window.
    inputs: u64,
}

impl Window {
    /// Called once per input, on the runner thread; allocates nothing itself.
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

/// A task with the allocation window around it: what the runner runs, measured.
struct Probe<T> {
    inner: T,
    window: Window,
}

impl<T: Task> Task for Probe<T> {
    type Input = T::Input;
    type Output = T::Output;
    const PROCESS: Process = T::PROCESS;
    const DROP_STALE: bool = T::DROP_STALE;

    #[inline]
    fn process(&mut self, input: &T::Input, at: &At, output: &mut T::Output) -> Emit {
        self.window.see(input.header());
        self.inner.process(input, at, output)
    }

    fn report(&self) -> Detail {
        self.inner.report()
    }
}

/// What one runner run produced.
struct Outcome<Out> {
    end: End,
    received_inputs: u64,
    published: u64,
    lost: u64,
    out_of_order: u64,
    last: Header,
    delays: u64,
    stale_episodes: u64,
    window: Window,
    /// The runner's outputs, as the feeder received them.
    received: Vec<Out>,
    /// The in-process loop's outputs with the headers the runner must have forwarded
    /// (`t_pub_ns` aside).
    expected: Vec<Out>,
    /// What the task reported.
    detail: Detail,
}

/// Runs `task` under the stage runner in this thread against a feeder thread that publishes
/// `source()`'s inputs (one per tick; `None` for a lost one) and collects the outputs.
fn relay<T: Task>(
    s: &Settings,
    source: impl FnMut() -> Option<(T::Input, T::Output)> + Send,
    task: T,
) -> Outcome<T::Output>
where
    T::Input: Send,
    T::Output: Send,
{
    std::thread::scope(|scope| {
        let feeder = scope.spawn(|| feed::<T::Input, T::Output>(s, T::PROCESS, source));
        let node = node::create(s.run_id(), T::PROCESS.name()).unwrap();
        // The counter must see this thread's allocations at all, or a zero proves nothing.
        let probe = alloc_count::allocations_during(|| drop(std::hint::black_box(vec![1u8; 16])));
        assert!(probe > 0, "the counting allocator missed an allocation");
        let probe = Probe {
            inner: task,
            window: Window::default(),
        };
        let mut runner = Runner::new(&node, s, probe).unwrap();
        let end = runner
            .run(&node)
            .unwrap_or_else(|e| panic!("the runner failed: {e}"));
        let (received, expected) = feeder.join().expect("feeder thread panicked");
        Outcome {
            end,
            received_inputs: runner.seq().received,
            published: runner.published,
            lost: runner.seq().lost,
            out_of_order: runner.seq().out_of_order,
            last: runner.last,
            delays: runner.delay.h.len(),
            stale_episodes: runner.watch.episodes,
            detail: runner.task.report(),
            window: std::mem::take(&mut runner.task.window),
            received,
            expected,
        }
    })
}

/// The upstream stage: waits for the relay's `.ready`, then publishes one input per tick at
/// its tick time (notifying the input's event for `event`), draining the output as it goes.
fn feed<In: Stamped, Out: Stamped>(
    s: &Settings,
    role: Process,
    mut source: impl FnMut() -> Option<(In, Out)>,
) -> (Vec<Out>, Vec<Out>) {
    let (input, output) = (role.input().unwrap(), role.output().unwrap());
    let id = s.run_id();
    let node = node::create(id, "feeder").unwrap();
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
    let wake = Wake::open(id, input).unwrap();
    let sub = Input::<Out>::open(&node, id, output, "output").unwrap();
    let drain = |into: &mut Vec<Out>| {
        sub.drain(|m| into.push(m)).unwrap();
    };
    let n = s.ticks as usize;
    let (mut received, mut expected) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let t0 = now_ns() + 2 * s.period_ns;
    for seq in 0..s.ticks {
        let Some((mut msg, mut out)) = source() else {
            continue;
        };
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
        wake.notify();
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
fn bits(v: &Values) -> (u32, [u64; MAX_DIM]) {
    (v.len, v.v.map(f64::to_bits))
}

/// Checks a run's counts, headers, payloads (`payload`: the bits that must match) and the
/// allocation window; `dropped` inputs never reached the runner.
fn verify<Out: Stamped, K: PartialEq + core::fmt::Debug>(
    what: &str,
    o: &Outcome<Out>,
    ticks: u64,
    dropped: u64,
    payload: impl Fn(&Out) -> K,
) {
    eprintln!(
        "{what}: end {:?}, received {}, published {}, window {:?} allocations over {} inputs, \
         stale episodes {}",
        o.end,
        o.received_inputs,
        o.published,
        o.window.allocations(),
        o.window.inputs,
        o.stale_episodes,
    );
    let delivered = ticks - dropped;
    assert_eq!(o.end, End::LastTick, "{what}: the loop ended early");
    assert_eq!(o.received_inputs, delivered, "{what}: inputs received");
    assert_eq!(o.published, delivered, "{what}: outputs published");
    assert_eq!((o.lost, o.out_of_order), (dropped, 0), "{what}: gaps");
    assert_eq!(o.last.seq, ticks - 1);
    assert!(o.last.is_last());
    assert_eq!(o.delays, delivered, "{what}: delays recorded");

    assert_eq!(o.expected.len() as u64, delivered);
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
        delivered - WARM_UP - 1,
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

impl Body<'_> {
    /// Generic over the sizes; the in-process upstream moves to the relay's thread, hence `Send`
    /// (the visitor of `Scenario::with_dims` cannot ask for it, so `check_scenario` dispatches).
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>)
    where
        DefaultAllocator: Alloc<N, NU, M>,
        Loop<N, NU, M>: Send,
    {
        let s = self.s;
        let what = format!("{:?}/{:?}", self.which, s.wait);
        // The upstream: the in-process loop with the stages the services build.
        let mut lp = Loop::new(stages(s, f), true);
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
                    Some((input, out))
                };
                // What obsloop-sensor runs.
                let o = relay(s, source, SensorTask::new(stages(s, f).sensor, f.lqr.n()));
                verify(&what, &o, s.ticks, 0, |m: &MeasurementMsg| {
                    (bits(&m.y), bits(&m.u_applied))
                });
            }
            Which::Ekf => {
                let source = move || {
                    if lp.k == DROPPED {
                        lp.tick_dropping();
                        return None;
                    }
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
                    Some((input, out))
                };
                // What obsloop-ekf runs (its gap prediction and time series included).
                let o = relay(s, source, EkfTask::new(stages(s, f).ekf, s.ticks));
                let Detail::Ekf(report) = &o.detail else {
                    panic!("an EKF task reported {:?}", o.detail)
                };
                assert_eq!(
                    report.gap_predictions, 1,
                    "{what}: the lost tick predicted through"
                );
                verify(&what, &o, s.ticks, 1, |m: &EstimateMsg| {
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
        shm::remove_run_files(std::path::Path::new("/dev/shm"), &self.run_id);
        let _ = std::fs::remove_dir_all(&self.out);
    }
}

fn check(which: Which, wait: WaitStrategy) {
    check_scenario("holonomic", which, wait);
}

fn check_scenario(scenario: &str, which: Which, wait: WaitStrategy) {
    let tag = if scenario == "holonomic" { "h" } else { "d" };
    let run_id =
        format!("relayalloc-{}-{tag}-{which:?}-{wait:?}", std::process::id()).to_lowercase();
    let out = std::env::temp_dir().join(&run_id);
    let _cleanup = Cleanup {
        run_id: run_id.clone(),
        out: out.clone(),
    };
    let args = LoopArgs {
        rate_hz: Some(1000.0),
        duration: Some(2.0),
        wait: Some(wait),
        out: Some(out),
        ..LoopArgs::for_scenario(scenario)
    };
    let s = Settings::resolve(args, run_id, false, false).unwrap();
    assert_eq!(s.ticks, 2000);
    let body = Body { s: &s, which };
    let sc = &s.scenario;
    if scenario == "holonomic" {
        body.run(&SizedScenario::<U2, U2, U1>::fixed(sc).unwrap());
    } else {
        let dyn_dims = (Dyn(sc.n()), Dyn(sc.p()), Dyn(sc.m()));
        body.run(&SizedScenario::new(sc, dyn_dims.0, dyn_dims.1, dyn_dims.2).unwrap());
    }
}

#[test]
fn sensor_relay_spin_allocates_nothing_after_warm_up() {
    check(Which::Sensor, WaitStrategy::Spin);
}

#[test]
fn sensor_relay_event_allocates_nothing_after_warm_up() {
    check(Which::Sensor, WaitStrategy::Event);
}

#[test]
fn sensor_relay_hybrid_allocates_nothing_after_warm_up() {
    check(Which::Sensor, WaitStrategy::Hybrid);
}

#[test]
fn ekf_relay_spin_allocates_nothing_after_warm_up() {
    check(Which::Ekf, WaitStrategy::Spin);
}

#[test]
fn ekf_relay_event_allocates_nothing_after_warm_up() {
    check(Which::Ekf, WaitStrategy::Event);
}

#[test]
fn ekf_relay_hybrid_allocates_nothing_after_warm_up() {
    check(Which::Ekf, WaitStrategy::Hybrid);
}

/// (5, 2, 3) is not compiled in: the same relays at run-time sizes allocate nothing either.
#[test]
fn sensor_relay_at_a_run_time_size_allocates_nothing_after_warm_up() {
    check_scenario(
        "tests/data/linear-5-2-3.toml",
        Which::Sensor,
        WaitStrategy::Hybrid,
    );
}

#[test]
fn ekf_relay_at_a_run_time_size_allocates_nothing_after_warm_up() {
    check_scenario(
        "tests/data/linear-5-2-3.toml",
        Which::Ekf,
        WaitStrategy::Hybrid,
    );
}
