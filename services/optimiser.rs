//! The optimiser process: computes a gain set offline and publishes it, versioned, on the run's
//! `gains` topic; the controller hot-swaps it. Runs until terminated, so a late-joining
//! controller still receives the set (the topic keeps the latest one).

#[path = "common/mod.rs"]
mod common;

use std::process::ExitCode;
use std::time::SystemTime;

use iceoryx2::port::update_connections::UpdateConnections;
use obsloop::gains::Gains;
use obsloop::scenario::SizedScenario;
use obsloop::transport::{
    GainsMsg, STATUS_IN_EFFECT, STATUS_PENDING, Topic, open_topic, read_gain_status,
};
use serde_json::json;

use common::args::{ServiceError, Settings, failed};
use common::clock::{now_ns, sleep_until_ns};
use common::signal::stop_requested;

fn main() -> ExitCode {
    common::main::<Optimiser>()
}

/// The gain set to publish: eq. `ModCost` minimised by `obsloop::optimiser` from the
/// scenario's `[optimiser]` start and box (offline: this process is not part of the loop). If
/// the optimisation fails, the `[optimiser] start` gains are published instead and the reason
/// is reported.
fn optimise<const N: usize, const NU: usize, const M: usize>(
    f: &SizedScenario<N, NU, M>,
) -> (Gains<NU>, String) {
    let opts = obsloop::optimiser::SynthesisOptions::default();
    match obsloop::optimiser::optimise_scenario(f, &opts, &mut |_| {}) {
        Ok(syn) => (
            syn.gains,
            format!(
                "optimised (J = {:.4}, J_lqr = {:.4})",
                syn.optimum.j, syn.lqr.j
            ),
        ),
        Err(e) => {
            eprintln!(
                "obsloop-optimiser: warning: optimisation failed ({e}); publishing optimiser.start"
            );
            (
                f.start_gains(),
                format!("optimiser.start (optimisation failed: {e})"),
            )
        }
    }
}

struct Optimiser;

impl common::Service for Optimiser {
    const NAME: &'static str = "optimiser";

    fn check(s: &Settings) -> Result<(), ServiceError> {
        if let Some(d) = s.args.gain_delay
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(ServiceError::Input(format!(
                "--gain-delay: must be a finite number of seconds >= 0, got {d}"
            )));
        }
        Ok(())
    }

    fn run<const N: usize, const NU: usize, const M: usize>(
        s: &Settings,
        f: &SizedScenario<N, NU, M>,
    ) -> Result<(), ServiceError> {
        let started = SystemTime::now();
        let node = common::node::create(s.run_id(), "optimiser")?;
        let publ = open_topic::<_, GainsMsg>(&node, s.run_id(), Topic::Gains)?
            .publisher_builder()
            .create()
            .map_err(failed("gains publisher"))?;
        common::telemetry::announce_ready(&s.out, "optimiser", json!({}))
            .map_err(|e| ServiceError::Failed(format!("write ready file: {e}")))?;
        let t_start = now_ns();
        let (gains, source) = optimise(f);
        let compute_ms = (now_ns() - t_start) as f64 * 1e-6;
        let delay = s.args.gain_delay.unwrap_or((0.3 * s.duration_s).min(0.5));
        sleep_until_ns(t_start + (delay * 1e9) as u64);
        if stop_requested() {
            return Ok(());
        }
        // The controller creates the status board; it is up once the loop runs.
        let version = loop {
            match read_gain_status(&node, s.run_id()) {
                Ok(st) => break st.max_seen_version + 1,
                Err(_) if !stop_requested() => sleep_until_ns(now_ns() + 20_000_000),
                Err(e) => return Err(e.into()),
            }
        };
        let k = gains.as_array();
        let mut msg = GainsMsg::from_lists(version, [&k[0], &k[1], &k[2], &k[3]])?;
        msg.t_pub_ns = now_ns();
        publ.send_copy(msg).map_err(failed("send gains"))?;
        eprintln!("obsloop-optimiser: published gain set v{version} ({source})");
        let rss_start_kib = common::telemetry::rss_kib();

        let mut outcome = json!(null);
        let mut last_poll = 0;
        while !stop_requested() {
            if now_ns() - last_poll > 20_000_000 {
                last_poll = now_ns();
                if let Ok(st) = read_gain_status(&node, s.run_id())
                    && st.version == version
                    && st.accepted != STATUS_PENDING
                {
                    outcome = json!({"accepted": st.accepted == STATUS_IN_EFFECT, "tick": st.tick, "latency_us": st.latency_ns as f64 / 1000.0, "reason": st.reason()});
                }
            }
            // A restarted controller's new subscriber gets the set from the topic's history,
            // which the publisher hands over when it next looks for new subscribers.
            let _ = publ.update_connections();
            sleep_until_ns(now_ns() + 5_000_000);
        }
        let extra = json!({
            "version": version,
            "source": source,
            "compute_ms": compute_ms,
            "gains": gains.to_table(),
            "outcome": outcome,
            "rss_start_kib": rss_start_kib,
            "rss_end_kib": common::telemetry::rss_kib(),
        });
        common::telemetry::write_report(&s.out, "optimiser", started, &[], extra)
            .map_err(|e| ServiceError::Failed(format!("write telemetry: {e}")))
    }
}
