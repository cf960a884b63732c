//! The controller process: `u = −(R⁻¹+S(x̂))BᵀPx̂` on every estimate, with gain sets hot-swapped
//! at tick boundaries (the per-tick path is `common::controller_tick::ControllerTick::tick`).

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use obsloop::scenario::{SizedScenario, WaitStrategy};
use obsloop::transport::Topic;
use serde_json::json;

use common::args::{ServiceError, Settings};
use common::controller_tick::ControllerTick;
use common::layout::Role;
use common::schedule::End;
use common::waiter::Outcome;

fn main() -> ExitCode {
    common::main::<Controller>()
}

struct Controller;

impl common::Service for Controller {
    const NAME: &'static str = "controller";

    fn run<const N: usize, const NU: usize, const M: usize>(
        s: &Settings,
        f: &SizedScenario<N, NU, M>,
    ) -> Result<(), ServiceError> {
        let started = SystemTime::now();
        let placement = common::stage::place(Role::Controller, s);
        let node = common::node::create(s.run_id(), "controller")?;
        let ctrl = common::stage::stages(s, f).controller;
        let mut tick = ControllerTick::new(
            &node,
            s.run_id(),
            ctrl,
            s.wait == WaitStrategy::Event,
            s.ticks,
            s.scenario.runtime.stale_after,
        )?;
        let mut waiter = common::stage::waiter(&node, s, Role::Controller, Topic::Estimate)?;
        let mut rss = common::telemetry::LoopRss::new(s.rate_hz, s.ticks);
        common::telemetry::announce_ready(&s.out, "controller", json!({}))
            .map_err(|e| ServiceError::Failed(format!("write ready file: {e}")))?;
        let mut end = End::LastTick;
        while !tick.finished {
            match waiter.wait(|| tick.estimates_ready()) {
                Outcome::Ready => {
                    if tick.tick()? > 0 {
                        waiter.saw(&tick.last);
                        rss.see(tick.last.seq);
                    }
                }
                Outcome::Idle => {
                    if tick.idle() {
                        end = End::RunOver;
                        break;
                    }
                }
                Outcome::Stop => {
                    end = End::Stop;
                    break;
                }
                Outcome::Silent => {
                    end = End::NeverStarted;
                    break;
                }
            }
        }
        rss.finish();
        let swaps: Vec<_> = tick
            .swaps
            .iter()
            .map(|r| json!({"version": r.version, "tick": r.tick, "latency_us": r.latency_ns as f64 / 1000.0}))
            .collect();
        let extra = common::telemetry::merged(
            rss.json(),
            json!({
                "received": tick.seq.received,
                "published": tick.processed,
                "gaps": tick.seq.lost,
                "out_of_order": tick.seq.out_of_order,
                "bad_estimates": tick.bad_estimates,
                "stale_estimates": tick.stale_estimates,
                "stale_episodes": tick.watch.episodes,
                "faults": common::telemetry::faults_json("estimate", &tick.watch),
                "gain_swaps": swaps,
                "gains_rejected": tick.rejected,
                "gain_version_final": tick.gain_version(),
                "gains_final": tick.gains().as_array().iter().map(|r| r.to_vec()).collect::<Vec<_>>(),
                "end": format!("{end:?}"),
                "core": placement.core,
                "realtime": common::stage::realtime(),
            }),
        );
        common::telemetry::write_report(
            &s.out,
            "controller",
            started,
            &[&tick.delay, &tick.swap],
            extra,
        )
        .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
