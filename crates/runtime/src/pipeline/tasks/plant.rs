//! The plant stage, the loop's source: each tick `k` it applies the newest control computed for
//! an earlier tick (a deadline miss if `u_{k−1}` itself has not arrived), advances `x` one period
//! with it held (`obsloop_core::plant::Plant`, exact zero-order hold) and publishes `x_k`.
//!
//! Safe action: while its control input is stale (controller or a stage before it down), the
//! plant holds zero input until a fresh control arrives. It never waits for the controller: the
//! tick schedule is the only thing it follows.

use std::path::Path;

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use obsloop_core::dims::{Alloc, InputDim};

use obsloop_core::plant::Plant;
use obsloop_core::stage::Stage;

use crate::observe::report::{Detail, PlantReport, StateAt, VersionAt};
use crate::observe::telemetry::{Series, decimation};
use crate::pipeline::runner::{At, Emit, Source, Task};
use crate::run_dir::RunDir;
use crate::sys::clock::{Mono, now_ns};
use crate::wire::msg::{ControlMsg, MAX_DIM, StateMsg, TelemetryMsg};
use crate::wire::stage_topics::Process;

/// Time-series row: seq, t (s), x (MAX_DIM), u (MAX_DIM), gain version.
const ROW: usize = 3 + 2 * MAX_DIM;
/// The last states kept for the final estimate-error comparison.
const TAIL: usize = 64;
/// Gain-version changes listed in the report.
const MAX_VERSION_CHANGES: usize = 64;

/// The plant as the runner's source: one state per tick, integrated over the tick with the
/// newest applicable control.
pub struct PlantTask<N: Dim, NU: InputDim>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    plant: Plant<N, NU>,
    ticks: u64,
    period_ns: u64,
    t0_ns: Option<u64>,
    x: OVector<f64, N>,
    /// The newest applicable control and the tick it was computed for.
    u: OVector<f64, NU>,
    /// All zeros: the input of a stale tick.
    zero_u: OVector<f64, NU>,
    applied_seq: Option<u64>,
    gain_version: u64,
    seen_version: u64,
    version_changes: heapless::Vec<VersionAt, MAX_VERSION_CHANGES>,
    version_changes_unlisted: u64,
    /// `u_{k−1}` arrived during tick `k`.
    got: bool,
    last_received: bool,
    deadline_misses: u64,
    late_controls: u64,
    stale_controls: u64,
    zero_input_ticks: u64,
    tail: [(u64, [f64; MAX_DIM]); TAIL],
    series: Series<ROW>,
    decim: u64,
}

impl<N: Dim, NU: InputDim> PlantTask<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    /// The task of `plant` for a run of `ticks` ticks of `period_ns`.
    pub fn new(plant: Plant<N, NU>, ticks: u64, period_ns: u64) -> Self {
        let decim = decimation(ticks);
        let (n, p) = (
            plant.state().shape_generic().0,
            plant.discrete().bd.shape_generic().1,
        );
        Self {
            plant,
            ticks,
            period_ns,
            t0_ns: None,
            x: OVector::zeros_generic(n, U1),
            u: OVector::zeros_generic(p, U1),
            zero_u: OVector::zeros_generic(p, U1),
            applied_seq: None,
            gain_version: 0,
            seen_version: 0,
            version_changes: heapless::Vec::new(),
            version_changes_unlisted: 0,
            got: false,
            last_received: false,
            deadline_misses: 0,
            late_controls: 0,
            stale_controls: 0,
            zero_input_ticks: 0,
            tail: [(u64::MAX, [0.0; MAX_DIM]); TAIL],
            series: Series::with_capacity((ticks / decim + 2) as usize),
            decim,
        }
    }

    fn record(&mut self, k: u64, t_tick_ns: u64, stale: bool) {
        let u_applied = if stale { &self.zero_u } else { &self.u };
        let (n, p) = (self.x.len(), u_applied.len());
        let t0 = *self.t0_ns.get_or_insert(t_tick_ns - k * self.period_ns);
        let mut msg_x = [0.0; MAX_DIM];
        msg_x[..n].copy_from_slice(self.x.as_slice());
        self.tail[(k as usize) % TAIL] = (k, msg_x);
        if k.is_multiple_of(self.decim) || k + 1 == self.ticks {
            let mut row = [0.0; ROW];
            row[0] = k as f64;
            row[1] = (t_tick_ns - t0) as f64 * 1e-9;
            row[2..2 + n].copy_from_slice(self.x.as_slice());
            row[2 + n..2 + n + p].copy_from_slice(u_applied.as_slice());
            row[2 + n + p] = self.gain_version as f64;
            self.series.push(row);
        }
    }
}

impl<N: Dim, NU: InputDim> Task for PlantTask<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    type Input = ControlMsg;
    type Output = StateMsg;
    const PROCESS: Process = Process::Plant;

    /// A control is applied if it is the newest for a past tick and not stale itself.
    #[inline]
    fn process(&mut self, c: &ControlMsg, at: &At, _out: &mut StateMsg) -> Emit {
        let (seq, k) = (c.h.seq, at.k);
        if seq < k && self.applied_seq.is_none_or(|a| seq > a) {
            if at.stale {
                self.stale_controls += 1;
            } else if self.valid(c) {
                // A non-finite control or one of the wrong length leaves the last in force.
                c.u.get_into(&mut self.u);
                self.applied_seq = Some(seq);
                self.gain_version = c.gain_version;
            }
        }
        // Version changes as received, in control order, applied or not.
        if c.gain_version != self.seen_version {
            self.seen_version = c.gain_version;
            let change = VersionAt {
                version: c.gain_version,
                tick: seq,
            };
            if self.version_changes.push(change).is_err() {
                self.version_changes_unlisted += 1;
            }
        }
        if seq + 1 == k {
            self.got = true;
        } else if seq + 1 < k {
            self.late_controls += 1;
        }
        self.last_received |= seq + 1 == self.ticks;
        Emit::Nothing
    }

    /// A finite control of the run's size (any other leaves the last one in force).
    #[inline]
    fn valid(&self, c: &ControlMsg) -> bool {
        c.u.finite_of_len(self.u.len())
    }

    /// `x_k` of the tick just produced, the misses so far, the gain version last applied.
    fn telemetry(&mut self, t: &mut TelemetryMsg, _now: Mono) {
        t.deadline_misses = self.deadline_misses;
        t.gain_version = self.gain_version;
        if let Some(c) = self.version_changes.last() {
            t.gain_changed_tick = c.tick;
        }
        t.x.set(&self.x);
    }

    /// Writes `plant.csv`: seq, t, x, u, gain version.
    fn write_files(&self, dir: &Path) -> std::io::Result<()> {
        let mut header = vec!["seq".to_string(), "t_s".to_string()];
        header.extend((0..self.x.len()).map(|i| format!("x{i}")));
        header.extend((0..self.u.len()).map(|i| format!("u{i}")));
        header.push("gain_version".into());
        self.series.write_csv(
            &RunDir::new(dir).series(Process::Plant),
            &header,
            3 + self.x.len() + self.u.len(),
        )
    }

    fn report(&self) -> Detail {
        let ticks_done = self
            .tail
            .iter()
            .filter(|(k, _)| *k != u64::MAX)
            .map(|(k, _)| k + 1);
        Detail::Plant(PlantReport {
            ticks: ticks_done.max().unwrap_or(0),
            ticks_planned: self.ticks,
            rate_hz: 1e9 / self.period_ns as f64,
            deadline_misses: self.deadline_misses,
            late_controls: self.late_controls,
            stale_controls: self.stale_controls,
            zero_input_ticks: self.zero_input_ticks,
            last_control_received: self.last_received,
            gain_version_final: self.gain_version,
            gain_version_changes: self.version_changes.to_vec(),
            gain_version_changes_unlisted: self.version_changes_unlisted,
            state_final: self.x.as_slice().to_vec(),
            state_tail: self
                .tail
                .iter()
                .filter(|(k, _)| *k != u64::MAX)
                .map(|(k, v)| StateAt {
                    seq: *k,
                    x: v[..self.x.len()].to_vec(),
                })
                .collect(),
            interrupted: crate::sys::signal::stop_requested(),
        })
    }
}

impl<N: Dim, NU: InputDim> Source for PlantTask<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    /// Tick `k`: the held control (zero while the input is stale) over `[t_{k−1}, t_k]`, `x_k`.
    #[inline]
    fn produce(&mut self, at: &At, out: &mut StateMsg) -> Emit {
        if at.k > 0 && !self.got {
            self.deadline_misses += 1;
        }
        self.got = false;
        if at.stale {
            self.zero_input_ticks += 1;
        }
        let u_applied = if at.stale { &self.zero_u } else { &self.u };
        self.plant.step(u_applied, &mut self.x);
        *out = StateMsg::for_tick(
            at.k,
            self.ticks,
            (at.t_tick.ns(), now_ns(), self.period_ns),
            &self.x,
            u_applied,
        );
        self.record(at.k, at.t_tick.ns(), at.stale);
        Emit::Publish
    }
}
