//! What each process reports at its exit and what `obsloop run` makes of it: one set of serde
//! types, used by the writer and the reader alike. `summary.json` (and `obsloop run --json`) is
//! a [`RunSummary`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use obsloop_core::fault::FaultKind;
use obsloop_core::scenario::WaitStrategy;

use crate::wire::stage_topics::{Process, StageTopics};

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
    /// Samples recorded.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest sample.
    pub max: f64,
}

/// A fault a stage saw on its input (`detail`: the input's topic).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageFault {
    /// What happened.
    pub kind: FaultKind,
    /// The plant tick at which it was noticed.
    pub tick: u64,
    /// CLOCK_MONOTONIC ns when it was noticed.
    pub t_ns: u64,
    /// The input's topic.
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
    /// Input samples taken.
    pub received: u64,
    /// Output samples published.
    pub published: u64,
    /// Sequence numbers skipped: lost upstream samples.
    pub gaps: u64,
    /// Samples whose sequence number was not above the one before.
    pub out_of_order: u64,
    /// Samples whose sequence number repeated the one before (also counted in `out_of_order`).
    #[serde(default)]
    pub duplicates: u64,
    /// Inputs already stale when they arrived.
    pub stale_inputs: u64,
    /// Times the input became stale ([`obsloop_core::fault::Watchdog`]).
    pub stale_episodes: u64,
    /// `event`: bumps of the input's wake counter while the stage ran (`Waiter::wake_bumps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wake_bumps: Option<u64>,
}

/// One `{version, tick}` pair: a gain version first seen in the control of `tick`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct VersionAt {
    /// The gain version.
    pub version: u64,
    /// The tick of the first control that carried it.
    pub tick: u64,
}

/// A gain swap: the first control computed with `version`, and how long after its publication.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Swap {
    /// The gain version.
    pub version: u64,
    /// The tick of the first control computed with it.
    pub tick: u64,
    /// Its publication to that control, in µs.
    pub latency_us: f64,
}

/// The plant's state at one tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateAt {
    /// The tick.
    pub seq: u64,
    /// `x` at that tick (NaN where it was not finite).
    #[serde(deserialize_with = "nan_for_null")]
    pub x: Vec<f64>,
}

/// What the plant reports: its ticks, the controls it got and the state it ended in.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PlantReport {
    /// Ticks produced.
    pub ticks: u64,
    /// Ticks the run was to have.
    pub ticks_planned: u64,
    /// The tick rate, in Hz.
    pub rate_hz: f64,
    /// Ticks `k > 0` by whose end `u_{k−1}` had not arrived.
    pub deadline_misses: u64,
    /// Controls that arrived after the tick following theirs.
    pub late_controls: u64,
    /// Controls already stale on arrival, not applied.
    pub stale_controls: u64,
    /// Ticks integrated with `u = 0` because the control input was stale.
    pub zero_input_ticks: u64,
    /// The control for the last tick arrived.
    pub last_control_received: bool,
    /// The gain version of the last control applied.
    pub gain_version_final: u64,
    /// Gain versions as they changed in the controls received, first ones only.
    pub gain_version_changes: Vec<VersionAt>,
    /// Changes not listed in `gain_version_changes` (it holds the first ones).
    #[serde(default)]
    pub gain_version_changes_unlisted: u64,
    /// The state after the last tick.
    #[serde(deserialize_with = "nan_for_null")]
    pub state_final: Vec<f64>,
    /// The last states, for the final estimate-error comparison.
    pub state_tail: Vec<StateAt>,
    /// A stop signal ended the run early.
    pub interrupted: bool,
}

/// What the sensor reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SensorReport {
    /// Readings flagged invalid (`h` undefined at the true state).
    pub invalid_readings: u64,
}

/// What the EKF reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EkfReport {
    /// Measurement updates applied.
    pub updates: u64,
    /// Measurement updates skipped ([`obsloop_core::ekf::Skip`]).
    pub skipped_updates: u64,
    /// Of `skipped_updates`, those at the measurement's singular point
    /// ([`obsloop_core::ekf::Ekf::skipped_singular_count`]).
    #[serde(default)]
    pub skipped_singular: u64,
    /// Predict-only steps through ticks whose measurement never arrived.
    pub gap_predictions: u64,
    /// The tick of the last estimate (`None`: none was made).
    pub last_seq: Option<u64>,
    /// The last estimate `x̂`.
    #[serde(deserialize_with = "nan_for_null")]
    pub x_hat_final: Vec<f64>,
}

/// What the controller reports: its estimates, gain swaps and safety-envelope fallbacks.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ControllerReport {
    /// Estimates not finite or not of the run's size.
    pub bad_estimates: u64,
    /// Gain sets taken into use, first ones only.
    pub gain_swaps: Vec<Swap>,
    /// Swaps not listed in `gain_swaps` (it holds the first ones).
    #[serde(default)]
    pub gain_swaps_unlisted: u64,
    /// Gain sets refused (invalid, or not admissible at the loop's rate).
    pub gains_rejected: u64,
    /// The gain version in force at the end.
    pub gain_version_final: u64,
    /// `[k1, k2, k3, k4]`, one list per gain.
    #[serde(deserialize_with = "nan_for_null_rows")]
    pub gains_final: Vec<Vec<f64>>,
    /// Controls computed by the LQR law instead of the gain set's: the estimate was outside
    /// the safety envelope (`obsloop_core::controller::Envelope`).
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
    /// The controller took it into use.
    pub accepted: bool,
    /// The tick whose control first used it (accepted only).
    pub tick: u64,
    /// Its publication to that control, in µs (accepted only).
    pub latency_us: f64,
    /// Why it was refused (empty if accepted).
    pub reason: String,
}

/// The optimiser's first set (from `cost.x0`) and, in receding mode, its replans.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct OptimiserReport {
    /// The first set's gain version.
    pub version: u64,
    /// Where it came from: optimised, or the fallback and why.
    pub source: String,
    /// Time spent computing it, in ms.
    pub compute_ms: f64,
    /// The first set.
    pub gains: obsloop_core::gains::GainsTable,
    /// What the controller made of it (`None`: no outcome seen before the end).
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
    /// The measurement is singular at the estimate, where the EKF skips its update too.
    Singular,
}

impl From<obsloop_core::optimiser::receding::Stop> for SkipReason {
    fn from(s: obsloop_core::optimiser::receding::Stop) -> Self {
        match s {
            obsloop_core::optimiser::receding::Stop::WithinUncertainty => Self::WithinUncertainty,
            obsloop_core::optimiser::receding::Stop::Observable => Self::Observable,
            obsloop_core::optimiser::receding::Stop::Singular => Self::Singular,
        }
    }
}

/// What one replan slot came to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum ReplanOutcome {
    /// Better by the margin: published as this version.
    Published {
        /// The gain version it was published as.
        version: u64,
    },
    /// Not better than the gains in force by the margin: nothing published.
    NotBetter,
    /// The replan (or its publication) failed; the gains in force stay.
    Failed {
        /// The error.
        reason: String,
    },
    /// The slot did not run.
    Skipped {
        /// Why.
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
    /// How long it ran, in ms.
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
    /// `J` of the replan's gains (see `j_before`).
    pub j_after: Option<f64>,
    /// The replan's gains, when they were published.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gains: Option<obsloop_core::gains::GainsTable>,
    /// What it came to.
    #[serde(flatten)]
    pub outcome: ReplanOutcome,
}

/// Replan slots by outcome, over the whole run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplanCounts {
    /// Replans published.
    pub published: u64,
    /// Replans not better by the margin.
    pub not_better: u64,
    /// Replans that failed.
    pub failed: u64,
    /// Slots skipped for want of a new estimate.
    pub skipped_no_estimate: u64,
    /// Slots skipped because the estimate was not finite.
    pub skipped_non_finite: u64,
    /// Slots skipped because the previous replan still ran.
    pub skipped_late: u64,
    /// Near the origin, by the stop rules (`optimiser.stop_sigmas`, `optimiser.stop_index`).
    #[serde(default)]
    pub skipped_within_uncertainty: u64,
    /// Slots skipped because the live index reached `optimiser.stop_index`.
    #[serde(default)]
    pub skipped_observable: u64,
    /// Slots skipped because the measurement is singular at the estimate.
    #[serde(default)]
    pub skipped_singular: u64,
}

impl ReplanCounts {
    /// Counts one slot's outcome.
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
                SkipReason::Singular => &mut self.skipped_singular,
            },
        };
        *c += 1;
    }

    /// Replans that ran (whatever their result).
    pub fn ran(&self) -> u64 {
        self.published + self.not_better + self.failed
    }

    /// Slots skipped, for whatever reason.
    pub fn skipped(&self) -> u64 {
        self.skipped_no_estimate + self.skipped_non_finite + self.skipped_late + self.stopped()
    }

    /// Skipped by the stop rules near the origin.
    pub fn stopped(&self) -> u64 {
        self.skipped_within_uncertainty + self.skipped_observable + self.skipped_singular
    }
}

/// Receding mode: its settings, the counts and the newest [`MAX_REPLAN_RECORDS`] records.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecedingReport {
    /// `optimiser.replan_period`, in seconds.
    pub replan_period_s: f64,
    /// `optimiser.horizon`, in seconds.
    pub horizon_s: f64,
    /// `optimiser.margin`.
    pub margin: f64,
    /// Every slot of the run, by outcome.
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
    /// The recording's directory.
    pub dir: String,
    /// Samples recorded, per topic.
    pub samples: BTreeMap<String, u64>,
    /// Ticks missing from the sequence, per topic.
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
    /// The plant's.
    Plant(PlantReport),
    /// The sensor's.
    Sensor(SensorReport),
    /// The EKF's.
    Ekf(EkfReport),
    /// The controller's.
    Controller(ControllerReport),
    /// The optimiser's.
    Optimiser(OptimiserReport),
    /// The recorder's.
    Recorder(RecorderReport),
}

/// `<run dir>/<name>.json`, written by each process at its exit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessReport {
    /// Which process.
    pub name: Process,
    /// Its process id.
    pub pid: u32,
    /// Its latency histograms by name (µs).
    pub histograms: BTreeMap<String, LatencySummary>,
    /// Loop stages only.
    pub counters: Option<Counters>,
    /// Its faults, first ones only.
    pub faults: Vec<StageFault>,
    /// Faults not listed in `faults` (each log keeps its first `fault::MAX_FAULTS`).
    #[serde(default)]
    pub faults_unlisted: u64,
    /// How its loop ended (loop stages only).
    pub end: Option<End>,
    /// Resident memory when its loop started, in KiB.
    pub rss_start_kib: Option<u64>,
    /// Resident memory at its end, in KiB.
    pub rss_end_kib: Option<u64>,
    /// The core it was pinned to.
    pub core: Option<usize>,
    /// It ran under SCHED_FIFO.
    pub realtime: bool,
    /// What only this kind of process reports.
    pub detail: Detail,
}

impl ProcessReport {
    /// The report of a process beside the loop (the optimiser, the recorder;
    /// [`crate::processes::side::run_beside`]): this process's, with no counters, faults, end or core, not
    /// real-time; its resident memory (KiB) at the start of its loop and at the end.
    pub fn beside(name: Process, rss_start_kib: u64, rss_end_kib: u64, detail: Detail) -> Self {
        Self {
            name,
            pid: std::process::id(),
            histograms: BTreeMap::new(),
            counters: None,
            faults: Vec::new(),
            faults_unlisted: 0,
            end: None,
            rss_start_kib: Some(rss_start_kib),
            rss_end_kib: Some(rss_end_kib),
            core: None,
            realtime: false,
            detail,
        }
    }
}

/// One line of `<run dir>/<name>.ready`: an instance has its ports open. The plant adds its
/// tick grid.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Ready {
    /// The instance's process id.
    pub pid: u32,
    /// CLOCK_MONOTONIC ns when its ports were open.
    pub t_ns: u64,
    /// The plant only: when tick 0 is due (CLOCK_MONOTONIC ns).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t0_ns: Option<u64>,
    /// The plant only: the tick period, in ns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub period_ns: Option<u64>,
    /// The plant only: the ticks of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ticks: Option<u64>,
}

/// A fault of the run, from a stage or from the launcher (`death`, `restart`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFault {
    /// The process it concerns.
    pub process: Process,
    /// What happened.
    pub kind: FaultKind,
    /// The plant tick at which it happened (`None` before the tick grid was known).
    pub tick: Option<u64>,
    /// CLOCK_MONOTONIC ns when it happened.
    pub t_ns: u64,
    /// The stage's input topic, or the launcher's description.
    pub detail: String,
}

/// A restarted loop process: its new instance's ready tick, and when the plant next had a fresh
/// control.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    /// The restarted process.
    pub process: Process,
    /// The tick at which its new instance had its ports open.
    pub ready_tick: Option<u64>,
    /// The tick at which the plant next had a fresh control.
    pub resumed_tick: Option<u64>,
    /// Ready to resumed, in ms.
    pub resume_ms: Option<f64>,
}

/// One process's resident memory at its loop's start and end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Memory {
    /// The process.
    pub name: Process,
    /// At the start of its loop, in KiB.
    pub rss_start_kib: Option<u64>,
    /// At its end, in KiB.
    pub rss_end_kib: Option<u64>,
}

/// How a process of the run ended (its last instance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessEnd {
    /// The process.
    pub name: Process,
    /// Its last instance's process id.
    pub pid: u32,
    /// `None` when killed by a signal.
    pub exit_code: Option<i32>,
    /// Times the launcher restarted it.
    pub restarts: u32,
}

/// What a run came to, worst last (docs/failure.md, "The verdict").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Nothing was off.
    #[default]
    Ok,
    /// It ran to the end and controlled the plant, but something was off: recovered faults,
    /// deadline misses or skipped updates above the host's noise, sequence anomalies.
    Degraded,
    /// The loop did not do its job, or its record cannot be trusted: exit 1.
    Failed,
}

impl Verdict {
    /// The name in the summary (`ok`, `degraded`, `failed`).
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
    /// The verdict it calls for.
    pub verdict: Verdict,
    /// What was off.
    pub reason: String,
}

/// What the stage receiving a loop topic saw of its sequence numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeqCounts {
    /// The stage that received the topic.
    pub receiver: Process,
    /// Sequence numbers skipped.
    pub gaps: u64,
    /// Sequence numbers repeated.
    pub duplicates: u64,
    /// Sequence numbers not above the one before.
    pub out_of_order: u64,
    /// Samples received.
    #[serde(default)]
    pub received: u64,
    /// `event`: how often the publisher bumped the topic's wake counter meanwhile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wake_bumps: Option<u64>,
}

/// `summary.json`, and what `obsloop run --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// The run's id (`--run-id`), which prefixes its service names.
    pub run_id: String,
    /// `ok`, `degraded` or `failed`; `failed` exits 1.
    pub verdict: Verdict,
    /// Why, worst first.
    pub reasons: Vec<Reason>,
    /// The scenario's name or path, as given.
    pub scenario: String,
    /// Ticks the plant produced.
    pub ticks: u64,
    /// The loop rate, in Hz.
    pub rate_hz: f64,
    /// The run's planned length, in seconds.
    pub duration_s: f64,
    /// How downstream stages waited for their input.
    pub wait: WaitStrategy,
    /// Processes were pinned to cores (`--pin`).
    pub pinned: bool,
    /// The plant ran under SCHED_FIFO.
    pub realtime: bool,
    /// Loop stages run by outside processes: the plant-side counters (deadline misses, late
    /// controls, zero-input ticks) are measured by obsloop's plant only.
    #[serde(default)]
    pub external: Vec<Process>,
    /// The plant's [`PlantReport::deadline_misses`].
    pub deadline_misses: u64,
    /// Deadline misses per tick after the first.
    pub deadline_miss_rate: f64,
    /// The plant's [`PlantReport::late_controls`].
    pub late_controls: u64,
    /// Samples lost over the data path, summed over the hops.
    pub lost_samples: u64,
    /// `"<from>-><to>"`: published − received; `null` where an end died.
    pub lost_by_hop: BTreeMap<String, Option<u64>>,
    /// Out-of-order samples the loop stages received, summed.
    pub out_of_order_samples: u64,
    /// Per loop topic (`state`, `measurement`, `estimate`, `control`), whoever published it.
    #[serde(default)]
    pub sequence: BTreeMap<String, SeqCounts>,
    /// Controls lost on `controller->plant` (`None`: an end died).
    pub lost_controls: Option<u64>,
    /// The plant's [`PlantReport::zero_input_ticks`].
    pub zero_input_ticks: u64,
    /// Estimates already stale when the controller received them.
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
    /// The controller's gain swaps, first ones only.
    pub gain_swaps: Vec<Swap>,
    /// Swaps beyond those listed in `gain_swaps` ("and N more").
    #[serde(default)]
    pub gain_swaps_unlisted: u64,
    /// The same count as `invalid_gains_rejected`, under the name scripts read before it.
    pub gains_rejected: u64,
    /// Gain sets the controller refused.
    pub invalid_gains_rejected: u64,
    /// The gain version of the plant's last applied control.
    pub gain_version_final: u64,
    /// Gain versions as the plant saw them change, first ones only.
    pub gain_version_changes: Vec<VersionAt>,
    /// Changes beyond those listed.
    #[serde(default)]
    pub gain_version_changes_unlisted: u64,
    /// Latency histograms by name (`wake`, `sensor`, `ekf`, `controller`, `e2e`, `swap`), µs.
    pub latency_us: BTreeMap<String, LatencySummary>,
    /// `‖x̂ − x‖` at the EKF's last estimate, against the plant's state of that tick.
    pub estimate_error_final: Option<f64>,
    /// The EKF's last estimate `x̂`.
    #[serde(deserialize_with = "nan_for_null")]
    pub estimate_final: Vec<f64>,
    /// The plant's state after the last tick.
    #[serde(deserialize_with = "nan_for_null")]
    pub state_final: Vec<f64>,
    /// Values that were not finite in the processes' reports (each is `null` where it stands).
    #[serde(default)]
    pub non_finite_values: u64,
    /// Controls by the LQR law (estimate outside the safety envelope) and estimates given no
    /// control (`hold`).
    #[serde(default)]
    pub envelope_fallbacks: u64,
    /// Estimates the controller gave no control.
    #[serde(default)]
    pub envelope_holds: u64,
    /// Every fault of the run, by time.
    pub faults: Vec<RunFault>,
    /// Faults beyond those listed (each process lists its first ones).
    #[serde(default)]
    pub faults_unlisted: u64,
    /// Restarts per process.
    pub restarts: BTreeMap<Process, u32>,
    /// One per restart of a loop stage.
    pub recoveries: Vec<Recovery>,
    /// Resident memory per process.
    pub memory: Vec<Memory>,
    /// How each process ended.
    pub processes: Vec<ProcessEnd>,
    /// A stop signal ended the run early.
    pub interrupted: bool,
    /// The optimiser's replans (`optimiser.mode = "receding"`), with `start_s` filled in.
    #[serde(default)]
    pub receding: Option<RecedingReport>,
    /// The run's directory.
    pub run_dir: String,
    /// The recorder's counts (`--record` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<RecorderReport>,
    /// The MCAP file written from the recording after the run (`--record --mcap` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mcap: Option<McapReport>,
}

/// An MCAP export of a recording ([`crate::recording::mcap_export`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct McapReport {
    /// The file (empty when it was not written).
    pub path: String,
    /// The file's size, in bytes.
    pub bytes: u64,
    /// Messages per channel, every channel listed.
    pub channels: BTreeMap<String, u64>,
    /// Why the file was not written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The run's one configuration file in its directory: [`RunInfo`].
pub use crate::run_dir::RUN_FILE;

/// `<run dir>/run.json`, written once by the launcher: the resolved run every service starts
/// from ([`RunInfo::config`]), and what an outside process needs to take a stage's place (with
/// the contract of `obsloop schema`): the tick grid, the system and the measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// The message contract's version ([`crate::wire::msg::CONTRACT_VERSION`]).
    pub contract_version: u32,
    /// The run's id, which prefixes its service names.
    pub run_id: String,
    /// The loop rate, in Hz.
    pub rate_hz: f64,
    /// The tick period, in ns.
    pub period_ns: u64,
    /// Ticks of the run.
    pub ticks: u64,
    /// How downstream stages wait for their input.
    pub wait: WaitStrategy,
    /// The noise seed.
    pub seed: u64,
    /// Loop stages run by outside processes.
    pub external: Vec<Process>,
    /// A recorder subscribes to every topic: an external plant waits for it too.
    pub record: bool,
    /// `A` and `B` by rows; the plant starts at `x0`.
    pub a: Vec<Vec<f64>>,
    /// `B` by rows.
    pub b: Vec<Vec<f64>>,
    /// The plant's initial state.
    pub x0: Vec<f64>,
    /// `[measurement]` as in the scenario file: `kind` and its parameters.
    pub measurement: serde_json::Value,
    /// Standard deviation of each output's measurement noise.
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
    /// Inputs `p`.
    #[serde(default)]
    pub p: usize,
    /// Outputs `m`.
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
    /// The run's resolved settings, as every service of it reads them.
    pub config: crate::settings::RunConfig,
}

/// Publisher and subscriber counts of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ports {
    /// Publishers.
    pub publishers: usize,
    /// Subscribers.
    pub subscribers: usize,
}

/// Who is on each loop topic once the run is connected: its publisher; its stage's
/// subscriber, the recorder's (`record`), and the launcher's for each outside stage (its
/// output and, but for the plant's, its input: `cli::run::external`).
pub fn connected_ports(external: &[Process], record: bool) -> BTreeMap<String, Ports> {
    use crate::wire::topics::Topic;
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
    /// The run of `s`, with `external` stages run outside.
    pub fn of(s: &crate::settings::Settings, external: &[Process]) -> Self {
        use obsloop_core::scenario::MeasurementSpec as M;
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
            contract_version: crate::wire::msg::CONTRACT_VERSION,
            run_id: s.run_id.clone(),
            rate_hz: s.rate_hz,
            period_ns: s.period_ns,
            ticks: s.ticks,
            wait: s.wait,
            seed: s.seed,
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
            connect_timeout_s: s.connect_timeout_s,
            event_timeout_ns: crate::settings::event_timeout_ns(s.period_ns),
            wait_for: connected_ports(external, s.record),
            config: s.config(),
        }
    }

    /// `<dir>/run.json`; a missing or unreadable file names its path.
    pub fn read(dir: &std::path::Path) -> Result<Self, obsloop_core::Error> {
        let path = crate::run_dir::RunDir::new(dir).config();
        let text = std::fs::read_to_string(&path).map_err(|e| {
            obsloop_core::Error::Input(format!("--run-dir: cannot read {}: {e}", path.display()))
        })?;
        serde_json::from_str(&text).map_err(|e| {
            obsloop_core::Error::Input(format!("{}: not a run.json: {e}", path.display()))
        })
    }

    /// Writes it to `<dir>/run.json`.
    pub fn write(&self, dir: &std::path::Path) -> Result<(), obsloop_core::Error> {
        let text = serde_json::to_string_pretty(self).unwrap_or_default();
        std::fs::write(crate::run_dir::RunDir::new(dir).config(), text)
            .map_err(|e| obsloop_core::Error::Failed(format!("write {RUN_FILE}: {e}")))
    }
}
