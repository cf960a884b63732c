//! The sensor process: `y_k = h(x_k) + v_k` on every plant state (`obsloop::sensor::Sensor`).

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use obsloop::scenario::SizedScenario;
use obsloop::transport::{StateMsg, Topic};
use serde_json::json;

use common::args::{ServiceError, Settings};
use common::layout::Role;
use common::passthrough::SensorRelay;

fn main() -> ExitCode {
    common::main::<Sensor>()
}

struct Sensor;

impl common::Service for Sensor {
    const NAME: &'static str = "sensor";

    fn run<const N: usize, const NU: usize, const M: usize>(
        s: &Settings,
        f: &SizedScenario<N, NU, M>,
    ) -> Result<(), ServiceError> {
        let started = SystemTime::now();
        let placement = common::stage::place(Role::Sensor, s);
        let node = common::node::create(s.run_id(), "sensor")?;
        let mut relay = SensorRelay::new(common::stage::stages(s, f).sensor);
        let stats = common::relay::run(
            &node,
            s,
            Role::Sensor,
            Topic::State,
            Topic::Measurement,
            "sensor",
            |m: &StateMsg| relay.on_state(m),
        )?;
        let extra = common::telemetry::merged(
            stats.report(Topic::State),
            json!({
                "invalid_readings": relay.sensor.invalid_count(),
                "core": placement.core,
                "realtime": common::stage::realtime(),
            }),
        );
        common::telemetry::write_report(&s.out, "sensor", started, &[&stats.delay], extra)
            .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
