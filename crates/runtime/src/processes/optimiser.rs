//! The optimiser process: computes a gain set offline and publishes it, versioned, on the run's
//! `gains` topic; the controller hot-swaps it. Runs until terminated, so a late-joining
//! controller still receives the set (the topic keeps the latest one).
//!
//! In receding mode (`optimiser.mode = "receding"`) it then re-plans every
//! `optimiser.replan_period` from the EKF's latest estimate ([`Replanner`]; the maths is
//! [`obsloop_core::optimiser::receding::replan`]) and publishes the result through the same path when
//! it is better by `optimiser.margin`. It is its own process and only ever reads the estimate
//! topic, whose queue overwrites its oldest sample when full, so a slow replan never holds up
//! the loop.

use std::collections::VecDeque;
use std::time::Duration;

use nalgebra::{DefaultAllocator, Dim, OVector};

use obsloop_core::dims::{Alloc, InputDim};

use obsloop_core::error::Error;
use obsloop_core::gains::Gains;
use obsloop_core::measurement::Measurement;
use obsloop_core::optimiser::SynthesisOptions;
use obsloop_core::optimiser::receding::{replan, stop};
use obsloop_core::scenario::{OptimiserMode, Receding, SizedScenario};

use crate::observe::report::{
    Detail, GainOutcomeReport, MAX_REPLAN_RECORDS, OptimiserReport, RecedingReport, ReplanCounts,
    ReplanOutcome, ReplanRecord, SkipReason,
};
use crate::processes::side::{self, SideProcess};
use crate::settings::Settings;
use crate::sys::clock::{now_ns, sleep_until_ns};
use crate::sys::poll::poll_for;
use crate::sys::signal::stop_requested;
use crate::transport::gain_status::next_version;
use crate::transport::gains_client::GainsClient;
use crate::transport::pool_rc::Ipc;
use crate::transport::ports::Input;
use crate::wire::msg::{EstimateMsg, GainOutcome, GainsMsg, TelemetryMsg};
use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// Synthesis settings beside the loop: one thread, so the stages keep the other cores.
fn loop_side_options() -> SynthesisOptions {
    SynthesisOptions {
        threads: 1,
        ..SynthesisOptions::default()
    }
}

/// Share of the replan period the searches may use: the verdict's evaluation of the result and
/// the publication follow them, and a search overruns its deadline by up to one iteration.
const REPLAN_SEARCH_SHARE: f64 = 0.7;

/// The gain set to publish: eq. `ModCost` minimised from the scenario's `[optimiser]` start and
/// box. If the optimisation fails, the `[optimiser] start` gains are published instead and the
/// reason is reported. The third value is the set's Theorem 1 margin (NaN for the fallback).
fn optimise<N: Dim, NU: InputDim, M: Dim>(f: &SizedScenario<N, NU, M>) -> (Gains<NU>, String, f64)
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let opts = loop_side_options();
    match obsloop_core::optimiser::optimise_scenario(f, &opts, &mut |_| {}) {
        Ok(syn) => (
            syn.gains,
            format!(
                "optimised (J = {:.4}, J_lqr = {:.4})",
                syn.optimum.j, syn.lqr.j
            ),
            syn.optimum.theorem1_margin,
        ),
        Err(e) => {
            eprintln!(
                "obsloop-optimiser: warning: optimisation failed ({e}); publishing optimiser.start"
            );
            (
                f.start_gains(),
                format!("optimiser.start (optimisation failed: {e})"),
                f64::NAN,
            )
        }
    }
}

/// Runs `work`, ending the process (exit 0) if a stop is requested meanwhile: the synthesis
/// cannot be interrupted, it may outlast the run (minutes at n = 32), and nothing is published
/// before it ends, so there is nothing to lose.
fn exit_on_stop_while<T>(work: impl FnOnce() -> T) -> T {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let done = Arc::new(AtomicBool::new(false));
    let flag = done.clone();
    let watcher = std::thread::spawn(move || {
        while !flag.load(Ordering::Relaxed) {
            if stop_requested() {
                eprintln!("obsloop-optimiser: stopped while optimising; nothing was published");
                std::process::exit(0);
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    });
    let out = work();
    done.store(true, Ordering::Relaxed);
    let _ = watcher.join();
    out
}

/// The next free version: one above the highest the controller has seen, once its board is up
/// (the controller creates it as it starts). `None` on a stop request meanwhile; an error if
/// the board is not up within the run's connect timeout, or no version can exceed it.
fn first_version(
    node: &iceoryx2::node::Node<Ipc>,
    s: &Settings,
    gains: &GainsClient,
) -> Result<Option<u64>, Error> {
    let timeout = Duration::from_nanos(s.connect_timeout_ns());
    let found = poll_for(timeout, Duration::from_millis(20), || {
        match gains.status(node) {
            Ok(st) => Some(next_version(s.run_id(), st.max_seen_version).map(Some)),
            Err(_) if stop_requested() => Some(Ok(None)),
            Err(_) => None,
        }
    });
    found.unwrap_or_else(|| {
        Err(Error::Failed(format!(
            "the controller's gain board was not up within {:.0} s (the run's connect timeout)",
            timeout.as_secs_f64()
        )))
    })
}

/// Sends gain set `gains` as `version`, stamped with its publication time.
fn send_gains<NU: InputDim>(
    client: &GainsClient,
    version: u64,
    gains: &Gains<NU>,
) -> Result<(), Error>
where
    DefaultAllocator:
        nalgebra::allocator::Allocator<NU> + nalgebra::allocator::Allocator<nalgebra::U4, NU>,
{
    let k = gains.as_array();
    let k = [0, 1, 2, 3].map(|j| k[j].as_slice());
    client.publish(
        GainsMsg::from_lists(version, [k[0], k[1], k[2], k[3]])?,
        version,
    )
}

/// The optimiser's whole run: its first gain set (optimised, or the scenario's start) after
/// the gain delay, then, until it is stopped, that set's outcome, receding mode's replans and
/// the `gains` topic's new subscribers ([`Optimiser`], driven by [`side::run_beside`]).
pub fn run<N: Dim, NU: InputDim, M: Dim>(
    s: &Settings,
    f: &SizedScenario<N, NU, M>,
) -> Result<(), Error>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let started = std::time::SystemTime::now();
    // Every set it proposes (the first and each replan) within the loop's sampled-data bound.
    let clipped = obsloop_core::admission::clipped_to_rate(f, s.rate_hz);
    let f = &clipped;
    let node = crate::transport::node::create(s.run_id(), Process::Optimiser.name())?;
    let publ = GainsClient::open(&node, s.run_id())?;
    // Subscribed before the loop starts, so the first estimates are not missed.
    let replanner = match f.optimiser.mode {
        OptimiserMode::Receding(r) => Some(Replanner::<N, NU>::new(&node, s, r)?),
        OptimiserMode::Once => None,
    };
    side::run_beside(&node, s, Process::Optimiser, started, || {
        Optimiser::first_set(&node, s, f, publ, replanner)
    })
}

/// How often the optimiser polls: the first set's outcome, receding mode's replans, the
/// `gains` topic's new subscribers.
const POLL_NS: u64 = 5_000_000;

/// The optimiser once its first set is out: the side process [`side::drive`] runs.
struct Optimiser<'a, N: Dim, NU: InputDim, M: Dim>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    node: &'a iceoryx2::node::Node<Ipc>,
    f: &'a SizedScenario<N, NU, M>,
    publ: GainsClient,
    replanner: Option<Replanner<N, NU>>,
    /// The first set, as published.
    gains: Gains<NU>,
    version: u64,
    /// Where it came from (optimised, or the fallback and why).
    source: String,
    compute_ms: f64,
    /// Its Theorem 1 margin (NaN for the fallback).
    margin: f64,
    /// Its outcome, once the controller's board has one.
    outcome: Option<GainOutcomeReport>,
    /// When the board was last read.
    last_poll_ns: u64,
}

impl<'a, N: Dim, NU: InputDim, M: Dim> Optimiser<'a, N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// Computes the first set and publishes it after the gain delay, as the next free version;
    /// `None` on a stop request meanwhile (nothing to report).
    fn first_set(
        node: &'a iceoryx2::node::Node<Ipc>,
        s: &'a Settings,
        f: &'a SizedScenario<N, NU, M>,
        publ: GainsClient,
        mut replanner: Option<Replanner<N, NU>>,
    ) -> Result<Option<Self>, Error> {
        let t_start = now_ns();
        let (gains, source, margin) = exit_on_stop_while(|| optimise(f));
        let compute_ms = (now_ns() - t_start) as f64 * 1e-6;
        sleep_until_ns(t_start + (s.gain_delay_s() * 1e9) as u64);
        if stop_requested() {
            return Ok(None);
        }
        let Some(version) = first_version(node, s, &publ)? else {
            return Ok(None);
        };
        send_gains(&publ, version, &gains)?;
        eprintln!("obsloop-optimiser: published gain set v{version} ({source})");
        if let Some(r) = &mut replanner {
            r.start(now_ns(), gains.clone(), version);
        }
        Ok(Some(Self {
            node,
            f,
            publ,
            replanner,
            gains,
            version,
            source,
            compute_ms,
            margin,
            outcome: None,
            last_poll_ns: 0,
        }))
    }
}

impl<N: Dim, NU: InputDim, M: Dim> SideProcess for Optimiser<'_, N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    type Report = Detail;
    const POLL: Duration = Duration::from_nanos(POLL_NS);

    fn poll(&mut self) -> Result<(), Error> {
        // Until the first set's outcome is known: opening the board is file-system work in
        // the kernel, on the loop's cores.
        if self.outcome.is_none() && now_ns() - self.last_poll_ns > 20_000_000 {
            self.last_poll_ns = now_ns();
            if let Some(st) = self.publ.verdict(self.node, self.version) {
                self.outcome = Some(GainOutcomeReport {
                    accepted: st.outcome() == Some(GainOutcome::InEffect),
                    tick: st.tick,
                    latency_us: st.latency_ns as f64 / 1000.0,
                    reason: st.reason().to_string(),
                });
            }
        }
        if let Some(r) = &mut self.replanner {
            r.poll(self.node, self.f, &self.publ)?;
        }
        // A restarted controller's new subscriber gets the set from the topic's history,
        // which the publisher hands over when it next looks for new subscribers.
        self.publ.update_connections();
        Ok(())
    }

    /// It has no ticks: one sample per telemetry period, `tick` 0.
    fn telemetry(&self) -> TelemetryMsg {
        TelemetryMsg {
            gain_version: self.version,
            theorem1_margin: self.margin,
            ..TelemetryMsg::default()
        }
    }

    fn report(self) -> Detail {
        Detail::Optimiser(OptimiserReport {
            version: self.version,
            source: self.source,
            compute_ms: self.compute_ms,
            gains: self.gains.to_table(),
            outcome: self.outcome,
            receding: self.replanner.map(Replanner::report),
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Receding mode.

/// The replan schedule: slot `i` is due at `first_ns + i·period_ns`. A slot whose due time
/// passes while the one before it still runs is skipped (late), not queued: a replan queued
/// behind an overrun would start from an estimate older than its period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slots {
    first_ns: u64,
    period_ns: u64,
    next: u64,
}

impl Slots {
    /// Slots every `period_ns` (at least 1) from `first_ns` (CLOCK_MONOTONIC ns).
    pub fn new(first_ns: u64, period_ns: u64) -> Self {
        Self {
            first_ns,
            period_ns: period_ns.max(1),
            next: 0,
        }
    }

    /// When the next slot is due.
    pub fn due_ns(&self) -> u64 {
        self.first_ns + self.next * self.period_ns
    }

    /// The due slot ran and ended at `end_ns`: moves on to the first slot due at or after
    /// `end_ns` and returns the due times of those passed over (late).
    pub fn finish(&mut self, end_ns: u64) -> Vec<u64> {
        self.next += 1;
        let mut late = Vec::new();
        while self.due_ns() < end_ns {
            late.push(self.due_ns());
            self.next += 1;
        }
        late
    }
}

/// The newest estimate on the `estimate` topic.
struct EstimateTap {
    sub: Input<EstimateMsg>,
    latest: Option<EstimateMsg>,
    /// The tick of the estimate the previous replan started from.
    used_seq: Option<u64>,
}

impl EstimateTap {
    fn open(node: &iceoryx2::node::Node<Ipc>, run_id: &str) -> Result<Self, Error> {
        Ok(Self {
            sub: Input::open(node, run_id, Topic::Estimate, "estimate")?,
            latest: None,
            used_seq: None,
        })
    }

    /// Takes every queued sample and keeps the newest.
    fn drain(&mut self) -> Result<(), Error> {
        let latest = &mut self.latest;
        self.sub
            .drain(|m| {
                if latest.is_none_or(|l| m.h.seq >= l.h.seq) {
                    *latest = Some(m);
                }
            })
            .map(drop)
    }

    /// The newest estimate not used before, as a state of `N` finite values, if the stop
    /// rules of `r` let a replan start from it (`valid`: whether the measurement is defined
    /// there); or why not. Either way it counts as used.
    fn take<N: Dim>(
        &mut self,
        n: N,
        r: &Receding,
        valid: impl Fn(&OVector<f64, N>) -> bool,
    ) -> Result<(u64, OVector<f64, N>), SkipReason>
    where
        DefaultAllocator: nalgebra::allocator::Allocator<N>,
    {
        let m = self
            .latest
            .filter(|m| self.used_seq.is_none_or(|u| m.h.seq > u))
            .ok_or(SkipReason::NoEstimate)?;
        self.used_seq = Some(m.h.seq);
        let (x, sigma) = match (m.x_hat.get(n), m.sigma.get(n)) {
            (Some(x), Some(s)) if x.iter().chain(s.iter()).all(|v| v.is_finite()) => (x, s),
            _ => return Err(SkipReason::NonFiniteEstimate),
        };
        match stop(&x, &sigma, m.obs_lambda_min_rel, valid(&x), r) {
            Some(why) => Err(why.into()),
            None => Ok((m.h.seq, x)),
        }
    }
}

/// Receding mode's state: the schedule, the gains in force and the records.
struct Replanner<N: Dim, NU: InputDim>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    r: Receding,
    tap: EstimateTap,
    /// `None` until the first set is out.
    slots: Option<Slots>,
    /// The last set this process published: the warm start and the set to beat.
    in_force: Option<(u64, Gains<NU>)>,
    counts: ReplanCounts,
    records: VecDeque<ReplanRecord>,
    dropped: u64,
    states: std::marker::PhantomData<fn() -> N>,
}

impl<N: Dim, NU: InputDim> Replanner<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    fn new(node: &iceoryx2::node::Node<Ipc>, s: &Settings, r: Receding) -> Result<Self, Error> {
        Ok(Self {
            r,
            tap: EstimateTap::open(node, s.run_id())?,
            slots: None,
            in_force: None,
            counts: ReplanCounts::default(),
            records: VecDeque::with_capacity(MAX_REPLAN_RECORDS),
            dropped: 0,
            states: std::marker::PhantomData,
        })
    }

    /// The first set (`version`) went out at `now_ns`: the first replan is one period later.
    fn start(&mut self, now_ns: u64, gains: Gains<NU>, version: u64) {
        self.in_force = Some((version, gains));
        self.slots = Some(Slots::new(
            now_ns + (self.r.replan_period * 1e9) as u64,
            (self.r.replan_period * 1e9) as u64,
        ));
    }

    /// Keeps the estimate current; runs the due slot, if any, and skips those it overran.
    fn poll<M: Dim>(
        &mut self,
        node: &iceoryx2::node::Node<Ipc>,
        f: &SizedScenario<N, NU, M>,
        publ: &GainsClient,
    ) -> Result<(), Error>
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        self.tap.drain()?;
        let Some(due) = self.slots.map(|sl| sl.due_ns()) else {
            return Ok(());
        };
        if now_ns() < due {
            return Ok(());
        }
        let rec = self.run_slot(node, f, publ);
        self.record(rec);
        let late = self.slots.as_mut().map(|sl| sl.finish(now_ns()));
        for t_ns in late.unwrap_or_default() {
            self.record(skipped(t_ns, SkipReason::Late, None));
        }
        Ok(())
    }

    /// One replan from the newest estimate.
    fn run_slot<M: Dim>(
        &mut self,
        node: &iceoryx2::node::Node<Ipc>,
        f: &SizedScenario<N, NU, M>,
        publ: &GainsClient,
    ) -> ReplanRecord
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let t0 = now_ns();
        let valid = |x: &OVector<f64, N>| f.model.is_valid(x);
        let (seq, x_hat) = match self.tap.take(f.lqr.n(), &self.r, valid) {
            Ok(v) => v,
            Err(reason) => return skipped(t0, reason, self.tap.used_seq),
        };
        let in_force = self
            .in_force
            .as_ref()
            .map_or_else(|| f.gains.clone(), |(_, g)| g.clone());
        let period_ms = self.r.replan_period * 1e3;
        let opts = SynthesisOptions {
            deadline: Some(
                std::time::Instant::now()
                    + std::time::Duration::from_secs_f64(
                        self.r.replan_period * REPLAN_SEARCH_SHARE,
                    ),
            ),
            ..loop_side_options()
        };
        let result = replan(f, x_hat, &in_force, &self.r, &opts);
        let cut_short = result.as_ref().is_ok_and(|p| p.cut_short);
        let elapsed_ms = now_ns().saturating_sub(t0) as f64 * 1e-6;
        let (j_before, j_after, gains, outcome) = match result {
            Ok(p) if elapsed_ms > period_ms => (
                Some(p.j_before),
                Some(p.j_after),
                None,
                ReplanOutcome::Failed {
                    reason: format!(
                        "finished after its period ({elapsed_ms:.0} ms > {period_ms:.0} ms): \
                         not published"
                    ),
                },
            ),
            Err(e) => (
                None,
                None,
                None,
                ReplanOutcome::Failed {
                    reason: e.to_string(),
                },
            ),
            Ok(p) if !p.better => (
                Some(p.j_before),
                Some(p.j_after),
                None,
                ReplanOutcome::NotBetter,
            ),
            Ok(p) => {
                let table = p.gains.to_table();
                let outcome = self.publish(node, publ, p.gains);
                let sent = matches!(outcome, ReplanOutcome::Published { .. });
                let gains = sent.then_some(table);
                (Some(p.j_before), Some(p.j_after), gains, outcome)
            }
        };
        ReplanRecord {
            t_ns: t0,
            start_s: None,
            duration_ms: now_ns().saturating_sub(t0) as f64 * 1e-6,
            period_ms,
            cut_short,
            estimate_seq: Some(seq),
            j_before,
            j_after,
            gains,
            outcome,
        }
    }

    /// Publishes a replan's gains as the next free version (above the controller's highest
    /// seen and above this process's last).
    fn publish(
        &mut self,
        node: &iceoryx2::node::Node<Ipc>,
        publ: &GainsClient,
        gains: Gains<NU>,
    ) -> ReplanOutcome {
        let failed = |reason: String| ReplanOutcome::Failed { reason };
        if stop_requested() {
            return failed("the run is stopping".into());
        }
        let in_force = self.in_force.as_ref().map_or(0, |(v, _)| *v);
        let version = match publ.next_version(node, in_force) {
            Ok(v) => v,
            Err(e) => return failed(format!("gain status unavailable: {e}")),
        };
        if let Err(e) = send_gains(publ, version, &gains) {
            return failed(e.to_string());
        }
        eprintln!("obsloop-optimiser: replan published gain set v{version}");
        self.in_force = Some((version, gains));
        ReplanOutcome::Published { version }
    }

    fn record(&mut self, rec: ReplanRecord) {
        self.counts.count(&rec.outcome);
        if self.records.len() == MAX_REPLAN_RECORDS {
            self.records.pop_front();
            self.dropped += 1;
        }
        self.records.push_back(rec);
    }

    fn report(self) -> RecedingReport {
        RecedingReport {
            replan_period_s: self.r.replan_period,
            horizon_s: self.r.horizon,
            margin: self.r.margin,
            counts: self.counts,
            replans: self.records.into(),
            replans_dropped: self.dropped,
        }
    }
}

/// The record of a slot that did not run.
fn skipped(t_ns: u64, reason: SkipReason, estimate_seq: Option<u64>) -> ReplanRecord {
    ReplanRecord {
        t_ns,
        start_s: None,
        duration_ms: 0.0,
        period_ms: 0.0,
        cut_short: false,
        estimate_seq,
        j_before: None,
        j_after: None,
        gains: None,
        outcome: ReplanOutcome::Skipped { reason },
    }
}

#[cfg(test)]
mod tests {
    use super::Slots;

    #[test]
    fn slots_run_on_time_in_turn() {
        let mut s = Slots::new(1000, 100);
        assert_eq!(s.due_ns(), 1000);
        assert!(s.finish(1050).is_empty());
        assert_eq!(s.due_ns(), 1100);
        // Ending exactly when the next is due is on time.
        assert!(s.finish(1200).is_empty());
        assert_eq!(s.due_ns(), 1200);
    }

    #[test]
    fn a_replan_that_overruns_its_period_skips_the_slots_it_covered() {
        let mut s = Slots::new(1000, 100);
        // Slot 0 ran from 1000 to 1350: slots due at 1100, 1200 and 1300 are late, skipped and
        // not queued; the next to run is the one due at 1400.
        assert_eq!(s.finish(1350), [1100, 1200, 1300]);
        assert_eq!(s.due_ns(), 1400);
        assert!(s.finish(1401).is_empty());
        assert_eq!(s.due_ns(), 1500);
    }
}
