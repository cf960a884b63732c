//! The whole `main` of a service binary: signals, timer slack, arguments, the scenario's sizes,
//! the stage built as the in-process simulation builds it, the runner, the exit code.

use std::process::ExitCode;

use clap::Parser;

use nalgebra::{DefaultAllocator, Dim};
use obsloop_core::error::Error;

use obsloop_core::dims::{Alloc, InputDim};
use obsloop_core::scenario::{SizedScenario, WithDims};

use crate::pipeline::runner::{Runner, Source, Task};
use crate::pipeline::tasks::{ControllerTask, EkfTask, PlantTask, SensorTask};
/// The run's stages, as every service builds them (they live with the tasks).
pub use crate::pipeline::tasks::{stages, stages_at};
use crate::settings::{ServiceArgs, Settings};
use crate::wire::stage_topics::Process;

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
    crate::sys::signal::install();
    crate::sys::clock::set_timer_slack_1ns();
    let a = ServiceArgs::parse();
    let info = crate::observe::report::RunInfo::read(&a.run_dir)?;
    let s = Settings::from_config(&info.config, info.run_id, &a.run_dir, a.seed_offset)?;
    if p == Process::Recorder {
        return crate::processes::recorder::run(&s);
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
            return crate::processes::optimiser::run(s, f);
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

/// One downstream loop stage as a process: its node, the runner, the report.
pub fn run_stage<T: Task>(s: &Settings, task: T) -> Result<(), Error> {
    let node = crate::transport::node::create(s.run_id(), T::PROCESS.name())?;
    Runner::new(&node, s, task)?.run(&node).map(|_| ())
}

/// The loop's source (the plant) as a process: its node, the runner, the report.
pub fn run_source<T: Source>(s: &Settings, task: T) -> Result<(), Error> {
    let node = crate::transport::node::create(s.run_id(), T::PROCESS.name())?;
    Runner::source(&node, s, task)?.run(&node).map(|_| ())
}
