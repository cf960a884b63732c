//! Where a stage is on the plant's tick grid, learned from the first message it receives, and
//! how its loop ended.

use std::path::{Path, PathBuf};

use obsloop_core::fault::TickClock;

use crate::wire::msg::Header;

use crate::observe::telemetry::plant_clock;
use crate::sys::clock::{now_ns, sleep_until_ns};

/// A stage whose upstream went quiet stops this long after the run's last tick was due.
pub const END_GRACE_NS: u64 = 1_000_000_000;

/// The grid the kernel's scheduler tick fires on: CLOCK_MONOTONIC multiples of `1/HZ` s, and
/// every `HZ` dividing 1000 (100, 250, 500, 1000) puts them on the millisecond grid.
pub const KERNEL_TICK_GRID_NS: u64 = 1_000_000;

/// When the loop's tick 0 is due: `start_in_ns` or more from `now_ns`, on the millisecond grid
/// shifted by half of `g = gcd(period, 1 ms)`.
///
/// Why: every plant tick `t0 + kT` is then `≡ g/2 (mod g)`, at least `g/2` from every kernel
/// tick (those are multiples of 1 ms, so of `g`), and so is each stage's spin just before it.
/// On the plain millisecond grid every fourth tick at 1 kHz (`HZ` 250) met the kernel's tick
/// interrupt, which holds the core while it runs, and the plant woke late on each of those
/// ticks (measured: docs/measurements/2026-12-15-loop-latency.md).
pub fn first_tick_ns(now_ns: u64, period_ns: u64, start_in_ns: u64) -> u64 {
    let grid = KERNEL_TICK_GRID_NS;
    let g = gcd(period_ns, grid);
    (now_ns + start_in_ns).div_ceil(grid) * grid + g / 2
}

/// The periodic wake-ups of the processes beside the loop (the optimiser, the recorder, the
/// launcher): each half a period off the plant's ticks once the plant's ready file gives the
/// grid ([`off_tick_ns`]).
///
/// Why: at normal priority they cannot take a core from a stage, but what a wake-up does in the
/// kernel (leaving idle, arming its next timer, which reprograms the timer hardware) holds the
/// core meanwhile. On free-running polls some met the ticks: a perf trace of a recorded 1 kHz
/// run had the optimiser switched in during a stage's window many times a second
/// (docs/measurements/2026-12-15-loop-latency.md).
pub struct OffTick {
    dir: PathBuf,
    grid: Option<TickClock>,
    /// Until the grid is known: when to look at the ready file again.
    next_look_ns: u64,
}

/// How often an [`OffTick`] looks for the plant's ready file until it has the grid.
const LOOK_EVERY_NS: u64 = 50_000_000;

impl OffTick {
    /// For the run whose directory is `dir`.
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            grid: None,
            next_look_ns: 0,
        }
    }

    /// When to wake next: `interval_ns` or more from now, off the ticks once the grid is known.
    pub fn next_ns(&mut self, interval_ns: u64) -> u64 {
        let now = now_ns();
        if self.grid.is_none() && now >= self.next_look_ns {
            self.grid = plant_clock(&self.dir);
            self.next_look_ns = now + LOOK_EVERY_NS;
        }
        off_tick_ns(now, interval_ns, self.grid)
    }

    /// Sleeps until [`OffTick::next_ns`].
    pub fn sleep(&mut self, interval_ns: u64) {
        sleep_until_ns(self.next_ns(interval_ns));
    }
}

/// The first time `interval_ns` or more after `now_ns` that lies half a period after a tick of
/// `grid` (no later than a period after that), or just `now_ns + interval_ns` without a grid.
pub fn off_tick_ns(now_ns: u64, interval_ns: u64, grid: Option<TickClock>) -> u64 {
    let t = now_ns + interval_ns;
    let Some(c) = grid else { return t };
    let mid = c.time_of(c.tick_at(t)) + c.period_ns / 2;
    if mid >= t { mid } else { mid + c.period_ns }
}

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// A stage's view of the plant's tick grid and of the run's end.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    clock: Option<TickClock>,
    ticks: u64,
}

impl Schedule {
    /// The schedule of a run of `ticks` ticks, before the first message.
    pub fn new(ticks: u64) -> Self {
        Self { clock: None, ticks }
    }

    /// Learns the tick grid from `h` if it is not known yet.
    #[inline]
    pub fn see(&mut self, h: &Header) {
        if self.clock.is_none() {
            self.clock = TickClock::from_tick(h.seq, h.t_tick_ns, h.period_ns);
        }
    }

    /// The tick `h` was due at on the grid (its `t_tick_ns`, to the nearest tick); `None`
    /// before the first message.
    #[inline]
    pub fn tick_of(&self, h: &Header) -> Option<u64> {
        self.clock
            .map(|c| c.tick_at(h.t_tick_ns.saturating_add(c.period_ns / 2)))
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

    /// Wake-ups come `interval` or more from now, within a period of that, and with a grid
    /// exactly half a period off a tick.
    #[test]
    fn off_tick_wake_ups_fall_half_a_period_after_a_tick() {
        assert_eq!(off_tick_ns(5, 7, None), 12);
        for period in [1_000_000, 100_000, 10_000_000, 30_000_000, 333_333] {
            let grid = TickClock::from_tick(7, 123_456_789 + 7 * period, period);
            for now in (200_000_000..260_000_000).step_by(1_234_567) {
                let t = off_tick_ns(now, 10_000_000, grid);
                assert!(t >= now + 10_000_000 && t < now + 10_000_000 + period);
                assert_eq!((t - 123_456_789) % period, period / 2, "{period} {now}");
            }
        }
    }
}
