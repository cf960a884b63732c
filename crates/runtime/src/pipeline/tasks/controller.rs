//! The controller stage: `u = −(R⁻¹+S(x̂))BᵀPx̂` on every estimate, with gain sets hot-swapped at
//! tick boundaries.
//!
//! A gain set is refused (reason on stderr and in `gain_status`, counted, last good gains kept)
//! if its version does not exceed every version seen before, if `Gains::from_slices` rejects
//! it, or if it could destabilise the loop at its period (`admission::Admission::check`, whose
//! bounds are computed once in `new`); an accepted one is swapped in O(1), with no lock and no allocation, and is in effect from
//! the next control computed. An estimate already stale on arrival gets no control (the runner
//! drops it); the plant then holds zero input by itself.
//!
//! The safety envelope (`obsloop_core::controller::Envelope`): an estimate outside it gets the LQR law,
//! a non-finite one (or one of the wrong size) no control at all, so the plant holds its last
//! control for up to `stale_after` ticks, then zero, by its one safe-action rule, rather than
//! a control the controller would have to invent. Each episode is an `envelope` or `hold`
//! fault at its first tick, and fails the run.

use core::fmt::Write as _;

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use obsloop_core::dims::{Alloc, InputDim};

use obsloop_core::admission::Admission;
use obsloop_core::controller::{Controller, Region};
use obsloop_core::fault::{FaultKind, FaultLog};
use obsloop_core::gains::Gains;
use obsloop_core::stage::Stage;

use crate::observe::report::{ControllerReport, Detail, Swap};
use crate::observe::telemetry::{Hist, Window, stats};
use crate::pipeline::runner::{At, Emit, Task};
use crate::sys::clock::Mono;
use crate::wire::msg::{
    ControlMsg, EstimateMsg, GainOutcome, GainStatusMsg, GainsMsg, REASON_LEN, TelemetryMsg,
};
use crate::wire::stage_topics::Process;

/// Gain swaps remembered for the report (later ones are still applied, just not listed).
pub const MAX_SWAPS: usize = 64;

/// The controller as a task of the runner: eq. `TV_opt_ctrl` on each estimate, gain sets swapped
/// in between.
pub struct ControllerTask<N: Dim, NU: InputDim>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    ctrl: Controller<N, NU>,
    version: u64,
    max_seen: u64,
    /// An accepted set not yet used: (version, its publish time).
    pending: Option<(u64, u64)>,
    u: OVector<f64, NU>,
    /// The estimate as received (allocated once).
    x_hat: OVector<f64, N>,
    /// A received gain set being validated (allocated once, so a swap allocates nothing).
    candidate: Gains<NU>,
    /// The sampled-data bound at the loop's period, with its workspace.
    admission: Admission<N, NU>,
    /// Plant sample → control published (end to end through the chain), every control. Kept
    /// here rather than at the plant so it is measured whoever runs the plant.
    pub e2e: Hist,
    /// The same over the live view's last second.
    e2e_window: Window,
    /// The newest swap in effect: (tick, when its first control was published).
    changed: (u64, u64),
    /// Gain publish → first control computed with it.
    pub swap: Hist,
    /// The first [`MAX_SWAPS`] swaps.
    pub swaps: heapless::Vec<Swap, MAX_SWAPS>,
    /// Swaps that did not fit in `swaps`.
    pub swaps_unlisted: u64,
    /// Gain sets refused.
    pub rejected: u64,
    /// Estimates not finite or of the wrong size.
    pub bad_estimates: u64,
    /// Controls by the LQR law (estimate outside the envelope).
    pub fallbacks: u64,
    /// Estimates given no control (not finite, or far outside the envelope).
    pub holds: u64,
    /// Where the previous estimate lay: a fault is logged when an episode begins.
    region: Region,
    /// The `envelope` and `hold` faults.
    pub faults: FaultLog,
}

impl<N: Dim, NU: InputDim> ControllerTask<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    /// The task for a loop of period `period_ns` (the admission bounds are computed here).
    pub fn new(ctrl: Controller<N, NU>, period_ns: u64) -> Self {
        let (n, p) = (ctrl.lqr().n(), ctrl.lqr().p());
        let candidate = ctrl.gains().clone();
        let admission = Admission::new(ctrl.lqr(), period_ns as f64 * 1e-9);
        Self {
            admission,
            ctrl,
            version: 0,
            max_seen: 0,
            pending: None,
            u: OVector::zeros_generic(p, U1),
            x_hat: OVector::zeros_generic(n, U1),
            candidate,
            e2e: Hist::new("e2e"),
            e2e_window: Window::new(),
            changed: (0, 0),
            swap: Hist::new("swap"),
            swaps: heapless::Vec::new(),
            swaps_unlisted: 0,
            rejected: 0,
            bad_estimates: 0,
            fallbacks: 0,
            holds: 0,
            region: Region::Inside,
            faults: FaultLog::default(),
        }
    }

    /// The version of the gain set in force (0: the scenario's own).
    pub fn gain_version(&self) -> u64 {
        self.version
    }

    /// The gain set in force.
    pub fn gains(&self) -> &Gains<NU> {
        self.ctrl.gains()
    }

    /// Counts an estimate's region and logs the start of an episode outside the envelope.
    #[inline]
    fn enter(&mut self, region: Region, at: &At) {
        let kind = match region {
            Region::Inside => None,
            Region::Outside => {
                self.fallbacks += 1;
                Some(FaultKind::Envelope)
            }
            Region::Hold => {
                self.holds += 1;
                Some(FaultKind::Hold)
            }
        };
        if let Some(kind) = kind
            && region != self.region
        {
            self.faults.push(kind, at.k, at.now.ns());
        }
        self.region = region;
    }

    fn status(&self, version: u64, outcome: GainOutcome) -> GainStatusMsg {
        GainStatusMsg {
            active_version: self.version,
            max_seen_version: self.max_seen,
            version,
            outcome: outcome as u32,
            ..GainStatusMsg::default()
        }
    }

    /// Validates `msg` into `self.candidate`: `true` if it may be applied, else `false` with the
    /// reason written into `reason` (no allocation either way).
    fn validate(
        &mut self,
        msg: &GainsMsg,
        previous_max: u64,
        reason: &mut heapless::String<REASON_LEN>,
    ) -> bool {
        if msg.version <= previous_max {
            let _ = write!(
                reason,
                "version {} is not above {previous_max}, the highest seen",
                msg.version
            );
            return false;
        }
        match msg.slices().map(|k| self.candidate.copy_from_slices(k)) {
            Some(Ok(())) => match self
                .admission
                .check(self.candidate.as_array()[0].as_slice())
            {
                Ok(()) => true,
                Err(e) => {
                    let _ = write!(reason, "{e}");
                    false
                }
            },
            Some(Err(e)) => {
                let _ = write!(reason, "{e}");
                false
            }
            None => {
                let _ = write!(reason, "{} inputs is more than a message holds", msg.inputs);
                false
            }
        }
    }
}

impl<N: Dim, NU: InputDim> Task for ControllerTask<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    type Input = EstimateMsg;
    type Output = ControlMsg;
    const PROCESS: Process = Process::Controller;
    const DROP_STALE: bool = true;
    const TAKES_GAINS: bool = true;

    #[inline]
    fn process(&mut self, est: &EstimateMsg, at: &At, out: &mut ControlMsg) -> Emit {
        let region = if est.x_hat.get_into(&mut self.x_hat) {
            self.ctrl.step(&self.x_hat, &mut self.u);
            self.ctrl.region()
        } else {
            Region::Hold
        };
        self.bad_estimates += u64::from(!self.valid(est));
        self.enter(region, at);
        if region == Region::Hold {
            return Emit::Nothing;
        }
        out.gain_version = self.version;
        out.u.set(&self.u);
        Emit::Publish
    }

    #[inline]
    fn valid(&self, est: &EstimateMsg) -> bool {
        est.x_hat.finite_of_len(self.x_hat.len())
    }

    fn faults(&self) -> Option<(&FaultLog, &'static str)> {
        Some((
            &self.faults,
            "estimate outside the safety envelope (envelope: LQR law; hold: no control)",
        ))
    }

    #[inline]
    fn on_gains(&mut self, msg: &GainsMsg) -> Option<GainStatusMsg> {
        let mut reason = heapless::String::<REASON_LEN>::new();
        let previous_max = self.max_seen;
        self.max_seen = self.max_seen.max(msg.version);
        match self.validate(msg, previous_max, &mut reason) {
            true => {
                self.ctrl.copy_gains(&self.candidate);
                self.version = msg.version;
                self.pending = Some((msg.version, msg.t_pub_ns));
                Some(self.status(msg.version, GainOutcome::Pending))
            }
            false => {
                self.rejected += 1;
                log_rejection(self.rejected, msg.version, &reason);
                let mut st = self.status(msg.version, GainOutcome::Rejected);
                st.set_reason(&reason);
                Some(st)
            }
        }
    }

    /// The first control computed with a new set: the swap is in effect.
    #[inline]
    fn published(&mut self, out: &ControlMsg) -> Option<GainStatusMsg> {
        let e2e = out.h.t_pub_ns.saturating_sub(out.h.t_sample_ns);
        self.e2e.record_ns(e2e);
        self.e2e_window.record_ns(e2e);
        let (version, t_pub) = self.pending.take()?;
        self.changed = (out.h.seq, out.h.t_pub_ns);
        let latency_ns = out.h.t_pub_ns.saturating_sub(t_pub);
        self.swap.record_ns(latency_ns);
        let swap = Swap {
            version,
            tick: out.h.seq,
            latency_us: latency_ns as f64 / 1000.0,
        };
        if self.swaps.push(swap).is_err() {
            self.swaps_unlisted += 1;
        }
        let mut st = self.status(version, GainOutcome::InEffect);
        st.tick = out.h.seq;
        st.latency_ns = latency_ns;
        Some(st)
    }

    /// The gain version in force and when it took effect; the end-to-end latency.
    fn telemetry(&mut self, t: &mut TelemetryMsg, now: Mono) {
        t.gain_version = self.version;
        (t.gain_changed_tick, t.gain_changed_ns) = self.changed;
        t.e2e_window = self.e2e_window.roll(now.ns());
        t.e2e_total = stats(&self.e2e.h);
    }

    fn histograms(&self) -> Vec<&Hist> {
        vec![&self.e2e, &self.swap]
    }

    fn report(&self) -> Detail {
        Detail::Controller(ControllerReport {
            bad_estimates: self.bad_estimates,
            gain_swaps: self.swaps.to_vec(),
            gain_swaps_unlisted: self.swaps_unlisted,
            envelope_fallbacks: self.fallbacks,
            envelope_holds: self.holds,
            gains_rejected: self.rejected,
            gain_version_final: self.version,
            gains_final: self
                .gains()
                .as_array()
                .iter()
                .map(|r| r.as_slice().to_vec())
                .collect(),
        })
    }
}

/// Rejections printed on stderr; later ones are only counted (status topic and summary).
const REJECTIONS_PRINTED: u64 = 8;

/// Prints the first [`REJECTIONS_PRINTED`] rejections. Bounded because stderr is a pipe the
/// launcher's caller may not drain while the loop runs: a line per rejected set (a sender
/// pushing at the loop's rate) filled it and blocked the controller's tick in `write`.
fn log_rejection(nth: u64, version: u64, reason: &str) {
    if nth <= REJECTIONS_PRINTED {
        eprintln!("obsloop-controller: gain set v{version} rejected: {reason}");
    }
    if nth == REJECTIONS_PRINTED {
        eprintln!("obsloop-controller: further rejected gain sets are counted, not printed");
    }
}
