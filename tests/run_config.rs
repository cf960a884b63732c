//! One resolved run configuration: `obsloop run` resolves the scenario, rate, seed, wait,
//! placement and timeouts once into `<run dir>/run.json` (its `config`), and every service is
//! started with only that directory. `obsloop run --prepare` writes the file without starting
//! anything, for services started by hand; a service without a readable file refuses to start.

use std::path::{Path, PathBuf};
use std::process::Command;

use obsloop::runtime::report::{RUN_FILE, RunInfo};
use obsloop::runtime::settings::{RunConfig, Settings};
use obsloop::scenario::WaitStrategy;

fn unique_id(what: &str) -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    format!("cfg-{what}-{}-{ns}", std::process::id())
}

fn service(name: &str) -> Command {
    Command::new(Path::new(env!("CARGO_BIN_EXE_obsloop")).with_file_name(format!("obsloop-{name}")))
}

/// A fresh run directory under the target directory.
fn run_dir(id: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(id);
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn prepare_writes_the_resolved_run_that_services_rebuild_exactly() {
    let id = unique_id("prepare");
    let dir = run_dir(&id);
    let out = Command::new(env!("CARGO_BIN_EXE_obsloop"))
        .args([
            "run",
            "--prepare",
            "--run-id",
            &id,
            "--scenario",
            "auv-range",
        ])
        .args([
            "--rate-hz",
            "500",
            "--duration",
            "3",
            "--seed",
            "7",
            "--wait",
            "event",
        ])
        .args([
            "--gain-delay",
            "0.25",
            "--connect-timeout",
            "4",
            "--no-rt",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    obsloop::runtime::shm::remove_run_files(Path::new("/dev/shm"), &id);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let printed = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    assert_eq!(printed, dir.canonicalize().unwrap());
    assert!(
        !dir.join("summary.json").exists() && !dir.join("plant.ready").exists(),
        "--prepare started something"
    );

    let info = RunInfo::read(&dir).unwrap();
    let c = &info.config;
    assert_eq!(info.run_id, id);
    assert_eq!(c.scenario, "auv-range");
    assert_eq!(
        c.scenario_text,
        obsloop::scenario::source_text("auv-range").unwrap()
    );
    assert_eq!((c.rate_hz, c.duration_s, c.seed), (500.0, 3.0, 7));
    assert_eq!((c.wait, c.gain_delay_s), (WaitStrategy::Event, Some(0.25)));
    assert_eq!((c.connect_timeout_s, c.pin, c.rt), (4.0, true, false));
    // The contract's own fields come from the same resolution.
    assert_eq!(
        (info.rate_hz, info.period_ns, info.ticks),
        (500.0, 2_000_000, 1500)
    );

    // What a service rebuilds from the file is what the launcher resolved.
    let s = Settings::from_config(c, info.run_id.clone(), &dir, 0).unwrap();
    assert_eq!(
        (s.period_ns, s.ticks, s.wait),
        (2_000_000, 1500, WaitStrategy::Event)
    );
    assert_eq!(
        (s.seed, s.gain_delay_s(), s.connect_timeout_ns()),
        (7, 0.25, 4_000_000_000)
    );
    assert_eq!(s.config(), *c);
    assert_eq!(s.scenario.n(), 4, "auv-range has four states");
    let restarted = Settings::from_config(c, info.run_id.clone(), &dir, 3).unwrap();
    assert_eq!(restarted.seed, 10, "a restarted sensor's seed offset");

    // A bad value in the file is named as the file spells it, not as a flag.
    for (field, bad) in [
        (
            "rate_hz",
            RunConfig {
                rate_hz: -1.0,
                ..c.clone()
            },
        ),
        (
            "duration_s",
            RunConfig {
                duration_s: f64::NAN,
                ..c.clone()
            },
        ),
        (
            "connect_timeout_s",
            RunConfig {
                connect_timeout_s: 0.0,
                ..c.clone()
            },
        ),
    ] {
        let e = Settings::from_config(&bad, info.run_id.clone(), &dir, 0).unwrap_err();
        let e = e.to_string();
        assert!(
            e.contains(&format!("run.json: {field}")) && !e.contains("--"),
            "{e}"
        );
    }
}

#[test]
fn a_service_without_its_run_file_refuses_to_start() {
    let id = unique_id("missing");
    let dir = run_dir(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let out = service("ekf").arg("--run-dir").arg(&dir).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--run-dir") && stderr.contains(RUN_FILE),
        "{stderr}"
    );

    std::fs::write(dir.join(RUN_FILE), "{\"run_id\": 3}").unwrap();
    let out = service("controller")
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("not a run.json"), "{stderr}");
}
