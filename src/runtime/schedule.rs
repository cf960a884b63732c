//! Where a stage is on the plant's tick grid, learned from the first message it receives, and
//! how its loop ended.

use crate::fault::TickClock;

use super::msg::Header;

use super::clock::now_ns;

/// A stage whose upstream went quiet stops this long after the run's last tick was due.
pub const END_GRACE_NS: u64 = 1_000_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// The plant's last tick passed through.
    LastTick,
    /// SIGINT/SIGTERM.
    Stop,
    /// Upstream never sent anything.
    NeverStarted,
    /// The run's end passed without the last tick arriving (upstream died near the end).
    RunOver,
}

#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    clock: Option<TickClock>,
    ticks: u64,
}

impl Schedule {
    pub fn new(ticks: u64) -> Self {
        Self { clock: None, ticks }
    }

    #[inline]
    pub fn see(&mut self, h: &Header) {
        if self.clock.is_none() {
            self.clock = TickClock::from_tick(h.seq, h.t_tick_ns, h.period_ns);
        }
    }

    /// The tick in progress now, and now (ns); `None` before the first message.
    #[inline]
    pub fn now(&self) -> Option<(u64, u64)> {
        let now = now_ns();
        self.clock.map(|c| (c.tick_at(now), now))
    }

    /// Whether the run's last tick was due more than `END_GRACE_NS` ago.
    #[inline]
    pub fn past_end(&self, now_ns: u64) -> bool {
        self.clock
            .is_some_and(|c| now_ns > c.time_of(self.ticks).saturating_add(END_GRACE_NS))
    }
}
