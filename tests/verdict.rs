//! Every run ends in a complete summary with a verdict (`ok`, `degraded`, `failed`), and a
//! failed one exits 1 (issue 24, items 2 and 4). The outside-plant cases use a plant written
//! here against the published contract (`obsloop::runtime::msg` and the run's `run.json`): this
//! test binary started again as [`fake_plant`], which misbehaves as told.

mod common;

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;

use iceoryx2::prelude::PortFactory;
use nalgebra::{DMatrix, DVector};
use obsloop::runtime::clock::{now_ns, sleep_until_ns};
use obsloop::runtime::msg::{ControlMsg, FLAG_LAST, GainsMsg, MeasurementMsg, StateMsg};
use obsloop::runtime::ports::{Input, open_topic, publisher};
use obsloop::runtime::report::RunInfo;
use obsloop::runtime::topics::Topic;
use obsloop::runtime::wake::Wake;
use serde_json::Value;

use common::{obsloop, out_dir, run_id, shm_entries};

/// Loops run one at a time (they share the two cores).
static SERIAL: Mutex<()> = Mutex::new(());

fn summary_file(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn reasons(s: &Value) -> String {
    s["reasons"].to_string()
}

/// `obsloop run` at 200 Hz for `duration` s with `extra` arguments, into `dir`.
fn run(id: &str, dir: &Path, duration: &str, extra: &[&str]) -> Command {
    let mut c = obsloop();
    c.args([
        "run",
        "--rate-hz",
        "200",
        "--duration",
        duration,
        "--run-id",
        id,
    ])
    .args(extra)
    .arg("--out")
    .arg(dir);
    c
}

#[test]
fn a_plant_whose_state_goes_non_finite_fails_with_its_counts_kept() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("blowup");
    let dir = out_dir(&id);
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/blowup-a1e6.toml");
    let out = run(&id, &dir, "1", &["--scenario", scenario.to_str().unwrap()])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{table}{}", stderr(&out));
    let first = table.lines().next().unwrap_or("");
    assert!(
        first.starts_with("verdict failed: ") && first.contains("not finite"),
        "the table's first line: {first}"
    );
    let s = summary_file(&dir);
    assert_eq!(s["verdict"], "failed", "{}", reasons(&s));
    // The plant's report was read, not dropped: its ticks and its (non-finite) state are there.
    assert_eq!(s["ticks"], 200, "{s}");
    assert!(s["non_finite_values"].as_u64().unwrap() > 0, "{s}");
    assert!(
        s["state_final"]
            .as_array()
            .unwrap()
            .iter()
            .any(Value::is_null),
        "{}",
        s["state_final"]
    );
    assert!(stderr(&out).contains("run failed: "), "{}", stderr(&out));
    assert!(shm_entries(&id).is_empty());
}

#[test]
fn a_healthy_run_is_ok_and_its_json_is_the_summary_file() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("healthy");
    let dir = out_dir(&id);
    let out = run(&id, &dir, "1", &["--json"]).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = summary_file(&dir);
    assert_eq!(printed, s, "--json and summary.json differ");
    assert_eq!(s["verdict"], "ok", "{}", reasons(&s));
    assert_eq!(s["reasons"], serde_json::json!([]));
    assert_eq!(s["non_finite_values"], 0);
    assert_eq!(s["envelope_fallbacks"], 0);
    assert_eq!(s["envelope_holds"], 0);
    for topic in ["state", "measurement", "estimate", "control"] {
        assert_eq!(s["sequence"][topic]["gaps"], 0, "{}", s["sequence"]);
    }
}

#[test]
fn more_than_64_gain_swaps_say_how_many_more() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("swaps");
    let dir = out_dir(&id);
    let mut child = run(&id, &dir, "3", &["--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(&dir.join("controller.ready"), &mut child);
    wait_for(&dir.join("plant.ready"), &mut child);
    let node = obsloop::runtime::node::create(&id, "swap-test").unwrap();
    let gains = open_topic::<_, GainsMsg>(&node, &id, Topic::Gains)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let sent = 80u64;
    let k = [[0.2, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]];
    for v in 0..sent {
        let set = GainsMsg::from_lists(1000 + v, k.each_ref().map(|r| r.as_slice())).unwrap();
        gains.send_copy(set).unwrap();
        // Two periods apart: each set is the only one at its tick boundary.
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    drop(gains);
    drop(node);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let s: Value = serde_json::from_slice(&out.stdout).unwrap();
    let listed = s["gain_swaps"].as_array().unwrap().len() as u64;
    let more = s["gain_swaps_unlisted"].as_u64().unwrap();
    assert_eq!(listed, 64, "{}", s["gain_swaps"]);
    // The optimiser's own set may be one more; a host stall may merge two of ours.
    assert!(
        more > 0 && listed + more <= sent + 1,
        "{listed} listed and {more} more of {sent} sent"
    );
    assert_eq!(s["gain_version_final"], 1000 + sent - 1);
}

/// Waits until `path` exists (or fails if `child` exits first).
fn wait_for(path: &Path, child: &mut Child) {
    let t0 = std::time::Instant::now();
    while !path.exists() {
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        assert!(
            t0.elapsed().as_secs() < 30,
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

/// How the fake outside plant misbehaves from tick [`FAULT_TICK`] on.
const FAULT_TICK: u64 = 100;
/// Its sequence jump (forward or back).
const JUMP: u64 = 50;

/// A 2 s run at 200 Hz with an outside plant started as [`fake_plant`] in `mode`: the run's
/// output, its summary file and the fake plant's exit.
fn with_fake_plant(mode: &str) -> (Output, Value, std::process::ExitStatus, String) {
    let id = run_id(&format!("fake-{mode}"));
    let dir = out_dir(&id);
    let run = run(&id, &dir, "2", &["--json", "--external", "plant"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !dir.join("run.json").exists() && t0.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let mut plant = Command::new(std::env::current_exe().unwrap())
        .args(["fake_plant", "--exact", "--ignored", "--nocapture"])
        .env("OBSLOOP_FAKE_PLANT", format!("{mode}:{id}"))
        .env("OBSLOOP_FAKE_PLANT_DIR", &dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let out = run.wait_with_output().unwrap();
    let status = plant.wait().unwrap();
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
    (out, summary_file(&dir), status, id)
}

fn ekf_report(s: &Value) -> Value {
    let dir = Path::new(s["run_dir"].as_str().unwrap());
    serde_json::from_str(&std::fs::read_to_string(dir.join("ekf.json")).unwrap()).unwrap()
}

fn faults_of<'a>(s: &'a Value, process: &str, kind: &str) -> Vec<&'a Value> {
    s["faults"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["process"] == process && f["kind"] == kind)
        .collect()
}

#[test]
fn an_outside_plant_sending_nan_fails_the_run_with_the_reason() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (out, s, _, _) = with_fake_plant("nan");
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(printed["verdict"], "failed");
    assert_eq!(s["verdict"], "failed");
    let bad = faults_of(&s, "sensor", "invalid_input");
    assert_eq!(bad.len(), 1, "{}", s["faults"]);
    // Reported once the bad run outlasts stale_after (3) inputs: at the fourth NaN or later.
    let tick = bad[0]["tick"].as_u64().unwrap();
    assert!((FAULT_TICK + 3..400).contains(&tick), "{}", bad[0]);
    assert!(
        reasons(&s).contains("sensor invalid_input"),
        "{}",
        reasons(&s)
    );
    assert!(s["ticks"].as_u64().unwrap() > FAULT_TICK, "{s}");
}

#[test]
fn an_outside_plant_that_keeps_its_publisher_but_goes_silent_is_stopped_and_fails_the_run() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (out, s, plant, _) = with_fake_plant("silent");
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert_eq!(s["verdict"], "failed", "{}", reasons(&s));
    let silent = faults_of(&s, "plant", "silent");
    assert_eq!(silent.len(), 1, "{}", s["faults"]);
    assert!(
        faults_of(&s, "plant", "death").is_empty(),
        "{}",
        s["faults"]
    );
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(
        plant.signal(),
        Some(libc::SIGTERM),
        "the hung plant was not told to stop: {plant}"
    );
    assert!(stderr(&out).contains("went silent"), "{}", stderr(&out));
}

#[test]
fn an_outside_plant_whose_sequence_jumps_is_counted_and_the_ekf_predicts_no_phantom_steps() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (out, s, plant, _) = with_fake_plant("jump");
    assert!(plant.success());
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert_eq!(s["verdict"], "degraded", "{}", reasons(&s));
    assert_eq!(s["sequence"]["state"]["gaps"], JUMP, "{}", s["sequence"]);
    assert!(s["lost_samples"].as_u64().unwrap() >= JUMP, "{s}");
    assert_eq!(ekf_report(&s)["detail"]["ekf"]["gap_predictions"], 0);
    let err = s["estimate_error_final"].as_f64().expect("estimate error");
    assert!(err < 0.05 * 32f64.sqrt(), "‖x̂ − x‖ = {err}");
}

#[test]
fn an_outside_plant_whose_sequence_goes_back_is_counted_and_the_loop_goes_on() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (out, s, plant, _) = with_fake_plant("back");
    assert!(plant.success());
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert_eq!(s["verdict"], "degraded", "{}", reasons(&s));
    // The JUMP samples below the highest seen are out of order; those after them are in order
    // again (the step back does not move the expectation back).
    assert_eq!(
        s["sequence"]["state"]["out_of_order"], JUMP,
        "{}",
        s["sequence"]
    );
    // The controller kept answering after the step back: a control for nearly every tick.
    let controls = s["latency_us"]["e2e"]["count"].as_u64().unwrap();
    assert!(controls > 380, "{controls} controls of 400 ticks");
    let err = s["estimate_error_final"].as_f64().expect("estimate error");
    assert!(err < 0.05 * 32f64.sqrt(), "‖x̂ − x‖ = {err}");
}

/// Not a test: the outside plant the tests above start (`OBSLOOP_FAKE_PLANT=<mode>:<run id>`).
/// The run's own dynamics, exact ZOH, the newest control applied; from [`FAULT_TICK`] on it
/// publishes NaN (`nan`), nothing with its publisher kept until told to stop (`silent`), or
/// sequence numbers [`JUMP`] ahead (`jump`) or behind (`back`), with honest tick times.
#[test]
#[ignore = "the outside plant of the tests above, started by them"]
fn fake_plant() {
    let spec = std::env::var("OBSLOOP_FAKE_PLANT").expect("OBSLOOP_FAKE_PLANT");
    let dir = std::env::var("OBSLOOP_FAKE_PLANT_DIR").expect("OBSLOOP_FAKE_PLANT_DIR");
    let (mode, id) = spec.split_once(':').unwrap();
    let info: RunInfo =
        serde_json::from_str(&std::fs::read_to_string(Path::new(&dir).join("run.json")).unwrap())
            .unwrap();
    let node = obsloop::runtime::node::create(id, "fake-plant").unwrap();
    let states = open_topic::<_, StateMsg>(&node, id, Topic::State).unwrap();
    let state_pub = publisher(&states, id, Topic::State).unwrap();
    let controls = open_topic::<_, ControlMsg>(&node, id, Topic::Control).unwrap();
    let control_sub = Input::subscribe(&controls, "control").unwrap();
    let wake = Wake::open(id, Topic::State).unwrap();
    let meas = open_topic::<_, MeasurementMsg>(&node, id, Topic::Measurement).unwrap();
    // The chain is up: the sensor and the launcher listen, the controller publishes.
    while states.dynamic_config().number_of_subscribers() < 2
        || meas.dynamic_config().number_of_publishers() < 1
        || controls.dynamic_config().number_of_publishers() < 1
    {
        sleep_until_ns(now_ns() + 1_000_000);
    }
    let rows = |m: &[Vec<f64>]| DMatrix::from_fn(m.len(), m[0].len(), |i, j| m[i][j]);
    let (period, ticks) = (info.period_ns, info.ticks);
    let disc =
        obsloop::plant::Discrete::new(&rows(&info.a), &rows(&info.b), 0.0, period as f64 * 1e-9);
    let mut x = DVector::from_vec(info.x0.clone());
    let mut u = DVector::zeros(info.b[0].len());
    let t0 = now_ns() + 20_000_000;
    for k in 0..ticks {
        let tk = t0 + k * period;
        sleep_until_ns(tk);
        control_sub
            .drain(|c| {
                c.u.get_into(&mut u);
            })
            .unwrap();
        if k > 0 {
            x = disc.propagate(&x, &u);
        }
        let seq = match (mode, k >= FAULT_TICK) {
            ("jump", true) => k + JUMP,
            ("back", true) => k - JUMP,
            _ => k,
        };
        let mut msg = StateMsg::for_tick(seq, u64::MAX, (tk, now_ns(), period), &x, &u);
        msg.h.flags = if k + 1 == ticks { FLAG_LAST } else { 0 };
        if k >= FAULT_TICK {
            match mode {
                "nan" => msg.x.v[0] = f64::NAN,
                // Keeps its publisher and sends nothing more; the launcher must stop it.
                "silent" => loop {
                    std::thread::sleep(std::time::Duration::from_secs(1));
                    if now_ns() > tk + 60_000_000_000 {
                        std::process::exit(3);
                    }
                },
                _ => {}
            }
        }
        msg.h.t_pub_ns = now_ns();
        state_pub.send_copy(msg).unwrap();
        wake.notify();
    }
    sleep_until_ns(now_ns() + 50_000_000);
}

/// A run long enough to drive holonomic's state to the origin, where its bearing `x2/x1` is
/// undefined: the EKF skips every update from there on, by design. Those skips are reported as
/// at the measurement's singular point and do not degrade the run (they did: "the EKF skipped
/// 8242 of 20000 updates, above 10 %" for a 20 s run at 1 kHz that had done its job).
#[test]
fn skips_at_the_measurements_singular_point_are_reported_but_do_not_degrade_the_run() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("singular");
    let dir = out_dir(&id);
    let mut c = obsloop();
    c.args([
        "run",
        "--duration",
        "20",
        "--run-id",
        &id,
        "--json",
        "--out",
    ])
    .arg(&dir);
    let out = c.output().unwrap();
    let s: Value = serde_json::from_slice(&out.stdout).expect("a summary");
    let skipped = s["ekf_skipped_updates"].as_u64().unwrap();
    assert!(
        skipped > 2000,
        "the state never reached the origin: {skipped} skips"
    );
    assert_eq!(s["ekf_skipped_at_singular_point"], skipped, "{s}");
    assert!(
        !reasons(&s).contains("skipped"),
        "singular-point skips degraded the run: {}",
        reasons(&s)
    );
    assert_ne!(s["verdict"], "failed", "{}", reasons(&s));
}
