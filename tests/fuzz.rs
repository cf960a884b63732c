//! Fuzzing the outside boundary: this test takes the plant's place (`--external plant`) and
//! publishes adversarial states (random raw bytes, wrong `Values.len`, NaN, ±inf, huge values,
//! random flags, random sequence numbers), and beside them random gain sets on `gains`, one per
//! tick of a short recorded run. No obsloop process may panic, no non-finite control may be
//! published, and the garbage must show in the summary's counts. Seeded, so a failure repeats;
//! no timing thresholds.

mod common;

use obsloop::runtime::StageTopics;
use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::PortFactory;
use obsloop::rng::SplitMix64;
use obsloop::runtime::Process;
use obsloop::runtime::clock::now_ns;
use obsloop::runtime::message::Stamped;
use obsloop::runtime::msg::{
    ControlMsg, EstimateMsg, FLAG_LAST, GainsMsg, MAX_DIM, MeasurementMsg, StateMsg, Values,
};
use obsloop::runtime::msg::{Header, Plain};
use obsloop::runtime::ports::{Input, open_topic, publisher};
use obsloop::runtime::record::{self, RECORD_DIR, topic_path};
use obsloop::runtime::report::RunInfo;
use obsloop::runtime::topics::Topic;
use obsloop::runtime::wake::Wake;
use serde_json::Value;

use common::{obsloop, out_dir, run_id, shm_entries};

/// How long the run may take before the test gives up on it (it is a 2 s loop).
const RUN_LIMIT: Duration = Duration::from_secs(90);

/// Any bit pattern as a `T` (every payload is plain old data: any bytes are a valid value).
fn raw<T: Copy + Default>(rng: &mut SplitMix64) -> T {
    let mut v = T::default();
    // SAFETY: `T` is a `#[repr(C)]` payload of integers and floats only (`Plain`).
    let bytes =
        unsafe { core::slice::from_raw_parts_mut((&mut v as *mut T).cast::<u8>(), size_of::<T>()) };
    for b in bytes {
        *b = rng.next_u64() as u8;
    }
    v
}

/// A value a careless or hostile outside process might send.
fn nasty(rng: &mut SplitMix64) -> f64 {
    match rng.next_u64() % 8 {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => f64::NEG_INFINITY,
        3 => f64::MAX,
        4 => -1e300,
        5 => f64::MIN_POSITIVE / 2.0,
        6 => f64::from_bits(rng.next_u64()),
        _ => rng.uniform(-1.0, 1.0),
    }
}

/// A vector of `n` entries, or of a wrong length (0, too long, past the capacity, any).
fn vector(rng: &mut SplitMix64, n: usize) -> Values {
    let mut v = Values::default();
    for x in &mut v.v {
        *x = nasty(rng);
    }
    v.len = match rng.next_u64() % 6 {
        0 => 0,
        1 => n as u32 + 1,
        2 => MAX_DIM as u32 + 1,
        3 => rng.next_u64() as u32,
        _ => n as u32,
    };
    v
}

/// Tick `k`'s sequence number: `k`, or with `chaos` sometimes any, behind or ahead.
fn seq(rng: &mut SplitMix64, k: u64, chaos: bool) -> u64 {
    match rng.next_u64() % 10 {
        0 if chaos => rng.next_u64(),
        1 if chaos => k.saturating_sub(rng.next_u64() % 50),
        2 if chaos => k + rng.next_u64() % 50,
        _ => k,
    }
}

/// Tick `k`'s state, mangled: raw bytes, or a header near the truth with garbage beside it.
fn state(
    rng: &mut SplitMix64,
    k: u64,
    chaos: bool,
    t: (u64, u64),
    dims: (usize, usize),
) -> StateMsg {
    let ((t_tick, period), (n, p)) = (t, dims);
    if rng.next_u64().is_multiple_of(5) {
        let mut m: StateMsg = raw(rng);
        m.h.flags &= !FLAG_LAST;
        (m.h.seq, m.h.t_tick_ns, m.h.period_ns) = (seq(rng, k, chaos), t_tick, period);
        return m;
    }
    let mut m = StateMsg::default();
    m.h.seq = seq(rng, k, chaos);
    (m.h.t_tick_ns, m.h.period_ns) = (t_tick, period);
    m.h.t_sample_ns = now_ns();
    m.h.flags = (rng.next_u64() as u32) & !FLAG_LAST;
    m.x = vector(rng, n);
    m.u_applied = vector(rng, p);
    m.h.t_pub_ns = now_ns();
    m
}

/// A random gain set: raw bytes, or `p` inputs of nasty gains, under a random version.
fn gains(rng: &mut SplitMix64, p: usize) -> GainsMsg {
    if rng.next_u64().is_multiple_of(4) {
        return raw(rng);
    }
    let mut g = GainsMsg {
        version: rng.next_u64() % 2000,
        t_pub_ns: now_ns(),
        inputs: if rng.next_u64().is_multiple_of(4) {
            rng.next_u64() as u32
        } else {
            p as u32
        },
        ..GainsMsg::default()
    };
    for row in &mut g.k {
        for x in row.iter_mut() {
            *x = if rng.next_u64().is_multiple_of(3) {
                nasty(rng)
            } else {
                rng.uniform(0.0, 2.0)
            };
        }
    }
    g
}

fn sleep_until_ns(t: u64) {
    let now = now_ns();
    if t > now {
        std::thread::sleep(Duration::from_nanos(t - now));
    }
}

/// Waits for `<dir>/run.json` (written before the launcher waits for the outside plant).
fn run_info(run: &mut Child, dir: &Path) -> RunInfo {
    let start = Instant::now();
    loop {
        if let Ok(t) = std::fs::read_to_string(dir.join("run.json"))
            && let Ok(info) = serde_json::from_str(&t)
        {
            return info;
        }
        assert!(run.try_wait().unwrap().is_none(), "obsloop run ended early");
        assert!(start.elapsed() < RUN_LIMIT, "no run.json in {dir:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Plays the plant: waits until the chain listens, then publishes one mangled state and one
/// random gain set per tick, and a clean last state. Returns the gain sets sent.
fn fuzz_plant(
    run: &mut Child,
    id: &str,
    info: &RunInfo,
    chaos: bool,
    gain_every: u64,
) -> Vec<GainsMsg> {
    let (n, p) = (info.x0.len(), info.b[0].len());
    let node = obsloop::runtime::node::create(id, "fuzz-plant").unwrap();
    let state_f = open_topic::<_, StateMsg>(&node, id, Topic::State).unwrap();
    let gains_f = open_topic::<_, GainsMsg>(&node, id, Topic::Gains).unwrap();
    let measurement = open_topic::<_, MeasurementMsg>(&node, id, Topic::Measurement).unwrap();
    let estimate = open_topic::<_, EstimateMsg>(&node, id, Topic::Estimate).unwrap();
    let control = open_topic::<_, ControlMsg>(&node, id, Topic::Control).unwrap();
    let states = publisher(&state_f, id, Topic::State).unwrap();
    let sets = gains_f.publisher_builder().create().unwrap();
    let wake = Wake::open(id, Topic::State).unwrap();
    // The launcher's, the sensor's and the recorder's subscribers, and every stage's publisher.
    let start = Instant::now();
    while state_f.dynamic_config().number_of_subscribers() < 3
        || measurement.dynamic_config().number_of_publishers() < 1
        || estimate.dynamic_config().number_of_publishers() < 1
        || control.dynamic_config().number_of_publishers() < 1
    {
        assert!(run.try_wait().unwrap().is_none(), "obsloop run ended early");
        assert!(start.elapsed() < RUN_LIMIT, "the chain never came up");
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut rng = SplitMix64(0x0b5_100b);
    let mut sent = Vec::new();
    let t0 = now_ns() + 20_000_000;
    for k in 0..info.ticks {
        let t = t0 + k * info.period_ns;
        sleep_until_ns(t);
        let mut m = state(&mut rng, k, chaos, (t, info.period_ns), (n, p));
        if k + 1 == info.ticks {
            m = StateMsg::default();
            (m.h.seq, m.h.t_tick_ns, m.h.period_ns) = (k, t, info.period_ns);
            m.h.flags = FLAG_LAST;
            m.x = Values::from_slice(&info.x0).unwrap();
        }
        states.send_copy(m).unwrap();
        wake.notify();
        let g = gains(&mut rng, p);
        if gain_every > 0 && k.is_multiple_of(gain_every) {
            sets.send_copy(g).unwrap();
            sent.push(g);
        }
    }
    std::thread::sleep(Duration::from_millis(50));
    sent
}

fn finish(mut run: Child) -> (Option<i32>, String, String) {
    let start = Instant::now();
    while run.try_wait().unwrap().is_none() {
        if start.elapsed() > RUN_LIMIT {
            let _ = run.kill();
            panic!("obsloop run did not end within {RUN_LIMIT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = run.wait_with_output().unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.code(), text(&out.stdout), text(&out.stderr))
}

#[test]
fn garbage_from_an_outside_plant_and_random_gain_sets_never_reach_the_actuator() {
    let s = fuzz_run(false, 20);
    assert!(s["invalid_gains_rejected"].as_u64().unwrap() > 0, "{s}");
}

/// A random gain set at every tick. The controller once printed a line per rejected set;
/// `finish` reads the run's stderr only at its end (as a caller collecting the output would),
/// so the pipe filled and blocked the controller's tick in `write`: the run never ended.
#[test]
fn random_gain_sets_at_the_runs_rate_never_hang_the_run() {
    let s = fuzz_run(false, 1);
    assert!(s["invalid_gains_rejected"].as_u64().unwrap() > 0, "{s}");
}

/// Sequence numbers that jump, go back or are random (issue 24 item 4: the runner's sequence
/// handling).
#[test]
fn random_sequence_numbers_from_an_outside_plant_never_hang_the_run() {
    fuzz_run(true, 0);
}

/// One fuzzed 2 s run at 500 Hz with this test as the plant, a random gain set every
/// `gain_every` ticks (none if 0), and its checks; returns the summary.
fn fuzz_run(chaos: bool, gain_every: u64) -> Value {
    fuzz_role(
        Process::Plant,
        |run, id, info| fuzz_plant(run, id, info, chaos, gain_every),
        |s, dir, info, sent| {
            for p in s["processes"].as_array().unwrap() {
                let c = p["exit_code"].as_i64();
                assert!(c.is_some(), "{}: exit {c:?}\n{s}", p["name"]);
            }
            let p = info.b[0].len();
            if controls_are_finite(dir, p) == 0 {
                // Garbage can leave the EKF without a usable estimate from the start: the
                // controller then holds (publishes nothing), and the run must say so and fail.
                assert!(
                    controller_held(s),
                    "no control published and no hold fault:\n{s}"
                );
                assert_eq!(s["verdict"], "failed", "{s}");
            }
            // Every gain set that took effect was finite; the garbage was refused and counted.
            for swap in s["gain_swaps"].as_array().unwrap() {
                let v = swap["version"].as_u64().unwrap();
                let Some(g) = sent.iter().find(|g| g.version == v) else {
                    continue; // the optimiser's own set
                };
                let mut used = g.k.iter().flat_map(|row| &row[..p]);
                assert!(used.all(|x| x.is_finite()), "v{v} applied: {:?}", g.k);
            }
            // Mangled states reach the EKF as unusable readings, each one skipped and counted.
            assert!(s["ekf_skipped_updates"].as_u64().unwrap() > 0, "{s}");
        },
    )
}

// ---------------------------------------------------------------------------------------------
// The other loop topics: this test takes the sensor's, the EKF's or the controller's place and
// answers each input with garbage on that stage's output (the plant's tick keeps the time).

/// A header for tick `input`'s answer: its tick and times, a sequence number that may jump.
fn answer_header<I: Stamped>(rng: &mut SplitMix64, input: &I) -> Header {
    let h = *input.header();
    Header {
        seq: seq(rng, h.seq, true),
        flags: (rng.next_u64() as u32) & !FLAG_LAST,
        t_pub_ns: now_ns(),
        t_prev_pub_ns: h.t_pub_ns,
        ..h
    }
}

/// A mangled answer: raw bytes one time in five, else garbage values under a near header.
fn garbage<O: Stamped>(
    rng: &mut SplitMix64,
    h: Header,
    fill: impl FnOnce(&mut SplitMix64, &mut O),
) -> O {
    let mut o = if rng.next_u64().is_multiple_of(5) {
        raw::<O>(rng)
    } else {
        let mut o = O::default();
        fill(rng, &mut o);
        o
    };
    let flags = o.header().flags & !FLAG_LAST;
    *o.header_mut() = Header { flags, ..h };
    o
}

fn measurement(rng: &mut SplitMix64, h: Header, (m, p): (usize, usize)) -> MeasurementMsg {
    garbage(rng, h, |r, o: &mut MeasurementMsg| {
        o.y = vector(r, m);
        o.u_applied = vector(r, p);
    })
}

fn estimate(rng: &mut SplitMix64, h: Header, n: usize) -> EstimateMsg {
    garbage(rng, h, |r, o: &mut EstimateMsg| {
        o.x_hat = vector(r, n);
        o.sigma = vector(r, n);
        (o.obs_lambda_min, o.obs_cond) = (nasty(r), nasty(r));
    })
}

fn control(rng: &mut SplitMix64, h: Header, p: usize) -> ControlMsg {
    garbage(rng, h, |r, o: &mut ControlMsg| {
        o.u = vector(r, p);
        o.gain_version = r.next_u64();
    })
}

/// Plays `role`: answers every input with `answer(rng, header, input)` on the role's output
/// and wakes its reader, until the input's last tick, which it passes on cleanly.
fn fuzz_stage<I: Stamped, O: Stamped>(
    run: &mut Child,
    id: &str,
    role: Process,
    mut answer: impl FnMut(&mut SplitMix64, Header, &I) -> O,
) {
    let (input, output) = (role.input().unwrap(), role.output().unwrap());
    let node = obsloop::runtime::node::create(id, "fuzz-stage").unwrap();
    let sub = Input::<I>::open(&node, id, input, "input").unwrap();
    let out_f = open_topic::<_, O>(&node, id, output).unwrap();
    let out = publisher(&out_f, id, output).unwrap();
    let wake = Wake::open(id, output).unwrap();
    let mut rng = SplitMix64(0xf022_57a6 ^ role as u64);
    let start = Instant::now();
    loop {
        assert!(
            start.elapsed() < RUN_LIMIT,
            "the {role}'s input never ended"
        );
        let Some(msg) = sub.take().unwrap() else {
            if run.try_wait().unwrap().is_some() {
                return; // the run ended early: the caller's checks say why
            }
            std::thread::sleep(Duration::from_micros(100));
            continue;
        };
        let h = answer_header(&mut rng, &msg);
        let o = if msg.header().flags & FLAG_LAST != 0 {
            let mut last = O::default();
            let (seq, flags) = (msg.header().seq, FLAG_LAST);
            *last.header_mut() = Header { seq, flags, ..h };
            last
        } else {
            answer(&mut rng, h, &msg)
        };
        out.send_copy(o).unwrap();
        wake.notify();
        if o.header().flags & FLAG_LAST != 0 {
            return;
        }
    }
}

/// A 2 s recorded run at 500 Hz with `role` played by `play`, the checks every fuzzed run must
/// pass, then `check(summary, run dir, run info, what play returned)`; returns the summary.
fn fuzz_role<P>(
    role: Process,
    play: impl FnOnce(&mut Child, &str, &RunInfo) -> P,
    check: impl FnOnce(&Value, &Path, &RunInfo, P),
) -> Value {
    let id = run_id(&format!("fuzz-{role}"));
    let dir = out_dir(&id);
    let mut run = obsloop()
        .args([
            "run",
            "--rate-hz",
            "500",
            "--duration",
            "2",
            "--record",
            "--json",
        ])
        .args(["--external", role.name(), "--run-id", &id, "--out"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let info = run_info(&mut run, &dir);
    let played = play(&mut run, &id, &info);
    let (code, stdout, stderr) = finish(run);
    assert!(
        !stderr.contains("panicked"),
        "a process panicked:\n{stderr}"
    );
    let s: Value = serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("no summary ({e}), exit {code:?}:\n{stderr}"));
    for p in s["processes"].as_array().unwrap() {
        let c = p["exit_code"].as_i64();
        assert!(c != Some(101), "{}: exit {c:?}\n{stderr}", p["name"]);
    }
    assert!(s["verdict"].is_string(), "no verdict:\n{s}");
    if s["verdict"] != "ok" {
        assert!(
            s["reasons"].as_array().is_some_and(|r| !r.is_empty()),
            "{s}"
        );
    }
    if s["verdict"] == "failed" {
        assert_ne!(code, Some(0), "a failed run exited 0:\n{s}");
    }
    check(&s, &dir, &info, played);
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
    s
}

fn recorded<T: Stamped + Plain>(dir: &Path, topic: Topic) -> Vec<T> {
    let r = record::read::<T>(&topic_path(&dir.join(RECORD_DIR), topic)).unwrap();
    r.samples.into_iter().map(|(_, m)| m).collect()
}

/// The controller held or fell back to the LQR law at least once (a `hold` or `envelope` fault).
fn controller_held(s: &Value) -> bool {
    s["faults"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f["process"] == "controller" && (f["kind"] == "hold" || f["kind"] == "envelope"))
}

/// Every control obsloop's controller published is finite and of the plant's width; returns
/// how many there were.
fn controls_are_finite(dir: &Path, p: usize) -> usize {
    let controls = recorded::<ControlMsg>(dir, Topic::Control);
    for c in &controls {
        let u = c.u.as_slice();
        assert_eq!(u.len(), p, "tick {}: u.len", c.h.seq);
        assert!(
            u.iter().all(|x| x.is_finite()),
            "tick {}: u = {u:?}",
            c.h.seq
        );
    }
    controls.len()
}

#[test]
fn garbage_measurements_from_an_outside_sensor_never_reach_the_actuator() {
    let s = fuzz_role(
        Process::Sensor,
        |run, id, info| {
            let dims = (info.noise_std.len(), info.b[0].len());
            fuzz_stage(run, id, Process::Sensor, |r, h, _: &StateMsg| {
                measurement(r, h, dims)
            });
        },
        |s, dir, info, ()| {
            controls_are_finite(dir, info.b[0].len());
            assert!(s["ekf_skipped_updates"].as_u64().unwrap() > 0, "{s}");
        },
    );
    eprintln!("{s}");
}

#[test]
fn garbage_estimates_from_an_outside_ekf_never_reach_the_actuator() {
    let s = fuzz_role(
        Process::Ekf,
        |run, id, info| {
            let n = info.x0.len();
            fuzz_stage(run, id, Process::Ekf, |r, h, _: &MeasurementMsg| {
                estimate(r, h, n)
            });
        },
        |s, dir, info, ()| {
            controls_are_finite(dir, info.b[0].len());
            assert!(
                controller_held(s),
                "garbage estimates and no hold or envelope fault:\n{s}"
            );
            assert_eq!(s["verdict"], "failed", "{s}");
        },
    );
    eprintln!("{s}");
}

#[test]
fn garbage_controls_from_an_outside_controller_are_never_applied() {
    let s = fuzz_role(
        Process::Controller,
        |run, id, info| {
            let p = info.b[0].len();
            fuzz_stage(run, id, Process::Controller, |r, h, _: &EstimateMsg| {
                control(r, h, p)
            });
        },
        |s, dir, info, ()| {
            let states = recorded::<StateMsg>(dir, Topic::State);
            assert!(!states.is_empty(), "no state recorded:\n{s}");
            for m in &states {
                let u = m.u_applied.as_slice();
                assert_eq!(u.len(), info.b[0].len(), "tick {}: u_applied.len", m.h.seq);
                assert!(
                    u.iter().all(|x| x.is_finite()),
                    "tick {}: applied {u:?}",
                    m.h.seq
                );
            }
        },
    );
    eprintln!("{s}");
}
