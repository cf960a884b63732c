//! What each process reports at its exit and what `obsloop run` makes of it: one set of serde
//! types, used by the writer and the reader alike. `summary.json` (and `obsloop run --json`) is
//! a [`RunSummary`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::fault::FaultKind;
use crate::scenario::WaitStrategy;

use super::Process;

/// Percentiles of one latency histogram, in µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

/// A fault a stage saw on its input (`detail`: the input's topic).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageFault {
    pub kind: FaultKind,
    pub tick: u64,
    pub t_ns: u64,
    pub detail: String,
}

/// How a stage's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum End {
    /// The plant's last tick passed through.
    LastTick,
    /// SIGINT/SIGTERM.
    Stop,
    /// Upstream never sent anything.
    NeverStarted,
    /// The run's end passed without the last tick arriving (upstream died near the end).
    RunOver,
}

/// The runner's counts for one stage's input and output.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub received: u64,
    pub published: u64,
    /// Sequence numbers skipped: lost upstream samples.
    pub gaps: u64,
    pub out_of_order: u64,
    /// Inputs already stale when they arrived.
    pub stale_inputs: u64,
    pub stale_episodes: u64,
}

/// One `{version, tick}` pair: a gain version first seen in the control of `tick`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct VersionAt {
    pub version: u64,
    pub tick: u64,
}

/// A gain swap: the first control computed with `version`, and how long after its publication.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Swap {
    pub version: u64,
    pub tick: u64,
    pub latency_us: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateAt {
    pub seq: u64,
    pub x: Vec<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PlantReport {
    pub ticks: u64,
    pub ticks_planned: u64,
    pub rate_hz: f64,
    pub deadline_misses: u64,
    pub late_controls: u64,
    pub stale_controls: u64,
    pub zero_input_ticks: u64,
    pub last_control_received: bool,
    pub gain_version_final: u64,
    pub gain_version_changes: Vec<VersionAt>,
    pub state_final: Vec<f64>,
    /// The last states, for the final estimate-error comparison.
    pub state_tail: Vec<StateAt>,
    pub interrupted: bool,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SensorReport {
    pub invalid_readings: u64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EkfReport {
    pub updates: u64,
    pub skipped_updates: u64,
    pub gap_predictions: u64,
    pub last_seq: Option<u64>,
    pub x_hat_final: Vec<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ControllerReport {
    pub bad_estimates: u64,
    pub gain_swaps: Vec<Swap>,
    pub gains_rejected: u64,
    pub gain_version_final: u64,
    /// `[k1, k2, k3, k4]`, one list per gain.
    pub gains_final: Vec<Vec<f64>>,
}

/// Whether the controller took the optimiser's set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GainOutcomeReport {
    pub accepted: bool,
    pub tick: u64,
    pub latency_us: f64,
    pub reason: String,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct OptimiserReport {
    pub version: u64,
    pub source: String,
    pub compute_ms: f64,
    pub gains: crate::gains::GainsTable,
    pub outcome: Option<GainOutcomeReport>,
}

/// What the recorder wrote: per topic (`state`, …, `gain_status`), samples recorded and ticks
/// missing from the sequence it saw (its queue overrun, or a tick never published: the
/// controller gives no control for a stale estimate); the first write error, which stopped it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecorderReport {
    pub dir: String,
    pub samples: BTreeMap<String, u64>,
    pub seq_gaps: BTreeMap<String, u64>,
    pub error: Option<String>,
}

/// What only one kind of process reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Detail {
    Plant(PlantReport),
    Sensor(SensorReport),
    Ekf(EkfReport),
    Controller(ControllerReport),
    Optimiser(OptimiserReport),
    Recorder(RecorderReport),
}

/// `<run dir>/<name>.json`, written by each process at its exit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessReport {
    pub name: Process,
    pub pid: u32,
    pub histograms: BTreeMap<String, LatencySummary>,
    /// Loop stages only.
    pub counters: Option<Counters>,
    pub faults: Vec<StageFault>,
    pub end: Option<End>,
    pub rss_start_kib: Option<u64>,
    pub rss_end_kib: Option<u64>,
    pub core: Option<usize>,
    pub realtime: bool,
    pub detail: Detail,
}

/// One line of `<run dir>/<name>.ready`: an instance has its ports open. The plant adds its
/// tick grid.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Ready {
    pub pid: u32,
    pub t_ns: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t0_ns: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub period_ns: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ticks: Option<u64>,
}

/// A fault of the run, from a stage or from the launcher (`death`, `restart`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFault {
    pub process: Process,
    pub kind: FaultKind,
    pub tick: Option<u64>,
    pub t_ns: u64,
    pub detail: String,
}

/// A restarted loop process: its new instance's ready tick, and when the plant next had a fresh
/// control.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    pub process: Process,
    pub ready_tick: Option<u64>,
    pub resumed_tick: Option<u64>,
    pub resume_ms: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Memory {
    pub name: Process,
    pub rss_start_kib: Option<u64>,
    pub rss_end_kib: Option<u64>,
}

/// How a process of the run ended (its last instance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessEnd {
    pub name: Process,
    pub pid: u32,
    /// `None` when killed by a signal.
    pub exit_code: Option<i32>,
    pub restarts: u32,
}

/// `summary.json`, and what `obsloop run --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub run_id: String,
    pub scenario: String,
    pub ticks: u64,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub wait: WaitStrategy,
    pub pinned: bool,
    pub realtime: bool,
    pub deadline_misses: u64,
    pub deadline_miss_rate: f64,
    pub late_controls: u64,
    pub lost_samples: u64,
    /// `"<from>-><to>"`: published − received; `null` where an end died.
    pub lost_by_hop: BTreeMap<String, Option<u64>>,
    pub out_of_order_samples: u64,
    pub lost_controls: Option<u64>,
    pub zero_input_ticks: u64,
    pub stale_estimates: u64,
    pub gain_swaps: Vec<Swap>,
    /// The same count as `invalid_gains_rejected`, under the name scripts read before it.
    pub gains_rejected: u64,
    pub invalid_gains_rejected: u64,
    pub gain_version_final: u64,
    pub gain_version_changes: Vec<VersionAt>,
    pub latency_us: BTreeMap<String, LatencySummary>,
    pub estimate_error_final: Option<f64>,
    pub estimate_final: Vec<f64>,
    pub state_final: Vec<f64>,
    pub faults: Vec<RunFault>,
    pub restarts: BTreeMap<Process, u32>,
    pub recoveries: Vec<Recovery>,
    pub memory: Vec<Memory>,
    pub processes: Vec<ProcessEnd>,
    pub interrupted: bool,
    pub run_dir: String,
    /// The recorder's counts (`--record` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<RecorderReport>,
}
