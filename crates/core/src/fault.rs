//! Stale-input detection and the fault log every loop stage keeps.
//!
//! One rule everywhere: an input produced for plant tick `j` is stale at tick `k` when
//! `k − j > stale_after`. The runtime's stage runner applies it to every stage's input: the
//! plant's control, the sensor's state, the EKF's measurement, the controller's estimate. Ticks,
//! not clock readings, so the rule means the same at every rate.

/// What happened. `Death`, `Restart` and `Silent` are recorded by the launcher; the stages
/// record the rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// A process exited before the run ended.
    Death,
    /// The launcher started a dead process again.
    Restart,
    /// An input became stale (more than `stale_after` ticks old).
    StaleInput,
    /// A fresh input arrived after a stale episode.
    Recovery,
    /// An outside stage kept its publisher but sent nothing for more than `stale_after`
    /// periods while its input flowed: told to stop and then treated as dead.
    Silent,
    /// Inputs not finite or not of the run's sizes for more than `stale_after` periods in a row.
    InvalidInput,
    /// The estimate left the controller's safety envelope: the LQR law took over.
    Envelope,
    /// The estimate was not finite, or far outside the envelope: no control was published, so
    /// the plant held its last control, then zero.
    Hold,
}

impl FaultKind {
    /// The name in reports (snake case, as serialised).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Death => "death",
            Self::Restart => "restart",
            Self::StaleInput => "stale_input",
            Self::Recovery => "recovery",
            Self::Silent => "silent",
            Self::InvalidInput => "invalid_input",
            Self::Envelope => "envelope",
            Self::Hold => "hold",
        }
    }

    /// Whether a fault of this kind fails the run by itself (docs/failure.md, "The verdict").
    pub fn fails_run(self) -> bool {
        matches!(
            self,
            Self::Silent | Self::InvalidInput | Self::Envelope | Self::Hold
        )
    }
}

/// One fault: what happened and when.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fault {
    /// What happened.
    pub kind: FaultKind,
    /// The plant tick at which it was noticed.
    pub tick: u64,
    /// CLOCK_MONOTONIC ns when it was noticed.
    pub t_ns: u64,
}

/// Faults a process remembers for its report; later ones are counted, not listed.
pub const MAX_FAULTS: usize = 128;

/// A stale/recovered transition of one input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    /// The input became stale.
    BecameStale,
    /// A fresh input ended a stale episode.
    Recovered,
}

/// Watches one input: the newest tick it has delivered, and whether it is stale now.
#[derive(Debug, Clone)]
pub struct Watchdog {
    stale_after: u64,
    newest: Option<u64>,
    stale: bool,
    /// Stale episodes so far.
    pub episodes: u64,
    /// The input's stale and recovery faults.
    pub log: FaultLog,
}

impl Watchdog {
    /// A watchdog that calls an input stale once it is more than `stale_after` ticks old (at
    /// least 1).
    pub fn new(stale_after: u32) -> Self {
        Self {
            stale_after: u64::from(stale_after.max(1)),
            newest: None,
            stale: false,
            episodes: 0,
            log: FaultLog::default(),
        }
    }

    /// Whether an input for tick `j` is stale at tick `k` (`k − j > stale_after`).
    #[inline]
    pub fn is_stale(&self, j: u64, k: u64) -> bool {
        k.saturating_sub(j) > self.stale_after
    }

    /// Whether the input is stale now.
    pub fn stale(&self) -> bool {
        self.stale
    }

    /// The newest tick delivered (`None` before the first input).
    pub fn newest(&self) -> Option<u64> {
        self.newest
    }

    /// An input for tick `j` arrived and is used at tick `k`. A stale one changes nothing; a
    /// fresh one after a stale episode is a recovery.
    #[inline]
    pub fn fresh(&mut self, j: u64, k: u64, t_ns: u64) -> Option<Transition> {
        if self.is_stale(j, k) {
            return None;
        }
        self.newest = Some(self.newest.map_or(j, |n| n.max(j)));
        if self.stale {
            self.stale = false;
            self.push(FaultKind::Recovery, k, t_ns);
            return Some(Transition::Recovered);
        }
        None
    }

    /// Called once per tick `k` with no fresh input: becomes stale when the newest input is too
    /// old. Before the first input there is nothing to be stale.
    #[inline]
    pub fn check(&mut self, k: u64, t_ns: u64) -> Option<Transition> {
        let newest = self.newest?;
        if !self.stale && self.is_stale(newest, k) {
            self.stale = true;
            self.episodes += 1;
            self.push(FaultKind::StaleInput, k, t_ns);
            return Some(Transition::BecameStale);
        }
        None
    }

    fn push(&mut self, kind: FaultKind, tick: u64, t_ns: u64) {
        self.log.push(kind, tick, t_ns);
    }

    /// The faults logged so far.
    pub fn faults(&self) -> &[Fault] {
        self.log.faults()
    }
}

/// A bounded log of a stage's own faults (beside its input's [`Watchdog`]): pushing never
/// allocates; what does not fit is counted.
#[derive(Debug, Clone, Default)]
pub struct FaultLog {
    log: heapless::Vec<Fault, MAX_FAULTS>,
    /// Faults that did not fit in the log.
    pub unlisted: u64,
}

impl FaultLog {
    /// Logs a fault of `kind` at plant tick `tick`, CLOCK_MONOTONIC `t_ns`; counts it if full.
    #[inline]
    pub fn push(&mut self, kind: FaultKind, tick: u64, t_ns: u64) {
        if self.log.push(Fault { kind, tick, t_ns }).is_err() {
            self.unlisted += 1;
        }
    }

    /// The faults logged, oldest first.
    pub fn faults(&self) -> &[Fault] {
        &self.log
    }
}

/// Counts a run of bad inputs: one fault once the run lasts more than `stale_after` inputs
/// in a row, none again until a good input ends it.
#[derive(Debug, Clone, Copy)]
pub struct BadRun {
    limit: u64,
    run: u64,
    /// Bad inputs in all.
    pub total: u64,
}

impl BadRun {
    /// A counter that faults once a run of bad inputs exceeds `stale_after` (at least 1).
    pub fn new(stale_after: u32) -> Self {
        Self {
            limit: u64::from(stale_after.max(1)),
            run: 0,
            total: 0,
        }
    }

    /// One input, good or bad: `true` exactly when this bad input makes the run too long.
    #[inline]
    pub fn see(&mut self, bad: bool) -> bool {
        if !bad {
            self.run = 0;
            return false;
        }
        self.total += 1;
        self.run += 1;
        self.run == self.limit + 1
    }
}

/// The plant's tick grid as seen from any message: tick `k` is due at `t0 + k·T`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickClock {
    /// When tick 0 was due (CLOCK_MONOTONIC ns).
    pub t0_ns: u64,
    /// The tick period `T`, in ns.
    pub period_ns: u64,
}

impl TickClock {
    /// From a message for tick `seq` scheduled at `t_tick_ns`.
    pub fn from_tick(seq: u64, t_tick_ns: u64, period_ns: u64) -> Option<Self> {
        (period_ns > 0).then(|| Self {
            t0_ns: t_tick_ns.saturating_sub(seq.saturating_mul(period_ns)),
            period_ns,
        })
    }

    /// The tick in progress at `t_ns` (0 before the first).
    #[inline]
    pub fn tick_at(&self, t_ns: u64) -> u64 {
        t_ns.saturating_sub(self.t0_ns) / self.period_ns
    }

    /// When tick `k` is due.
    pub fn time_of(&self, k: u64) -> u64 {
        self.t0_ns.saturating_add(k.saturating_mul(self.period_ns))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_after_more_than_stale_after_ticks_and_recovers_once() {
        let mut w = Watchdog::new(3);
        assert_eq!(
            w.check(100, 0),
            None,
            "nothing to be stale before the first input"
        );
        assert_eq!(w.fresh(10, 10, 0), None);
        for k in 11..=13 {
            assert_eq!(w.check(k, 0), None, "tick {k}");
        }
        assert_eq!(w.check(14, 1), Some(Transition::BecameStale));
        assert_eq!(w.check(15, 2), None, "one fault per episode");
        assert!(w.stale());
        // An input that is itself stale does not end the episode.
        assert_eq!(w.fresh(11, 16, 3), None);
        assert!(w.stale());
        assert_eq!(w.fresh(15, 16, 4), Some(Transition::Recovered));
        assert!(!w.stale());
        assert_eq!(w.episodes, 1);
        let kinds: Vec<_> = w.faults().iter().map(|f| (f.kind, f.tick)).collect();
        assert_eq!(
            kinds,
            [(FaultKind::StaleInput, 14), (FaultKind::Recovery, 16)]
        );
    }

    #[test]
    fn full_log_counts_the_rest() {
        let mut w = Watchdog::new(1);
        w.fresh(0, 0, 0);
        let mut k = 0;
        for _ in 0..MAX_FAULTS {
            k += 2;
            w.check(k, 0);
            w.fresh(k, k, 0);
        }
        assert_eq!(w.faults().len(), MAX_FAULTS);
        assert_eq!(w.log.unlisted, MAX_FAULTS as u64);
        assert_eq!(w.episodes, MAX_FAULTS as u64);
    }

    #[test]
    fn a_bad_run_is_reported_once_past_stale_after() {
        let mut r = BadRun::new(3);
        let seen: Vec<bool> = [true, true, true, true, true, false, true, true, true, true]
            .into_iter()
            .map(|b| r.see(b))
            .collect();
        assert_eq!(
            seen,
            [
                false, false, false, true, false, false, false, false, false, true
            ]
        );
        assert_eq!(r.total, 9);
    }

    #[test]
    fn tick_clock_round_trip() {
        let c = TickClock::from_tick(7, 1_007_000, 1000).unwrap();
        assert_eq!(c.t0_ns, 1_000_000);
        assert_eq!(c.tick_at(1_007_999), 7);
        assert_eq!(c.time_of(9), 1_009_000);
        assert_eq!(c.tick_at(0), 0);
        assert!(TickClock::from_tick(1, 1, 0).is_none());
    }
}
