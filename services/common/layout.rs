//! Which core, priority and wake-up slot each process gets.
//!
//! Two cores (anything below five): core 0 runs the plant then the EKF, core 1 the sensor then
//! the controller. Under `hybrid` with SCHED_FIFO the first stage of a core has the higher
//! priority, so the second one, woken at the same moment, stays runnable but off the CPU while
//! the first spins and runs the instant it sleeps: at most one spinner per core. Without
//! SCHED_FIFO the second stage of a core wakes `GUARD_NS` after the tick instead, when the first
//! has already published and gone back to sleep.
//!
//! `event` puts all four on the last core (same-core wake-ups cost ~15 µs here, cross-core ones
//! 50–70 µs), priorities falling along the data path. Five or more cores: one stage per core on
//! cores 1–4, core 0 left to the launcher, the optimiser and the OS.

use obsloop::scenario::WaitStrategy;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Plant,
    Sensor,
    Ekf,
    Controller,
}

impl Role {
    /// The process name (`obsloop-<name>`, `<name>.json`, `<name>.ready`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Plant => "plant",
            Self::Sensor => "sensor",
            Self::Ekf => "ekf",
            Self::Controller => "controller",
        }
    }

    fn index(self) -> usize {
        match self {
            Self::Plant => 0,
            Self::Sensor => 1,
            Self::Ekf => 2,
            Self::Controller => 3,
        }
    }
}

/// Lower stages of a core wake this long after the tick when not running SCHED_FIFO.
pub const GUARD_NS: u64 = 20_000;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub core: usize,
    pub priority: i32,
    /// Whether this stage shares its core with an earlier stage that spins (`hybrid`).
    pub second_on_core: bool,
}

pub fn placement(role: Role, wait: WaitStrategy, cores: usize) -> Placement {
    let i = role.index();
    if cores >= 5 {
        return Placement {
            core: 1 + i,
            priority: 80,
            second_on_core: false,
        };
    }
    match wait {
        WaitStrategy::Event => Placement {
            core: cores.saturating_sub(1),
            priority: 80 - 10 * i as i32,
            second_on_core: false,
        },
        WaitStrategy::Spin | WaitStrategy::Hybrid => {
            let (core, second) = match role {
                Role::Plant => (0, false),
                Role::Ekf => (0, true),
                Role::Sensor => (1, false),
                Role::Controller => (1, true),
            };
            Placement {
                core: core.min(cores.saturating_sub(1)),
                priority: if second { 70 } else { 80 },
                second_on_core: second,
            }
        }
    }
}

/// How long before a tick the plant starts spinning for it, and downstream stages start polling.
///
/// At 1 kHz: 100 µs and 150 µs (timer wake-ups here are 40–100 µs late, so the spin absorbs
/// them); at high rates at most a quarter period each, so spinning never fills a core (a
/// SCHED_FIFO task that does is throttled by the kernel for ~50 ms).
pub fn leads_ns(period_ns: u64) -> (u64, u64) {
    let plant = 100_000.min(period_ns / 4);
    let stage = 150_000.min(period_ns / 4);
    (plant, stage)
}
