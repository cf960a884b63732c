//! The `obsloop` command line: evaluate, optimise, simulate and reproduce the paper, and run the
//! real-time loop.

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "obsloop",
    version,
    about = "Observability-enhancing augmented LQR, as a real-time loop"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// LQR, u(x0), J, the empirical observability Gramian and the Theorem 1 margin of a scenario.
    Evaluate(cli::evaluate::Args),
    /// Optimise the gains k1..k4 (eq. ModCost) with forward-sensitivity gradients.
    Optimise(cli::optimise::Args),
    /// One closed-loop run (plant, noisy sensor, EKF, controller) in-process.
    Simulate(cli::simulate::Args),
    /// Regenerate the paper's figures and a report.
    Reproduce(cli::reproduce::Args),
    /// Run the real-time loop as separate processes over iceoryx2 (the default command).
    #[cfg(feature = "runtime")]
    Run(cli::run::Args),
    /// Gain sets for a running loop.
    #[cfg(feature = "runtime")]
    Gains(cli::gains::Args),
    /// The message contract of a run (JSON, a Python module or a C header), for your own plant
    /// or sensor.
    #[cfg(feature = "runtime")]
    Schema(cli::schema::Args),
    /// Replay a recorded run (`run --record`) through the EKF and controller, bit for bit.
    #[cfg(feature = "runtime")]
    Replay(cli::replay::Args),
    /// A recorded run as one CSV per topic.
    #[cfg(feature = "runtime")]
    Export(cli::export::Args),
    /// A run as PNGs: latency percentiles; from a recording, estimates, controls, misses.
    #[cfg(feature = "runtime")]
    Plot(cli::plot::Args),
    /// Bridge a run's gain sets in, gain status and estimates out, over Zenoh.
    #[cfg(feature = "zenoh")]
    Bridge(cli::bridge::BridgeArgs),
    /// Print what a run's bridge sends out over Zenoh (from any host), one JSON line each.
    #[cfg(feature = "zenoh")]
    Watch(cli::bridge::WatchArgs),
    /// The live view of a running loop: per-stage latency, misses, gains, estimate error,
    /// observability.
    #[cfg(feature = "runtime")]
    Top(cli::top::Args),
}

fn main() -> ExitCode {
    let parsed = Cli::parse();
    let result = match parsed.command {
        Some(Command::Evaluate(a)) => cli::evaluate::main(a),
        Some(Command::Optimise(a)) => cli::optimise::main(a),
        Some(Command::Simulate(a)) => cli::simulate::main(a),
        Some(Command::Reproduce(a)) => cli::reproduce::main(a),
        #[cfg(feature = "runtime")]
        Some(Command::Run(a)) => cli::run::main(a),
        #[cfg(feature = "runtime")]
        Some(Command::Gains(a)) => cli::gains::main(a),
        #[cfg(feature = "runtime")]
        Some(Command::Schema(a)) => cli::schema::main(a),
        #[cfg(feature = "runtime")]
        Some(Command::Replay(a)) => cli::replay::main(a),
        #[cfg(feature = "runtime")]
        Some(Command::Export(a)) => cli::export::main(a),
        #[cfg(feature = "runtime")]
        Some(Command::Plot(a)) => cli::plot::main(a),
        #[cfg(feature = "zenoh")]
        Some(Command::Bridge(a)) => cli::bridge::bridge(a),
        #[cfg(feature = "zenoh")]
        Some(Command::Watch(a)) => cli::bridge::watch_cmd(a),
        #[cfg(feature = "runtime")]
        Some(Command::Top(a)) => cli::top::main(a),
        #[cfg(feature = "runtime")]
        None => cli::run::main(cli::run::Args::defaults()),
        #[cfg(not(feature = "runtime"))]
        None => Err(cli::CliError::Input(
            "built without the `runtime` feature: give a command (evaluate, optimise, simulate, reproduce)".into(),
        )),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("obsloop: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
