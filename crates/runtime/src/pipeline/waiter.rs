//! The three ways a downstream stage waits for its input.
//!
//! - `event`: sleep on the topic's futex wake counter (`crate::transport::wake`) until the publisher bumps
//!   it; on every wake the caller drains all queued samples (wake-ups may coalesce, samples are
//!   not lost).
//! - `spin`: poll the subscriber in a busy loop.
//! - `hybrid`: time-triggered. From the last input's tick time and period the next input's tick
//!   is known; sleep until `lead` before it (plus the layout's offset), then poll until the input
//!   is there or a quarter period has passed.
//!
//! Every strategy returns `Idle` when a tick slot passes without input, so the caller can check
//! its input for staleness and the run's end: an upstream that goes quiet mid-run (killed,
//! restarting) never blocks a stage.

use obsloop_core::error::Error;
use obsloop_core::scenario::WaitStrategy;

use crate::pipeline::placement::{
    GUARD_NS, leads_ns, num_cores, placement, realtime, second_ahead_ns,
};
use crate::settings::Settings;
use crate::sys::clock::{Pacer, now_ns, sleep_until_ns};
use crate::sys::signal::stop_requested;
use crate::transport::wake::Wake;
use crate::wire::msg::Header;
use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// Give up on an upstream that never starts after this long, unless told otherwise
/// (`--connect-timeout`, [`Waiter::silent_after`]).
pub const SILENT_BEFORE_FIRST_NS: u64 = 30_000_000_000;

pub use crate::settings::{EVENT_TIMEOUT_MIN_NS, event_timeout_ns};

/// `hybrid`, after a slot passed empty: how often to look for its late input until the next
/// slot's lead, rather than leave it queued for most of a period.
pub const CATCH_UP_NS: u64 = 20_000;

/// How a [`Waiter`] waits: one variant per [`WaitStrategy`].
pub enum Mode {
    /// The input's wake counter, and its value when the waiter was made.
    Event(Wake, u32),
    /// Poll the input without pause.
    Spin,
    /// Sleep until shortly before the input is due, then poll.
    Hybrid {
        /// How long before the input's due time to wake, in ns.
        lead_ns: u64,
        /// How long after the tick the input is due, in ns (a core's second stage without
        /// SCHED_FIFO).
        offset_ns: u64,
    },
}

/// What a wait ended with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// An input is there.
    Ready,
    /// A stop was requested (SIGINT/SIGTERM).
    Stop,
    /// A tick slot passed without input.
    Idle,
    /// No input at all within the connect timeout of the start.
    Silent,
}

/// A downstream stage's wait for its input, under the run's strategy.
pub struct Waiter {
    mode: Mode,
    next_tick_ns: Option<u64>,
    period_ns: u64,
    /// With no input by then, upstream never started.
    silent_at_ns: u64,
    seen_any: bool,
    /// `hybrid`: slots passed empty since the last input.
    empty_slots: u32,
    pacer: Pacer,
}

/// What a wait with no input yet ends with, if anything: a stop request, silence before the
/// first input, or (`slot_over`) an idle tick slot.
fn done(silent_at_ns: u64, seen_any: bool, slot_over: bool) -> Option<Outcome> {
    if stop_requested() {
        Some(Outcome::Stop)
    } else if !seen_any && now_ns() > silent_at_ns {
        Some(Outcome::Silent)
    } else if slot_over {
        Some(Outcome::Idle)
    } else {
        None
    }
}

impl Waiter {
    /// The waiter of `role` for its `input` under the run's strategy and layout.
    pub fn for_stage(s: &Settings, role: Process, input: Topic) -> Result<Self, Error> {
        let p = placement(role, s.wait, num_cores());
        let mode = match s.wait {
            WaitStrategy::Spin => Mode::Spin,
            WaitStrategy::Event => {
                let wake = Wake::open(s.run_id(), input)?;
                let start = wake.seen();
                Mode::Event(wake, start)
            }
            WaitStrategy::Hybrid => {
                let (_, lead_ns) = leads_ns(s.period_ns);
                let (lead_ns, offset_ns) = match (p.second_on_core, realtime()) {
                    (false, _) => (lead_ns, 0),
                    (true, true) => (lead_ns + second_ahead_ns(s.period_ns), 0),
                    // Without SCHED_FIFO the core-mate must not wake while the first stage spins.
                    (true, false) => (0, GUARD_NS),
                };
                Mode::Hybrid { lead_ns, offset_ns }
            }
        };
        Ok(Self::new(mode, s.period_ns).silent_after(s.connect_timeout_ns()))
    }

    /// Gives up on a silent upstream `ns` after now.
    pub fn silent_after(mut self, ns: u64) -> Self {
        self.silent_at_ns = now_ns().saturating_add(ns);
        self
    }

    /// A waiter in `mode` for a loop of period `period_ns`, giving up on a silent upstream after
    /// [`SILENT_BEFORE_FIRST_NS`].
    pub fn new(mode: Mode, period_ns: u64) -> Self {
        Self {
            mode,
            next_tick_ns: None,
            period_ns,
            silent_at_ns: now_ns().saturating_add(SILENT_BEFORE_FIRST_NS),
            seen_any: false,
            empty_slots: 0,
            pacer: Pacer::new(),
        }
    }

    /// `event`: how often the input's publisher has bumped its wake counter since this waiter
    /// was made (one atomic load; read at the end, off the tick path). A publisher that bumps
    /// after every sample has bumped at least as often as samples arrived.
    pub fn wake_bumps(&self) -> Option<u64> {
        match &self.mode {
            Mode::Event(wake, start) => Some(u64::from(wake.seen().wrapping_sub(*start))),
            _ => None,
        }
    }

    /// Tell the waiter an input arrived: the next one is due one period after its tick.
    #[inline]
    pub fn saw(&mut self, h: &Header) {
        if h.period_ns > 0 {
            self.period_ns = h.period_ns;
        }
        self.next_tick_ns = Some(h.t_tick_ns + self.period_ns);
        self.seen_any = true;
        self.empty_slots = 0;
    }

    /// `hybrid`: the slot just passed empty and this is the first since an input, so the input
    /// is late (a stalled upstream or host) rather than gone: look for it until the next lead.
    /// Only for one slot, so a dead upstream costs no more than one slot of wake-ups.
    #[inline]
    fn catching_up(&self) -> bool {
        self.empty_slots == 1
    }

    /// `hybrid`: sleeps until the lead before the next input is due (if that is ahead), so the
    /// caller can use the moment before polling; [`Waiter::wait`] then only polls. The other
    /// strategies have no such moment and return at once.
    #[inline]
    pub fn sleep_until_due(&mut self) {
        if self.catching_up() {
            return;
        }
        if let Some(wake) = self.hybrid_wake_ns()
            && now_ns() < wake
        {
            self.pacer.sleep_until(wake, self.period_ns);
        }
    }

    /// `hybrid`: when to stop sleeping for the next input (its tick, the layout's offset, less
    /// the lead); `None` before the first input or under another strategy.
    #[inline]
    fn hybrid_wake_ns(&self) -> Option<u64> {
        match (&self.mode, self.next_tick_ns) {
            (&Mode::Hybrid { lead_ns, offset_ns }, Some(t)) => {
                Some((t + offset_ns).saturating_sub(lead_ns))
            }
            _ => None,
        }
    }

    /// Returns when `ready()` holds, on a termination request, when a tick slot passed without
    /// input, or when upstream never started.
    #[inline]
    pub fn wait(&mut self, mut ready: impl FnMut() -> bool) -> Outcome {
        if ready() {
            return Outcome::Ready;
        }
        let seen = self.seen_any;
        let silent_at = self.silent_at_ns;
        let slot_end = now_ns() + self.period_ns;
        match &self.mode {
            Mode::Spin => loop {
                for _ in 0..256 {
                    if ready() {
                        return Outcome::Ready;
                    }
                    std::hint::spin_loop();
                }
                if let Some(o) = done(silent_at, seen, now_ns() >= slot_end) {
                    return o;
                }
            },
            Mode::Event(wake, _) => {
                let timeout_ns = event_timeout_ns(self.period_ns);
                loop {
                    // The counter is read before the last check, so a sample published after
                    // the check moves it on and the futex refuses to sleep: no lost wake-up.
                    let seen_count = wake.seen();
                    if ready() {
                        return Outcome::Ready;
                    }
                    wake.wait(seen_count, timeout_ns);
                    if ready() {
                        return Outcome::Ready;
                    }
                    if let Some(o) = done(silent_at, seen, true) {
                        return o;
                    }
                }
            }
            &Mode::Hybrid { offset_ns, .. } => {
                let (Some(t), Some(wake)) = (self.next_tick_ns, self.hybrid_wake_ns()) else {
                    // Before the first input there is no schedule yet: poll gently.
                    loop {
                        sleep_until_ns(now_ns() + 50_000);
                        if ready() {
                            return Outcome::Ready;
                        }
                        if let Some(o) = done(silent_at, seen, false) {
                            return o;
                        }
                    }
                };
                if self.catching_up() {
                    // Off the timerfd's phase on purpose: a timer set up per step is the cost
                    // of a late slot only, and the periodic one stays armed for the next.
                    while now_ns() < wake && !stop_requested() {
                        sleep_until_ns((now_ns() + CATCH_UP_NS).min(wake));
                        if ready() {
                            return Outcome::Ready;
                        }
                    }
                } else if now_ns() < wake {
                    self.pacer.sleep_until(wake, self.period_ns);
                }
                let give_up = t + offset_ns + self.period_ns / 4;
                loop {
                    if ready() {
                        return Outcome::Ready;
                    }
                    if now_ns() >= give_up {
                        break;
                    }
                    std::hint::spin_loop();
                }
                // The slot passed empty: the next one is the first still ahead (after a stall,
                // skip the slots already gone rather than return Idle for each).
                let behind = now_ns().saturating_sub(t) / self.period_ns;
                self.next_tick_ns = Some(t + (behind.max(1)) * self.period_ns);
                self.empty_slots = self.empty_slots.saturating_add(1);
                done(silent_at, seen, true).unwrap_or(Outcome::Idle)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: u64 = 200_000_000;
    const LEAD: u64 = 1_000_000;

    /// A hybrid waiter that has seen the input of the tick at `t0` (so expects the next at
    /// `t0 + T`).
    fn hybrid_after_input(t0: u64) -> Waiter {
        let mut w = Waiter::new(
            Mode::Hybrid {
                lead_ns: LEAD,
                offset_ns: 0,
            },
            T,
        );
        w.saw(&Header {
            t_tick_ns: t0,
            period_ns: T,
            ..Header::default()
        });
        w
    }

    #[test]
    fn hybrid_takes_a_late_input_in_the_slot_after_it_not_a_period_later() {
        let t0 = now_ns();
        let mut w = hybrid_after_input(t0);
        assert_eq!(w.wait(|| false), Outcome::Idle, "slot t0 + T passed empty");
        // The input of t0 + T turns up late, well before the next slot's lead.
        let arrives = now_ns() + T / 10;
        assert_eq!(w.wait(|| now_ns() >= arrives), Outcome::Ready);
        let next_lead = t0 + 2 * T - LEAD;
        assert!(
            now_ns() < next_lead,
            "a late input waited for the next slot's lead ({} ns early would have been in time)",
            next_lead.saturating_sub(arrives)
        );
    }

    #[test]
    fn hybrid_catches_up_for_one_empty_slot_only() {
        let t0 = now_ns();
        let mut w = hybrid_after_input(t0);
        assert_eq!(w.wait(|| false), Outcome::Idle);
        assert_eq!(
            w.wait(|| false),
            Outcome::Idle,
            "second empty slot: upstream is gone"
        );
        // After two empty slots the waiter sleeps to the lead again: an input arriving before
        // it is seen only there, so a dead upstream costs no wake-ups between slots.
        let arrives = now_ns() + T / 10;
        assert_eq!(w.wait(|| now_ns() >= arrives), Outcome::Ready);
        assert!(now_ns() >= t0 + 3 * T - LEAD);
    }
}
