//! The whole `main` of a service binary: signals, timer slack, arguments, the scenario's sizes,
//! the stage built as the in-process simulation builds it, the runner, the exit code.

use std::process::ExitCode;

use clap::Parser;

use nalgebra::{DefaultAllocator, Dim};
use obsloop_core::error::Error;

use obsloop_core::dims::{Alloc, InputDim};
use obsloop_core::scenario::{SizedScenario, WithDims};
use obsloop_core::sim::Stages;

use super::Process;
use super::runner::{Runner, Source, Task};
use super::settings::{ServiceArgs, Settings};
use super::tasks::{ControllerTask, EkfTask, PlantTask, SensorTask};

/// Runs the process `p` with the command line's arguments: bad input exits 2, a run-time
/// failure 1, success 0; errors go to stderr prefixed with the process name.
pub fn main(p: Process) -> ExitCode {
    match start(p) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("obsloop-{p}: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn start(p: Process) -> Result<(), Error> {
    super::signal::install();
    super::clock::set_timer_slack_1ns();
    let a = ServiceArgs::parse();
    let info = super::report::RunInfo::read(&a.run_dir)?;
    let s = Settings::from_config(&info.config, info.run_id, &a.run_dir, a.seed_offset)?;
    if p == Process::Recorder {
        return super::recorder::run(&s);
    }
    s.scenario.with_dims(Dispatch(p, &s))?
}

struct Dispatch<'a>(Process, &'a Settings);

impl WithDims for Dispatch<'_> {
    type Output = Result<(), Error>;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>) -> Self::Output
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let Dispatch(p, s) = self;
        let n = f.lqr.n();
        if p == Process::Optimiser {
            return super::optimiser::run(s, f);
        }
        let st = stages(s, f);
        match p {
            Process::Plant => run_source(s, PlantTask::new(st.plant, s.ticks, s.period_ns)),
            Process::Sensor => run_stage(s, SensorTask::new(st.sensor, n)),
            Process::Ekf => run_stage(s, EkfTask::new(st.ekf, s.ticks)),
            Process::Controller => run_stage(s, ControllerTask::new(st.controller, s.period_ns)),
            Process::Optimiser | Process::Recorder => unreachable!("handled above"),
        }
    }
}

/// The run's four stages, built by the same constructor as `obsloop simulate`, at the loop's
/// period.
pub fn stages<N: Dim, NU: InputDim, M: Dim>(
    s: &Settings,
    f: &SizedScenario<N, NU, M>,
) -> Stages<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    stages_at(f, s.args.seed, s.period_ns)
}

/// The run's stages from what a recording keeps (seed, period): `obsloop replay` rebuilds the
/// EKF and controller with this, the very constructor the processes used.
pub fn stages_at<N: Dim, NU: InputDim, M: Dim>(
    f: &SizedScenario<N, NU, M>,
    seed: u64,
    period_ns: u64,
) -> Stages<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    Stages::at_period(
        f,
        f.gains.clone(),
        f.x0.clone(),
        seed,
        period_ns as f64 * 1e-9,
    )
}

/// One downstream loop stage as a process: its node, the runner, the report.
pub fn run_stage<T: Task>(s: &Settings, task: T) -> Result<(), Error> {
    let node = super::node::create(s.run_id(), T::PROCESS.name())?;
    Runner::new(&node, s, task)?.run(&node).map(|_| ())
}

/// The loop's source (the plant) as a process: its node, the runner, the report.
pub fn run_source<T: Source>(s: &Settings, task: T) -> Result<(), Error> {
    let node = super::node::create(s.run_id(), T::PROCESS.name())?;
    Runner::source(&node, s, task)?.run(&node).map(|_| ())
}
