//! The optimiser process: computes a gain set offline and publishes it, versioned, on the run's
//! `gains` topic; the controller hot-swaps it. Runs until terminated, so a late-joining
//! controller still receives the set (the topic keeps the latest one).

use iceoryx2::port::update_connections::UpdateConnections;

use crate::error::Error;
use crate::gains::Gains;
use crate::scenario::SizedScenario;

use super::Process;
use super::clock::{now_ns, sleep_until_ns};
use super::gain_status::read_gain_status;
use super::msg::{GainOutcome, GainsMsg};
use super::report::{Detail, GainOutcomeReport, OptimiserReport, ProcessReport};
use super::settings::Settings;
use super::signal::stop_requested;
use super::telemetry::{announce_ready, rss_kib, write_report};
use super::topics::{Topic, open_topic};

/// The gain set to publish: eq. `ModCost` minimised from the scenario's `[optimiser]` start and
/// box. If the optimisation fails, the `[optimiser] start` gains are published instead and the
/// reason is reported.
fn optimise<const N: usize, const NU: usize, const M: usize>(
    f: &SizedScenario<N, NU, M>,
) -> (Gains<NU>, String) {
    let opts = crate::optimiser::SynthesisOptions::default();
    match crate::optimiser::optimise_scenario(f, &opts, &mut |_| {}) {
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

/// The next free version: one above the highest the controller has seen (its board is up once
/// the loop runs). `None` on a stop request.
fn next_version(
    node: &iceoryx2::node::Node<super::Ipc>,
    run_id: &str,
) -> Result<Option<u64>, Error> {
    loop {
        match read_gain_status(node, run_id) {
            Ok(st) => return Ok(Some(st.max_seen_version + 1)),
            Err(_) if !stop_requested() => sleep_until_ns(now_ns() + 20_000_000),
            Err(_) => return Ok(None),
        }
    }
}

pub fn run<const N: usize, const NU: usize, const M: usize>(
    s: &Settings,
    f: &SizedScenario<N, NU, M>,
) -> Result<(), Error> {
    let started = std::time::SystemTime::now();
    let node = super::node::create(s.run_id(), Process::Optimiser.name())?;
    let publ = open_topic::<_, GainsMsg>(&node, s.run_id(), Topic::Gains)?
        .publisher_builder()
        .create()
        .map_err(Error::failed("gains publisher"))?;
    announce_ready(&s.out, Process::Optimiser, Default::default())
        .map_err(|e| Error::Failed(format!("write ready file: {e}")))?;
    let t_start = now_ns();
    let (gains, source) = optimise(f);
    let compute_ms = (now_ns() - t_start) as f64 * 1e-6;
    sleep_until_ns(t_start + (s.gain_delay_s() * 1e9) as u64);
    if stop_requested() {
        return Ok(());
    }
    let Some(version) = next_version(&node, s.run_id())? else {
        return Ok(());
    };
    let k = gains.as_array();
    let mut msg = GainsMsg::from_lists(version, [&k[0], &k[1], &k[2], &k[3]])?;
    msg.t_pub_ns = now_ns();
    publ.send_copy(msg).map_err(Error::failed("send gains"))?;
    eprintln!("obsloop-optimiser: published gain set v{version} ({source})");
    let rss_start_kib = rss_kib();

    let mut outcome = None;
    let mut last_poll = 0;
    while !stop_requested() {
        if now_ns() - last_poll > 20_000_000 {
            last_poll = now_ns();
            if let Ok(st) = read_gain_status(&node, s.run_id())
                && st.version == version
                && st.outcome() != Some(GainOutcome::Pending)
            {
                outcome = Some(GainOutcomeReport {
                    accepted: st.outcome() == Some(GainOutcome::InEffect),
                    tick: st.tick,
                    latency_us: st.latency_ns as f64 / 1000.0,
                    reason: st.reason().to_string(),
                });
            }
        }
        // A restarted controller's new subscriber gets the set from the topic's history,
        // which the publisher hands over when it next looks for new subscribers.
        let _ = publ.update_connections();
        sleep_until_ns(now_ns() + 5_000_000);
    }
    let report = ProcessReport {
        name: Process::Optimiser,
        pid: std::process::id(),
        histograms: Default::default(),
        counters: None,
        faults: Vec::new(),
        end: None,
        rss_start_kib: Some(rss_start_kib),
        rss_end_kib: Some(rss_kib()),
        core: None,
        realtime: false,
        detail: Detail::Optimiser(OptimiserReport {
            version,
            source,
            compute_ms,
            gains: gains.to_table(),
            outcome,
        }),
    };
    write_report(&s.out, started, &[], report)
        .map_err(|e| Error::Failed(format!("write telemetry: {e}")))
}
