//! obsloop: augmented state feedback that keeps a linear system with nonlinear measurements
//! observable while LQR stabilises it (Alaeddini, Morgansen & Mesbahi), as a library of the
//! paper's mathematics plus the message types of the real-time loop.
//!
//! Each of the paper's equations is one named function; its doc comment carries the equation's
//! label from the paper's source (`CARE`, `TV_opt_ctrl`, `EmpObsGram`, `Gamma`, `ModCost`, …).

pub mod controller;
pub mod cost;
pub mod ekf;
pub mod fault;
pub mod gains;
pub mod lqr;
pub mod measurement;
pub mod ode;
pub mod optimiser;
pub mod plant;
pub mod pool_rc;
pub mod real;
pub mod rng;
pub mod scenario;
pub mod sensitivity;
pub mod sensor;
pub mod sim;
pub mod stage;
pub mod system;
pub mod transport;
