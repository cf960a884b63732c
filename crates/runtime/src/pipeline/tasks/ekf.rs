//! The EKF stage: predict with the applied control (through any ticks that never arrived),
//! update with `y_k`, publish `x̂_k` and `σ`.

use std::path::Path;

use nalgebra::{DefaultAllocator, Dim, OVector};

use obsloop_core::dims::{Alloc, InputDim};

use obsloop_core::ekf::{Ekf, EkfInput, Estimate, ObservabilityIndex};
use obsloop_core::fault::TickClock;
use obsloop_core::stage::Stage;

use crate::observe::report::{Detail, EkfReport};
use crate::observe::telemetry::{Series, decimation};
use crate::pipeline::runner::{At, Emit, Task};
use crate::run_dir::RunDir;
use crate::sys::clock::Mono;
use crate::wire::msg::{EstimateMsg, FLAG_INVALID, MAX_DIM, MeasurementMsg, TelemetryMsg};
use crate::wire::stage_topics::Process;

/// Time-series row: seq, x̂ (MAX_DIM), σ (MAX_DIM).
const ROW: usize = 1 + 2 * MAX_DIM;

/// The EKF as a task of the runner: one predict and update per measurement, one estimate out.
pub struct EkfTask<N: Dim, NU: InputDim, M: Dim>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The filter.
    pub ekf: Ekf<N, NU, M>,
    est: Estimate<N, M>,
    /// The last estimate's tick (`last_x` is its `x̂`, allocated once).
    last: Option<u64>,
    last_x: OVector<f64, N>,
    /// The input as received (allocated once).
    input: EkfInput<NU, M>,
    /// Every `decimation(ticks)`-th estimate, preallocated for the run.
    series: Series<ROW>,
    decim: u64,
    /// The observability index, refreshed every `index_every` ticks (10 Hz).
    index: ObservabilityIndex,
    index_every: u64,
    /// The plant's tick grid, from the first measurement: the filter counts ticks by when
    /// they were due, not by their sequence numbers.
    grid: Option<TickClock>,
}

impl<N: Dim, NU: InputDim, M: Dim> EkfTask<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The task of `ekf` for a run of `ticks` ticks (its time series sized for them).
    pub fn new(ekf: Ekf<N, NU, M>, ticks: u64) -> Self {
        let decim = decimation(ticks);
        let (n, p) = (
            ekf.x_hat().shape_generic().0,
            ekf.discrete().bd.shape_generic().1,
        );
        let m = ekf.innovation().shape_generic().0;
        Self {
            est: Estimate::zeros(n, m),
            last: None,
            last_x: ekf.x_hat().clone(),
            input: EkfInput::zeros(p, m),
            series: Series::with_capacity((ticks / decim + 2) as usize),
            decim,
            index_every: ((0.1 / ekf.discrete().period).floor() as u64).max(1),
            index: ObservabilityIndex {
                lambda_min: 0.0,
                lambda_max: 0.0,
                lambda_min_rel: 0.0,
                cond: f64::INFINITY,
            },
            ekf,
            grid: None,
        }
    }

    /// The tick `m` was due at: a sequence number that jumps (an outside plant renumbering)
    /// makes the filter predict through no tick that did not pass. Its sequence number until
    /// the grid is known or if the message has none.
    #[inline]
    fn due_tick(&mut self, m: &MeasurementMsg) -> u64 {
        let h = &m.h;
        if self.grid.is_none() {
            self.grid = TickClock::from_tick(h.seq, h.t_tick_ns, h.period_ns);
        }
        match self.grid {
            Some(c) if h.t_tick_ns > 0 => c.tick_at(h.t_tick_ns.saturating_add(c.period_ns / 2)),
            _ => h.seq,
        }
    }

    /// The stage's input from a measurement message: a wrong-length or flagged reading is
    /// invalid (the update is skipped), a wrong-length control is taken as zero.
    #[inline]
    pub fn read_input(m: &MeasurementMsg, input: &mut EkfInput<NU, M>) {
        input.seq = m.h.seq;
        let y_ok = m.y.get_into(&mut input.y);
        if !y_ok {
            input.y.fill(0.0);
        }
        input.valid = m.h.flags & FLAG_INVALID == 0 && y_ok;
        if !m.u_applied.get_into(&mut input.u) {
            input.u.fill(0.0);
        }
    }

    /// Writes `ekf.csv`: seq, x̂, σ.
    pub fn write_series(&self, dir: &Path) -> std::io::Result<()> {
        let mut header = vec!["seq".to_string()];
        let n = self.last_x.len();
        header.extend((0..n).map(|i| format!("xhat{i}")));
        header.extend((0..n).map(|i| format!("sigma{i}")));
        self.series
            .write_csv(&RunDir::new(dir).series(Process::Ekf), &header, 1 + 2 * n)
    }
}

impl<N: Dim, NU: InputDim, M: Dim> Task for EkfTask<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    type Input = MeasurementMsg;
    type Output = EstimateMsg;
    const PROCESS: Process = Process::Ekf;

    #[inline]
    fn process(&mut self, m: &MeasurementMsg, _at: &At, out: &mut EstimateMsg) -> Emit {
        Self::read_input(m, &mut self.input);
        self.input.seq = self.due_tick(m);
        self.ekf.step(&self.input, &mut self.est);
        out.x_hat.set(&self.est.x_hat);
        out.sigma.set(&self.est.sigma);
        if m.h.seq.is_multiple_of(self.index_every) {
            self.index = self.ekf.observability_index();
        }
        out.obs_lambda_min = self.index.lambda_min;
        out.obs_lambda_min_rel = self.index.lambda_min_rel;
        out.obs_cond = self.index.cond;
        self.last = Some(m.h.seq);
        self.last_x.copy_from(&self.est.x_hat);
        if m.h.seq.is_multiple_of(self.decim) || m.h.is_last() {
            let mut row = [0.0; ROW];
            row[0] = m.h.seq as f64;
            let n = self.last_x.len();
            row[1..1 + n].copy_from_slice(self.est.x_hat.as_slice());
            row[1 + n..1 + 2 * n].copy_from_slice(self.est.sigma.as_slice());
            self.series.push(row);
        }
        Emit::Publish
    }

    /// A reading the sensor flagged unmeasurable is valid input (the update is skipped as
    /// designed); otherwise `y` and the control must be finite and of the run's sizes.
    #[inline]
    fn valid(&self, m: &MeasurementMsg) -> bool {
        (m.h.flags & FLAG_INVALID != 0 || m.y.finite_of_len(self.input.y.len()))
            && m.u_applied.finite_of_len(self.input.u.len())
    }

    /// `x̂`, `σ` of the tick just handled and the observability index in force.
    fn telemetry(&mut self, t: &mut TelemetryMsg, _now: Mono) {
        t.x.set(&self.est.x_hat);
        t.sigma.set(&self.est.sigma);
        t.obs_lambda_min = self.index.lambda_min;
        t.obs_lambda_min_rel = self.index.lambda_min_rel;
        t.obs_cond = self.index.cond;
    }

    fn write_files(&self, dir: &Path) -> std::io::Result<()> {
        self.write_series(dir)
    }

    fn report(&self) -> Detail {
        Detail::Ekf(EkfReport {
            updates: self.ekf.update_count(),
            skipped_updates: self.ekf.skipped_count(),
            skipped_singular: self.ekf.skipped_singular_count(),
            gap_predictions: self.ekf.gap_predictions(),
            last_seq: self.last,
            x_hat_final: self
                .last
                .map(|_| self.last_x.as_slice().to_vec())
                .unwrap_or_default(),
        })
    }
}
