//! obsloop: augmented state feedback that keeps a linear system with nonlinear measurements
//! observable while LQR stabilises it (Alaeddini, Morgansen & Mesbahi), as a library of the
//! paper's mathematics, the EKF, the in-process simulation and scenario files. It knows nothing
//! of processes: the real-time loop over iceoryx2 is `obsloop-runtime`, on top of this crate
//! (`cargo test -p obsloop-core` builds and tests the mathematics alone).
//!
//! Each of the paper's equations is one named function; its doc comment carries the equation's
//! label from the paper's source (`CARE`, `TV_opt_ctrl`, `EmpObsGram`, `Gamma`, `ModCost`, …).

#![warn(missing_docs)]

pub mod adjoint;
pub mod admission;
pub mod choices;
pub mod controller;
pub mod cost;
pub mod dims;
pub mod ekf;
pub mod error;
pub mod fault;
pub mod gains;
pub mod lqr;
pub mod measurement;
pub mod names;
pub mod ode;
pub mod optimiser;
pub mod plant;
pub mod process;
pub mod real;
pub mod report;
pub mod rng;
pub mod robust;
pub mod scenario;
pub mod sensitivity;
pub mod sensor;
pub mod sim;
pub mod stage;
pub mod system;

pub use error::Error;
