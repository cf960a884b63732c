//! The EKF stage: predict with the applied control (through any ticks that never arrived),
//! update with `y_k`, publish `x̂_k` and `σ`.

use std::path::Path;

use nalgebra::SVector;

use crate::ekf::{Ekf, EkfInput, Estimate, ObservabilityIndex};
use crate::stage::Stage;

use super::super::Process;
use super::super::msg::{EstimateMsg, FLAG_INVALID, MAX_DIM, MeasurementMsg, TelemetryMsg};
use super::super::report::{Detail, EkfReport};
use super::super::runner::{At, Emit, Task};
use super::super::telemetry::{Series, decimation};

/// Time-series row: seq, x̂ (MAX_DIM), σ (MAX_DIM).
const ROW: usize = 1 + 2 * MAX_DIM;

pub struct EkfTask<const N: usize, const NU: usize, const M: usize> {
    pub ekf: Ekf<N, NU, M>,
    est: Estimate<N, M>,
    /// The newest estimate: (seq, x̂).
    last: Option<(u64, SVector<f64, N>)>,
    /// Every `decimation(ticks)`-th estimate, preallocated for the run.
    series: Series<ROW>,
    decim: u64,
    /// The observability index, refreshed every `index_every` ticks (10 Hz).
    index: ObservabilityIndex,
    index_every: u64,
}

impl<const N: usize, const NU: usize, const M: usize> EkfTask<N, NU, M> {
    pub fn new(ekf: Ekf<N, NU, M>, ticks: u64) -> Self {
        let decim = decimation(ticks);
        Self {
            est: Estimate::default(),
            last: None,
            series: Series::with_capacity((ticks / decim + 2) as usize),
            decim,
            index_every: ((0.1 / ekf.discrete().period).floor() as u64).max(1),
            index: ObservabilityIndex {
                lambda_min: 0.0,
                lambda_max: 0.0,
                cond: f64::INFINITY,
            },
            ekf,
        }
    }

    /// The stage's input from a measurement message: a wrong-length or flagged reading is
    /// invalid (the update is skipped), a wrong-length control is taken as zero.
    #[inline]
    pub fn input(m: &MeasurementMsg) -> EkfInput<NU, M> {
        EkfInput {
            seq: m.h.seq,
            y: m.y.get::<M>().unwrap_or_else(SVector::zeros),
            valid: m.h.flags & FLAG_INVALID == 0 && m.y.len as usize == M,
            u: m.u_applied.get::<NU>().unwrap_or_else(SVector::zeros),
        }
    }

    /// Writes `ekf.csv`: seq, x̂, σ.
    pub fn write_series(&self, dir: &Path) -> std::io::Result<()> {
        let mut header = vec!["seq".to_string()];
        header.extend((0..N).map(|i| format!("xhat{i}")));
        header.extend((0..N).map(|i| format!("sigma{i}")));
        self.series
            .write_csv(&dir.join("ekf.csv"), &header, 1 + 2 * N)
    }
}

impl<const N: usize, const NU: usize, const M: usize> Task for EkfTask<N, NU, M> {
    type Input = MeasurementMsg;
    type Output = EstimateMsg;
    const PROCESS: Process = Process::Ekf;

    #[inline]
    fn process(&mut self, m: &MeasurementMsg, _at: &At, out: &mut EstimateMsg) -> Emit {
        self.ekf.step(&Self::input(m), &mut self.est);
        out.x_hat.set(&self.est.x_hat);
        out.sigma.set(&self.est.sigma);
        if m.h.seq.is_multiple_of(self.index_every) {
            self.index = self.ekf.observability_index();
        }
        out.obs_lambda_min = self.index.lambda_min;
        out.obs_cond = self.index.cond;
        self.last = Some((m.h.seq, self.est.x_hat));
        if m.h.seq.is_multiple_of(self.decim) || m.h.is_last() {
            let mut row = [0.0; ROW];
            row[0] = m.h.seq as f64;
            row[1..1 + N].copy_from_slice(self.est.x_hat.as_slice());
            row[1 + N..1 + 2 * N].copy_from_slice(self.est.sigma.as_slice());
            self.series.push(row);
        }
        Emit::Publish
    }

    /// `x̂`, `σ` of the tick just handled and the observability index in force.
    fn telemetry(&mut self, t: &mut TelemetryMsg, _now_ns: u64) {
        t.x.set(&self.est.x_hat);
        t.sigma.set(&self.est.sigma);
        t.obs_lambda_min = self.index.lambda_min;
        t.obs_cond = self.index.cond;
    }

    fn write_files(&self, dir: &Path) -> std::io::Result<()> {
        self.write_series(dir)
    }

    fn report(&self) -> Detail {
        Detail::Ekf(EkfReport {
            updates: self.ekf.update_count(),
            skipped_updates: self.ekf.skipped_count(),
            gap_predictions: self.ekf.gap_predictions(),
            last_seq: self.last.map(|(s, _)| s),
            x_hat_final: self
                .last
                .map(|(_, x)| x.as_slice().to_vec())
                .unwrap_or_default(),
        })
    }
}
