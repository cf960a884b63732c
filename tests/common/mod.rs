#![allow(dead_code)] // each test crate uses its own part of these helpers
//! What the whole-loop tests share: unique run ids and directories, the `obsloop` binary, the
//! run's shared-memory files and its time series.

pub mod pty;
pub mod python;

use std::path::{Path, PathBuf};
use std::process::Command;

/// A run id no other test (or test process) uses.
pub fn run_id(tag: &str) -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    format!("test-{tag}-{}-{}", std::process::id(), ns % 1_000_000_000)
}

/// A fresh run directory for `id`.
pub fn out_dir(id: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("obsloop-{id}"));
    let _ = std::fs::remove_dir_all(&d);
    d
}

pub fn obsloop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_obsloop"))
}

/// A finished process's stdout and stderr, as text.
pub fn text(out: &std::process::Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Every /dev/shm file naming the run.
pub fn shm_entries(id: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(id))
                .collect()
        })
        .unwrap_or_default()
}

/// Rows of timeseries.csv as (header, rows).
#[allow(dead_code)] // not every test binary reads the time series
pub fn csv(dir: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(dir.join("timeseries.csv")).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| {
            l.split(',')
                .map(|c| c.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    (header, rows)
}

#[allow(dead_code)] // not every test binary reads the time series
pub fn col(header: &[String], name: &str) -> usize {
    header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
}
