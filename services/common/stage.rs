//! Per-process set-up shared by the stages: placement (pinning, SCHED_FIFO), the stage objects
//! built exactly as the in-process simulation builds them, and the input waiter.

use iceoryx2::prelude::*;
use obsloop::scenario::{SizedScenario, WaitStrategy};
use obsloop::sim::Stages;
use obsloop::transport::Ipc;
use obsloop::transport::{Topic, open_event};

use super::args::{ServiceError, Settings};
use super::layout::{GUARD_NS, Placement, Role, leads_ns, placement};
use super::rt;
use super::waiter::{Mode, Waiter};

/// Whether this process ended up SCHED_FIFO.
static REALTIME: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

pub fn realtime() -> bool {
    REALTIME.load(std::sync::atomic::Ordering::Relaxed)
}

/// Applies `--pin` / `--rt` for `role`. Spinning stages that share a core never go SCHED_FIFO
/// (a FIFO spinner would starve its core-mate for good).
pub fn place(role: Role, s: &Settings) -> Placement {
    let cores = rt::num_cores();
    let p = placement(role, s.wait, cores);
    let name = role.name();
    if s.args.pin && !rt::pin(p.core) {
        eprintln!("obsloop-{name}: warning: could not pin to core {}", p.core);
    }
    let spin_shared = s.wait == WaitStrategy::Spin && role != Role::Plant && cores < 5;
    if s.args.rt && !spin_shared {
        match rt::go_realtime(p.priority) {
            Ok(()) => REALTIME.store(true, std::sync::atomic::Ordering::Relaxed),
            Err(e) => eprintln!("obsloop-{name}: warning: {e}; running without real-time priority"),
        }
    }
    p
}

/// The run's four stages, built by the same constructor as `obsloop simulate`, at the loop's
/// period.
pub fn stages<const N: usize, const NU: usize, const M: usize>(
    s: &Settings,
    f: &SizedScenario<N, NU, M>,
) -> Stages<N, NU, M> {
    let mut f = f.clone();
    f.ekf.sample_period = s.period_ns as f64 * 1e-9;
    Stages::new(&f, f.gains, f.x0, s.args.seed)
}

/// The input waiter for `role` under the run's strategy.
pub fn waiter(
    node: &Node<Ipc>,
    s: &Settings,
    role: Role,
    input: Topic,
) -> Result<Waiter, ServiceError> {
    let p = placement(role, s.wait, rt::num_cores());
    let mode = match s.wait {
        WaitStrategy::Spin => Mode::Spin,
        WaitStrategy::Event => Mode::Event(Box::new(
            open_event(node, s.run_id(), input)?
                .listener_builder()
                .create()
                .map_err(|e| ServiceError::Failed(format!("listener: {e:?}")))?,
        )),
        WaitStrategy::Hybrid => {
            let (_, lead_ns) = leads_ns(s.period_ns);
            // Without SCHED_FIFO the core-mate must not wake while the first stage spins.
            let (lead_ns, offset_ns) = if p.second_on_core && !realtime() {
                (0, GUARD_NS)
            } else {
                (lead_ns, 0)
            };
            Mode::Hybrid { lead_ns, offset_ns }
        }
    };
    Ok(Waiter::new(mode, s.period_ns))
}
