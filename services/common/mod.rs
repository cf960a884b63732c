//! Wiring shared by the service binaries (included with `#[path]`, so each binary compiles the
//! parts it uses): arguments, the clock, pinning and priorities, signals, telemetry, the input
//! wait strategies and the controller's per-tick path.
#![allow(dead_code)]

pub mod args;
pub mod clock;
pub mod controller_tick;
pub mod layout;
pub mod node;
pub mod passthrough;
pub mod relay;
pub mod rt;
pub mod schedule;
pub mod signal;
pub mod stage;
pub mod telemetry;
pub mod waiter;

use std::marker::PhantomData;
use std::process::ExitCode;

use clap::Parser;
use obsloop::scenario::{SizedScenario, WithDims};

use args::{ServiceArgs, ServiceError, Settings};

/// One service binary's body, run at the scenario's compile-time sizes.
pub trait Service {
    /// The name after `obsloop-` in messages and telemetry.
    const NAME: &'static str;
    /// Checks of the arguments beyond what every service checks.
    fn check(_s: &Settings) -> Result<(), ServiceError> {
        Ok(())
    }
    fn run<const N: usize, const NU: usize, const M: usize>(
        s: &Settings,
        f: &SizedScenario<N, NU, M>,
    ) -> Result<(), ServiceError>;
}

/// The whole `main` of a service binary: signal handling, 1 ns timer slack, arguments, size
/// dispatch and the exit code.
pub fn main<S: Service>() -> ExitCode {
    exit_with(S::NAME, start::<S>())
}

fn start<S: Service>() -> Result<(), ServiceError> {
    signal::install();
    clock::set_timer_slack_1ns();
    let s = Settings::resolve(ServiceArgs::parse())?;
    S::check(&s)?;
    s.scenario
        .with_dims(Dispatch::<S>(&s, PhantomData))
        .map_err(|e| ServiceError::Input(e.to_string()))?
}

struct Dispatch<'a, S>(&'a Settings, PhantomData<S>);

impl<S: Service> WithDims for Dispatch<'_, S> {
    type Output = Result<(), ServiceError>;
    fn run<const N: usize, const NU: usize, const M: usize>(
        self,
        f: &SizedScenario<N, NU, M>,
    ) -> Self::Output {
        S::run(self.0, f)
    }
}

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
