//! obsloop: augmented state feedback that keeps a linear system with nonlinear measurements
//! observable while LQR stabilises it (Alaeddini, Morgansen & Mesbahi).
//!
//! This package is the command line (`obsloop`), the service binaries and the figures; the work
//! is done by the workspace's crates, re-exported here under one name:
//! - [`obsloop_core`] (its modules at this crate's root): the paper's mathematics, the EKF, the
//!   in-process simulation and scenario files. It knows nothing of processes;
//! - [`runtime`] (`obsloop-runtime`, feature `runtime`, on by default): the real-time loop as
//!   iceoryx2 processes;
//! - [`bridge`] (`obsloop-bridge`, feature `zenoh`): a run's low-rate topics over Zenoh;
//! - [`view`] (feature `runtime`): the live view's rendering with ratatui.

pub use obsloop_core::*;

#[cfg(feature = "zenoh")]
pub use obsloop_bridge as bridge;
#[cfg(feature = "runtime")]
pub use obsloop_runtime as runtime;
#[cfg(feature = "runtime")]
pub mod view;
