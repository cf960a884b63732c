//! Loop benchmark: end-to-end latency (plant sample → control published) of the four-process
//! pipeline at 1 kHz and 10 kHz for each wait strategy, against two baselines:
//!
//! - the floor: one raw iceoryx2 hop (busy-polling ping-pong between two pinned processes,
//!   half the round trip);
//! - the conventional design: the same four stages (the same library step functions) as
//!   processes chained over Unix datagram sockets with blocking reads, the plant paced the same
//!   way.
//!
//! Before them, when `cyclictest` (Debian `rt-tests`) is installed, it runs at each rate with the
//! plant's period and priority, one thread on each core, for the same duration: the host's own
//! wake-up floor, printed beside each pipeline's plant wake-up lateness and deadline-miss rate,
//! so what the host costs can be told from what obsloop adds. Each pipeline is held against the
//! cores its stages run on, in periods: the fraction of the run's periods that those cores'
//! late wake-ups (beyond half a period) cover.
//!
//! `cargo bench --bench loop -- [--duration S] [--rates 1000,10000] [--waits hybrid,event,spin]`
//! (default 10 s per run; the deadline-miss target is stated over 60 s). Prints a table and
//! writes `runs/bench-loop-<time>.json`.
//!
//! `cargo bench --bench loop -- --record-ab [--pairs N] [--duration S] [--rates …] [--waits …]`
//! instead measures what recording costs the stages: for each rate and strategy, `N` (default 3)
//! pairs of runs, one without and one with `--record`, alternated so host drift hits both alike;
//! prints each pair's e2e percentiles and the with/without ratios, writes
//! `runs/bench-record-<time>.json`.
//!
//! `cargo bench --bench loop -- --top-ab [--pairs N] …` does the same without and with an
//! `obsloop top` attached (in a pseudo-terminal of the bench's own, `tests/common/pty.rs`, its
//! output fed through a VT100 emulator, so it renders into a real terminal at its 5 Hz; nothing
//! to install), writing `runs/bench-top-<time>.json`. The same executable is re-run as the
//! baselines' peer processes (selected by `OBSLOOP_BENCH_ROLE`).

use nalgebra::{DefaultAllocator, Dim, OVector, U1};
use obsloop::dims::{Alloc, InputDim};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use iceoryx2::prelude::*;
use obsloop::runtime::msg::{ControlMsg, EstimateMsg, FLAG_LAST, MeasurementMsg, StateMsg};
use obsloop::runtime::poll::poll_for;
use obsloop::runtime::ports::{Input, open_topic};
use obsloop::runtime::schedule::first_tick_ns;
use obsloop::runtime::topics::Topic;
use obsloop::runtime::{node, placement, shm, signal};
use obsloop::scenario::{Scenario, SizedScenario, WithDims};
use obsloop::sim::Stages;
use obsloop::stage::Stage;
use serde_json::{Value, json};

use obsloop::runtime::clock::{Pacer, now_ns, spin_until_ns};
use obsloop::runtime::telemetry::Hist;

/// The tests' pseudo-terminal, for `--top-ab`'s `top`.
#[path = "../tests/common/pty.rs"]
#[allow(dead_code)] // the bench only starts a terminal; the tests also read its screen
mod pty;

const ROLE: &str = "OBSLOOP_BENCH_ROLE";
const RUN: &str = "OBSLOOP_BENCH_RUN";
const HOP_ROUND_TRIPS: u64 = 200_000;

fn arg(name: &str) -> Option<String> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1).cloned())
}

fn main() {
    if let Ok(role) = std::env::var(ROLE) {
        signal::install();
        obsloop::runtime::clock::set_timer_slack_1ns();
        let run = std::env::var(RUN).expect("run id");
        match role.as_str() {
            "hop-echo" => hop_echo(&run),
            r => uds_stage(r, Path::new(&run)),
        }
        return;
    }
    let duration: f64 = arg("--duration")
        .and_then(|v| v.parse().ok())
        .unwrap_or(10.0);
    let rates: Vec<f64> = arg("--rates")
        .unwrap_or("1000,10000".into())
        .split(',')
        .filter_map(|v| v.parse().ok())
        .collect();
    let waits: Vec<String> = arg("--waits")
        .unwrap_or("hybrid,event,spin".into())
        .split(',')
        .map(String::from)
        .collect();
    let tag = format!("{}-{}", std::process::id(), now_ns() % 1_000_000_000);
    if std::env::args().any(|a| a == "--record-ab") {
        let pairs = arg("--pairs").and_then(|v| v.parse().ok()).unwrap_or(3);
        ab(duration, &rates, &waits, pairs, &tag, Variant::Record);
        return;
    }
    if std::env::args().any(|a| a == "--top-ab") {
        let pairs = arg("--pairs").and_then(|v| v.parse().ok()).unwrap_or(3);
        ab(duration, &rates, &waits, pairs, &tag, Variant::Top);
        return;
    }

    // The host's own floor first, at each rate: what any timer-woken process gets here.
    let floors: Vec<(f64, Option<Floors>)> = rates
        .iter()
        .map(|&rate| {
            eprintln!("loop bench: cyclictest at {rate} Hz for {duration} s (host floor)");
            (rate, cyclictest(rate, duration))
        })
        .collect();
    eprintln!("loop bench: raw iceoryx2 hop ({HOP_ROUND_TRIPS} round trips)");
    let hop = raw_hop(&format!("bench-hop-{tag}"));
    let mut uds = Vec::new();
    for &rate in &rates {
        eprintln!("loop bench: UDS pipeline at {rate} Hz for {duration} s");
        uds.push((rate, uds_pipeline(rate, duration, &tag)));
    }
    let mut pipe = Vec::new();
    for &rate in &rates {
        for w in &waits {
            eprintln!("loop bench: iceoryx2 pipeline, {w}, {rate} Hz for {duration} s");
            pipe.push(pipeline(
                rate,
                w,
                duration,
                &format!("bench-{w}-{}-{tag}", rate as u64),
            ));
        }
    }

    let q = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    println!("\nend-to-end latency, µs (plant sample → control published)");
    println!(
        "{:<28} {:>8} {:>8} {:>8} {:>9} {:>9} {:>10} {:>8}",
        "setup", "p50", "p90", "p99", "p99.9", "max", "miss %", "lost"
    );
    let row = |name: &str, h: &Value, miss: f64, lost: u64| {
        println!(
            "{:<28} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>9.1} {:>10.3} {:>8}",
            name,
            q(h, "p50"),
            q(h, "p90"),
            q(h, "p99"),
            q(h, "p999"),
            q(h, "max"),
            100.0 * miss,
            lost
        )
    };
    row("raw iceoryx2 hop (floor)", &hop, 0.0, 0);
    for (rate, u) in &uds {
        row(
            &format!("UDS pipeline {rate} Hz"),
            &u["e2e"],
            q(u, "miss_rate"),
            0,
        );
    }
    for p in &pipe {
        let name = format!(
            "iceoryx2 {} {} Hz",
            p["wait"].as_str().unwrap_or("?"),
            q(p, "rate_hz")
        );
        row(
            &name,
            &p["latency_us"]["e2e"],
            q(p, "deadline_miss_rate"),
            p["lost_samples"].as_u64().unwrap_or(0),
        );
    }
    print_floors(&floors, &pipe);
    println!("\nratios of e2e latency (pipeline ÷ baseline)");
    println!(
        "{:<28} {:>12} {:>12} {:>12} {:>12}",
        "setup", "p50/hop", "p99/hop", "p50/UDS", "p99/UDS"
    );
    let mut ratios = Vec::new();
    for p in &pipe {
        let rate = q(p, "rate_hz");
        let e = &p["latency_us"]["e2e"];
        let u = uds
            .iter()
            .find(|(r, _)| *r == rate)
            .map(|(_, u)| u["e2e"].clone())
            .unwrap_or(Value::Null);
        let r = json!({
            "wait": p["wait"], "rate_hz": rate,
            "p50_over_hop": q(e, "p50") / q(&hop, "p50"), "p99_over_hop": q(e, "p99") / q(&hop, "p99"),
            "p50_over_uds": q(e, "p50") / q(&u, "p50"), "p99_over_uds": q(e, "p99") / q(&u, "p99"),
        });
        println!(
            "{:<28} {:>12.1} {:>12.1} {:>12.3} {:>12.3}",
            format!("{} {} Hz", p["wait"].as_str().unwrap_or("?"), rate),
            q(&r, "p50_over_hop"),
            q(&r, "p99_over_hop"),
            q(&r, "p50_over_uds"),
            q(&r, "p99_over_uds")
        );
        ratios.push(r);
    }
    let report = json!({
        "duration_s": duration,
        "raw_hop_us": hop,
        "uds": uds.iter().map(|(r, u)| json!({"rate_hz": r, "result": u})).collect::<Vec<_>>(),
        "pipeline": pipe,
        "ratios": ratios,
        "cyclictest": floors.iter().map(|(r, f)| json!({"rate_hz": r, "cores": f.as_ref().map(Floors::json)})).collect::<Vec<_>>(),
    });
    let _ = std::fs::create_dir_all("runs");
    let path = PathBuf::from("runs").join(format!("bench-loop-{tag}.json"));
    if std::fs::write(
        &path,
        serde_json::to_string_pretty(&report).unwrap_or_default(),
    )
    .is_ok()
    {
        println!("\nwritten to {}", path.display());
    }
}

/// The host's timer wake-up latency on one core, from `cyclictest` (Debian `rt-tests`), µs.
struct Floor {
    p50: f64,
    p99: f64,
    max: f64,
    /// Wake-ups later than half a period: a loop that needs its wake-up on time misses those.
    late_half_period: f64,
    /// The periods those late wake-ups cover, as a fraction of the run's: a wake-up `L` late
    /// passes the half-period mark of `⌊(L − T/2)/T⌋ + 1` periods. cyclictest counts one late
    /// wake-up per stall (it skips the periods the stall overran), a fixed-rate loop misses every
    /// period in it, so this is the figure to hold deadline misses against.
    late_periods: f64,
}

impl Floor {
    fn json(&self) -> Value {
        json!({"p50": self.p50, "p99": self.p99, "max": self.max,
            "late_half_period": self.late_half_period, "late_periods": self.late_periods})
    }
}

/// The host's floor at one rate: cyclictest on every core at once.
struct Floors {
    cores: Vec<Floor>,
}

impl Floors {
    /// What the cores `on` cost a pipeline that needs every one of them on time: the sum of
    /// their late-period fractions (the union of their stalls, at most; stalls of different
    /// cores rarely overlap here).
    fn late_periods_on(&self, on: &[usize]) -> f64 {
        on.iter()
            .filter_map(|&c| self.cores.get(c))
            .map(|f| f.late_periods)
            .sum()
    }

    fn json(&self) -> Value {
        json!(self.cores.iter().map(Floor::json).collect::<Vec<_>>())
    }
}

/// The cores a pipeline's loop stages run on under `wait` (the runtime's own layout).
fn cores_of(wait: &str) -> Vec<usize> {
    let Ok(w) = wait.parse::<obsloop::scenario::WaitStrategy>() else {
        return Vec::new();
    };
    let cores = placement::num_cores();
    let mut on: Vec<usize> = obsloop::process::Process::LOOP
        .iter()
        .map(|&p| placement::placement(p, w, cores).core)
        .collect();
    on.sort_unstable();
    on.dedup();
    on
}

/// Runs `cyclictest` with the plant's period and priority (FIFO 80), one thread pinned to each
/// core, for the same duration; `None` when it is not installed (the bench says so).
fn cyclictest(rate: f64, duration: f64) -> Option<Floors> {
    let period_us = (1e6 / rate).round() as u64;
    let cores = placement::num_cores();
    let bins = 20_000;
    let out = Command::new("cyclictest")
        .args(["-m", "-p80", "-q"])
        .arg(format!("-t{cores}"))
        .arg(format!("-a0-{}", cores - 1))
        .arg(format!("-i{period_us}"))
        .arg(format!("-D{}", duration.ceil() as u64))
        .arg(format!("-h{bins}"))
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut counts = vec![vec![0u64; bins]; cores];
    let (mut overflows, mut max) = (vec![0u64; cores], vec![0.0; cores]);
    let numbers = |s: &str| -> Vec<f64> {
        s.split_whitespace()
            .filter_map(|v| v.parse().ok())
            .collect()
    };
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            max = numbers(rest);
        } else if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            overflows = numbers(rest).iter().map(|&v| v as u64).collect();
        } else if !line.starts_with('#') {
            let row = numbers(line);
            if let Some((&b, per_core)) = row.split_first()
                && (b as usize) < bins
            {
                for (c, &n) in per_core.iter().enumerate().take(cores) {
                    counts[c][b as usize] = n as u64;
                }
            }
        }
    }
    let floors: Vec<Floor> = (0..cores)
        .filter_map(|c| {
            floor(
                &counts[c],
                overflows.get(c).copied().unwrap_or(0),
                max.get(c).copied().unwrap_or(0.0),
                period_us,
            )
        })
        .collect();
    (floors.len() == cores).then_some(Floors { cores: floors })
}

/// One core's floor from its cyclictest histogram (1 µs bins; `overflows` past the last, each
/// taken as late as `max`).
fn floor(counts: &[u64], overflows: u64, max: f64, period_us: u64) -> Option<Floor> {
    let total = counts.iter().sum::<u64>() + overflows;
    if total == 0 {
        return None;
    }
    let quantile = |q: f64| {
        let want = (q * total as f64).ceil() as u64;
        let mut seen = 0;
        for (b, c) in counts.iter().enumerate() {
            seen += c;
            if seen >= want {
                return b as f64;
            }
        }
        max
    };
    let (t, half) = (period_us as f64, (period_us / 2) as usize);
    let periods = |late_us: f64| ((late_us - t / 2.0) / t).floor() + 1.0;
    let late = counts[half.min(counts.len())..].iter().sum::<u64>() + overflows;
    let late_periods = counts
        .iter()
        .enumerate()
        .skip(half)
        .map(|(b, &c)| c as f64 * periods(b as f64))
        .sum::<f64>()
        + overflows as f64 * periods(max);
    Some(Floor {
        p50: quantile(0.5),
        p99: quantile(0.99),
        max,
        late_half_period: late as f64 / total as f64,
        late_periods: late_periods / total as f64,
    })
}

/// The host's floor beside each pipeline's deadline misses and plant wake-up lateness: each
/// core's cyclictest, then each pipeline with the late periods of the cores it runs on.
fn print_floors(floors: &[(f64, Option<Floors>)], pipe: &[Value]) {
    println!("\nhost floor (cyclictest, FIFO 80, one thread per core) beside the pipelines, µs");
    println!(
        "{:<28} {:>8} {:>8} {:>9} {:>14} {:>14} {:>10}",
        "setup", "wake p50", "wake p99", "wake max", "late > T/2 %", "late periods %", "miss %"
    );
    for (rate, f) in floors {
        let Some(f) = f else {
            println!("cyclictest {rate} Hz: not installed (apt-get install rt-tests)");
            continue;
        };
        for (c, core) in f.cores.iter().enumerate() {
            println!(
                "{:<28} {:>8.1} {:>8.1} {:>9.1} {:>14.3} {:>14.3} {:>10}",
                format!("cyclictest {rate} Hz core {c}"),
                core.p50,
                core.p99,
                core.max,
                100.0 * core.late_half_period,
                100.0 * core.late_periods,
                "-"
            );
        }
        for p in pipe.iter().filter(|p| p["rate_hz"].as_f64() == Some(*rate)) {
            let w = &p["latency_us"]["wake"];
            let wait = p["wait"].as_str().unwrap_or("?");
            let on = cores_of(wait);
            println!(
                "{:<28} {:>8.1} {:>8.1} {:>9.1} {:>14} {:>14.3} {:>10.3}",
                format!("plant, {wait} (cores {on:?})"),
                w["p50"].as_f64().unwrap_or(f64::NAN),
                w["p99"].as_f64().unwrap_or(f64::NAN),
                w["max"].as_f64().unwrap_or(f64::NAN),
                "-",
                100.0 * f.late_periods_on(&on),
                100.0 * p["deadline_miss_rate"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
}

/// What the second run of each pair adds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Variant {
    /// `obsloop run --record`.
    Record,
    /// An `obsloop top` attached to the run.
    Top,
}

impl Variant {
    fn name(self) -> &'static str {
        match self {
            Self::Record => "record",
            Self::Top => "top",
        }
    }

    /// The run with this variant.
    fn run(self, rate: f64, wait: &str, duration: f64, run_id: &str) -> Value {
        match self {
            Self::Record => pipeline_with(rate, wait, duration, run_id, &["--record"]),
            Self::Top => with_top(run_id, || pipeline_with(rate, wait, duration, run_id, &[])),
        }
    }
}

/// Runs `f` with `obsloop top --run-id run_id` in a pseudo-terminal of its own
/// ([`pty::Pty`]). When `f` returns, `top` gets 10 s to leave with the loop, then the
/// terminal's session is hung up and reaped, and what a hung-up `top` left in /dev/shm removed.
fn with_top(run_id: &str, f: impl FnOnce() -> Value) -> Value {
    const LEFT: &str = "obsloop-bench: top exited";
    let top = format!(
        "{} top --run-id {} --wait 60; echo '{LEFT}'",
        pty::shell_quote(env!("CARGO_BIN_EXE_obsloop")),
        pty::shell_quote(run_id)
    );
    let term = pty::Pty::start(&top);
    let v = f();
    let left = poll_for(Duration::from_secs(10), Duration::from_millis(100), || {
        term.capture().iter().any(|l| l == LEFT).then_some(())
    });
    if left.is_none() {
        eprintln!("loop bench: top did not leave with the loop; hanging it up");
    }
    drop(term);
    shm::remove_run_files(Path::new("/dev/shm"), run_id);
    v
}

/// Pairs of runs without and with the variant (see the module doc).
fn ab(duration: f64, rates: &[f64], waits: &[String], pairs: usize, tag: &str, with: Variant) {
    let q = |v: &Value, k: &str| v["latency_us"]["e2e"][k].as_f64().unwrap_or(f64::NAN);
    let mut rows = Vec::new();
    let name = with.name();
    println!("e2e latency µs without → with {name}, and with/without ratios");
    println!(
        "{:<22} {:>4} {:>18} {:>18} {:>20} {:>8} {:>8}",
        "setup", "pair", "p50", "p99", "max", "p50 ×", "p99 ×"
    );
    for &rate in rates {
        for w in waits {
            for i in 0..pairs {
                let id = |r: &str| format!("bench-{name}{r}-{w}-{}-{i}-{tag}", rate as u64);
                eprintln!("loop bench: {w} {rate} Hz, pair {i}: without, then with {name}");
                let off = pipeline_with(rate, w, duration, &id("off"), &[]);
                let on = with.run(rate, w, duration, &id("on"));
                println!(
                    "{:<22} {:>4} {:>8.1} → {:>7.1} {:>8.1} → {:>7.1} {:>9.1} → {:>8.1} {:>8.3} {:>8.3}",
                    format!("{w} {rate} Hz"),
                    i,
                    q(&off, "p50"),
                    q(&on, "p50"),
                    q(&off, "p99"),
                    q(&on, "p99"),
                    q(&off, "max"),
                    q(&on, "max"),
                    q(&on, "p50") / q(&off, "p50"),
                    q(&on, "p99") / q(&off, "p99"),
                );
                rows.push(
                    json!({"wait": w, "rate_hz": rate, "pair": i, "without": off, "with": on}),
                );
            }
        }
    }
    let _ = std::fs::create_dir_all("runs");
    let path = PathBuf::from("runs").join(format!("bench-{name}-{tag}.json"));
    let text = serde_json::to_string_pretty(&json!({"duration_s": duration, "runs": rows}));
    if std::fs::write(&path, text.unwrap_or_default()).is_ok() {
        println!("\nwritten to {}", path.display());
    }
}

/// One `obsloop run --json` of the real pipeline.
fn pipeline(rate: f64, wait: &str, duration: f64, run_id: &str) -> Value {
    pipeline_with(rate, wait, duration, run_id, &[])
}

/// The same with extra `obsloop run` flags.
fn pipeline_with(rate: f64, wait: &str, duration: f64, run_id: &str, extra: &[&str]) -> Value {
    let out_dir = std::env::temp_dir().join(run_id);
    let out = Command::new(env!("CARGO_BIN_EXE_obsloop"))
        .args(["run", "--json", "--wait", wait, "--run-id", run_id])
        .args(extra)
        .args([
            "--rate-hz",
            &rate.to_string(),
            "--duration",
            &duration.to_string(),
        ])
        .arg("--out")
        .arg(&out_dir)
        .stderr(Stdio::inherit())
        .output()
        .expect("start obsloop run");
    let v: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or(json!({"wait": wait, "rate_hz": rate, "error": "no summary"}));
    let _ = std::fs::remove_dir_all(&out_dir);
    v
}

fn spawn_self(role: &str, run: &str) -> Child {
    Command::new(std::env::current_exe().expect("current exe"))
        .env(ROLE, role)
        .env(RUN, run)
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn peer")
}

/// The floor: one iceoryx2 hop between busy-polling processes on different cores.
fn raw_hop(run: &str) -> Value {
    node::quiet_logs();
    let mut child = spawn_self("hop-echo", run);
    placement::pin(0);
    let node = node::create(run, "hop-ping").expect("node");
    let ping_f = open_topic::<_, StateMsg>(&node, run, Topic::State).expect("ping topic");
    let pong_f =
        open_topic::<_, MeasurementMsg>(&node, run, Topic::Measurement).expect("pong topic");
    let ping = ping_f.publisher_builder().create().expect("ping publisher");
    let pong = Input::subscribe(&pong_f, "pong").expect("pong subscriber");
    while ping_f.dynamic_config().number_of_subscribers() == 0
        || pong_f.dynamic_config().number_of_publishers() == 0
    {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut hist = Hist::new("hop");
    for i in 0..HOP_ROUND_TRIPS + 10_000 {
        let mut m = StateMsg::default();
        m.h.seq = i;
        let t0 = now_ns();
        ping.send_copy(m).expect("send ping");
        loop {
            // The sample itself, its sequence number read in place: the raw hop, no copy.
            if let Some(s) = pong.take_sample().expect("receive pong")
                && s.payload().h.seq == i
            {
                break;
            }
            std::hint::spin_loop();
        }
        if i >= 10_000 {
            hist.record_ns((now_ns() - t0) / 2);
        }
    }
    let mut last = StateMsg::default();
    last.h.flags = FLAG_LAST;
    let _ = ping.send_copy(last);
    let _ = child.wait();
    shm::remove_run_files(std::path::Path::new("/dev/shm"), run);
    unpin();
    hist.summary_json()
}

/// Back to every core, so the processes started after the hop baseline are not confined to
/// core 0.
fn unpin() {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET stays within it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in 0..placement::num_cores().min(libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set);
    }
}

fn hop_echo(run: &str) {
    placement::pin(1);
    let node = node::create(run, "hop-echo").expect("node");
    let ping = Input::<StateMsg>::open(&node, run, Topic::State, "ping").expect("ping");
    let pong = open_topic::<_, MeasurementMsg>(&node, run, Topic::Measurement)
        .expect("pong")
        .publisher_builder()
        .create()
        .expect("pub");
    loop {
        if let Some(m) = ping.take().expect("receive") {
            if m.h.is_last() || signal::stop_requested() {
                return;
            }
            // The same header and vectors back, on the measurement topic's payload.
            let echo = MeasurementMsg {
                h: m.h,
                y: m.x,
                u_applied: m.u_applied,
            };
            pong.send_copy(echo).expect("send");
        }
        std::hint::spin_loop();
    }
}

// ---------------------------------------------------------------------------------------------
// The conventional baseline: Unix datagram sockets, blocking reads, default scheduling.

fn bytes<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: `T` is one of the `#[repr(C)]` plain-data messages.
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, size_of::<T>()) }
}

/// The message in a datagram; a datagram of another size is a bench bug (a truncating buffer,
/// a message type that changed), so it stops the bench rather than stalling the pipeline.
fn from_bytes<T: Copy + Default>(b: &[u8]) -> T {
    assert_eq!(
        b.len(),
        size_of::<T>(),
        "loop bench: a {}-byte datagram where {} bytes were expected",
        b.len(),
        size_of::<T>()
    );
    let mut v = T::default();
    // SAFETY: sizes match, `T` is plain data written by `bytes` of the same type.
    unsafe { std::ptr::copy_nonoverlapping(b.as_ptr(), &mut v as *mut T as *mut u8, b.len()) };
    v
}

/// Room for the largest message a UDS stage receives (the payloads grew with contract v2; a
/// shorter buffer truncates every datagram and the pipeline never moves).
const UDS_BUF: usize = {
    let sizes = [
        size_of::<StateMsg>(),
        size_of::<MeasurementMsg>(),
        size_of::<EstimateMsg>(),
        size_of::<ControlMsg>(),
    ];
    let (mut i, mut max) = (0, 0);
    while i < sizes.len() {
        if sizes[i] > max {
            max = sizes[i];
        }
        i += 1;
    }
    max
};

fn sock(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.sock"))
}

/// Runs the plant here and the other three stages as processes over UDS.
fn uds_pipeline(rate: f64, duration: f64, tag: &str) -> Value {
    let dir = std::env::temp_dir().join(format!("obsloop-uds-{tag}-{}", rate as u64));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("uds dir");
    let plant_sock = UnixDatagram::bind(sock(&dir, "plant")).expect("bind plant");
    let children: Vec<Child> = ["sensor", "ekf", "controller"]
        .iter()
        .map(|r| spawn_self(&format!("uds-{r}"), dir.to_str().unwrap()))
        .collect();
    while !["sensor", "ekf", "controller"]
        .iter()
        .all(|r| sock(&dir, r).exists())
    {
        std::thread::sleep(Duration::from_millis(1));
    }
    plant_sock.set_nonblocking(true).expect("nonblocking");
    let sc = Scenario::load("holonomic").expect("scenario");
    let v = sc
        .with_dims(UdsPlant {
            sock: plant_sock,
            dir: dir.clone(),
            rate,
            duration,
        })
        .expect("dims");
    for mut c in children {
        let _ = c.wait();
    }
    let _ = std::fs::remove_dir_all(&dir);
    v
}

fn stages<N: Dim, NU: InputDim, M: Dim>(f: &SizedScenario<N, NU, M>, rate: f64) -> Stages<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let mut f = f.clone();
    f.ekf.sample_period = 1.0 / rate;
    Stages::new(&f, f.gains.clone(), f.x0.clone(), 1)
}

struct UdsPlant {
    sock: UnixDatagram,
    dir: PathBuf,
    rate: f64,
    duration: f64,
}

impl WithDims for UdsPlant {
    type Output = Value;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>) -> Value
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let (nd, pd, _) = f.dims();
        let period = (1e9 / self.rate) as u64;
        let ticks = (self.duration * self.rate) as u64;
        let mut plant = stages(f, self.rate).plant;
        let (lead, _) = placement::leads_ns(period);
        let sensor = sock(&self.dir, "sensor");
        let mut e2e = Hist::new("e2e");
        let mut wake = Hist::new("wake");
        let (mut misses, mut buf) = (0u64, [0u8; UDS_BUF]);
        let mut x = OVector::zeros_generic(nd, U1);
        let mut u = OVector::zeros_generic(pd, U1);
        // Phased and paced exactly as the iceoryx2 pipeline's plant is.
        let t0 = first_tick_ns(now_ns(), period, 50_000_000);
        let mut pacer = Pacer::new();
        for k in 0..ticks {
            let tk = t0 + k * period;
            pacer.wait_until(tk, lead, period);
            wake.record_between(tk, now_ns());
            let mut got = false;
            while let Ok(n) = self.sock.recv(&mut buf) {
                let c = from_bytes::<ControlMsg>(&buf[..n]);
                e2e.record_between(c.h.t_sample_ns, c.h.t_pub_ns);
                if c.h.seq < k {
                    c.u.get_into(&mut u);
                }
                got |= c.h.seq + 1 == k;
            }
            if k > 0 && !got {
                misses += 1;
            }
            plant.step(&u, &mut x);
            let mut m = StateMsg::for_tick(k, ticks, (tk, now_ns(), period), &x, &u);
            m.h.t_pub_ns = now_ns();
            let _ = self.sock.send_to(bytes(&m), &sensor);
        }
        spin_until_ns(now_ns() + 20_000_000);
        while let Ok(n) = self.sock.recv(&mut buf) {
            let c = from_bytes::<ControlMsg>(&buf[..n]);
            e2e.record_between(c.h.t_sample_ns, c.h.t_pub_ns);
        }
        json!({"e2e": e2e.summary_json(), "wake": wake.summary_json(), "deadline_misses": misses, "miss_rate": misses as f64 / (ticks.max(2) - 1) as f64})
    }
}

fn uds_stage(role: &str, dir: &Path) {
    let sc = Scenario::load("holonomic").expect("scenario");
    sc.with_dims(UdsStage {
        role: role.to_string(),
        dir: dir.to_path_buf(),
    })
    .expect("dims");
}

struct UdsStage {
    role: String,
    dir: PathBuf,
}

impl WithDims for UdsStage {
    type Output = ();
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>)
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let (nd, pd, md) = f.dims();
        let (me, next) = match self.role.as_str() {
            "uds-sensor" => ("sensor", "ekf"),
            "uds-ekf" => ("ekf", "controller"),
            _ => ("controller", "plant"),
        };
        let s = UnixDatagram::bind(sock(&self.dir, me)).expect("bind");
        let next = sock(&self.dir, next);
        // The period only matters for the discretisation; messages carry the real one.
        let mut st = stages(f, 1000.0);
        let mut reading = obsloop::sensor::Reading::zeros(md);
        let mut est = obsloop::ekf::Estimate::zeros(nd, md);
        let mut input = obsloop::ekf::EkfInput::zeros(pd, md);
        let mut x = OVector::zeros_generic(nd, U1);
        let mut u = OVector::zeros_generic(pd, U1);
        let mut buf = [0u8; UDS_BUF];
        loop {
            let Ok(n) = s.recv(&mut buf) else { return };
            let now = now_ns;
            let last = match me {
                "sensor" => {
                    let m = from_bytes::<StateMsg>(&buf[..n]);
                    if !m.x.get_into(&mut x) {
                        x.fill(0.0);
                    }
                    st.sensor.step(&x, &mut reading);
                    let mut o = MeasurementMsg {
                        h: m.h,
                        u_applied: m.u_applied,
                        ..Default::default()
                    };
                    o.y.set(&reading.y);
                    o.h.t_prev_pub_ns = m.h.t_pub_ns;
                    o.h.t_pub_ns = now();
                    let _ = s.send_to(bytes(&o), &next);
                    m.h.is_last()
                }
                "ekf" => {
                    let m = from_bytes::<MeasurementMsg>(&buf[..n]);
                    input.seq = m.h.seq;
                    input.valid = true;
                    if !m.y.get_into(&mut input.y) {
                        input.y.fill(0.0);
                    }
                    if !m.u_applied.get_into(&mut input.u) {
                        input.u.fill(0.0);
                    }
                    st.ekf.step(&input, &mut est);
                    let mut o = EstimateMsg {
                        h: m.h,
                        ..Default::default()
                    };
                    o.x_hat.set(&est.x_hat);
                    o.h.t_prev_pub_ns = m.h.t_pub_ns;
                    o.h.t_pub_ns = now();
                    let _ = s.send_to(bytes(&o), &next);
                    m.h.is_last()
                }
                _ => {
                    let m = from_bytes::<EstimateMsg>(&buf[..n]);
                    if !m.x_hat.get_into(&mut x) {
                        x.fill(0.0);
                    }
                    st.controller.step(&x, &mut u);
                    let mut o = ControlMsg {
                        h: m.h,
                        ..Default::default()
                    };
                    o.u.set(&u);
                    o.h.t_prev_pub_ns = m.h.t_pub_ns;
                    o.h.t_pub_ns = now();
                    let _ = s.send_to(bytes(&o), &next);
                    m.h.is_last()
                }
            };
            if last || signal::stop_requested() {
                return;
            }
        }
    }
}
