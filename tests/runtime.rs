//! The whole loop as processes: `obsloop run` for a few seconds, then its summary, time series
//! and shared memory are checked. No timing thresholds: only counts and versions.

mod common;

use std::path::Path;
use std::process::Output;
use std::sync::Mutex;

use serde_json::Value;

use common::{col, csv, obsloop, out_dir, run_id, shm_entries};

/// Two loops at once would share the two cores' spin slots: run the loops one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn parse(out: &Output) -> Value {
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(&text).unwrap_or_else(|e| {
        panic!(
            "bad JSON ({e}):\n{text}\nstderr:\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

fn check_common(s: &Value, id: &str) {
    for p in s["processes"].as_array().unwrap() {
        assert_eq!(p["exit_code"], 0, "process {p} did not exit 0");
    }
    assert_eq!(s["processes"].as_array().unwrap().len(), 5);
    assert_eq!(s["lost_controls"], 0, "lost control messages");
    assert_eq!(s["lost_samples"], 0, "lost samples anywhere in the chain");
    for h in ["wake", "sensor", "ekf", "controller", "e2e", "swap"] {
        assert!(
            s["latency_us"][h]["count"].as_u64().unwrap() > 0,
            "histogram {h} is empty: {}",
            s["latency_us"]
        );
    }
    let left = shm_entries(id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// `obsloop run --json --run-id id --out dir` with `args`: asserts it succeeded and passes
/// [`check_common`], and returns its summary.
fn run_ok<I, A>(id: &str, dir: &Path, args: I) -> Value
where
    I: IntoIterator<Item = A>,
    A: AsRef<std::ffi::OsStr>,
{
    let out = obsloop()
        .args(["run", "--json", "--run-id", id, "--out"])
        .arg(dir)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "obsloop run failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = parse(&out);
    check_common(&s, id);
    s
}

#[test]
fn loop_runs_swaps_gains_and_converges() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("loop");
    let dir = out_dir(&id);
    let s = run_ok(&id, &dir, ["--duration", "2", "--gain-delay", "0.5"]);
    assert_eq!(s["ticks"], 2000);
    assert_eq!(s["wait"], "hybrid");

    // The optimiser's set (v1) was swapped in, and the plant saw v1 arrive at that very tick.
    let swaps = s["gain_swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 1, "{swaps:?}");
    assert_eq!(swaps[0]["version"], 1);
    let swap_tick = swaps[0]["tick"].as_u64().unwrap();
    assert!(swap_tick > 0 && swap_tick < 2000);
    assert_eq!(s["gain_version_final"], 1);
    let changes = s["gain_version_changes"].as_array().unwrap();
    assert_eq!(changes.len(), 1, "{changes:?}");
    assert_eq!(changes[0]["tick"].as_u64(), Some(swap_tick));

    // Earlier controls carry v0, later ones v1, and the version never goes back. A tick after
    // the swap may still apply v0 only when its v1 control missed its deadline (the plant
    // holds the previous control), so each such row is a missed tick of its own: without
    // misses the change comes at the very next tick.
    let (h, rows) = csv(&dir);
    let (seq, gv) = (col(&h, "seq"), col(&h, "gain_version"));
    assert!(rows.len() > 100);
    let misses = s["deadline_misses"].as_u64().unwrap();
    let (mut seen_v1, mut held_v0) = (false, 0u64);
    for r in &rows {
        let (k, v) = (r[seq] as u64, r[gv]);
        if k <= swap_tick {
            assert_eq!(v, 0.0, "row at seq {k}, before the swap, carries v{v}");
        } else if v == 0.0 {
            assert!(!seen_v1, "row at seq {k} went back to v0 after v1");
            held_v0 += 1;
        } else {
            assert_eq!(v, 1.0, "row at seq {k} carries v{v}");
            seen_v1 = true;
        }
    }
    assert!(seen_v1, "no row carries v1");
    assert!(
        held_v0 <= misses,
        "{held_v0} rows after the swap carry v0, more than the {misses} deadlines missed"
    );

    // The estimate converges: the final error is a small fraction of the initial one.
    let (x0, x1, e0, e1) = (
        col(&h, "x0"),
        col(&h, "x1"),
        col(&h, "xhat0"),
        col(&h, "xhat1"),
    );
    let err = |r: &Vec<f64>| ((r[x0] - r[e0]).powi(2) + (r[x1] - r[e1]).powi(2)).sqrt();
    let initial = err(&rows[0]);
    let last = s["estimate_error_final"].as_f64().unwrap();
    assert!(initial > 0.5, "initial error {initial}");
    assert!(
        last < 0.1 * initial,
        "estimate did not converge: {initial} -> {last}"
    );
    for f in [
        "summary.json",
        "plant.hlog",
        "controller.hlog",
        "ekf.hlog",
        "sensor.hlog",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let plant = std::fs::read_to_string(dir.join("plant.hlog")).unwrap();
    assert!(plant.contains("Tag=wake"), "{plant}");
    let controller = std::fs::read_to_string(dir.join("controller.hlog")).unwrap();
    assert!(controller.contains("Tag=e2e"), "{controller}");
}

/// A 3 s holonomic run at 1 kHz whose optimiser publishes at 0.2 s, for pushes.
fn spawn_push_target(id: &str, dir: &Path) -> std::process::Child {
    obsloop()
        .args([
            "run",
            "--duration",
            "3",
            "--rate-hz",
            "1000",
            "--gain-delay",
            "0.2",
        ])
        .args(["--json", "--run-id", id, "--out"])
        .arg(dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// `obsloop gains push --run-id id [extra] file`.
fn push_gains(id: &str, file: &Path, extra: &[&str]) -> Output {
    obsloop()
        .args(["gains", "push", "--run-id", id])
        .args(extra)
        .arg(file)
        .output()
        .unwrap()
}

#[test]
fn pushed_gains_are_swapped_or_rejected_with_a_reason() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("push");
    let dir = out_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let child = spawn_push_target(&id, &dir);
    let good = dir.join("good.toml");
    let bad = dir.join("bad.toml");
    std::fs::write(
        &good,
        "[gains]\nk1 = [0.4, 0.2]\nk2 = [1.0, 1.0]\nk3 = [1.0, 1.0]\nk4 = [0.5, 0.5]\n",
    )
    .unwrap();
    std::fs::write(
        &bad,
        "[gains]\nk1 = [-0.4, 0.2]\nk2 = [1.0, 1.0]\nk3 = [1.0, 1.0]\nk4 = [0.5, 0.5]\n",
    )
    .unwrap();
    // Wait until the optimiser's v1 is in (its status is on the topic), then push.
    let push = |file: &Path, extra: &[&str]| push_gains(&id, file, extra);
    std::thread::sleep(std::time::Duration::from_millis(1200));
    let ok = push(&good, &[]);
    assert!(
        ok.status.success(),
        "push failed: {}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(String::from_utf8_lossy(&ok.stdout).contains("took effect at tick"));
    let refused = push(&bad, &[]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("gains.k1[0]"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    let stale = push(&good, &["--version", "1"]);
    assert_eq!(stale.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&stale.stderr).contains("not above"),
        "{}",
        String::from_utf8_lossy(&stale.stderr)
    );

    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "obsloop run failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = parse(&out);
    check_common(&s, &id);
    let versions: Vec<u64> = s["gain_swaps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["version"].as_u64().unwrap())
        .collect();
    assert_eq!(versions, [1, 2]);
    assert_eq!(s["gains_rejected"], 2);
    assert_eq!(s["gain_version_final"], 2);
}

#[test]
fn a_push_beyond_the_sampled_data_bound_is_refused_and_the_loop_converges() {
    // k1 = 5000 with k2 = k3 = 0, k4 = π/2 is S ≡ 5000·I: one tick multiplies the state by
    // 1 − T(1 + 5000) ≈ −4 at 1 kHz. Proposition 1 (continuous time) would accept it.
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("bound");
    let dir = out_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let child = spawn_push_target(&id, &dir);
    let wild = dir.join("wild.toml");
    std::fs::write(
        &wild,
        "[gains]\nk1 = [5000.0, 5000.0]\nk2 = [0.0, 0.0]\nk3 = [0.0, 0.0]\nk4 = [1.5707963267948966, 1.5707963267948966]\n",
    )
    .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1200));
    let refused = push_gains(&id, &wild, &[]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{err}");
    assert!(
        err.contains(
            "gains.k1[0] = 5000 exceeds 1999.0, the largest that keeps this loop stable at 1000 Hz"
        ),
        "{err}"
    );
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "obsloop run failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = parse(&out);
    check_common(&s, &id);
    assert_eq!(s["gains_rejected"], 1);
    let x: Vec<f64> = s["state_final"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    // The loop converged: from ‖x0‖ = 5.66, a tenth of it after 3 s (e^{-3} at the LQR rate).
    assert!(norm < 0.566, "state_final {x:?}");
}

/// Holonomic with the optimiser in receding mode: replans every `period` s over a 3 s horizon.
fn receding_scenario(dir: &Path, period: f64) -> std::path::PathBuf {
    let text = obsloop::scenario::BUILTIN[0]
        .1
        .replace(
            "start = { k1",
            &format!("mode = \"receding\"\nreplan_period = {period}\nhorizon = 3.0\nstart = {{ k1"),
        )
        .replace("w = 50.0", "w = 50.0\nobjective = \"trace\"");
    let path = dir.join("receding.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `obsloop run` of [`receding_scenario`] for `duration` s: its summary, checked as every run.
fn run_receding(id: &str, dir: &Path, period: f64, duration: &str) -> Value {
    let scenario = receding_scenario(dir, period);
    let scenario = scenario.to_str().unwrap();
    let args = [
        "--duration",
        duration,
        "--gain-delay",
        "0.3",
        "--scenario",
        scenario,
    ];
    run_ok(id, dir, args)
}

#[test]
fn receding_mode_replans_and_every_published_set_is_swapped_in() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("receding");
    let dir = out_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let s = run_receding(&id, &dir, 0.3, "3");

    // Replans ran, each with a recorded outcome; counts and records agree.
    let r = &s["receding"];
    assert_eq!(r["replan_period_s"], 0.3);
    assert_eq!(r["horizon_s"], 3.0);
    let records = r["replans"].as_array().unwrap();
    let c = &r["counts"];
    let n = |k: &str| c[k].as_u64().unwrap();
    let ran = n("published") + n("not_better") + n("failed");
    assert!(ran >= 1, "no replan ran: {r}");
    let total = ran
        + n("skipped_no_estimate")
        + n("skipped_non_finite")
        + n("skipped_late")
        + n("skipped_within_uncertainty")
        + n("skipped_observable")
        + n("skipped_singular");
    assert_eq!(records.len() as u64, total, "{r}");
    let mut published = Vec::new();
    for rec in records {
        assert!(rec["start_s"].as_f64().is_some(), "{rec}");
        match rec["outcome"].as_str().unwrap() {
            "published" => {
                let (b, a) = (rec["j_before"].as_f64(), rec["j_after"].as_f64());
                assert!(a.unwrap() < b.unwrap(), "{rec}");
                published.push(rec["version"].as_u64().unwrap());
            }
            "not_better" => assert!(rec["j_after"].as_f64().is_some(), "{rec}"),
            "failed" => assert!(!rec["reason"].as_str().unwrap().is_empty(), "{rec}"),
            "skipped" => assert!(rec["reason"].is_string(), "{rec}"),
            other => panic!("unknown outcome {other}: {rec}"),
        }
    }

    // The controller swapped in the first set and every replan's, in order, refusing none.
    let swapped: Vec<u64> = s["gain_swaps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["version"].as_u64().unwrap())
        .collect();
    let expected: Vec<u64> = std::iter::once(1)
        .chain(published.iter().copied())
        .collect();
    assert_eq!(swapped, expected, "published {published:?}");
    assert_eq!(s["invalid_gains_rejected"], 0);
    assert_eq!(s["gain_version_final"], *expected.last().unwrap());

    // Every control the plant applied is finite and computed by a version the controller took.
    let (h, rows) = csv(&dir);
    let (u0, u1, gv) = (col(&h, "u0"), col(&h, "u1"), col(&h, "gain_version"));
    for row in &rows {
        assert!(row[u0].is_finite() && row[u1].is_finite(), "{row:?}");
        let v = row[gv] as u64;
        assert!(v == 0 || swapped.contains(&v), "gain version {v}");
    }
    let last = s["estimate_error_final"].as_f64().unwrap();
    assert!(last < 0.1, "estimate did not converge: {last}");

    // The controller ends on exactly the gains last published (the first set's, if no replan's).
    let report = |name: &str| -> Value {
        let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    let last_published = records
        .iter()
        .rev()
        .find(|r| r["outcome"] == "published")
        .map(|r| r["gains"].clone())
        .unwrap_or_else(|| report("optimiser")["detail"]["optimiser"]["gains"].clone());
    let expected: Vec<Value> = ["k1", "k2", "k3", "k4"]
        .iter()
        .map(|k| last_published[k].clone())
        .collect();
    let final_gains = &report("controller")["detail"]["controller"]["gains_final"];
    assert_eq!(
        final_gains.as_array().unwrap(),
        &expected,
        "swapped {swapped:?}, records {records:?}"
    );
}

/// Near the origin replans stay comparable and stop (issue 29): over an 8 s holonomic run,
/// replanning every second, no replan's `J` exceeds the first's `|J|` by more than 100× (with the
/// paper's fixed ε they grew from −58 to −1.2e9), and the replans skipped by the stop rules are
/// counted in the summary, each record with its reason.
#[test]
fn replans_near_the_origin_stay_comparable_and_stop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("origin");
    let dir = out_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let s = run_receding(&id, &dir, 1.0, "8");
    let r = &s["receding"];
    let records = r["replans"].as_array().unwrap();
    let js: Vec<f64> = records
        .iter()
        .flat_map(|rec| [rec["j_before"].as_f64(), rec["j_after"].as_f64()])
        .flatten()
        .collect();
    let first = js.first().copied().expect("no replan ran").abs();
    for j in &js {
        assert!(
            j.abs() <= 100.0 * first,
            "J {j} against the first {first}: {r}"
        );
    }
    let c = &r["counts"];
    let stopped = |reason: &str| {
        records
            .iter()
            .filter(|rec| rec["outcome"] == "skipped" && rec["reason"] == reason)
            .count() as u64
    };
    let (within, observable) = (stopped("within_uncertainty"), stopped("observable"));
    assert_eq!(
        c["skipped_within_uncertainty"].as_u64(),
        Some(within),
        "{c}"
    );
    assert_eq!(c["skipped_observable"].as_u64(), Some(observable), "{c}");
    assert!(
        within + observable >= 1,
        "no replan stopped near the origin: {r}"
    );
}

#[test]
fn replans_longer_than_their_period_are_skipped_as_late_not_queued() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("late");
    let dir = out_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    // A 1 ms period: every replan (two searches of J and its gradient) outlasts it.
    let s = run_receding(&id, &dir, 0.001, "2");
    let r = &s["receding"];
    let c = &r["counts"];
    let n = |k: &str| c[k].as_u64().unwrap();
    let ran = n("published") + n("not_better") + n("failed");
    assert!(ran >= 2, "{c}");
    assert!(n("skipped_late") >= 1, "{c}");

    // Kept bounded: the newest 256 records, the rest counted as dropped.
    let records = r["replans"].as_array().unwrap();
    let total = ran
        + n("skipped_no_estimate")
        + n("skipped_non_finite")
        + n("skipped_late")
        + n("skipped_within_uncertainty")
        + n("skipped_observable")
        + n("skipped_singular");
    let kept = total.min(256);
    assert_eq!(records.len() as u64, kept);
    assert_eq!(r["replans_dropped"].as_u64().unwrap(), total - kept);

    // Not queued: each replan that ran started after the one before it had ended (to the ns
    // rounding of `duration_ms`), and every slot skipped as late fell due before the next
    // replan started: it was dropped, not run afterwards.
    let t = |rec: &Value| rec["t_ns"].as_u64().unwrap();
    let end = |rec: &Value| t(rec) + (rec["duration_ms"].as_f64().unwrap() * 1e6) as u64;
    let mut previous: Option<&Value> = None;
    let mut late_since: Vec<u64> = Vec::new();
    for rec in records {
        if rec["outcome"] == "skipped" {
            if rec["reason"] == "late" {
                late_since.push(t(rec));
            }
            continue;
        }
        if let Some(prev) = previous {
            assert!(t(rec) + 1 >= end(prev), "{rec} started before {prev} ended");
        }
        assert!(
            late_since.iter().all(|&due| due < t(rec)),
            "{late_since:?} vs {rec}"
        );
        late_since.clear();
        previous = Some(rec);
    }
    assert_eq!(s["invalid_gains_rejected"], 0);

    // Cut to their period: a replan that ran records its period and whether its searches were
    // cut short, and one that ended after its period was not published as if on time.
    let ran: Vec<&Value> = records
        .iter()
        .filter(|r| r["outcome"] != "skipped")
        .collect();
    assert!(ran.iter().any(|r| r["cut_short"] == true), "{r}");
    for rec in ran {
        assert_eq!(rec["period_ms"].as_f64(), Some(1.0), "{rec}");
        if rec["duration_ms"].as_f64().unwrap() > 1.0 {
            assert_ne!(rec["outcome"], "published", "{rec}");
        }
    }
}

/// A size with no fixed-size instantiation, (5, 2, 2) with linear outputs, runs end to end at
/// run-time sizes: every process exits 0, the histograms fill, the estimate converges.
#[test]
fn a_run_time_size_runs_end_to_end() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("dyn");
    let dir = out_dir(&id);
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/linear-5-2-2.toml");
    let s = run_ok(&id, &dir, ["--scenario", scenario, "--duration", "4"]);
    assert_eq!(s["ticks"], 800);
    assert_eq!(
        s["gain_version_final"], 1,
        "the optimiser's set was not swapped in"
    );
    let e2e = s["latency_us"]["e2e"]["count"].as_u64().unwrap();
    // Not every tick: the controller drops an estimate that is already stale on arrival.
    assert!(e2e >= 760, "e2e histogram holds {e2e} of 800 ticks");
    let (h, rows) = csv(&dir);
    let err = |r: &Vec<f64>| {
        (0..5)
            .map(|i| (r[col(&h, &format!("x{i}"))] - r[col(&h, &format!("xhat{i}"))]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    // The first row is after the first update (x̂0 = 1.25·x0 starts 0.625 off).
    let initial = err(&rows[0]);
    let last = s["estimate_error_final"].as_f64().unwrap();
    assert!(initial > 0.2, "initial error {initial}");
    assert!(
        last < 0.05 * initial,
        "estimate did not converge: {initial} -> {last}"
    );
}

/// Beyond the message capacity `obsloop run` refuses the scenario at load, naming the field and
/// the limit, with the bad-input exit code; `evaluate` takes the same file.
#[test]
fn run_refuses_a_size_over_its_limit() {
    let dir = out_dir(&run_id("limit"));
    std::fs::create_dir_all(&dir).unwrap();
    let n = obsloop::dims::MAX_RUN_STATES + 1;
    let eye = |k: usize| {
        let rows: Vec<String> = (0..k)
            .map(|i| {
                let r: Vec<&str> = (0..k)
                    .map(|j| if i == j { "-1.0" } else { "0.0" })
                    .collect();
                format!("[{}]", r.join(", "))
            })
            .collect();
        format!("[{}]", rows.join(", "))
    };
    let b: Vec<String> = (0..n)
        .map(|i| {
            if i == 0 {
                "[1.0]".into()
            } else {
                "[0.0]".into()
            }
        })
        .collect();
    let c: Vec<&str> = (0..n).map(|i| if i == 0 { "1.0" } else { "0.0" }).collect();
    let text = format!(
        "name = \"big\"\n[system]\na = {a}\nb = [{b}]\nq = {q}\nr = [[1.0]]\n\
         [measurement]\nkind = \"linear\"\nc = [[{c}]]\nnoise_std = [0.1]\n\
         [gains]\nk1 = [0.0]\nk2 = [1.0]\nk3 = [0.0]\nk4 = [0.0]\n\
         [cost]\nx0 = [{x0}]\neps = 0.01\ntf = 1.0\nalpha = 1.0\nw = 1.0\n",
        a = eye(n),
        b = b.join(", "),
        q = eye(n).replace("-1.0", "1.0"),
        c = c.join(", "),
        x0 = vec!["1.0"; n].join(", "),
    );
    let path = dir.join("big.toml");
    std::fs::write(&path, text).unwrap();
    let out = obsloop()
        .arg("run")
        .arg("--scenario")
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("system.a") && err.contains(&format!("limit of {}", n - 1)),
        "{err}"
    );
    let ok = obsloop()
        .arg("evaluate")
        .arg("--scenario")
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
