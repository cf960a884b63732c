//! MCAP out (`obsloop run --record --mcap`, `obsloop export --mcap`): one recorded run, its file
//! read back by an independent reader (the Python `mcap` package, tests/data/read_mcap.py), and
//! the export's error paths. No timing thresholds: channel names, counts, orders and bytes.
//!
//! The reader lives in the venv `target/ci-python` (which `.ci/run` also fills); the test
//! installs it there on first use. Without it the reader test is skipped with a message, except
//! under CI (`CI` set), where that is a failure.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use obsloop::runtime::record::{HEADER_LEN, RECORD_DIR, topic_path};
use obsloop::runtime::topics::Topic;
use serde_json::Value;

use common::{obsloop, out_dir, run_id, shm_entries, text};

const TICKS: u64 = 400;
const RECORDED: [&str; 6] = [
    "state",
    "measurement",
    "estimate",
    "control",
    "gains",
    "gain_status",
];
const PLOTS: [&str; 3] = ["/plot/state", "/plot/estimate", "/plot/error"];

struct Run {
    dir: PathBuf,
    summary: Value,
}

/// 2 s at 200 Hz with the optimiser's gain set swapped in mid-run (so `gains` and
/// `gain_status` carry messages), recorded and converted at the end.
fn recorded() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let id = run_id("mcap");
        let dir = out_dir(&id);
        let out = obsloop()
            .args([
                "run",
                "--record",
                "--mcap",
                "--duration",
                "2",
                "--rate-hz",
                "200",
            ])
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

/// The venv's python3 with the `mcap` package (the independent reader), installed on first use.
fn reader() -> Command {
    common::python::python_with(&["mcap"], &["mcap"])
}

/// What the independent reader says about `file`.
fn read_with_python(file: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/read_mcap.py");
    let out = reader().arg(script).arg(file).output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "read_mcap.py failed:\n{stderr}");
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

#[test]
fn the_python_reader_finds_every_recorded_topic_and_the_plots() {
    let run = recorded();
    let s = &run.summary;
    let file = run.dir.join("run.mcap");
    assert_eq!(s["mcap"]["path"], file.display().to_string(), "{s}");
    assert!(s["mcap"]["error"].is_null(), "{}", s["mcap"]);
    let r = read_with_python(&file);
    println!("independent reader: {r}");
    let ch = &r["channels"];

    let mut expected: Vec<String> = RECORDED.iter().map(|t| format!("/{t}")).collect();
    expected.extend(PLOTS.iter().map(|t| t.to_string()));
    expected.sort();
    let mut found: Vec<String> = ch.as_object().unwrap().keys().cloned().collect();
    found.sort();
    assert_eq!(found, expected);

    // Every sample the recorder kept is a message, and the exporter's own tally agrees.
    let samples = &s["record"]["samples"];
    for t in RECORDED {
        let c = &ch[format!("/{t}")];
        assert_eq!(c["count"], samples[t], "/{t}: {c}");
        assert_eq!(c["schema_encoding"], "jsonschema", "/{t}");
        assert_eq!(c["message_encoding"], "json", "/{t}");
        assert!(
            c["schema_name"]
                .as_str()
                .unwrap()
                .starts_with("obsloop::v3::"),
            "/{t}: {c}"
        );
    }
    for (topic, n) in s["mcap"]["channels"].as_object().unwrap() {
        assert_eq!(&ch[topic]["count"], n, "{topic}");
    }
    assert_eq!(r["statistics"], s["mcap"]["channels"]);
    // The run swapped a gain set in: the gain topics are not empty, so their checks bite.
    assert!(samples["gains"].as_u64().unwrap() >= 1, "{samples}");
    assert!(samples["gain_status"].as_u64().unwrap() >= 1, "{samples}");

    // One state per tick, and the plots have one message per state and estimate.
    assert_eq!(ch["/state"]["count"], TICKS);
    assert_eq!(ch["/state"]["first_seq"], 0);
    assert_eq!(ch["/state"]["last_seq"], TICKS - 1);
    assert_eq!(ch["/plot/state"]["count"], ch["/state"]["count"]);
    assert_eq!(ch["/plot/estimate"]["count"], ch["/estimate"]["count"]);
    assert_eq!(ch["/plot/error"]["count"], ch["/estimate"]["count"]);

    for (topic, c) in ch.as_object().unwrap() {
        if c["count"] == 0 {
            continue;
        }
        assert_eq!(c["monotonic"], true, "{topic}: log times go back");
        assert_eq!(
            c["keys_match_schema"], true,
            "{topic}: keys differ from the schema"
        );
        assert_eq!(c["seq_is_tick"], true, "{topic}: sequence is not the tick");
        if !topic.starts_with("/plot") && !topic.starts_with("/gain") {
            assert_eq!(c["log_is_pub"], true, "{topic}: log time is not t_pub_ns");
        }
    }
    assert_eq!(r["metadata"]["obsloop"]["ticks"], TICKS.to_string());
    assert_eq!(r["attachments"], serde_json::json!(["scenario.toml"]));
}

#[test]
fn the_plot_error_is_the_estimate_minus_the_state_of_its_tick() {
    let run = recorded();
    // The last message of each channel, as the independent reader decodes them.
    let script = r#"
import json, sys
from mcap.reader import make_reader
last = {}
with open(sys.argv[1], "rb") as f:
    for _, ch, m in make_reader(f).iter_messages():
        last[ch.topic] = json.loads(m.data)
print(json.dumps(last))
"#;
    let out = reader()
        .args(["-c", script])
        .arg(run.dir.join("run.mcap"))
        .output()
        .unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stderr}");
    let last: Value = serde_json::from_str(&stdout).unwrap();
    let (x, xhat) = (&last["/state"]["x"], &last["/estimate"]["x_hat"]);
    let tick = TICKS - 1;
    assert_eq!(last["/state"]["h"]["seq"], tick);
    assert_eq!(last["/estimate"]["h"]["seq"], tick);
    for p in PLOTS {
        assert_eq!(last[p]["tick"], tick, "{p}");
    }
    let n = x.as_array().unwrap().len();
    assert_eq!(n, xhat.as_array().unwrap().len());
    assert!(n >= 1);
    let mut norm2 = 0.0;
    for i in 0..n {
        let (x, xhat) = (x[i].as_f64().unwrap(), xhat[i].as_f64().unwrap());
        assert_eq!(last["/plot/state"][format!("x{i}")].as_f64(), Some(x));
        assert_eq!(
            last["/plot/estimate"][format!("xhat{i}")].as_f64(),
            Some(xhat)
        );
        let e = last["/plot/error"][format!("e{i}")].as_f64().unwrap();
        assert_eq!(e, xhat - x, "e{i}");
        norm2 += e * e;
    }
    assert_eq!(last["/plot/error"]["norm"].as_f64(), Some(f64::sqrt(norm2)));
    assert!(last["/plot/state"].get(format!("x{n}")).is_none());
}

/// A copy of the run's recording in a fresh directory, to break.
fn copy_of(run: &Run, tag: &str) -> PathBuf {
    let dir = out_dir(&run_id(tag));
    let rec = dir.join(RECORD_DIR);
    std::fs::create_dir_all(&rec).unwrap();
    for e in std::fs::read_dir(run.dir.join(RECORD_DIR)).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), rec.join(e.file_name())).unwrap();
    }
    dir
}

fn export(dir: &Path, out: &Path) -> (Option<i32>, String, String) {
    let o = obsloop()
        .arg("export")
        .arg(dir)
        .arg("--mcap")
        .arg(out)
        .output()
        .unwrap();
    let (stdout, stderr) = text(&o);
    (o.status.code(), stdout, stderr)
}

/// Files in `dir` other than the given ones (a temporary file left behind shows here).
fn others(dir: &Path, known: &[&str]) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !known.contains(&n.as_str()))
        .collect()
}

#[test]
fn export_writes_the_same_file_as_the_run_and_replaces_an_old_one() {
    let run = recorded();
    let dir = copy_of(run, "mcap-again");
    let out = dir.join("again.mcap");
    std::fs::write(&out, b"an older file").unwrap();
    let (code, stdout, stderr) = export(&dir, &out);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("again.mcap") && stdout.contains("9 channels"),
        "{stdout}"
    );
    // The export is a function of the recording alone.
    let a = std::fs::read(&out).unwrap();
    let b = std::fs::read(run.dir.join("run.mcap")).unwrap();
    assert!(
        a == b,
        "export and run --mcap differ ({} vs {} bytes)",
        a.len(),
        b.len()
    );
    assert_eq!(
        others(&dir, &[RECORD_DIR, "again.mcap"]),
        Vec::<String>::new()
    );
}

#[test]
fn a_bad_recording_or_output_fails_naming_the_file_and_keeps_the_good_file() {
    let run = recorded();
    let good = std::fs::read(run.dir.join("run.mcap")).unwrap();

    // No recording at all.
    let empty = out_dir(&run_id("mcap-none"));
    std::fs::create_dir_all(&empty).unwrap();
    let (code, _, stderr) = export(&empty, &empty.join("x.mcap"));
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains(&empty.join(RECORD_DIR).display().to_string()),
        "{stderr}"
    );
    assert!(!empty.join("x.mcap").exists());

    // A recording cut short: refused by the state file's name, the old output untouched and
    // no temporary file left.
    let dir = copy_of(run, "mcap-cut");
    let out = dir.join("out.mcap");
    std::fs::write(&out, &good).unwrap();
    let state = topic_path(&dir.join(RECORD_DIR), Topic::State);
    let bytes = std::fs::read(&state).unwrap();
    std::fs::write(
        &state,
        &bytes[..HEADER_LEN + (bytes.len() - HEADER_LEN) / 2],
    )
    .unwrap();
    let (code, _, stderr) = export(&dir, &out);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains(&state.display().to_string()) && stderr.contains("not whole"),
        "{stderr}"
    );
    assert!(
        std::fs::read(&out).unwrap() == good,
        "the old file was changed"
    );
    assert_eq!(
        others(&dir, &[RECORD_DIR, "out.mcap"]),
        Vec::<String>::new()
    );

    // An output that cannot be written: in a missing directory, or where a directory stands.
    let dir = copy_of(run, "mcap-unwritable");
    let missing = dir.join("no/such/dir/out.mcap");
    let (code, _, stderr) = export(&dir, &missing);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains(&dir.join("no/such/dir").display().to_string()),
        "{stderr}"
    );
    let taken = dir.join("taken.mcap");
    std::fs::create_dir(&taken).unwrap();
    std::fs::write(taken.join("keep"), b"kept").unwrap();
    let (code, _, stderr) = export(&dir, &taken);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains(&taken.display().to_string()), "{stderr}");
    assert_eq!(std::fs::read(taken.join("keep")).unwrap(), b"kept");
    assert_eq!(
        others(&dir, &[RECORD_DIR, "taken.mcap"]),
        Vec::<String>::new()
    );
}

#[test]
fn mcap_without_a_recording_is_refused_before_the_run() {
    let id = run_id("mcap-norec");
    let dir = out_dir(&id);
    let out = obsloop()
        .args([
            "run",
            "--mcap",
            "--duration",
            "0.1",
            "--run-id",
            &id,
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--mcap") && stderr.contains("--record"),
        "{stderr}"
    );
    assert!(!dir.join("summary.json").exists());
}
