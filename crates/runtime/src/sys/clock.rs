//! CLOCK_MONOTONIC in nanoseconds, absolute-deadline sleeps and short spins. [`Mono`] is an
//! instant on that clock, the type the stage runner's interfaces take (spans are
//! `std::time::Duration`); the messages keep raw `u64` nanoseconds, their wire format.

use std::time::Duration;

use crate::sys::signal;

/// An instant on CLOCK_MONOTONIC, in ns since boot: what the messages' `t_*_ns` fields hold, as
/// a type of its own so that an instant cannot be passed where a span or a count is meant.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Mono(pub u64);

impl Mono {
    /// Now.
    #[inline]
    pub fn now() -> Self {
        Self(now_ns())
    }

    /// The instant in ns, as the messages carry it.
    #[inline]
    pub fn ns(self) -> u64 {
        self.0
    }

    /// How long after `earlier` this is; zero if it is not after it.
    #[inline]
    pub fn since(self, earlier: Mono) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }
}

impl core::ops::Add<Duration> for Mono {
    type Output = Mono;
    #[inline]
    fn add(self, d: Duration) -> Mono {
        Mono(
            self.0
                .saturating_add(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        )
    }
}

impl core::ops::Sub<Duration> for Mono {
    type Output = Mono;
    #[inline]
    fn sub(self, d: Duration) -> Mono {
        Mono(
            self.0
                .saturating_sub(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        )
    }
}

/// CLOCK_MONOTONIC now, in ns.
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `t_ns` (`clock_nanosleep` + `TIMER_ABSTIME`,
/// so lateness never accumulates). Returns early on a termination request.
#[inline]
pub fn sleep_until_ns(t_ns: u64) {
    let ts = timespec(t_ns);
    loop {
        // SAFETY: valid timespec, null remainder (unused with TIMER_ABSTIME).
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if r != libc::EINTR || signal::stop_requested() {
            return;
        }
    }
}

/// `ns` nanoseconds as a `timespec`.
fn timespec(ns: u64) -> libc::timespec {
    libc::timespec {
        tv_sec: (ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (ns % 1_000_000_000) as libc::c_long,
    }
}

/// Busy-waits until `t_ns`.
#[inline]
pub fn spin_until_ns(t_ns: u64) {
    while now_ns() < t_ns {
        std::hint::spin_loop();
    }
}

/// Timer slack 1 ns: the default 50 µs slack is added to every timed sleep otherwise.
pub fn set_timer_slack_1ns() {
    // SAFETY: plain prctl with integer arguments.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
}

/// Sleeps on a periodic timer for the loop's waits, so the kernel arms the next wake-up when the
/// sleeper wakes (ahead of its input), not when it goes to sleep (right after its output).
///
/// Why: a `clock_nanosleep` arms its timer on the way to sleep; when that timer is the core's
/// earliest, the kernel reprograms the timer hardware then, which takes time
/// (docs/measurements/2026-12-15-loop-latency.md) during which a lower-priority core-mate waiting
/// for the CPU (the hybrid layout's second stage) cannot run. A periodic timerfd is re-armed by the
/// read that returns from its expiry, so going back to sleep costs only a blocking read.
///
/// Deadlines on the timer's phase (`t ≡ phase mod period`) cost nothing beyond the read; a
/// deadline off it re-phases the timer once. Falls back to [`sleep_until_ns`] if no timerfd
/// can be made.
pub struct Pacer {
    fd: Option<std::os::fd::OwnedFd>,
    /// The next expiry the timer is armed for, and its period (0: not armed).
    armed: (u64, u64),
}

impl Default for Pacer {
    fn default() -> Self {
        Self::new()
    }
}

impl Pacer {
    /// A pacer with its timerfd, not armed yet (without a timerfd it falls back to sleeps).
    pub fn new() -> Self {
        use std::os::fd::FromRawFd;
        // SAFETY: plain syscall with constant flags; the fd is owned from here on.
        let fd = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_CLOEXEC) };
        Self {
            // SAFETY: a fresh fd that nothing else owns.
            fd: (fd >= 0).then(|| unsafe { std::os::fd::OwnedFd::from_raw_fd(fd) }),
            armed: (0, 0),
        }
    }

    /// Sleeps until the absolute CLOCK_MONOTONIC time `t_ns`, a point of a schedule with period
    /// `period_ns`. Returns early on a termination request.
    #[inline]
    pub fn sleep_until(&mut self, t_ns: u64, period_ns: u64) {
        let Some(fd) = self.fd.as_ref().map(std::os::fd::AsRawFd::as_raw_fd) else {
            return sleep_until_ns(t_ns);
        };
        if period_ns == 0 {
            return sleep_until_ns(t_ns);
        }
        let (next, period) = self.armed;
        let on_phase =
            period == period_ns && t_ns >= next && (t_ns - next).is_multiple_of(period_ns);
        if !on_phase && !self.arm(fd, t_ns, period_ns) {
            return sleep_until_ns(t_ns);
        }
        let mut expirations = 0u64;
        while now_ns() < t_ns && !signal::stop_requested() {
            // SAFETY: reads 8 bytes into a u64 from our timerfd. A read that returns early
            // (a stale expiry, EINTR) is followed by another until `t_ns` has passed.
            unsafe { libc::read(fd, (&raw mut expirations).cast(), 8) };
        }
        self.armed.0 = t_ns + period_ns;
    }

    /// Arms the timer to expire at `t_ns` and every `period_ns` after.
    fn arm(&mut self, fd: i32, t_ns: u64, period_ns: u64) -> bool {
        let spec = libc::itimerspec {
            it_interval: timespec(period_ns),
            it_value: timespec(t_ns.max(1)),
        };
        // SAFETY: valid itimerspec, null old value.
        let ok = unsafe {
            libc::timerfd_settime(fd, libc::TFD_TIMER_ABSTIME, &spec, std::ptr::null_mut())
        } == 0;
        self.armed = if ok { (t_ns, period_ns) } else { (0, 0) };
        ok
    }

    /// Sleeps until `spin_ns` before `t_ns`, then spins to `t_ns`: the timer's lateness (the
    /// host's, as cyclictest measures it) is absorbed by the spin.
    #[inline]
    pub fn wait_until(&mut self, t_ns: u64, spin_ns: u64, period_ns: u64) {
        self.sleep_until(t_ns.saturating_sub(spin_ns), period_ns);
        if !signal::stop_requested() {
            spin_until_ns(t_ns);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instants_add_and_subtract_spans_without_wrapping() {
        let t = Mono(1_000);
        assert_eq!(t + Duration::from_nanos(500), Mono(1_500));
        assert_eq!(t - Duration::from_nanos(1_500), Mono(0));
        assert_eq!(Mono(u64::MAX) + Duration::from_secs(1), Mono(u64::MAX));
        assert_eq!(Mono(1_500).since(t), Duration::from_nanos(500));
        assert_eq!(t.since(Mono(1_500)), Duration::ZERO);
        assert!(Mono::now() >= Mono::now() - Duration::from_secs(1));
    }

    /// The pacer never returns before a deadline, whether the deadline is on its timer's phase,
    /// skips slots, falls back off it (re-phasing), or has already passed.
    #[test]
    fn pacer_sleeps_to_every_deadline_on_and_off_its_phase() {
        let mut p = Pacer::new();
        assert!(p.fd.is_some(), "timerfd_create failed");
        let period = 200_000;
        let t0 = now_ns() + 1_000_000;
        let deadlines = [
            t0,
            t0 + period,
            t0 + 2 * period,
            t0 + 5 * period,          // slots skipped: on phase
            t0 + 5 * period + 70_000, // off phase: re-armed
            t0 + 6 * period + 70_000,
        ];
        for t in deadlines {
            p.sleep_until(t, period);
            assert!(now_ns() >= t, "woke before the deadline {t}");
            assert_eq!(
                p.armed,
                (t + period, period),
                "the phase follows the last deadline"
            );
        }
        let past = now_ns() - 1_000;
        p.sleep_until(past, period);
        p.wait_until(now_ns() + 300_000, 100_000, period);
    }
}
