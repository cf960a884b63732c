//! What the sensor and EKF processes do with one message: run the library stage, turning the
//! input message into the stage's input and its output into the next message. The services and
//! `tests/relay_alloc.rs` call this same code.

use nalgebra::SVector;
use obsloop::ekf::{Ekf, EkfInput, Estimate};
use obsloop::sensor::{Reading, Sensor};
use obsloop::stage::Stage;
use obsloop::transport::{EstimateMsg, FLAG_INVALID, MAX_DIM, MeasurementMsg, StateMsg};

use super::telemetry::{Series, decimation};

pub struct SensorRelay<const N: usize, const M: usize> {
    pub sensor: Sensor<N, M>,
    reading: Reading<M>,
}

impl<const N: usize, const M: usize> SensorRelay<N, M> {
    pub fn new(sensor: Sensor<N, M>) -> Self {
        Self {
            sensor,
            reading: Reading::default(),
        }
    }

    /// `y_k = h(x_k) + v_k` (`FLAG_INVALID` when unmeasurable), the applied control forwarded.
    #[inline]
    pub fn on_state(&mut self, m: &StateMsg) -> MeasurementMsg {
        let mut out = MeasurementMsg {
            u_applied: m.u_applied,
            ..MeasurementMsg::default()
        };
        match m.x.get::<N>() {
            Some(x) => {
                self.sensor.step(&x, &mut self.reading);
                out.y.set(&self.reading.y);
                if !self.reading.valid {
                    out.h.flags |= FLAG_INVALID;
                }
            }
            None => out.h.flags |= FLAG_INVALID,
        }
        out
    }
}

/// A longer gap is predicted through this many ticks only (the covariance has long saturated).
pub const MAX_GAP_PREDICTIONS: u64 = 100_000;
/// Time-series row: seq, x̂ (MAX_DIM), σ (MAX_DIM).
pub const EKF_ROW: usize = 1 + 2 * MAX_DIM;

pub struct EkfRelay<const N: usize, const NU: usize, const M: usize> {
    pub ekf: Ekf<N, NU, M>,
    est: Estimate<N, M>,
    previous_seq: Option<u64>,
    /// Predict-only steps taken for ticks that never arrived.
    pub gap_predictions: u64,
    /// The newest estimate: (seq, x̂).
    pub last: (u64, [f64; MAX_DIM]),
    /// Every `decimation(ticks)`-th estimate, preallocated for the run.
    pub series: Series<EKF_ROW>,
    decim: u64,
}

impl<const N: usize, const NU: usize, const M: usize> EkfRelay<N, NU, M> {
    pub fn new(ekf: Ekf<N, NU, M>, ticks: u64) -> Self {
        let decim = decimation(ticks);
        Self {
            ekf,
            est: Estimate::default(),
            previous_seq: None,
            gap_predictions: 0,
            last: (0, [0.0; MAX_DIM]),
            series: Series::with_capacity((ticks / decim + 2) as usize),
            decim,
        }
    }

    /// Predict with the applied control, update with `y_k`, publish `x̂_k`.
    ///
    /// Ticks that never reached the EKF (sensor down, samples lost) are predicted through with
    /// the input the plant reports for the newest interval: during an outage longer than
    /// `stale_after` ticks that is its safe zero input.
    #[inline]
    pub fn on_measurement(&mut self, m: &MeasurementMsg) -> EstimateMsg {
        let input = EkfInput::<NU, M> {
            y: m.y.get::<M>().unwrap_or_else(SVector::zeros),
            valid: m.h.flags & FLAG_INVALID == 0 && m.y.len as usize == M,
            u: m.u_applied.get::<NU>().unwrap_or_else(SVector::zeros),
        };
        if let Some(p) = self.previous_seq {
            let missed = m.h.seq.saturating_sub(p + 1).min(MAX_GAP_PREDICTIONS);
            for _ in 0..missed {
                self.ekf.predict(&input.u);
            }
            self.gap_predictions += missed;
        }
        self.previous_seq = Some(self.previous_seq.map_or(m.h.seq, |p| p.max(m.h.seq)));
        self.ekf.step(&input, &mut self.est);
        let mut out = EstimateMsg::default();
        out.x_hat.set(&self.est.x_hat);
        out.sigma.set(&self.est.sigma);
        self.last = (m.h.seq, out.x_hat.v);
        if m.h.seq.is_multiple_of(self.decim) || m.h.is_last() {
            let mut row = [0.0; EKF_ROW];
            row[0] = m.h.seq as f64;
            row[1..1 + N].copy_from_slice(self.est.x_hat.as_slice());
            row[1 + N..1 + 2 * N].copy_from_slice(self.est.sigma.as_slice());
            self.series.push(row);
        }
        out
    }
}
