//! obsloop's real-time runtime: the loop's processes over iceoryx2 shared memory, on the
//! mathematics of `obsloop-core` (re-exported by the `obsloop` package as `obsloop::runtime`,
//! its feature `runtime`, on by default).
//!
//! Where things are:
//! - [`runner`]: the one stage runner (waiting, sequence checks, staleness, transport, telemetry,
//!   shutdown) and the [`runner::Task`] trait every stage implements ([`runner::Source`] too
//!   for the plant, the loop's source);
//! - [`tasks`]: the plant, sensor, EKF and controller as tasks of the runner;
//! - [`waiter`]: how a downstream stage waits for its input (hybrid, event, spin); [`wake`]:
//!   the futex counter the `event` strategy sleeps on;
//! - [`placement`]: which core and priority each process gets, pinning, SCHED_FIFO;
//! - [`msg`]: every payload (the message contract); [`contract`]: the contract as data, for
//!   outside processes (`obsloop schema`); [`topics`]: service names and QoS;
//!   [`gain_status`]: the gain-outcome blackboard; [`shm`]: shared-memory clean-up;
//! - [`settings`]: the arguments every process shares and their one validation;
//! - [`report`]: what each process reports and the run summary; [`telemetry`]: histograms,
//!   time series and the report files;
//! - [`service`]: the whole `main` of a service binary; [`optimiser`]: the optimiser process;
//!   [`side`]: the one runner of the processes beside the loop (the optimiser, the recorder,
//!   the bridge) and the [`side::SideProcess`] trait they implement;
//!   [`recorder`]: the recorder process, writing the format of [`record`]; [`replay`]: a
//!   recording through the EKF and controller tasks again, compared bit for bit; [`top`]: the
//!   live view of a running loop, from its telemetry topics.

#![warn(missing_docs)]

pub mod clock;
pub mod contract;
mod contract_gen;
pub mod gain_status;
pub mod gains_client;
pub mod mcap_export;
pub mod msg;
pub mod node;
pub mod optimiser;
pub mod placement;
pub mod poll;
pub mod pool_rc;
pub mod ports;
pub mod process;
pub mod record;
pub mod recorder;
pub mod replay;
pub mod report;
pub mod runner;
pub mod schedule;
pub mod service;
pub mod settings;
pub mod shm;
pub mod side;
pub mod signal;
pub mod tasks;
pub mod telemetry;
pub mod top;
pub mod topics;
pub mod waiter;
pub mod wake;

#[cfg(test)]
mod tests;

pub use process::{Process, StageTopics};

/// The iceoryx2 service type every obsloop process uses: `ipc::Service` with its per-sample
/// reference count taken from a recycling pool, so publishing allocates nothing after warm-up
/// ([`pool_rc`]). Shared memory is laid out as with `ipc::Service`, so the two interoperate.
pub use pool_rc::Ipc;
