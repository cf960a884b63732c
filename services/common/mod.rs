//! Wiring shared by the service binaries (included with `#[path]`, so each binary compiles the
//! parts it uses): arguments, the clock, pinning and priorities, signals, telemetry, the input
//! wait strategies and the controller's per-tick path.
#![allow(dead_code)]

pub mod args;
pub mod clock;
pub mod controller_tick;
pub mod layout;
pub mod node;
pub mod relay;
pub mod rt;
pub mod signal;
pub mod stage;
pub mod telemetry;
pub mod waiter;

use std::process::ExitCode;

/// Runs a service body: bad input exits 2, a runtime failure 1, success 0; errors go to stderr
/// prefixed with the service name.
pub fn exit_with(name: &str, r: Result<(), args::ServiceError>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("obsloop-{name}: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
