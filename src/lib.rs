//! obsloop: augmented state feedback that keeps a linear system with nonlinear measurements
//! observable while LQR stabilises it (Alaeddini, Morgansen & Mesbahi), as a library of the
//! paper's mathematics, the EKF and the in-process simulation, plus (feature `runtime`, on by
//! default) the real-time loop as iceoryx2 processes. The mathematics knows nothing of
//! processes and builds without the runtime: `cargo test --no-default-features`.
//!
//! Each of the paper's equations is one named function; its doc comment carries the equation's
//! label from the paper's source (`CARE`, `TV_opt_ctrl`, `EmpObsGram`, `Gamma`, `ModCost`, …).

pub mod adjoint;
pub mod admission;
#[cfg(feature = "zenoh")]
pub mod bridge;
pub mod controller;
pub mod cost;
pub mod dims;
pub mod ekf;
pub mod error;
pub mod fault;
pub mod gains;
pub mod lqr;
pub mod measurement;
pub mod ode;
pub mod optimiser;
pub mod plant;
pub mod process;
pub mod real;
pub mod report;
pub mod rng;
pub mod robust;
#[cfg(feature = "runtime")]
pub mod runtime;
pub mod scenario;
pub mod sensitivity;
pub mod sensor;
pub mod sim;
pub mod stage;
pub mod system;

pub use error::Error;
