//! The sensor process: `y_k = h(x_k) + v_k` on every plant state (`obsloop::sensor::Sensor`).

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use clap::Parser;
use obsloop::scenario::{Fixed, WithDims};
use obsloop::sensor::Reading;
use obsloop::stage::Stage;
use obsloop::transport::{FLAG_INVALID, MeasurementMsg, StateMsg, Topic};
use serde_json::json;

use common::args::{ServiceArgs, ServiceError, Settings};
use common::layout::Role;

fn main() -> ExitCode {
    common::exit_with("sensor", run())
}

fn run() -> Result<(), ServiceError> {
    common::signal::install();
    common::clock::set_timer_slack_1ns();
    let s = Settings::resolve(ServiceArgs::parse())?;
    s.scenario
        .with_dims(Main(&s))
        .map_err(|e| ServiceError::Input(e.to_string()))?
}

struct Main<'a>(&'a Settings);

impl WithDims for Main<'_> {
    type Output = Result<(), ServiceError>;
    fn run<const N: usize, const P: usize, const M: usize>(
        self,
        f: &Fixed<N, P, M>,
    ) -> Self::Output {
        let s = self.0;
        let started = SystemTime::now();
        let placement = common::stage::place(Role::Sensor, s);
        let node = common::node::create(s.run_id(), "sensor")?;
        let mut sensor = common::stage::stages(s, f).sensor;
        let mut reading = Reading::<M>::default();
        let stats = common::relay::run(
            &node,
            s,
            Role::Sensor,
            Topic::State,
            Topic::Measurement,
            "sensor",
            |m: &StateMsg| {
                let mut out = MeasurementMsg {
                    u_applied: m.u_applied,
                    ..MeasurementMsg::default()
                };
                match m.x.get::<N>() {
                    Some(x) => {
                        sensor.step(&x, &mut reading);
                        out.y.set(&reading.y);
                        if !reading.valid {
                            out.h.flags |= FLAG_INVALID;
                        }
                    }
                    None => out.h.flags |= FLAG_INVALID,
                }
                out
            },
        )?;
        let extra = json!({
            "received": stats.seq.received,
            "lost": stats.seq.lost,
            "out_of_order": stats.seq.out_of_order,
            "invalid_readings": sensor.invalid_count(),
            "end": format!("{:?}", stats.outcome),
            "core": placement.core,
            "realtime": common::stage::realtime(),
        });
        common::telemetry::write_report(&s.out, "sensor", started, &[&stats.delay], extra)
            .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
