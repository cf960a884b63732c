//! `obsloop run`: the real-time loop as separate processes over iceoryx2.
//!
//! Starts `obsloop-sensor`, `-ekf`, `-controller`, `-optimiser` and `-plant` (found next to this
//! executable) under one run id, waits for the plant's last tick to pass through the chain,
//! stops the optimiser, then reads each process's report from the run directory and prints
//! the latency table (or `--json`) and writes `summary.json` and `timeseries.csv` there.

mod external;
mod summary;
mod supervise;
mod verdict;

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use obsloop::runtime::Process;
use obsloop::runtime::report::{RunSummary, Verdict};
use obsloop::runtime::settings::{LoopArgs, Settings};
use obsloop::scenario::WaitStrategy;

use super::CliError;

pub use summary::print_table;
pub use supervise::launch;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub run: LoopArgs,
    /// Names every iceoryx2 service and shared-memory file of the run (default: pid + time).
    #[arg(long)]
    pub run_id: Option<String>,
    /// Print the JSON summary instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Pin each process to its layout core (the default).
    #[arg(long, conflicts_with = "no_pin")]
    pub pin: bool,
    #[arg(long)]
    pub no_pin: bool,
    /// SCHED_FIFO + mlockall for the stages and cores kept out of deep idle (default for hybrid
    /// and event); falls back with a warning.
    #[arg(long, conflicts_with = "no_rt")]
    pub rt: bool,
    #[arg(long)]
    pub no_rt: bool,
    /// Start a sensor, EKF, controller or optimiser again when it dies before the end (at most
    /// `MAX_RESTARTS` times each).
    #[arg(long)]
    pub restart: bool,
    /// Keep every core awake for the run with a SCHED_IDLE busy loop per core: an idle core
    /// that halts is slow to wake. Costs all the idle CPU time (yielded to any other task).
    #[arg(long)]
    pub keep_awake: bool,
    /// Loop stages run by your own processes (plant, sensor, ekf, controller; comma-separated;
    /// default: the scenario's `runtime.external`). The launcher starts the others, prints the
    /// services and the contract command, and waits `--connect-timeout` for these to publish.
    #[arg(long, value_delimiter = ',')]
    pub external: Option<Vec<String>>,
    /// Show the live view (`obsloop top`) in this terminal while the loop runs; the summary
    /// is printed after it, as without.
    #[arg(long)]
    pub live: bool,
    /// With `--record`: after the run, write the recording as `<run dir>/run.mcap` (as
    /// `obsloop export --mcap`); the summary names the file.
    #[arg(long)]
    pub mcap: bool,
    /// Resolve the run, write `<run dir>/run.json` and its wake counters, print the run
    /// directory and exit: start the services by hand with `--run-dir DIR`.
    #[arg(long)]
    pub prepare: bool,
}

impl Args {
    /// The arguments of a bare `obsloop run`, for `obsloop` with no subcommand.
    pub fn defaults() -> Self {
        #[derive(clap::Parser)]
        struct Bare {
            #[command(flatten)]
            args: Args,
        }
        <Bare as clap::Parser>::parse_from(["run"]).args
    }
}

/// A resolved `run`: the settings every process gets, and what only the launcher does.
#[derive(Debug, Clone)]
pub struct Plan {
    pub s: Settings,
    pub restart: bool,
    pub keep_awake: bool,
    /// Loop stages run by outside processes.
    pub external: Vec<Process>,
    /// `--live`: the view runs in the launcher.
    pub live: bool,
    /// `--mcap`: convert the recording once the run is over.
    pub mcap: bool,
}

impl Plan {
    /// The processes obsloop starts itself.
    pub fn started(&self) -> Vec<Process> {
        Process::ALL
            .into_iter()
            .filter(|p| p.starts_in(self.s.record) && !self.external.contains(p))
            .collect()
    }

    pub fn from_args(a: &Args) -> Result<Self, CliError> {
        let run_id = a.run_id.clone().unwrap_or_else(|| {
            let ms = SystemTime::now()
                .duration_since(SystemTime::UNIX_EPOCH)
                .unwrap_or_default()
                .as_millis();
            format!("{}-{ms}", std::process::id())
        });
        // Read once: the scenario's runtime defaults decide what follows, then the settings.
        let text = obsloop::scenario::source_text(&a.run.scenario)?;
        let scenario = obsloop::scenario::Scenario::from_toml(&text, &a.run.scenario)?;
        let external = match &a.external {
            Some(names) => obsloop::scenario::external_roles("--external", names)
                .map_err(|e| CliError::Input(e.to_string()))?,
            None => scenario.runtime.external.clone(),
        };
        // The wait strategy decides the defaults of --pin and --rt, so resolve it first. With
        // external stages it is `event`: a stage spinning at real-time priority would starve
        // an outside process that is not real-time on the same core.
        let wait = match a.run.wait {
            Some(w) => w,
            None if !external.is_empty() => WaitStrategy::Event,
            None => scenario.runtime.wait,
        };
        let mut run = a.run.clone();
        run.wait = Some(wait);
        // Every strategy pins: `event`'s stages share one core, where a wake-up is a direct
        // hand-over instead of a cross-core interrupt to a halted core.
        let pin = !a.no_pin;
        // A FIFO spinner would starve its core-mate, so spin never defaults to it; event's
        // futex wake-ups are several times faster with cores kept out of deep idle.
        let rt = !a.no_rt && (a.rt || wait != WaitStrategy::Spin);
        let s = Settings::resolve_loaded(run, text, scenario, run_id, pin, rt)?;
        if a.mcap && !s.record {
            return Err(CliError::Input(
                "--mcap converts the recording: it needs --record (or `[runtime] record = true`)"
                    .into(),
            ));
        }
        Ok(Self {
            s,
            restart: a.restart,
            keep_awake: a.keep_awake,
            external,
            live: a.live,
            mcap: a.mcap,
        })
    }
}

/// Where a service binary is: next to the running executable (or its parent, for test and
/// bench executables under `target/<profile>/deps`).
pub fn service_binary(p: Process) -> Result<PathBuf, CliError> {
    let exe = std::env::current_exe().map_err(|e| CliError::Failed(format!("current_exe: {e}")))?;
    let file = p.binary();
    let dir = exe.parent().unwrap_or(Path::new("."));
    for d in [Some(dir), dir.parent()].into_iter().flatten() {
        let path = d.join(&file);
        if path.is_file() {
            return Ok(path);
        }
    }
    Err(CliError::Failed(format!(
        "{file} not found next to {}: build all binaries (cargo build --release)",
        exe.display()
    )))
}

/// Runs the loop, prints its summary and fails (exit 1) when its verdict is `failed`.
pub fn main(args: Args) -> Result<(), CliError> {
    let plan = Plan::from_args(&args)?;
    if args.prepare {
        write_run_info(&plan)?;
        obsloop::runtime::wake::create_all(&plan.s.run_id)?;
        println!("{}", plan.s.out.display());
        return Ok(());
    }
    let show = |s: &RunSummary| match args.json {
        true => super::print_json(s),
        false => print_table(s),
    };
    let summary: RunSummary = launch(&plan, &show)?;
    if summary.verdict == Verdict::Failed {
        let why: Vec<&str> = summary
            .reasons
            .iter()
            .filter(|r| r.verdict == Verdict::Failed)
            .map(|r| r.reason.as_str())
            .collect();
        return Err(CliError::Failed(format!("run failed: {}", why.join("; "))));
    }
    // Asked for and not written: the run is fine, the command did not do all it was told.
    if let Some(e) = summary.mcap.as_ref().and_then(|m| m.error.as_ref()) {
        return Err(CliError::Failed(format!("--mcap: {e}")));
    }
    Ok(())
}

/// Writes `<run dir>/run.json` ([`obsloop::runtime::report::RunInfo`]) for external processes.
pub fn write_run_info(plan: &Plan) -> Result<(), CliError> {
    obsloop::runtime::report::RunInfo::of(&plan.s, &plan.external).write(&plan.s.out)
}
