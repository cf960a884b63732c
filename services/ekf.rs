//! The EKF process: predict with the applied control, update with `y_k`, publish `x̂_k`
//! (`obsloop::ekf::Ekf` through `common::passthrough::EkfRelay`).

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use obsloop::scenario::SizedScenario;
use obsloop::transport::{MeasurementMsg, Topic};
use serde_json::json;

use common::args::{ServiceError, Settings};
use common::layout::Role;
use common::passthrough::EkfRelay;

fn main() -> ExitCode {
    common::main::<Ekf>()
}

struct Ekf;

impl common::Service for Ekf {
    const NAME: &'static str = "ekf";

    fn run<const N: usize, const NU: usize, const M: usize>(
        s: &Settings,
        f: &SizedScenario<N, NU, M>,
    ) -> Result<(), ServiceError> {
        let started = SystemTime::now();
        let placement = common::stage::place(Role::Ekf, s);
        let node = common::node::create(s.run_id(), "ekf")?;
        let mut relay = EkfRelay::new(common::stage::stages(s, f).ekf, s.ticks);
        let stats = common::relay::run(
            &node,
            s,
            Role::Ekf,
            Topic::Measurement,
            Topic::Estimate,
            "ekf",
            |m: &MeasurementMsg| relay.on_measurement(m),
        )?;
        let mut header = vec!["seq".to_string()];
        header.extend((0..N).map(|i| format!("xhat{i}")));
        header.extend((0..N).map(|i| format!("sigma{i}")));
        relay
            .series
            .write_csv(&s.out.join("ekf.csv"), &header, 1 + 2 * N)
            .map_err(|e| ServiceError::Failed(format!("write ekf.csv: {e}")))?;
        let extra = common::telemetry::merged(
            stats.report(Topic::Measurement),
            json!({
                "updates": relay.ekf.update_count(),
                "skipped_updates": relay.ekf.skipped_count(),
                "gap_predictions": relay.gap_predictions,
                "last_seq": relay.last.0,
                "x_hat_final": &relay.last.1[..N],
                "core": placement.core,
                "realtime": common::stage::realtime(),
            }),
        );
        common::telemetry::write_report(&s.out, "ekf", started, &[&stats.delay], extra)
            .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
