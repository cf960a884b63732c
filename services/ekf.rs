//! The EKF process: predict with the applied control, update with `y_k`, publish `x̂_k`
//! (`obsloop::ekf::Ekf`).

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use obsloop::ekf::{EkfInput, Estimate};
use obsloop::scenario::Fixed;
use obsloop::stage::Stage;
use obsloop::transport::{EstimateMsg, FLAG_INVALID, MeasurementMsg, Topic};
use serde_json::json;

use common::args::{ServiceError, Settings};
use common::layout::Role;
use common::telemetry::{Series, decimation};

/// A longer gap is predicted through this many ticks only (the covariance has long saturated).
const MAX_GAP_PREDICTIONS: u64 = 100_000;

/// Time-series row: seq, x̂ (MAX_DIM), σ (MAX_DIM).
const W: usize = 1 + 2 * obsloop::transport::MAX_DIM;

fn main() -> ExitCode {
    common::main::<Ekf>()
}

struct Ekf;

impl common::Service for Ekf {
    const NAME: &'static str = "ekf";

    fn run<const N: usize, const P: usize, const M: usize>(
        s: &Settings,
        f: &Fixed<N, P, M>,
    ) -> Result<(), ServiceError> {
        let started = SystemTime::now();
        let placement = common::stage::place(Role::Ekf, s);
        let node = common::node::create(s.run_id(), "ekf")?;
        let mut ekf = common::stage::stages(s, f).ekf;
        let mut est = Estimate::<N, M>::default();
        let decim = decimation(s.ticks);
        let mut series = Series::<W>::with_capacity((s.ticks / decim + 2) as usize);
        let mut last = (0u64, [0.0; obsloop::transport::MAX_DIM]);
        let mut previous_seq: Option<u64> = None;
        let mut gap_predictions = 0u64;
        let stats = common::relay::run(
            &node,
            s,
            Role::Ekf,
            Topic::Measurement,
            Topic::Estimate,
            "ekf",
            |m: &MeasurementMsg| {
                let input = EkfInput::<P, M> {
                    y: m.y.get::<M>().unwrap_or_else(nalgebra::SVector::zeros),
                    valid: m.h.flags & FLAG_INVALID == 0 && m.y.len as usize == M,
                    u: m.u_applied
                        .get::<P>()
                        .unwrap_or_else(nalgebra::SVector::zeros),
                };
                // Ticks that never reached this EKF (sensor down, samples lost) are predicted
                // through with the input the plant reports for the newest interval: during an
                // outage longer than stale_after ticks that is its safe zero input.
                if let Some(p) = previous_seq {
                    let missed = m.h.seq.saturating_sub(p + 1).min(MAX_GAP_PREDICTIONS);
                    for _ in 0..missed {
                        ekf.predict(&input.u);
                    }
                    gap_predictions += missed;
                }
                previous_seq = Some(previous_seq.map_or(m.h.seq, |p| p.max(m.h.seq)));
                ekf.step(&input, &mut est);
                let mut out = EstimateMsg::default();
                out.x_hat.set(&est.x_hat);
                out.sigma.set(&est.sigma);
                last.0 = m.h.seq;
                last.1 = out.x_hat.v;
                if m.h.seq.is_multiple_of(decim) || m.h.is_last() {
                    let mut row = [0.0; W];
                    row[0] = m.h.seq as f64;
                    row[1..1 + N].copy_from_slice(est.x_hat.as_slice());
                    row[1 + N..1 + 2 * N].copy_from_slice(est.sigma.as_slice());
                    series.push(row);
                }
                out
            },
        )?;
        let mut header = vec!["seq".to_string()];
        header.extend((0..N).map(|i| format!("xhat{i}")));
        header.extend((0..N).map(|i| format!("sigma{i}")));
        series
            .write_csv(&s.out.join("ekf.csv"), &header, 1 + 2 * N)
            .map_err(|e| ServiceError::Failed(format!("write ekf.csv: {e}")))?;
        let extra = common::telemetry::merged(
            stats.report(Topic::Measurement),
            json!({
                "updates": ekf.update_count(),
                "skipped_updates": ekf.skipped_count(),
                "gap_predictions": gap_predictions,
                "last_seq": last.0,
                "x_hat_final": &last.1[..N],
                "core": placement.core,
                "realtime": common::stage::realtime(),
            }),
        );
        common::telemetry::write_report(&s.out, "ekf", started, &[&stats.delay], extra)
            .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
