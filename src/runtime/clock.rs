//! CLOCK_MONOTONIC in nanoseconds, absolute-deadline sleeps and short spins.

use super::signal;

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
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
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

/// Busy-waits until `t_ns`.
#[inline]
pub fn spin_until_ns(t_ns: u64) {
    while now_ns() < t_ns {
        std::hint::spin_loop();
    }
}

/// Sleeps until `t_ns − spin_ns`, then spins to `t_ns`: timer lateness (tens of µs here) is
/// absorbed by the spin.
#[inline]
pub fn wait_until_ns(t_ns: u64, spin_ns: u64) {
    sleep_until_ns(t_ns.saturating_sub(spin_ns));
    if !signal::stop_requested() {
        spin_until_ns(t_ns);
    }
}

/// Timer slack 1 ns: the default 50 µs slack is added to every timed sleep otherwise.
pub fn set_timer_slack_1ns() {
    // SAFETY: plain prctl with integer arguments.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
}
