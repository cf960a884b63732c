//! A run's directory, and the one home of every file name in it: the launcher, the processes,
//! the recorder, replay, export and `plot` all find a file through [`RunDir`], so no two of them
//! can spell it differently.
//!
//! ```text
//! <run dir>/
//!   run.json             the resolved run configuration (RunDir::config)
//!   <process>.ready      one line per started instance (RunDir::ready)
//!   <process>.json       the process's report (RunDir::report)
//!   <process>.hlog       its histograms, HdrHistogram interval log (RunDir::histograms)
//!   plant.csv, ekf.csv   the stages' time series (RunDir::series)
//!   timeseries.csv       the two joined by tick (RunDir::timeseries)
//!   summary.json         the run's verdict and figures (RunDir::summary)
//!   stderr.log           every process's stderr (RunDir::live_log)
//!   run.mcap             the MCAP export (RunDir::mcap)
//!   record/              the recording (RunDir::record):
//!     <topic>.bin, meta.json, scenario.toml
//! ```

use std::path::{Path, PathBuf};

use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// The run configuration's file name (`run.json`).
pub const RUN_FILE: &str = "run.json";
/// The recording's directory inside a run directory.
pub const RECORD_DIR: &str = "record";
/// The scenario copy inside the recording's directory.
pub const SCENARIO_FILE: &str = "scenario.toml";
/// The recording's settings inside its directory.
pub const META_FILE: &str = "meta.json";
/// The MCAP export's file name.
pub const MCAP_FILE: &str = "run.mcap";
/// Where the launcher collects every process's stderr.
pub const LIVE_LOG: &str = "stderr.log";
/// The run summary's file name.
pub const SUMMARY_FILE: &str = "summary.json";
/// The joined time series' file name.
pub const TIMESERIES_FILE: &str = "timeseries.csv";

/// A run's directory: every file of a run is one of its methods.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir(PathBuf);

impl RunDir {
    /// The run directory at `path`.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self(path.into())
    }

    /// The directory itself.
    pub fn path(&self) -> &Path {
        &self.0
    }

    /// `run.json`: the run's resolved configuration.
    pub fn config(&self) -> PathBuf {
        self.0.join(RUN_FILE)
    }

    /// `<process>.<ext>`.
    fn of(&self, p: Process, ext: &str) -> PathBuf {
        self.0.join(format!("{}.{ext}", p.name()))
    }

    /// `<process>.ready`: one line per started instance.
    pub fn ready(&self, p: Process) -> PathBuf {
        self.of(p, "ready")
    }

    /// `<process>.json`: the process's report.
    pub fn report(&self, p: Process) -> PathBuf {
        self.of(p, "json")
    }

    /// `<process>.hlog`: the process's histograms.
    pub fn histograms(&self, p: Process) -> PathBuf {
        self.of(p, "hlog")
    }

    /// `<process>.csv`: a stage's time series (the plant's and the EKF's).
    pub fn series(&self, p: Process) -> PathBuf {
        self.of(p, "csv")
    }

    /// Every file a process leaves (report, ready lines, histograms, series): what a run
    /// that reuses the directory clears first.
    pub fn process_files(&self, p: Process) -> [PathBuf; 4] {
        [
            self.report(p),
            self.ready(p),
            self.histograms(p),
            self.series(p),
        ]
    }

    /// `timeseries.csv`: the plant's and the EKF's series joined by tick.
    pub fn timeseries(&self) -> PathBuf {
        self.0.join(TIMESERIES_FILE)
    }

    /// `summary.json`: the run's verdict and figures.
    pub fn summary(&self) -> PathBuf {
        self.0.join(SUMMARY_FILE)
    }

    /// `stderr.log`: every process's stderr, as the launcher collects it.
    pub fn live_log(&self) -> PathBuf {
        self.0.join(LIVE_LOG)
    }

    /// `run.mcap`: the recording exported to MCAP.
    pub fn mcap(&self) -> PathBuf {
        self.0.join(MCAP_FILE)
    }

    /// `record/`: the recording.
    pub fn record(&self) -> PathBuf {
        self.0.join(RECORD_DIR)
    }

    /// `record/<topic>.bin`: one recorded topic.
    pub fn recorded(&self, topic: Topic) -> PathBuf {
        topic_path(&self.record(), topic)
    }

    /// `record/meta.json`: the recording's settings.
    pub fn record_meta(&self) -> PathBuf {
        self.record().join(META_FILE)
    }

    /// `record/scenario.toml`: the scenario the run ran.
    pub fn record_scenario(&self) -> PathBuf {
        self.record().join(SCENARIO_FILE)
    }
}

/// `<dir>/<topic>.bin`: a recorded topic inside a recording's directory.
pub fn topic_path(dir: &Path, topic: Topic) -> PathBuf {
    dir.join(format!("{}.bin", topic.as_str()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_is_under_the_run_directory_with_its_documented_name() {
        let d = RunDir::new("/tmp/r");
        let names = [
            (d.config(), "/tmp/r/run.json"),
            (d.ready(Process::Ekf), "/tmp/r/ekf.ready"),
            (d.report(Process::Controller), "/tmp/r/controller.json"),
            (d.histograms(Process::Plant), "/tmp/r/plant.hlog"),
            (d.series(Process::Plant), "/tmp/r/plant.csv"),
            (d.timeseries(), "/tmp/r/timeseries.csv"),
            (d.summary(), "/tmp/r/summary.json"),
            (d.live_log(), "/tmp/r/stderr.log"),
            (d.mcap(), "/tmp/r/run.mcap"),
            (
                d.recorded(Topic::GainStatus),
                "/tmp/r/record/gain_status.bin",
            ),
            (d.record_meta(), "/tmp/r/record/meta.json"),
            (d.record_scenario(), "/tmp/r/record/scenario.toml"),
        ];
        for (got, want) in names {
            assert_eq!(got, Path::new(want));
        }
    }
}
