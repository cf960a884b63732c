//! The plant process: paces the loop. Each tick `k` at `t0 + k·T` (absolute `clock_nanosleep`,
//! 1 ns timer slack, a short spin for the last microseconds) it takes the newest control with
//! `seq ≤ k−1` (a deadline miss if `u_{k−1}` itself has not arrived), advances `x` one period
//! with it held (`obsloop::plant::Plant`, exact zero-order hold) and publishes `x_k`.
//!
//! Safe action: when the newest control is more than `stale_after` ticks old (controller or a
//! stage before it down), the plant holds zero input until a fresh control arrives, and logs the
//! episode. It never waits for the controller: the tick schedule is the only thing it follows.

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use iceoryx2::prelude::*;
use nalgebra::SVector;
use obsloop::fault::Watchdog;
use obsloop::scenario::{SizedScenario, WaitStrategy};
use obsloop::stage::Stage;
use obsloop::transport::{
    ControlMsg, EstimateMsg, MAX_DIM, MeasurementMsg, StateMsg, Topic, open_event, open_topic,
};
use serde_json::json;

use common::args::{ServiceError, Settings, failed};
use common::clock::{now_ns, sleep_until_ns, wait_until_ns};
use common::layout::{Role, leads_ns};
use common::relay::SeqCheck;
use common::signal::stop_requested;
use common::telemetry::{Hist, Series, decimation};

/// Time-series row: seq, t (s), x (MAX_DIM), u (MAX_DIM), gain version.
const W: usize = 3 + 2 * MAX_DIM;
/// The last states kept for the final estimate-error comparison.
const TAIL: usize = 64;
/// How long the plant waits for all downstream processes to connect.
const CONNECT_TIMEOUT_NS: u64 = 30_000_000_000;

fn main() -> ExitCode {
    common::main::<Plant>()
}

struct Plant;

impl common::Service for Plant {
    const NAME: &'static str = "plant";

    fn run<const N: usize, const NU: usize, const M: usize>(
        s: &Settings,
        f: &SizedScenario<N, NU, M>,
    ) -> Result<(), ServiceError> {
        let started = SystemTime::now();
        let placement = common::stage::place(Role::Plant, s);
        let node = common::node::create(s.run_id(), "plant")?;
        let run_id = s.run_id();
        let state_f = open_topic::<_, StateMsg>(&node, run_id, Topic::State)?;
        let meas_f = open_topic::<_, MeasurementMsg>(&node, run_id, Topic::Measurement)?;
        let est_f = open_topic::<_, EstimateMsg>(&node, run_id, Topic::Estimate)?;
        let ctl_f = open_topic::<_, ControlMsg>(&node, run_id, Topic::Control)?;
        let publ = state_f
            .publisher_builder()
            .create()
            .map_err(failed("state publisher"))?;
        let controls = ctl_f
            .subscriber_builder()
            .create()
            .map_err(failed("control subscriber"))?;
        let notifier = match s.wait {
            WaitStrategy::Event => Some(
                open_event(&node, run_id, Topic::State)?
                    .notifier_builder()
                    .create()
                    .map_err(failed("notifier"))?,
            ),
            _ => None,
        };

        // Start only once the whole chain is connected: nothing published before is lost.
        let t_connect = now_ns();
        loop {
            let ready = state_f.dynamic_config().number_of_subscribers() >= 1
                && meas_f.dynamic_config().number_of_publishers() >= 1
                && meas_f.dynamic_config().number_of_subscribers() >= 1
                && est_f.dynamic_config().number_of_publishers() >= 1
                && est_f.dynamic_config().number_of_subscribers() >= 1
                && ctl_f.dynamic_config().number_of_publishers() >= 1;
            if ready {
                break;
            }
            if stop_requested() {
                return Ok(());
            }
            if now_ns() - t_connect > CONNECT_TIMEOUT_NS {
                return Err(ServiceError::Failed(
                    "sensor, ekf and controller did not all connect within 30 s".into(),
                ));
            }
            sleep_until_ns(now_ns() + 1_000_000);
        }

        let mut plant = common::stage::stages(s, f).plant;
        let period = s.period_ns;
        let (lead, _) = leads_ns(period);
        let decim = decimation(s.ticks);
        let mut series = Series::<W>::with_capacity((s.ticks / decim + 2) as usize);
        let mut tail = [(u64::MAX, [0.0; MAX_DIM]); TAIL];
        let mut wake = Hist::new("wake");
        let mut e2e = Hist::new("e2e");
        let mut seq = SeqCheck::default();
        let (mut misses, mut late, mut gain_version) = (0u64, 0u64, 0u64);
        let mut version_changes: Vec<(u64, u64)> = Vec::with_capacity(64);
        let mut x = SVector::<f64, N>::zeros();
        let mut u = SVector::<f64, NU>::zeros();
        let mut applied_seq: Option<u64> = None;
        let (mut zero_input_ticks, mut stale_controls) = (0u64, 0u64);
        let mut watch = Watchdog::new(s.scenario.runtime.stale_after);
        let mut seen_version = 0u64;
        // A control is applied if it is the newest for a past tick and not stale itself.
        let mut on_control = |c: &ControlMsg,
                              k: u64,
                              u: &mut SVector<f64, NU>,
                              gv: &mut u64,
                              got: &mut bool,
                              watch: &mut Watchdog| {
            seq.see(c.h.seq);
            e2e.record_between(c.h.t_sample_ns, c.h.t_pub_ns);
            if c.h.seq < k && applied_seq.is_none_or(|a| c.h.seq > a) {
                if watch.is_stale(c.h.seq, k) {
                    stale_controls += 1;
                } else {
                    if let Some(v) = c.u.get::<NU>() {
                        *u = v;
                    }
                    applied_seq = Some(c.h.seq);
                    watch.fresh(c.h.seq, k, now_ns());
                    *gv = c.gain_version;
                }
            }
            // Version changes as received, in control order, applied or not.
            if c.gain_version != seen_version {
                seen_version = c.gain_version;
                if version_changes.len() < version_changes.capacity() {
                    version_changes.push((c.gain_version, c.h.seq));
                }
            }
            if c.h.seq + 1 == k {
                *got = true;
            } else if c.h.seq + 1 < k {
                late += 1;
            }
        };

        let t0 = (now_ns() + 20_000_000) / 1_000_000 * 1_000_000;
        let mut rss = common::telemetry::LoopRss::new(s.rate_hz, s.ticks);
        common::telemetry::announce_ready(
            &s.out,
            "plant",
            json!({"t0_ns": t0, "period_ns": period, "ticks": s.ticks}),
        )
        .map_err(|e| ServiceError::Failed(format!("write ready file: {e}")))?;
        let mut ticks_done = 0;
        for k in 0..s.ticks {
            if stop_requested() {
                break;
            }
            let tk = t0 + k * period;
            wait_until_ns(tk, lead);
            let now = now_ns();
            wake.record_between(tk, now);
            let mut got = false;
            while let Some(sample) = controls.receive().map_err(failed("receive control"))? {
                let c = *sample.payload();
                drop(sample);
                on_control(&c, k, &mut u, &mut gain_version, &mut got, &mut watch);
            }
            if k > 0 && !got {
                misses += 1;
            }
            watch.check(k, now);
            let u_applied = if watch.stale() {
                zero_input_ticks += 1;
                SVector::zeros()
            } else {
                u
            };
            plant.step(&u_applied, &mut x);
            let mut msg = StateMsg::for_tick(k, s.ticks, (tk, now_ns(), period), &x, &u_applied);
            msg.h.t_pub_ns = now_ns();
            publ.loan_uninit()
                .map_err(failed("loan state"))?
                .write_payload(msg)
                .send()
                .map_err(failed("send state"))?;
            if let Some(n) = &notifier {
                let _ = n.notify();
            }
            tail[(k as usize) % TAIL] = (k, msg.x.v);
            if k.is_multiple_of(decim) || k + 1 == s.ticks {
                let mut row = [0.0; W];
                row[0] = k as f64;
                row[1] = (tk - t0) as f64 * 1e-9;
                row[2..2 + N].copy_from_slice(x.as_slice());
                row[2 + N..2 + N + NU].copy_from_slice(u_applied.as_slice());
                row[2 + N + NU] = gain_version as f64;
                series.push(row);
            }
            rss.see(k);
            ticks_done = k + 1;
        }
        // The last tick's control has no next tick to meet; wait briefly to measure it.
        let t_end = now_ns() + (5 * period).max(20_000_000);
        let mut got_last = false;
        while now_ns() < t_end && !got_last && !stop_requested() {
            while let Some(sample) = controls.receive().map_err(failed("receive control"))? {
                let c = *sample.payload();
                drop(sample);
                let mut got = false;
                on_control(
                    &c,
                    ticks_done,
                    &mut u,
                    &mut gain_version,
                    &mut got,
                    &mut watch,
                );
                got_last |= got;
            }
            sleep_until_ns(now_ns() + 100_000);
        }

        rss.finish();
        let mut header = vec!["seq".to_string(), "t_s".to_string()];
        header.extend((0..N).map(|i| format!("x{i}")));
        header.extend((0..NU).map(|i| format!("u{i}")));
        header.push("gain_version".into());
        series
            .write_csv(&s.out.join("plant.csv"), &header, 3 + N + NU)
            .map_err(|e| ServiceError::Failed(format!("write plant.csv: {e}")))?;
        let tail: Vec<_> = tail
            .iter()
            .filter(|(k, _)| *k != u64::MAX)
            .map(|(k, v)| json!({"seq": k, "x": &v[..N]}))
            .collect();
        let extra = common::telemetry::merged(
            rss.json(),
            json!({
                "ticks": ticks_done,
                "ticks_planned": s.ticks,
                "rate_hz": s.rate_hz,
                "wait": s.wait.as_str(),
                "deadline_misses": misses,
                "late_controls": late,
                "gaps": seq.lost,
                "out_of_order": seq.out_of_order,
                "received": seq.received,
                // Every tick publishes its state once (a failed send ends the process).
                "published": ticks_done,
                "stale_controls": stale_controls,
                "zero_input_ticks": zero_input_ticks,
                "stale_episodes": watch.episodes,
                "faults": common::telemetry::faults_json("control", &watch),
                "last_control_received": got_last,
                "gain_version_final": gain_version,
                "gain_version_changes": version_changes.iter().map(|(v, t)| json!({"version": v, "tick": t})).collect::<Vec<_>>(),
                "state_final": x.as_slice(),
                "state_tail": tail,
                "interrupted": stop_requested(),
                "core": placement.core,
                "realtime": common::stage::realtime(),
            }),
        );
        common::telemetry::write_report(&s.out, "plant", started, &[&wake, &e2e], extra)
            .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
