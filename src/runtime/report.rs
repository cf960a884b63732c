//! What each process reports at its exit and what `obsloop run` makes of it: one set of serde
//! types, used by the writer and the reader alike. `summary.json` (and `obsloop run --json`) is
//! a [`RunSummary`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::fault::FaultKind;
use crate::scenario::WaitStrategy;

use super::Process;

/// Reads a list of numbers in which a non-finite value was written as `null` (JSON has no NaN
/// or infinity; serde_json writes them as `null`): each `null` comes back as NaN, so a report
/// whose state blew up is still read whole, and counted by [`non_finite`].
pub fn nan_for_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

/// [`nan_for_null`] for a list of lists.
pub fn nan_for_null_rows<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Vec<Vec<f64>>, D::Error> {
    let v: Vec<Vec<Option<f64>>> = Deserialize::deserialize(d)?;
    Ok(v.into_iter()
        .map(|r| r.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
        .collect())
}

/// How many of `v` are not finite (written as `null`).
pub fn non_finite(v: &[f64]) -> u64 {
    v.iter().filter(|x| !x.is_finite()).count() as u64
}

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
    /// Samples whose sequence number repeated the one before (also counted in `out_of_order`).
    #[serde(default)]
    pub duplicates: u64,
    /// Inputs already stale when they arrived.
    pub stale_inputs: u64,
    pub stale_episodes: u64,
    /// `event`: bumps of the input's wake counter while the stage ran (`Waiter::wake_bumps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wake_bumps: Option<u64>,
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
    #[serde(deserialize_with = "nan_for_null")]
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
    /// Changes not listed in `gain_version_changes` (it holds the first ones).
    #[serde(default)]
    pub gain_version_changes_unlisted: u64,
    #[serde(deserialize_with = "nan_for_null")]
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
    /// Of `skipped_updates`, those at the measurement's singular point
    /// ([`crate::ekf::Ekf::skipped_singular_count`]).
    #[serde(default)]
    pub skipped_singular: u64,
    pub gap_predictions: u64,
    pub last_seq: Option<u64>,
    #[serde(deserialize_with = "nan_for_null")]
    pub x_hat_final: Vec<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ControllerReport {
    pub bad_estimates: u64,
    pub gain_swaps: Vec<Swap>,
    /// Swaps not listed in `gain_swaps` (it holds the first ones).
    #[serde(default)]
    pub gain_swaps_unlisted: u64,
    pub gains_rejected: u64,
    pub gain_version_final: u64,
    /// `[k1, k2, k3, k4]`, one list per gain.
    #[serde(deserialize_with = "nan_for_null_rows")]
    pub gains_final: Vec<Vec<f64>>,
    /// Controls computed by the LQR law instead of the gain set's: the estimate was outside
    /// the safety envelope (`crate::controller::Envelope`).
    #[serde(default)]
    pub envelope_fallbacks: u64,
    /// Estimates given no control at all (non-finite, or far outside the envelope): the plant
    /// holds its last control, then zero.
    #[serde(default)]
    pub envelope_holds: u64,
}

/// Whether the controller took the optimiser's set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GainOutcomeReport {
    pub accepted: bool,
    pub tick: u64,
    pub latency_us: f64,
    pub reason: String,
}

/// The optimiser's first set (from `cost.x0`) and, in receding mode, its replans.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct OptimiserReport {
    pub version: u64,
    pub source: String,
    pub compute_ms: f64,
    pub gains: crate::gains::GainsTable,
    pub outcome: Option<GainOutcomeReport>,
    /// `optimiser.mode = "receding"` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub receding: Option<RecedingReport>,
}

/// Replan records kept (the newest; the counts cover them all).
pub const MAX_REPLAN_RECORDS: usize = 256;

/// Why a replan slot did not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    /// No estimate newer than the one the previous replan used (none yet, or the loop is over).
    NoEstimate,
    /// The latest estimate was not finite (or not of the scenario's size).
    NonFiniteEstimate,
    /// The slot's start passed while the previous replan still ran: skipped, not queued.
    Late,
    /// `‖x̂‖ ≤ optimiser.stop_sigmas·‖σ‖`: the estimate cannot tell the state from the origin.
    WithinUncertainty,
    /// The live scale-free index `λ_min` reached `optimiser.stop_index`.
    Observable,
}

impl From<crate::optimiser::receding::Stop> for SkipReason {
    fn from(s: crate::optimiser::receding::Stop) -> Self {
        match s {
            crate::optimiser::receding::Stop::WithinUncertainty => Self::WithinUncertainty,
            crate::optimiser::receding::Stop::Observable => Self::Observable,
        }
    }
}

/// What one replan slot came to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum ReplanOutcome {
    /// Better by the margin: published as this version.
    Published {
        version: u64,
    },
    /// Not better than the gains in force by the margin: nothing published.
    NotBetter,
    /// The replan (or its publication) failed; the gains in force stay.
    Failed {
        reason: String,
    },
    Skipped {
        reason: SkipReason,
    },
}

/// One replan slot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplanRecord {
    /// When it started (a skipped slot: when it was due), CLOCK_MONOTONIC ns.
    pub t_ns: u64,
    /// Seconds after the plant's tick 0: filled in by `obsloop run` from the plant's tick grid.
    #[serde(default)]
    pub start_s: Option<f64>,
    pub duration_ms: f64,
    /// The replan period it had to finish in (`duration_ms` against it: a replan over its
    /// period is not published).
    #[serde(default)]
    pub period_ms: f64,
    /// Its searches reached their deadline and stopped at their best point so far.
    #[serde(default)]
    pub cut_short: bool,
    /// The plant tick of the estimate it started from.
    pub estimate_seq: Option<u64>,
    /// `J` from that estimate over the horizon: of the gains in force, and of the replan's.
    pub j_before: Option<f64>,
    pub j_after: Option<f64>,
    /// The replan's gains, when they were published.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gains: Option<crate::gains::GainsTable>,
    #[serde(flatten)]
    pub outcome: ReplanOutcome,
}

/// Replan slots by outcome, over the whole run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplanCounts {
    pub published: u64,
    pub not_better: u64,
    pub failed: u64,
    pub skipped_no_estimate: u64,
    pub skipped_non_finite: u64,
    pub skipped_late: u64,
    /// Near the origin, by the stop rules (`optimiser.stop_sigmas`, `optimiser.stop_index`).
    #[serde(default)]
    pub skipped_within_uncertainty: u64,
    #[serde(default)]
    pub skipped_observable: u64,
}

impl ReplanCounts {
    pub fn count(&mut self, o: &ReplanOutcome) {
        let c = match o {
            ReplanOutcome::Published { .. } => &mut self.published,
            ReplanOutcome::NotBetter => &mut self.not_better,
            ReplanOutcome::Failed { .. } => &mut self.failed,
            ReplanOutcome::Skipped { reason } => match reason {
                SkipReason::NoEstimate => &mut self.skipped_no_estimate,
                SkipReason::NonFiniteEstimate => &mut self.skipped_non_finite,
                SkipReason::Late => &mut self.skipped_late,
                SkipReason::WithinUncertainty => &mut self.skipped_within_uncertainty,
                SkipReason::Observable => &mut self.skipped_observable,
            },
        };
        *c += 1;
    }

    /// Replans that ran (whatever their result).
    pub fn ran(&self) -> u64 {
        self.published + self.not_better + self.failed
    }

    pub fn skipped(&self) -> u64 {
        self.skipped_no_estimate + self.skipped_non_finite + self.skipped_late + self.stopped()
    }

    /// Skipped by the stop rules near the origin.
    pub fn stopped(&self) -> u64 {
        self.skipped_within_uncertainty + self.skipped_observable
    }
}

/// Receding mode: its settings, the counts and the newest [`MAX_REPLAN_RECORDS`] records.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecedingReport {
    pub replan_period_s: f64,
    pub horizon_s: f64,
    pub margin: f64,
    pub counts: ReplanCounts,
    /// Oldest first.
    pub replans: Vec<ReplanRecord>,
    /// Records dropped from the front of `replans` to keep it bounded.
    pub replans_dropped: u64,
}

/// What the recorder wrote: per topic (`state`, …, `gain_status`), samples recorded and ticks
/// missing from the sequence it saw (its queue overrun, or a tick never published: the
/// controller gives no control for a stale estimate); the first write error, which stopped it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecorderReport {
    pub dir: String,
    pub samples: BTreeMap<String, u64>,
    pub seq_gaps: BTreeMap<String, u64>,
    /// Every sample the recorder received is in the files, with no gap: no write error and no
    /// recorder restart. A run whose recording is not complete lost data.
    #[serde(default)]
    pub complete: bool,
    /// Recorder restarts, each a gap in every file.
    #[serde(default)]
    pub gaps: u64,
    /// The first write error: the samples after it are gone, and the run's verdict is `failed`.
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
    /// Faults not listed in `faults` (each log keeps its first `fault::MAX_FAULTS`).
    #[serde(default)]
    pub faults_unlisted: u64,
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

/// What a run came to, worst last (docs/failure.md, "The verdict").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    #[default]
    Ok,
    /// It ran to the end and controlled the plant, but something was off: recovered faults,
    /// deadline misses or skipped updates above the host's noise, sequence anomalies.
    Degraded,
    /// The loop did not do its job, or its record cannot be trusted: exit 1.
    Failed,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Degraded => "degraded",
            Self::Failed => "failed",
        }
    }
}

/// One reason for a run's verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reason {
    pub verdict: Verdict,
    pub reason: String,
}

/// What the stage receiving a loop topic saw of its sequence numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeqCounts {
    pub receiver: Process,
    pub gaps: u64,
    pub duplicates: u64,
    pub out_of_order: u64,
    #[serde(default)]
    pub received: u64,
    /// `event`: how often the publisher bumped the topic's wake counter meanwhile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wake_bumps: Option<u64>,
}

/// `summary.json`, and what `obsloop run --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub run_id: String,
    /// `ok`, `degraded` or `failed`; `failed` exits 1.
    pub verdict: Verdict,
    /// Why, worst first.
    pub reasons: Vec<Reason>,
    pub scenario: String,
    pub ticks: u64,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub wait: WaitStrategy,
    pub pinned: bool,
    pub realtime: bool,
    /// Loop stages run by outside processes: the plant-side counters (deadline misses, late
    /// controls, zero-input ticks) are measured by obsloop's plant only.
    #[serde(default)]
    pub external: Vec<Process>,
    pub deadline_misses: u64,
    pub deadline_miss_rate: f64,
    pub late_controls: u64,
    pub lost_samples: u64,
    /// `"<from>-><to>"`: published − received; `null` where an end died.
    pub lost_by_hop: BTreeMap<String, Option<u64>>,
    pub out_of_order_samples: u64,
    /// Per loop topic (`state`, `measurement`, `estimate`, `control`), whoever published it.
    #[serde(default)]
    pub sequence: BTreeMap<String, SeqCounts>,
    pub lost_controls: Option<u64>,
    pub zero_input_ticks: u64,
    pub stale_estimates: u64,
    /// Measurement updates the EKF skipped: flagged, wrong-length or non-finite readings (from an
    /// outside sensor, say), or a singular innovation covariance. The estimate is then the
    /// prediction.
    #[serde(default)]
    pub ekf_skipped_updates: u64,
    /// Of `ekf_skipped_updates`, those where the measurement is undefined at the estimate (a
    /// bearing's `x̂1 ≈ 0`, reached when the loop has driven the state to the origin): reported,
    /// but they do not degrade the run, since there is nothing to measure there.
    #[serde(default)]
    pub ekf_skipped_at_singular_point: u64,
    pub gain_swaps: Vec<Swap>,
    /// Swaps beyond those listed in `gain_swaps` ("and N more").
    #[serde(default)]
    pub gain_swaps_unlisted: u64,
    /// The same count as `invalid_gains_rejected`, under the name scripts read before it.
    pub gains_rejected: u64,
    pub invalid_gains_rejected: u64,
    pub gain_version_final: u64,
    pub gain_version_changes: Vec<VersionAt>,
    #[serde(default)]
    pub gain_version_changes_unlisted: u64,
    pub latency_us: BTreeMap<String, LatencySummary>,
    pub estimate_error_final: Option<f64>,
    #[serde(deserialize_with = "nan_for_null")]
    pub estimate_final: Vec<f64>,
    #[serde(deserialize_with = "nan_for_null")]
    pub state_final: Vec<f64>,
    /// Values that were not finite in the processes' reports (each is `null` where it stands).
    #[serde(default)]
    pub non_finite_values: u64,
    /// Controls by the LQR law (estimate outside the safety envelope) and estimates given no
    /// control (`hold`).
    #[serde(default)]
    pub envelope_fallbacks: u64,
    #[serde(default)]
    pub envelope_holds: u64,
    pub faults: Vec<RunFault>,
    /// Faults beyond those listed (each process lists its first ones).
    #[serde(default)]
    pub faults_unlisted: u64,
    pub restarts: BTreeMap<Process, u32>,
    pub recoveries: Vec<Recovery>,
    pub memory: Vec<Memory>,
    pub processes: Vec<ProcessEnd>,
    pub interrupted: bool,
    /// The optimiser's replans (`optimiser.mode = "receding"`), with `start_s` filled in.
    #[serde(default)]
    pub receding: Option<RecedingReport>,
    pub run_dir: String,
    /// The recorder's counts (`--record` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<RecorderReport>,
    /// The MCAP file written from the recording after the run (`--record --mcap` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mcap: Option<McapReport>,
}

/// An MCAP export of a recording ([`super::mcap_export`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct McapReport {
    /// The file (empty when it was not written).
    pub path: String,
    pub bytes: u64,
    /// Messages per channel, every channel listed.
    pub channels: BTreeMap<String, u64>,
    /// Why the file was not written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// `<run dir>/run.json`: what an outside process needs to take a stage's place (with the
/// contract of `obsloop schema`): the tick grid, the system and the measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub contract_version: u32,
    pub run_id: String,
    pub rate_hz: f64,
    pub period_ns: u64,
    pub ticks: u64,
    pub wait: WaitStrategy,
    pub seed: u64,
    pub external: Vec<Process>,
    /// A recorder subscribes to every topic: an external plant waits for it too.
    pub record: bool,
    /// `A` and `B` by rows; the plant starts at `x0`.
    pub a: Vec<Vec<f64>>,
    pub b: Vec<Vec<f64>>,
    pub x0: Vec<f64>,
    /// `[measurement]` as in the scenario file: `kind` and its parameters.
    pub measurement: serde_json::Value,
    pub noise_std: Vec<f64>,
    /// The last tick's sequence number, `ticks − 1`: the plant's message for it carries
    /// `FLAG_LAST`.
    #[serde(default)]
    pub last_seq: u64,
    /// An input for tick `j` is stale at tick `k` when `k − j > stale_after`.
    #[serde(default)]
    pub stale_after: u32,
    /// States, inputs and outputs: the `len` of every `Values` (x, x̂, σ: `n`; u: `p`; y: `m`).
    #[serde(default)]
    pub n: usize,
    #[serde(default)]
    pub p: usize,
    #[serde(default)]
    pub m: usize,
    /// The built-in plant's process noise density `q` (`Qc = q·I`; 0: none).
    #[serde(default)]
    pub process_noise: f64,
    /// How long the launcher waits for the outside stages to publish (s).
    #[serde(default)]
    pub connect_timeout_s: f64,
    /// Under `event`: how long a stage sleeps on its input's wake counter before it looks
    /// anyway (ns).
    #[serde(default)]
    pub event_timeout_ns: u64,
    /// Per loop topic, how many publishers and subscribers it has once the whole run is
    /// connected (an outside plant's own included): the plant's tick 0 waits for them.
    #[serde(default)]
    pub wait_for: BTreeMap<String, Ports>,
}

/// Publisher and subscriber counts of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ports {
    pub publishers: usize,
    pub subscribers: usize,
}

/// Who is on each loop topic once the run is connected: its publisher; its stage's
/// subscriber, the recorder's (`record`), and the launcher's for each outside stage (its
/// output and, but for the plant's, its input: `cli::run::external`).
pub fn connected_ports(external: &[Process], record: bool) -> BTreeMap<String, Ports> {
    use super::topics::Topic;
    Topic::LOOP
        .into_iter()
        .map(|t| {
            let launcher = external
                .iter()
                .filter(|r| {
                    r.output() == Some(t) || (**r != Process::Plant && r.input() == Some(t))
                })
                .count();
            let ports = Ports {
                publishers: 1,
                subscribers: 1 + usize::from(record) + launcher,
            };
            (t.as_str().to_string(), ports)
        })
        .collect()
}

impl RunInfo {
    pub fn of(s: &super::settings::Settings, external: &[Process]) -> Self {
        use crate::scenario::MeasurementSpec as M;
        let rows = |m: &nalgebra::DMatrix<f64>| -> Vec<Vec<f64>> {
            m.row_iter().map(|r| r.iter().copied().collect()).collect()
        };
        let sc = &s.scenario;
        let measurement = match &sc.measurement {
            M::Ratio { num, den } => serde_json::json!({"kind": "ratio", "num": num, "den": den}),
            M::Bearing { beacons, dim } => {
                serde_json::json!({"kind": "bearing", "beacons": beacons, "dim": dim})
            }
            M::Range { beacons, dim } => {
                serde_json::json!({"kind": "range", "beacons": beacons, "dim": dim})
            }
            M::Linear { c } => serde_json::json!({"kind": "linear", "c": rows(c)}),
        };
        Self {
            contract_version: super::contract::CONTRACT_VERSION,
            run_id: s.run_id.clone(),
            rate_hz: s.rate_hz,
            period_ns: s.period_ns,
            ticks: s.ticks,
            wait: s.wait,
            seed: s.args.seed,
            external: external.to_vec(),
            record: s.record,
            a: rows(&sc.system.a),
            b: rows(&sc.system.b),
            x0: sc.cost.x0.clone(),
            measurement,
            noise_std: sc.noise_std.clone(),
            last_seq: s.ticks.saturating_sub(1),
            stale_after: sc.runtime.stale_after,
            n: sc.system.a.nrows(),
            p: sc.system.b.ncols(),
            m: sc.noise_std.len(),
            process_noise: sc.ekf.process_noise,
            connect_timeout_s: s.args.connect_timeout,
            event_timeout_ns: super::waiter::event_timeout_ns(s.period_ns),
            wait_for: connected_ports(external, s.record),
        }
    }
}
