//! obsloop's real-time runtime: the loop's processes over iceoryx2 shared memory, on the
//! mathematics of `obsloop-core` (re-exported by the `obsloop` package as `obsloop::runtime`,
//! its feature `runtime`, on by default).
//!
//! One folder a concept, each depending only on those listed before it:
//! - [`sys`]: stop signals, the monotonic clock, the poll-until-a-deadline helper;
//! - [`wire`]: every payload and the topic that carries it, the run's topic names and QoS;
//! - [`transport`]: the typed ports over iceoryx2 ([`transport::ports`]: `Input`, `Output`),
//!   the wake counter, nodes, shared-memory clean-up, the gain board and the gains client;
//! - [`settings`]: the run's one resolved configuration (`run.json`) and its validation;
//!   [`run_dir`]: the name of every file in a run's directory;
//! - [`observe`]: histograms, telemetry, reports, the run summary, `top`'s board;
//! - [`pipeline`]: the one stage runner and the four stages as its tasks, waiting, the tick
//!   schedule, placement;
//! - [`recording`]: the recording format, replay, the MCAP export;
//! - [`processes`]: the runner of the processes beside the loop, the optimiser, the recorder,
//!   the `main` of every service binary;
//! - [`outside`]: the contract as data for outside processes, and its Python and C renderings.
//!
//! The modules are also named at the crate's root (`obsloop_runtime::msg`, `::runner`, …), the
//! paths the binaries, tests and outside crates use.

#![warn(missing_docs)]

pub mod observe;
pub mod outside;
pub mod pipeline;
pub mod processes;
pub mod recording;
pub mod run_dir;
pub mod settings;
pub mod sys;
pub mod transport;
pub mod wire;

#[cfg(test)]
mod tests;

pub use observe::{board as top, report, telemetry};
pub use outside::{codegen, contract};
pub use pipeline::{placement, runner, schedule, tasks, waiter};
pub use processes::{optimiser, recorder, service, side};
pub use recording::{mcap_export, record, replay};
pub use sys::{clock, poll, signal};
pub use transport::{gain_status, gains_client, node, pool_rc, ports, shm, wake};
pub use wire::{error, message, msg, stage_topics as process, topics};

pub use wire::stage_topics::{Process, StageTopics};

/// The iceoryx2 service type every obsloop process uses: `ipc::Service` with its per-sample
/// reference count taken from a recycling pool, so publishing allocates nothing after warm-up
/// ([`pool_rc`]). Shared memory is laid out as with `ipc::Service`, so the two interoperate.
pub use pool_rc::Ipc;
