//! Record, replay and export: one recorded run of the loop (3 s at 200 Hz, the optimiser's gain
//! set swapped in mid-run) is shared by every test here. No timing thresholds: counts, bits and
//! exit codes only.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use obsloop::runtime::msg::{ControlMsg, MeasurementMsg};
use obsloop::runtime::record::{self, HEADER_LEN, RECORD_DIR, topic_path};
use obsloop::runtime::topics::Topic;
use serde_json::Value;

use common::{obsloop, out_dir, run_id, shm_entries, text};

const TICKS: u64 = 600;

/// The recorded run: its directory and summary.
struct Run {
    dir: PathBuf,
    summary: Value,
}

fn recorded() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let id = run_id("record");
        let dir = out_dir(&id);
        let out = obsloop()
            .args(["run", "--record", "--duration", "3", "--rate-hz", "200"])
            .args(["--gain-delay", "0.5", "--json", "--run-id", &id, "--out"])
            .arg(&dir)
            .output()
            .unwrap();
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "obsloop run failed:\n{stderr}");
        let summary: Value = serde_json::from_str(&stdout).unwrap();
        let left = shm_entries(&id);
        assert!(left.is_empty(), "shared memory left behind: {left:?}");
        Run { dir, summary }
    })
}

/// A copy of the run's recording and controller report in a fresh directory, to edit.
fn copy_of(run: &Run, tag: &str) -> PathBuf {
    let dir = out_dir(&run_id(tag));
    let rec = dir.join(RECORD_DIR);
    std::fs::create_dir_all(&rec).unwrap();
    for e in std::fs::read_dir(run.dir.join(RECORD_DIR)).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), rec.join(e.file_name())).unwrap();
    }
    std::fs::copy(run.dir.join("controller.json"), dir.join("controller.json")).unwrap();
    dir
}

fn published(dir: &Path, process: &str) -> u64 {
    let r: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join(format!("{process}.json"))).unwrap(),
    )
    .unwrap();
    r["counters"]["published"].as_u64().unwrap()
}

#[test]
fn the_recorder_keeps_every_published_sample() {
    let run = recorded();
    let s = &run.summary;
    assert_eq!(s["ticks"], TICKS);
    assert_eq!(s["processes"].as_array().unwrap().len(), 6);
    for p in s["processes"].as_array().unwrap() {
        assert_eq!(p["exit_code"], 0, "process {p} did not exit 0");
    }
    let rec = &s["record"];
    assert_eq!(rec["error"], Value::Null);
    for (topic, stage) in [
        ("state", "plant"),
        ("measurement", "sensor"),
        ("estimate", "ekf"),
        ("control", "controller"),
    ] {
        assert_eq!(
            rec["samples"][topic].as_u64(),
            Some(published(&run.dir, stage)),
            "{topic}: recorded {} but {stage} published another count",
            rec["samples"][topic]
        );
    }
    assert_eq!(rec["samples"]["state"], TICKS);
    assert_eq!(rec["samples"]["gains"], 1, "the optimiser's one set");
    // The board's initial entry and the swap's outcome, at least.
    assert!(rec["samples"]["gain_status"].as_u64().unwrap() >= 2);
    let meta: Value = serde_json::from_str(
        &std::fs::read_to_string(run.dir.join(RECORD_DIR).join("meta.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(meta["period_ns"], 5_000_000);
    assert_eq!(meta["ticks"], TICKS);
}

#[test]
fn replay_is_bit_for_bit_with_the_gain_swap_at_its_tick() {
    let run = recorded();
    let swap_tick = run.summary["gain_swaps"][0]["tick"].as_u64().unwrap();
    let out = obsloop().arg("replay").arg(&run.dir).output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "replay failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains(", 0 divergences"), "{stdout}");
    assert!(
        stdout.contains(&format!("{TICKS} estimates and")),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("gain swaps: v1 at tick {swap_tick}")),
        "{stdout}"
    );
}

#[test]
fn a_flipped_measurement_diverges_at_exactly_its_tick() {
    let run = recorded();
    let dir = copy_of(run, "flip");
    let path = topic_path(&dir.join(RECORD_DIR), Topic::Measurement);
    let recording = record::read::<MeasurementMsg>(&path).unwrap();
    let tick = 300;
    let index = recording
        .samples
        .iter()
        .position(|(_, m)| m.h.seq == tick)
        .unwrap();
    // y.v[0]: after the receive time (8), the header and y's length and padding.
    let y0 = core::mem::offset_of!(MeasurementMsg, y) + 8;
    let at = HEADER_LEN + index * recording.header.record_size as usize + 8 + y0;
    let mut bytes = std::fs::read(&path).unwrap();
    let v = f64::from_ne_bytes(bytes[at..at + 8].try_into().unwrap());
    assert_eq!(v, recording.samples[index].1.y.v[0]);
    let flipped = f64::from_bits(v.to_bits() ^ (1 << 30));
    bytes[at..at + 8].copy_from_slice(&flipped.to_ne_bytes());
    std::fs::write(&path, bytes).unwrap();

    let out = obsloop().arg("replay").arg(&dir).output().unwrap();
    let (stdout, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    assert!(
        stdout.contains(&format!(
            "first divergence: tick {tick}, topic estimate, field x_hat[0]"
        )),
        "{stdout}"
    );
}

#[test]
fn a_damaged_recording_is_refused_naming_the_file() {
    let run = recorded();
    let dir = copy_of(run, "damaged");
    let path = topic_path(&dir.join(RECORD_DIR), Topic::Control);
    std::fs::write(&path, b"garbage").unwrap();
    let out = obsloop().arg("replay").arg(&dir).output().unwrap();
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("control.bin") && stderr.contains("bad magic"),
        "{stderr}"
    );

    let none = out_dir(&run_id("norecord"));
    std::fs::create_dir_all(&none).unwrap();
    let out = obsloop().arg("replay").arg(&none).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out).1.contains("no recording here"),
        "{}",
        text(&out).1
    );
}

/// Replays `dir`: exit code and stderr.
fn replay_of(dir: &Path) -> (Option<i32>, String) {
    let out = obsloop().arg("replay").arg(dir).output().unwrap();
    (out.status.code(), text(&out).1)
}

#[test]
fn a_cut_or_duplicated_control_record_is_refused_naming_the_tick() {
    let run = recorded();
    let dir = copy_of(run, "cut");
    let path = topic_path(&dir.join(RECORD_DIR), Topic::Control);
    let recording = record::read::<ControlMsg>(&path).unwrap();
    let size = recording.header.record_size as usize;
    let n = recording.samples.len();
    let bytes = std::fs::read(&path).unwrap();

    // Cut at a record boundary: the last record gone.
    std::fs::write(&path, &bytes[..bytes.len() - size]).unwrap();
    let last = recording.samples[n - 2].1.h.seq;
    let (code, stderr) = replay_of(&dir);
    assert_eq!(code, Some(1), "{stderr}");
    let cut = format!(
        "control.bin is not whole: cut: {} of the {n} samples",
        n - 1
    );
    assert!(stderr.contains(&cut), "{stderr}");
    assert!(
        stderr.contains(&format!("its last sample is tick {last}")),
        "{stderr}"
    );

    // A record written twice.
    let i = n / 2;
    let at = HEADER_LEN + (i + 1) * size;
    let dup = [&bytes[..at], &bytes[at - size..at], &bytes[at..]].concat();
    std::fs::write(&path, dup).unwrap();
    let tick = recording.samples[i].1.h.seq;
    let (code, stderr) = replay_of(&dir);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("tick {tick} is recorded twice")),
        "{stderr}"
    );
}

#[test]
fn export_writes_one_row_per_recorded_sample() {
    let run = recorded();
    let csv = run.dir.join("csv");
    let out = obsloop()
        .arg("export")
        .arg(&run.dir)
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out).1);
    for topic in Topic::ALL {
        let name = topic.as_str();
        let body = std::fs::read_to_string(csv.join(format!("{name}.csv"))).unwrap();
        let mut lines = body.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let rows: Vec<&str> = lines.collect();
        assert_eq!(
            Some(rows.len() as u64),
            run.summary["record"]["samples"][name].as_u64(),
            "{name}.csv"
        );
        for r in &rows {
            assert_eq!(r.split(',').count(), header.len(), "{name}.csv row {r}");
        }
    }
    let est = std::fs::read_to_string(csv.join("estimate.csv")).unwrap();
    let head = est.lines().next().unwrap();
    assert_eq!(
        head,
        "recv_ns,seq,t_tick_ns,t_sample_ns,t_pub_ns,t_prev_pub_ns,period_ns,flags,\
         xhat0,xhat1,sigma0,sigma1,obs_lambda_min,obs_lambda_min_rel,obs_cond"
    );
}

#[test]
fn what_if_replays_under_other_gains_open_loop() {
    let run = recorded();
    let gains = out_dir(&run_id("whatif")).with_extension("toml");
    // The scenario's own (LQR) gains: they differ from the recorded run after its swap only.
    std::fs::write(
        &gains,
        "[gains]\nk1 = [0.0, 0.0]\nk2 = [0.0, 0.0]\nk3 = [0.0, 0.0]\nk4 = [0.0, 0.0]\n",
    )
    .unwrap();
    let out = obsloop()
        .arg("replay")
        .arg(&run.dir)
        .arg("--gains")
        .arg(&gains)
        .output()
        .unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stdout.contains("open loop with respect to the plant"),
        "{stdout}"
    );
    let controls = published(&run.dir, "controller");
    assert!(
        stdout.contains(&format!("{controls} controls compared")),
        "{stdout}"
    );
    assert!(!stdout.contains("max |Δu| 0.000000e0, RMS Δu"), "{stdout}");

    std::fs::write(
        &gains,
        "[gains]\nk1 = [-1.0, 0.0]\nk2 = [0.0, 0.0]\nk3 = [0.0, 0.0]\nk4 = [0.0, 0.0]\n",
    )
    .unwrap();
    let out = obsloop()
        .arg("replay")
        .arg(&run.dir)
        .arg("--gains")
        .arg(&gains)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out).1.contains("k1"), "{}", text(&out).1);
}

#[test]
fn plot_writes_non_trivial_pngs() {
    let run = recorded();
    let out_png = run.dir.join("plots");
    let out = obsloop()
        .arg("plot")
        .arg(&run.dir)
        .arg("--out")
        .arg(&out_png)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out).1);
    for name in [
        "latency.png",
        "estimate.png",
        "controls.png",
        "deadline_misses.png",
        "observability.png",
    ] {
        let bytes = std::fs::read(out_png.join(name)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{name} is not a PNG");
        // IHDR: width and height, big-endian, at bytes 16..24.
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        assert_eq!(width, 1200, "{name}");
        // A blank canvas compresses to a few kB; drawn curves and text do not.
        assert!(bytes.len() > 20_000, "{name}: only {} bytes", bytes.len());
    }
}

#[test]
fn a_recording_cut_by_a_full_disk_is_reported_truncated_by_replay() {
    // A 2 MB tmpfs as `--out`: the recording fills it within the run.
    let id = run_id("diskfull");
    let mnt = out_dir(&id);
    std::fs::create_dir_all(&mnt).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    }
    let dir = mnt.join("run");
    let run = obsloop()
        .args([
            "run",
            "--record",
            "--duration",
            "3",
            "--run-id",
            &id,
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let out = obsloop().arg("replay").arg(&dir).output().unwrap();
    let _ = std::process::Command::new("umount").arg(&mnt).status();
    // The launcher cannot clean up after a failed summary write on a full disk (issue 24 item
    // 6, the summary's part): not what this test is about.
    for name in shm_entries(&id) {
        let _ = std::fs::remove_file(Path::new("/dev/shm").join(name));
    }
    let (_, stderr) = text(&out);
    assert!(!run.status.success(), "the run filled its disk");
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("state.bin is not whole: truncated:")
            && stderr.contains(
                "never written (a write error, e.g. a full disk), its last sample is tick"
            ),
        "{stderr}"
    );
    assert!(!stderr.contains("divergence"), "{stderr}");
}
