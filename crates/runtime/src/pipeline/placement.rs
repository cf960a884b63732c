//! Which core, priority and wake-up slot each process gets.
//!
//! Two cores (anything below five): core 0 runs the plant then the EKF, core 1 the sensor then
//! the controller. Under `hybrid` with SCHED_FIFO the first stage of a core has the higher
//! priority, so the second one, woken a little earlier ([`second_ahead_ns`]) and polling, is
//! preempted when the first wakes, stays runnable but off the CPU while the first spins, and
//! polls again the instant it sleeps: at most one spinner per core. Without
//! SCHED_FIFO the second stage of a core wakes `GUARD_NS` after the tick instead, when the first
//! has already published and gone back to sleep.
//!
//! `event` puts all four on the last core (a same-core wake-up is several times cheaper than a
//! cross-core one on a host whose idle cores halt), priorities rising along the data path.
//! Five or more cores: one stage per core on cores 1–4, core 0 left to the launcher, the
//! optimiser and the OS.

use std::sync::atomic::{AtomicBool, Ordering};

use obsloop_core::scenario::WaitStrategy;

use crate::settings::Settings;
use crate::wire::stage_topics::Process;

/// Lower stages of a core wake this long after the tick when not running SCHED_FIFO.
pub const GUARD_NS: u64 = 20_000;

/// Where one process runs: its core and its SCHED_FIFO priority.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// The core it pins to.
    pub core: usize,
    /// Its SCHED_FIFO priority (higher runs first).
    pub priority: i32,
    /// Whether this stage shares its core with an earlier stage that spins (`hybrid`).
    pub second_on_core: bool,
}

/// The placement of `role` under `wait` on a machine of `cores` cores: a core each from five
/// cores on, else the stages share the cores there are.
pub fn placement(role: Process, wait: WaitStrategy, cores: usize) -> Placement {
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
            priority: event_priority(role),
            second_on_core: false,
        },
        WaitStrategy::Spin | WaitStrategy::Hybrid => {
            let (core, second) = match role {
                Process::Plant => (0, false),
                Process::Ekf => (0, true),
                Process::Sensor => (1, false),
                Process::Controller => (1, true),
                Process::Optimiser | Process::Recorder => (0, false),
            };
            Placement {
                core: core.min(cores.saturating_sub(1)),
                priority: if second { 70 } else { 80 },
                second_on_core: second,
            }
        }
    }
}

/// `event`'s priorities on one core, rising along the data path (plant 50 … controller 80): a
/// stage's wake-up of the next one preempts it on the spot, at the return from the wake, so
/// the sample goes down the chain before any stage goes back to sleep. (Falling priorities made
/// each stage wait for its upstream to finish going to sleep, timer set-up included.)
fn event_priority(role: Process) -> i32 {
    match role {
        Process::Optimiser | Process::Recorder => 40,
        stage => 50 + 10 * stage.index() as i32,
    }
}

/// How long before a tick the plant starts spinning for it, and downstream stages start polling.
///
/// At 1 kHz: 100 µs and 150 µs, longer than a timer wake-up is usually late on the hosts measured
/// (docs/measurements/2026-12-15-loop-latency.md), so the spin absorbs it; at high rates at most a
/// quarter period each, so spinning never fills a core (the kernel throttles a SCHED_FIFO task that
/// does).
pub fn leads_ns(period_ns: u64) -> (u64, u64) {
    let plant = 100_000.min(period_ns / 4);
    let stage = 150_000.min(period_ns / 4);
    (plant, stage)
}

/// How much earlier than its core-mate the second stage of a core wakes (`hybrid` under
/// SCHED_FIFO): [`SECOND_AHEAD_NS`] when its poll window then still fits in a quarter period,
/// else nothing.
///
/// Why: woken with its core-mate, the second stage first runs when the core-mate sleeps after
/// its output, and only then returns from its own timer read, which re-arms the periodic
/// timerfd: on the data path, since the controller's input comes right after the sensor's
/// output. Woken well ahead, it is polling in user space when the core-mate's timer preempts it
/// and polls again the instant it has the core back. Only well ahead: a core leaving idle is
/// slow to run anyone, so 20 µs ahead the stage still first ran after its core-mate, and its
/// re-arm, then the core's earliest timer, reprogrammed the timer hardware; woken together, the
/// re-arm lands behind the core-mate's, already programmed, for free. The figures:
/// docs/measurements/2026-12-15-loop-latency.md, "The figures behind the wait strategies".
pub fn second_ahead_ns(period_ns: u64) -> u64 {
    let (_, lead) = leads_ns(period_ns);
    if lead + SECOND_AHEAD_NS <= period_ns / 4 {
        SECOND_AHEAD_NS
    } else {
        0
    }
}

/// See [`second_ahead_ns`].
pub const SECOND_AHEAD_NS: u64 = 60_000;

/// Whether this process ended up SCHED_FIFO.
static REALTIME: AtomicBool = AtomicBool::new(false);

/// Whether this process runs SCHED_FIFO.
pub fn realtime() -> bool {
    REALTIME.load(Ordering::Relaxed)
}

/// Applies `--pin` / `--rt` for `role`. Spinning stages that share a core never go SCHED_FIFO
/// (a FIFO spinner would starve its core-mate for good).
pub fn place(role: Process, s: &Settings) -> Placement {
    let cores = num_cores();
    let p = placement(role, s.wait, cores);
    let name = role.name();
    if s.pin && !pin(p.core) {
        eprintln!("obsloop-{name}: warning: could not pin to core {}", p.core);
    }
    let spin_shared = s.wait == WaitStrategy::Spin && role != Process::Plant && cores < 5;
    if s.rt && !spin_shared {
        match go_realtime(p.priority) {
            Ok(()) => REALTIME.store(true, Ordering::Relaxed),
            Err(e) => eprintln!("obsloop-{name}: warning: {e}; running without real-time priority"),
        }
    }
    p
}

/// Pins the calling process to `core`; false if that core does not exist or pinning failed.
///
/// The core is named directly rather than looked up in `core_affinity::get_core_ids()`, which
/// lists only the cores of the *inherited* mask (a parent started under `taskset` would
/// otherwise make every other core unreachable).
pub fn pin(core: usize) -> bool {
    core < num_cores() && core_affinity::set_for_current(core_affinity::CoreId { id: core })
}

/// Online cores of the machine (not of the inherited affinity mask).
pub fn num_cores() -> usize {
    // SAFETY: sysconf with a constant name.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n > 0 { n as usize } else { 1 }
}

/// SCHED_FIFO at `priority` and all memory locked. On failure the process keeps SCHED_OTHER
/// and the error says why.
pub fn go_realtime(priority: i32) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` outlives the call.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(format!(
            "SCHED_FIFO refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    // SAFETY: flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(format!(
            "mlockall refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    Ok(())
}
