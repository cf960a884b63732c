//! Fault handling of `obsloop run` as processes: a stage killed mid-run (restarted by the
//! launcher or by hand), the optimiser killed and restarted, and SIGTERM/SIGINT to the launcher.
//! No timing thresholds: only counts, kinds, orders and values of the summary, the ready files,
//! the time series and /dev/shm.

mod common;

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use obsloop::runtime::msg::StateMsg;
use obsloop::runtime::record::{self, RECORD_DIR, topic_path};
use obsloop::runtime::topics::Topic;
use serde_json::Value;

use common::{col, csv, obsloop, out_dir, run_id, shm_entries};

/// Two loops at once would share the two cores' spin slots: run the loops one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

const POLL: Duration = Duration::from_millis(20);
/// How long a ready file may take to appear before the test gives up.
const READY_LIMIT: Duration = Duration::from_secs(60);
/// How long a run may take to end before the test gives up (the launcher's own limit is the
/// run's duration + 45 s).
const RUN_LIMIT: Duration = Duration::from_secs(120);

const PROCESSES: [&str; 5] = ["sensor", "ekf", "controller", "optimiser", "plant"];

/// A service binary next to `obsloop`.
fn service(name: &str) -> Command {
    let bin = Path::new(env!("CARGO_BIN_EXE_obsloop"))
        .with_file_name(format!("obsloop-{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.is_file(),
        "{} not found: build all binaries",
        bin.display()
    );
    Command::new(bin)
}

/// CLOCK_MONOTONIC in ns, the clock of the ready files' `t0_ns`.
fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn sleep_until_ns(t_ns: u64) {
    let now = now_ns();
    if t_ns > now {
        std::thread::sleep(Duration::from_nanos(t_ns - now));
    }
}

fn send_signal(pid: i32, sig: libc::c_int) {
    // SAFETY: plain kill(2).
    let r = unsafe { libc::kill(pid, sig) };
    assert_eq!(
        r,
        0,
        "kill({pid}, {sig}) failed: {}",
        std::io::Error::last_os_error()
    );
}

/// Whether `pid` is gone: kill(pid, 0) fails with ESRCH.
fn gone(pid: i32) -> bool {
    // SAFETY: signal 0 only checks the pid.
    let r = unsafe { libc::kill(pid, 0) };
    r == -1 && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
}

/// A process started by the test, stdout and stderr read on threads (so a full pipe never
/// blocks it). Dropped unfinished (a failed assertion), it is stopped: SIGTERM, then SIGKILL.
struct Proc {
    what: String,
    child: Option<Child>,
    stdout: Option<JoinHandle<Vec<u8>>>,
    stderr: Option<JoinHandle<Vec<u8>>>,
}

struct Finished {
    what: String,
    status: ExitStatus,
    stdout: String,
    stderr: String,
}

fn drain(mut r: impl Read + Send + 'static) -> JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut buf = Vec::new();
        let _ = r.read_to_end(&mut buf);
        buf
    })
}

impl Proc {
    fn spawn(what: &str, cmd: &mut Command) -> Self {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        let stdout = child.stdout.take().map(drain);
        let stderr = child.stderr.take().map(drain);
        Self {
            what: what.to_string(),
            child: Some(child),
            stdout,
            stderr,
        }
    }

    fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    fn exited(&mut self) -> Option<ExitStatus> {
        self.child.as_mut().unwrap().try_wait().unwrap()
    }

    fn collect(&mut self, status: ExitStatus) -> Finished {
        self.child = None;
        let text = |h: Option<JoinHandle<Vec<u8>>>| {
            h.map(|h| String::from_utf8_lossy(&h.join().unwrap_or_default()).into_owned())
                .unwrap_or_default()
        };
        Finished {
            what: self.what.clone(),
            status,
            stdout: text(self.stdout.take()),
            stderr: text(self.stderr.take()),
        }
    }

    /// Waits for the process to end (panics after `RUN_LIMIT`).
    fn finish(mut self) -> Finished {
        let start = Instant::now();
        loop {
            if let Some(st) = self.exited() {
                return self.collect(st);
            }
            assert!(
                start.elapsed() < RUN_LIMIT,
                "{} did not end within {RUN_LIMIT:?}",
                self.what
            );
            std::thread::sleep(POLL);
        }
    }

    /// Panics with the process's output if it has already ended (it should still be running).
    fn expect_running(&mut self, waiting_for: &str) {
        if let Some(st) = self.exited() {
            let f = self.collect(st);
            panic!(
                "{} ended ({}) while waiting for {waiting_for}\nstdout:\n{}\nstderr:\n{}",
                f.what, f.status, f.stdout, f.stderr
            );
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let Some(c) = self.child.as_mut() else {
            return;
        };
        if matches!(c.try_wait(), Ok(None)) {
            // SAFETY: plain kill(2) on our own child.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let start = Instant::now();
            while matches!(c.try_wait(), Ok(None)) && start.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(POLL);
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Finished {
    fn json(&self) -> Value {
        serde_json::from_str(&self.stdout).unwrap_or_else(|e| {
            panic!(
                "{}: bad JSON ({e}):\n{}\nstderr:\n{}",
                self.what, self.stdout, self.stderr
            )
        })
    }
}

/// `obsloop run --json` of `duration` seconds under `id` into `dir`, with `extra` flags.
fn start_run(id: &str, dir: &Path, duration: &str, extra: &[&str]) -> Proc {
    Proc::spawn(
        &format!("obsloop run {id}"),
        obsloop()
            .args(["run", "--duration", duration, "--json", "--run-id", id])
            .args(extra)
            .arg("--out")
            .arg(dir),
    )
}

/// Every complete line of `<dir>/<name>.ready` (one per start of that process).
fn ready_lines(dir: &Path, name: &str) -> Vec<Value> {
    std::fs::read_to_string(dir.join(format!("{name}.ready")))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(Value::is_object)
        .collect()
}

/// Polls until `<name>.ready` has at least `n` lines; panics if `run` ends first or after
/// `READY_LIMIT`.
fn wait_ready(run: &mut Proc, dir: &Path, name: &str, n: usize) -> Vec<Value> {
    let start = Instant::now();
    loop {
        let lines = ready_lines(dir, name);
        if lines.len() >= n {
            return lines;
        }
        run.expect_running(&format!("{name}.ready line {n}"));
        assert!(
            start.elapsed() < READY_LIMIT,
            "{name}.ready did not get {n} line(s) within {READY_LIMIT:?}: {lines:?}"
        );
        std::thread::sleep(POLL);
    }
}

fn pid_of(ready: &Value) -> i32 {
    ready["pid"]
        .as_i64()
        .unwrap_or_else(|| panic!("ready line without a pid: {ready}")) as i32
}

/// The plant's first ready line: (t0_ns, period_ns).
fn plant_clock(run: &mut Proc, dir: &Path) -> (u64, u64) {
    let plant = wait_ready(run, dir, "plant", 1).swap_remove(0);
    let t0 = plant["t0_ns"]
        .as_u64()
        .unwrap_or_else(|| panic!("plant.ready without t0_ns: {plant}"));
    let period = plant["period_ns"]
        .as_u64()
        .unwrap_or_else(|| panic!("plant.ready without period_ns: {plant}"));
    assert_eq!(period, 1_000_000, "1 kHz run: {plant}");
    (t0, period)
}

/// The faults of `process` of `kind`, in summary order.
fn faults(s: &Value, process: &str, kind: &str) -> Vec<Value> {
    s["faults"]
        .as_array()
        .unwrap_or_else(|| panic!("no faults list in the summary: {s}"))
        .iter()
        .filter(|f| f["process"] == process && f["kind"] == kind)
        .cloned()
        .collect()
}

fn tick(f: &Value) -> u64 {
    f["tick"]
        .as_u64()
        .unwrap_or_else(|| panic!("fault without a tick: {f}"))
}

/// Each stale episode of `process` on input `detail`: (stale tick, tick of the recovery that
/// ended it, `None` if the run ended first). Each watched input alternates stale → recovery, so
/// the faults pair up in the summary's (time) order.
fn episodes(s: &Value, process: &str, detail: &str) -> Vec<(u64, Option<u64>)> {
    let mut eps: Vec<(u64, Option<u64>)> = Vec::new();
    let mine = s["faults"]
        .as_array()
        .unwrap_or_else(|| panic!("no faults list in the summary: {s}"))
        .iter()
        .filter(|f| f["process"] == process && f["detail"] == detail);
    for f in mine {
        match (f["kind"].as_str(), eps.last_mut()) {
            (Some("stale_input"), None | Some((_, Some(_)))) => eps.push((tick(f), None)),
            (Some("recovery"), Some((k, r @ None))) => {
                assert!(
                    tick(f) >= *k,
                    "{process}'s {detail} recovered before it went stale: {}",
                    s["faults"]
                );
                *r = Some(tick(f));
            }
            (Some("stale_input" | "recovery"), _) => panic!(
                "{process}'s {detail} faults do not alternate stale/recovery at {f}: {}",
                s["faults"]
            ),
            _ => {}
        }
    }
    eps
}

/// Whether some episode ended with a recovery after tick `k`.
fn recovered_after(eps: &[(u64, Option<u64>)], k: u64) -> bool {
    eps.iter().any(|&(_, r)| r.is_some_and(|r| r > k))
}

fn process<'a>(s: &'a Value, name: &str) -> &'a Value {
    s["processes"]
        .as_array()
        .unwrap_or_else(|| panic!("no processes list: {s}"))
        .iter()
        .find(|p| p["name"] == name)
        .unwrap_or_else(|| panic!("no process {name}: {}", s["processes"]))
}

/// Checks that the plant applied exactly u = 0 strictly inside each of its stale episodes,
/// that there was at least one such row, and that `zero_input_ticks` covers them.
fn check_zero_input(s: &Value, dir: &Path) {
    let eps = episodes(s, "plant", "control");
    assert!(
        !eps.is_empty(),
        "the plant never saw its control go stale: {}",
        s["faults"]
    );
    let ticks = s["ticks"]
        .as_u64()
        .unwrap_or_else(|| panic!("no ticks: {s}"));
    let (h, rows) = csv(dir);
    let seq = col(&h, "seq");
    let us: Vec<usize> = (0..)
        .map(|i| format!("u{i}"))
        .take_while(|n| h.contains(n))
        .map(|n| col(&h, &n))
        .collect();
    assert_eq!(us.len(), 2, "holonomic has u0, u1: {h:?}");
    let mut inside = 0;
    for r in &rows {
        let k = r[seq] as u64;
        if eps.iter().any(|&(a, b)| a < k && b.is_none_or(|b| k < b)) {
            inside += 1;
            for &c in &us {
                assert_eq!(
                    r[c], 0.0,
                    "{} = {} at tick {k}, inside a stale episode {eps:?}",
                    h[c], r[c]
                );
            }
        }
    }
    assert!(
        inside > 0,
        "no time-series row inside the stale episodes {eps:?}"
    );
    // Ticks strictly inside the episodes; the plant holds u = 0 on all of them.
    let inner: u64 = eps
        .iter()
        .map(|&(a, b)| b.unwrap_or(ticks).saturating_sub(a + 1))
        .sum();
    let zero = s["zero_input_ticks"]
        .as_u64()
        .unwrap_or_else(|| panic!("no zero_input_ticks: {s}"));
    assert!(
        zero > 0 && zero >= inner,
        "zero_input_ticks {zero}, but the stale episodes {eps:?} hold {inner} ticks"
    );
}

fn restarts(s: &Value, name: &str) -> u64 {
    s["restarts"][name].as_u64().unwrap_or(0)
}

/// A 4 s `--restart` run whose `victim` was SIGKILLed, and what it reported.
struct Killed {
    id: String,
    dir: std::path::PathBuf,
    killed: i32,
    t0: u64,
    period: u64,
    summary: Value,
}

/// Runs 4 s with `--restart` and SIGKILLs `victim` `after_ns` past tick 0; the run must still
/// succeed.
fn kill_under_restart(victim: &str, after_ns: u64) -> Killed {
    let id = run_id(&format!("kill-{victim}"));
    let dir = out_dir(&id);
    let mut run = start_run(&id, &dir, "4", &["--restart", "--gain-delay", "0.3"]);
    let (t0, period) = plant_clock(&mut run, &dir);
    let killed = pid_of(&wait_ready(&mut run, &dir, victim, 1)[0]);
    sleep_until_ns(t0 + after_ns);
    run.expect_running("the kill");
    send_signal(killed, libc::SIGKILL);
    let done = run.finish();
    assert!(
        done.status.success(),
        "obsloop run failed ({}):\n{}\nstderr:\n{}",
        done.status,
        done.stdout,
        done.stderr
    );
    let summary = done.json();
    Killed {
        id,
        dir,
        killed,
        t0,
        period,
        summary,
    }
}

/// Kills `victim` about 1.5 s into a 4 s run with `--restart`, and checks the restart, the
/// stale episode it caused and the recovery.
fn killed_process_is_restarted_and_the_loop_recovers(victim: &str) {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let k = kill_under_restart(victim, 1_500_000_000);
    let (id, dir, killed, t0, period, s) = (k.id, k.dir, k.killed, k.t0, k.period, k.summary);
    let all = &s["faults"];

    assert_eq!(
        s["ticks"], 4000,
        "the plant kept going: ticks {}",
        s["ticks"]
    );
    let procs = &s["processes"];
    assert_eq!(procs.as_array().map(Vec::len), Some(5), "{procs}");
    for name in PROCESSES {
        let p = process(&s, name);
        assert_eq!(p["exit_code"], 0, "{name} did not exit 0: {procs}");
        let expect = u64::from(name == victim);
        assert_eq!(p["restarts"], expect, "{name}'s restarts: {procs}");
        assert_eq!(
            restarts(&s, name),
            expect,
            "restarts[{name}]: {}",
            s["restarts"]
        );
    }

    // The launcher saw one death, the victim's, and restarted it once; the new instance
    // announced itself with a second ready line, and it is the pid the summary reports.
    let ready = ready_lines(&dir, victim);
    assert_eq!(ready.len(), 2, "{victim}.ready: {ready:?}");
    let new_pid = pid_of(&ready[1]);
    assert_eq!(pid_of(&ready[0]), killed, "{ready:?}");
    assert_ne!(new_pid, killed, "{ready:?}");
    assert_eq!(process(&s, victim)["pid"], new_pid, "{procs}");
    for name in PROCESSES {
        let (d, r) = (
            faults(&s, name, "death").len(),
            faults(&s, name, "restart").len(),
        );
        let expect = usize::from(name == victim);
        assert_eq!((d, r), (expect, expect), "{name}'s deaths/restarts: {all}");
    }
    let death = &faults(&s, victim, "death")[0];
    let restart = &faults(&s, victim, "restart")[0];
    let detail = death["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains('9') || detail.contains("KILL"),
        "death detail should name SIGKILL: {death}"
    );
    assert_eq!(
        restart["detail"],
        format!("pid {new_pid}"),
        "restart detail: {restart}"
    );
    let t_ns = |f: &Value| {
        f["t_ns"]
            .as_u64()
            .unwrap_or_else(|| panic!("fault without t_ns: {f}"))
    };
    assert!(
        tick(restart) >= tick(death) && t_ns(restart) >= t_ns(death),
        "restart before death: {all}"
    );

    // The plant's control went stale and came back, with u = 0 in between.
    check_zero_input(&s, &dir);
    assert!(
        recovered_after(&episodes(&s, "plant", "control"), tick(death)),
        "the plant's control never came back after {victim}'s death: {all}"
    );
    match victim {
        "sensor" => assert!(
            recovered_after(&episodes(&s, "ekf", "measurement"), tick(death)),
            "the EKF saw no stale measurement through the sensor's death: {all}"
        ),
        "ekf" => assert!(
            recovered_after(&episodes(&s, "controller", "estimate"), tick(death)),
            "the controller saw no stale estimate through the EKF's death: {all}"
        ),
        _ => {}
    }

    // One recovery record for the restart: the new instance's ready line, then the plant's
    // first fresh control after it.
    let recs: Vec<&Value> = s["recoveries"]
        .as_array()
        .unwrap_or_else(|| panic!("no recoveries list: {s}"))
        .iter()
        .filter(|r| r["process"] == victim)
        .collect();
    assert_eq!(recs.len(), 1, "recoveries: {}", s["recoveries"]);
    let rec = recs[0];
    let ready_tick = rec["ready_tick"]
        .as_u64()
        .unwrap_or_else(|| panic!("{rec}"));
    let resumed = rec["resumed_tick"]
        .as_u64()
        .unwrap_or_else(|| panic!("{rec}"));
    assert!(resumed >= ready_tick, "resumed before ready: {rec}");
    assert!(
        ready_tick >= tick(death),
        "ready before the death: {rec}, {death}"
    );
    let ready_ns = ready[1]["t_ns"]
        .as_u64()
        .unwrap_or_else(|| panic!("ready line without t_ns: {}", ready[1]));
    let tick_of = |t_ns: u64| (t_ns - t0) / period;
    assert_eq!(
        ready_tick,
        tick_of(ready_ns),
        "ready_tick is not the tick of {victim}'s second ready line {}: {rec}",
        ready[1]
    );
    let next = faults(&s, "plant", "recovery")
        .iter()
        .filter(|f| f["detail"] == "control")
        .filter_map(|f| f["t_ns"].as_u64())
        .filter(|&t| t >= ready_ns)
        .min()
        .unwrap_or_else(|| panic!("no plant recovery after {victim} was ready again: {all}"));
    assert_eq!(
        resumed,
        tick_of(next),
        "resumed_tick is not the plant's first recovery after the ready line: {rec}, {all}"
    );
    let ms = rec["resume_ms"].as_f64().unwrap_or(f64::NAN);
    let expect_ms = (next - ready_ns) as f64 * 1e-6;
    assert!(
        (ms - expect_ms).abs() < 1e-3,
        "resume_ms {ms}, but the ready line and the plant's recovery are {expect_ms} ms apart: {rec}"
    );

    // A hop with a dead end has no known loss; every other hop lost nothing.
    let lost_controls = &s["lost_controls"];
    if victim == "controller" {
        assert!(
            lost_controls.is_null() || *lost_controls == 0,
            "lost_controls {lost_controls}"
        );
    } else {
        assert_eq!(*lost_controls, 0, "lost controls: {}", s["lost_by_hop"]);
    }
    assert_eq!(
        s["lost_samples"], 0,
        "lost samples on hops whose ends never died: {}",
        s["lost_by_hop"]
    );
    assert!(
        s["invalid_gains_rejected"].is_u64() && s["invalid_gains_rejected"] == s["gains_rejected"],
        "invalid_gains_rejected {} vs gains_rejected {}",
        s["invalid_gains_rejected"],
        s["gains_rejected"]
    );
    // The optimiser's v1 is in at the end, also after a controller restart (topic history).
    assert_eq!(
        s["gain_version_final"], 1,
        "gain_swaps {}, changes {}",
        s["gain_swaps"], s["gain_version_changes"]
    );
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn killed_sensor_is_restarted_and_the_loop_recovers() {
    killed_process_is_restarted_and_the_loop_recovers("sensor");
}

#[test]
fn killed_ekf_is_restarted_and_the_loop_recovers() {
    killed_process_is_restarted_and_the_loop_recovers("ekf");
}

#[test]
fn killed_controller_is_restarted_and_the_loop_recovers() {
    killed_process_is_restarted_and_the_loop_recovers("controller");
}

#[test]
fn killed_optimiser_is_restarted_and_publishes_again() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // v1 has been published by then (0.3 s after the optimiser's start, before tick 0).
    let k = kill_under_restart("optimiser", 800_000_000);
    let (id, dir, s) = (k.id, k.dir, k.summary);
    let all = &s["faults"];
    assert_eq!(s["ticks"], 4000, "ticks {}", s["ticks"]);
    for name in PROCESSES {
        let p = process(&s, name);
        assert_eq!(p["exit_code"], 0, "{name}: {}", s["processes"]);
        let expect = u64::from(name == "optimiser");
        assert_eq!(p["restarts"], expect, "{name}: {}", s["processes"]);
        assert_eq!(restarts(&s, name), expect, "{}", s["restarts"]);
    }
    let ready = ready_lines(&dir, "optimiser");
    assert_eq!(ready.len(), 2, "optimiser.ready: {ready:?}");
    let deaths = faults(&s, "optimiser", "death");
    let restarts_ = faults(&s, "optimiser", "restart");
    assert_eq!(
        (deaths.len(), restarts_.len()),
        (1, 1),
        "optimiser deaths/restarts: {all}"
    );
    assert!(
        tick(&restarts_[0]) >= tick(&deaths[0]),
        "restart before death: {all}"
    );
    assert_eq!(
        restarts_[0]["detail"],
        format!("pid {}", pid_of(&ready[1])),
        "{all}"
    );

    // The restarted optimiser published above what the controller had seen: v2.
    let versions: Vec<u64> = s["gain_swaps"]
        .as_array()
        .unwrap_or_else(|| panic!("no gain_swaps: {s}"))
        .iter()
        .filter_map(|w| w["version"].as_u64())
        .collect();
    assert!(
        versions.contains(&1) && versions.contains(&2),
        "gain swaps: {}",
        s["gain_swaps"]
    );
    assert_eq!(
        s["gain_version_final"], 2,
        "changes {}",
        s["gain_version_changes"]
    );
    assert_eq!(s["gains_rejected"], 0, "{}", s["gains_rejected"]);
    assert_eq!(
        s["invalid_gains_rejected"], 0,
        "{}",
        s["invalid_gains_rejected"]
    );
    assert_eq!(
        s["recoveries"].as_array().map(Vec::len),
        Some(0),
        "recoveries are for loop processes: {}",
        s["recoveries"]
    );
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");

    // The optimiser is not in the loop: the loop ran every tick and no loop process died.
    // (Stale episodes are not checked: on this VM the host's own stalls cause some.)
    assert_eq!(s["ticks"], 4000, "the loop did not run to its end");
    for name in ["plant", "sensor", "ekf", "controller"] {
        assert!(
            faults(&s, name, "death").is_empty(),
            "{name} died with only the optimiser killed: {all}"
        );
    }
}

#[test]
fn a_service_started_again_by_hand_rejoins() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("by-hand");
    let dir = out_dir(&id);
    let mut run = start_run(&id, &dir, "4", &[]);
    let (t0, _) = plant_clock(&mut run, &dir);
    let killed = pid_of(&wait_ready(&mut run, &dir, "ekf", 1)[0]);
    sleep_until_ns(t0 + 1_500_000_000);
    run.expect_running("the kill");
    send_signal(killed, libc::SIGKILL);
    std::thread::sleep(Duration::from_millis(300));
    run.expect_running("the hand start");
    // The launcher's command line: the run directory, whose run.json says the rest.
    let out = dir.canonicalize().unwrap();
    let mut ekf = Proc::spawn(
        "obsloop-ekf (by hand)",
        service("ekf").arg("--run-dir").arg(&out),
    );
    let ready = wait_ready(&mut ekf, &dir, "ekf", 2);
    assert_eq!(pid_of(&ready[1]), ekf.pid(), "ekf.ready: {ready:?}");

    let done = run.finish();
    let by_hand = ekf.finish();
    assert!(
        by_hand.status.success(),
        "the hand-started ekf failed ({}):\n{}",
        by_hand.status,
        by_hand.stderr
    );
    assert_eq!(
        done.status.code(),
        Some(1),
        "obsloop run should fail: a process it started died\nstderr:\n{}",
        done.stderr
    );
    let s = done.json();
    let all = &s["faults"];
    assert_eq!(s["ticks"], 4000, "the plant kept going: {}", s["ticks"]);
    for name in PROCESSES {
        let p = process(&s, name);
        let expect = if name == "ekf" {
            Value::Null
        } else {
            Value::from(0)
        };
        assert_eq!(p["exit_code"], expect, "{name}: {}", s["processes"]);
        assert_eq!(p["restarts"], 0, "{name}: {}", s["processes"]);
        assert_eq!(restarts(&s, name), 0, "{}", s["restarts"]);
    }
    assert_eq!(process(&s, "ekf")["pid"], killed, "{}", s["processes"]);
    assert_eq!(faults(&s, "ekf", "death").len(), 1, "{all}");
    let restarted: Vec<&Value> = all
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] == "restart")
        .collect();
    assert!(restarted.is_empty(), "no --restart, yet: {all}");
    let death = tick(&faults(&s, "ekf", "death")[0]);

    // The loop stalled without the EKF and came back with the hand-started one.
    let eps = episodes(&s, "plant", "control");
    assert!(
        !eps.is_empty(),
        "the plant's control never went stale: {all}"
    );
    assert!(
        recovered_after(&eps, death),
        "the plant never recovered after the EKF's death at tick {death}: {all}"
    );
    assert!(
        recovered_after(&episodes(&s, "controller", "estimate"), death),
        "the controller never got a fresh estimate again: {all}"
    );
    check_zero_input(&s, &dir);
}

#[test]
fn sigterm_and_sigint_leave_no_process_and_no_shared_memory() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for (sig, tag) in [(libc::SIGTERM, "sigterm"), (libc::SIGINT, "sigint")] {
        let id = run_id(tag);
        let dir = out_dir(&id);
        let mut run = start_run(&id, &dir, "30", &[]);
        let pids: Vec<(&str, i32)> = PROCESSES
            .iter()
            .map(|n| (*n, pid_of(&wait_ready(&mut run, &dir, n, 1)[0])))
            .collect();
        send_signal(run.pid(), sig);
        let done = run.finish();
        assert_eq!(
            done.status.code(),
            Some(0),
            "{tag}: obsloop run ({}):\n{}\nstderr:\n{}",
            done.status,
            done.stdout,
            done.stderr
        );
        let s = done.json();
        assert_eq!(s["interrupted"], true, "{tag}: {s}");
        let ticks = s["ticks"].as_u64().unwrap_or(u64::MAX);
        assert!(ticks < 30_000, "{tag}: the run was not cut short: {ticks}");
        for (name, pid) in &pids {
            assert!(gone(*pid), "{tag}: {name} (pid {pid}) is still there");
        }
        let left = shm_entries(&id);
        assert!(
            left.is_empty(),
            "{tag}: shared memory left behind: {left:?}"
        );
    }
}

#[test]
fn a_crashed_run_leaves_nothing_that_stops_the_next() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("crash");
    let dir = out_dir(&id);
    let mut run = start_run(&id, &dir, "30", &[]);
    let pids: Vec<i32> = PROCESSES
        .iter()
        .map(|n| pid_of(&wait_ready(&mut run, &dir, n, 1)[0]))
        .collect();
    // A crash of everything at once: the launcher is frozen first so that it cannot clean up
    // after its children, then all die by SIGKILL.
    send_signal(run.pid(), libc::SIGSTOP);
    for p in &pids {
        send_signal(*p, libc::SIGKILL);
    }
    send_signal(run.pid(), libc::SIGKILL);
    let crashed = run.finish();
    assert!(!crashed.status.success(), "{}", crashed.status);
    let left = shm_entries(&id);
    assert!(
        !left.is_empty(),
        "a run killed with SIGKILL left no shared memory, so this test shows nothing"
    );

    // The same run id again, at once: it runs, and afterwards nothing of either is left.
    let dir2 = out_dir(&format!("{id}-again"));
    let again = start_run(&id, &dir2, "1", &[]).finish();
    assert!(
        again.status.success(),
        "the run after the crash failed ({}):\n{}",
        again.status,
        again.stderr
    );
    let s = again.json();
    assert_eq!(s["ticks"], 1000, "{s}");
    for p in s["processes"].as_array().unwrap() {
        assert_eq!(p["exit_code"], 0, "{p}");
    }
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn a_killed_recorder_is_restarted_and_appends_marking_the_gap() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("kill-recorder");
    let dir = out_dir(&id);
    let mut run = start_run(&id, &dir, "3", &["--restart", "--record"]);
    let (t0, _) = plant_clock(&mut run, &dir);
    let killed = pid_of(&wait_ready(&mut run, &dir, "recorder", 1)[0]);
    sleep_until_ns(t0 + 1_500_000_000);
    run.expect_running("the kill");
    send_signal(killed, libc::SIGKILL);
    let done = run.finish();
    let s = done.json();
    assert_eq!(s["ticks"], 3000, "ticks {}", s["ticks"]);
    assert_eq!(restarts(&s, "recorder"), 1, "{}", s["restarts"]);
    let rec = &s["record"];
    assert_eq!(
        (&rec["complete"], &rec["gaps"]),
        (&Value::Bool(false), &Value::from(1))
    );

    // Both instances' samples are in the file, the first from tick 0, a marker between.
    let path = topic_path(&dir.join(RECORD_DIR), Topic::State);
    let r = record::read::<StateMsg>(&path).unwrap();
    let seqs: Vec<u64> = r.samples.iter().map(|(_, m)| m.h.seq).collect();
    assert_eq!((seqs.first(), seqs.last()), (Some(&0), Some(&2999)));
    assert_eq!(r.gaps.len(), 1, "gap markers in state.bin");
    let (before, after) = (seqs[r.gaps[0] - 1], seqs[r.gaps[0]]);
    assert!(before < after, "ticks {before} then {after} across the gap");
    assert_eq!(rec["samples"]["state"], seqs.len() as u64);

    let out = obsloop().arg("replay").arg(&dir).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let named = format!(
        "state.bin is not whole: the recorder restarted: nothing recorded between tick {before} and tick {after}"
    );
    assert!(stderr.contains(&named), "{stderr}");
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}
