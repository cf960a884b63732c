//! Where a stage is on the plant's tick grid, learned from the first message it receives, and
//! how its loop ended.

use crate::fault::TickClock;

use super::msg::Header;

use super::clock::now_ns;

/// A stage whose upstream went quiet stops this long after the run's last tick was due.
pub const END_GRACE_NS: u64 = 1_000_000_000;

/// The grid the kernel's scheduler tick fires on: CLOCK_MONOTONIC multiples of `1/HZ` s, and
/// every `HZ` dividing 1000 (100, 250, 500, 1000) puts them on the millisecond grid.
pub const KERNEL_TICK_GRID_NS: u64 = 1_000_000;

/// When the loop's tick 0 is due: `start_in_ns` or more from `now_ns`, on the millisecond grid
/// shifted by half of `g = gcd(period, 1 ms)`.
///
/// Why: every plant tick `t0 + kT` is then `≡ g/2 (mod g)`, at least `g/2` from every kernel
/// tick (those are multiples of `g`'s multiples), and so is each stage's spin just before it.
/// On the plain millisecond grid every fourth tick at 1 kHz (`HZ` 250) met the kernel's tick
/// interrupt, which holds a core for tens of microseconds on this kind of VM: the plant's
/// wake-up lateness p90 was over 20 µs, and 0.1 µs with the shift (README, "Measured here").
pub fn first_tick_ns(now_ns: u64, period_ns: u64, start_in_ns: u64) -> u64 {
    let grid = KERNEL_TICK_GRID_NS;
    let g = gcd(period_ns, grid);
    (now_ns + start_in_ns).div_ceil(grid) * grid + g / 2
}

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// No tick of the first `ticks` comes nearer than `g/2` to the millisecond grid, for
    /// periods that divide it, are multiples of it, or neither; and tick 0 is far enough ahead.
    #[test]
    fn ticks_keep_half_of_the_common_grid_away_from_the_kernel_tick() {
        let now = 123_456_789_012;
        for (period, g) in [
            (1_000_000, 1_000_000),
            (100_000, 100_000),
            (10_000, 10_000),
            (2_000_000, 1_000_000),
            (2_500_000, 500_000),
            (3_000_000, 1_000_000),
            (10_000_000, 1_000_000),
            (400_000, 200_000),
        ] {
            let t0 = first_tick_ns(now, period, 20_000_000);
            assert!(t0 >= now + 20_000_000, "period {period}: t0 {t0} too soon");
            for k in 0..4_000 {
                let phase = (t0 + k * period) % KERNEL_TICK_GRID_NS;
                let dist = phase.min(KERNEL_TICK_GRID_NS - phase);
                assert!(
                    dist >= g / 2,
                    "period {period}: tick {k} is {dist} ns from the grid, under {}",
                    g / 2
                );
            }
        }
    }
}
