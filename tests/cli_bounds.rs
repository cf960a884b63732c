//! Bad numbers and names at the command line: every duration, timeout and delay above its
//! bound (`obsloop::dims::MAX_SECONDS`), a gain version that can never be exceeded and a run id
//! that reads as a flag are refused with exit 2, naming the option and the value, never with a
//! panic (exit 101); a second run under a live run's id leaves that run alone.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use common::{obsloop, out_dir, run_id};

fn gains_file(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let f = dir.join("g.toml");
    std::fs::write(
        &f,
        "[gains]\nk1 = [0.4, 0.2]\nk2 = [1.0, 1.0]\nk3 = [1.0, 1.0]\nk4 = [0.5, 0.5]\n",
    )
    .unwrap();
    f
}

/// Exit 2, and stderr names every one of `names`.
fn assert_refused(out: &Output, names: &[&str], what: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{what}: {err}");
    for n in names {
        assert!(err.contains(n), "{what}: `{n}` not named in: {err}");
    }
}

fn run_args(id: &str, dir: &Path, extra: &[&str]) -> Output {
    obsloop()
        .args(["run", "--json", "--run-id", id, "--out"])
        .arg(dir)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn loop_spans_above_the_bound_are_refused_naming_option_and_value() {
    // `--duration 0.3` where the span under test is another: a run that ignored it would end.
    for (flag, value, extra) in [
        ("--duration", "1e308", None),
        ("--duration", "1e19", None),
        ("--connect-timeout", "1e308", Some("0.3")),
        ("--gain-delay", "1e20", Some("0.3")),
    ] {
        let id = run_id("span");
        let dir = out_dir(&id);
        let mut args = vec![flag, value];
        if let Some(d) = extra {
            args.extend(["--duration", d]);
        }
        let out = run_args(&id, &dir, &args);
        assert_refused(
            &out,
            &[flag, value, "at most 86400"],
            &format!("{flag} {value}"),
        );
        assert!(
            common::shm_entries(&id).is_empty(),
            "{flag}: shared memory left"
        );
    }
}

#[test]
fn a_scenario_duration_above_the_bound_is_refused_naming_the_field() {
    let dir = out_dir(&run_id("scn-dir"));
    std::fs::create_dir_all(&dir).unwrap();
    let base = std::fs::read_to_string("scenarios/holonomic.toml").unwrap();
    let path = dir.join("long.toml");
    std::fs::write(&path, format!("{base}\n[runtime]\nduration_s = 1e308\n")).unwrap();
    let id = run_id("scn-span");
    let out = run_args(&id, &dir, &["--scenario", path.to_str().unwrap()]);
    assert_refused(&out, &["runtime.duration_s", "1e308"], "runtime.duration_s");
}

#[test]
fn side_command_spans_above_the_bound_are_refused_naming_option_and_value() {
    let id = run_id("side-span");
    let g = gains_file(&out_dir(&id));
    let g = g.to_str().unwrap();
    let cases: [(&[&str], &str); 3] = [
        (&["gains", "push", "--timeout", "1e308", g], "--timeout"),
        (&["top", "--wait", "1e308"], "--wait"),
        (
            &["watch", "--zenoh", "tcp/127.0.0.1:9", "--duration", "1e308"],
            "--duration",
        ),
    ];
    for (args, flag) in cases {
        let out = obsloop()
            .args(args)
            .args(["--run-id", &id])
            .output()
            .unwrap();
        assert_refused(&out, &[flag, "1e308"], &args.join(" "));
    }
}

#[test]
fn a_gain_version_that_cannot_be_exceeded_is_refused() {
    let id = run_id("max-version");
    let g = gains_file(&out_dir(&id));
    let max = u64::MAX.to_string();
    let out = obsloop()
        .args(["gains", "push", "--run-id", &id, "--version", &max])
        .arg(&g)
        .output()
        .unwrap();
    assert_refused(&out, &["--version", &max], "--version u64::MAX");
}

#[test]
fn flag_like_run_ids_are_refused_naming_them() {
    let dir = out_dir(&run_id("flag-id"));
    let g = gains_file(&dir);
    for id in ["-rp", "--help", "_x"] {
        let id_arg = format!("--run-id={id}");
        let run = obsloop()
            .args(["run", "--duration", "0.2", &id_arg, "--out"])
            .arg(&dir)
            .output()
            .unwrap();
        assert_refused(&run, &[&format!("`{id}`")], &format!("run {id}"));
        let push = obsloop()
            .args(["gains", "push", &id_arg])
            .arg(&g)
            .output()
            .unwrap();
        assert_refused(&push, &[&format!("`{id}`")], &format!("gains push {id}"));
    }
}

/// The `*.ready` files of a run directory, sorted.
fn ready_files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".ready"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn a_second_run_with_a_live_runs_id_leaves_the_live_run_alone() {
    let id = run_id("live-twice");
    let dir = out_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let first = obsloop()
        .args(["run", "--duration", "3", "--json", "--run-id", &id, "--out"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Every process of the live run has written its ready file (the plant's is not always
    // the last: a stage may announce itself after the plant's ticks start).
    let all = ["controller", "ekf", "optimiser", "plant", "sensor"].map(|p| format!("{p}.ready"));
    let since = Instant::now();
    while ready_files(&dir) != all && since.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = ready_files(&dir);
    assert_eq!(before, all, "the live run's ready files");
    // The live run reserves its summary's space at its start (a placeholder it overwrites at
    // its end): the second run must leave those bytes as they are.
    let summary_before = std::fs::read(dir.join("summary.json")).ok();
    let second = run_args(&id, &dir, &["--duration", "0.5"]);
    assert_refused(&second, &[&id, "live"], "second run");
    assert_eq!(
        ready_files(&dir),
        before,
        "the second run touched the ready files"
    );
    assert_eq!(
        std::fs::read(dir.join("summary.json")).ok(),
        summary_before,
        "the second run wrote a summary into the live run's directory"
    );
    let out = first.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "the live run failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["ticks"], 3000, "{summary}");
}
