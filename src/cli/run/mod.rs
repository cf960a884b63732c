//! `obsloop run`: the real-time loop as separate processes over iceoryx2.
//!
//! Starts `obsloop-sensor`, `-ekf`, `-controller`, `-optimiser` and `-plant` (found next to this
//! executable) under one run id, waits for the plant's last tick to pass through the chain,
//! stops the optimiser, then reads each process's telemetry from the run directory and prints
//! the latency table (or `--json`) and writes `summary.json` and `timeseries.csv` there.

mod summary;
mod supervise;

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use obsloop::scenario::{Scenario, WaitStrategy, validate_rate};
use obsloop::transport;

use super::CliError;

pub use summary::print_table;
pub use supervise::launch;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Built-in scenario name (holonomic, consensus) or path to a scenario TOML.
    #[arg(long, default_value = "holonomic")]
    pub scenario: String,
    /// Run length in seconds (default: the scenario's `runtime.duration_s`, 10 s built in).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Loop rate (default `runtime.rate_hz`, 1 kHz built in).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// How downstream stages wait: hybrid (time-triggered, default), event or spin.
    #[arg(long, value_enum)]
    pub wait: Option<WaitStrategy>,
    /// Names every iceoryx2 service and shared-memory file of the run (default: pid + time).
    #[arg(long)]
    pub run_id: Option<String>,
    /// Print the JSON summary instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Run directory (default `runs/<run-id>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pin each process to its layout core (default for hybrid and spin).
    #[arg(long, conflicts_with = "no_pin")]
    pub pin: bool,
    #[arg(long)]
    pub no_pin: bool,
    /// SCHED_FIFO + mlockall for the stages (default for hybrid); falls back with a warning.
    #[arg(long, conflicts_with = "no_rt")]
    pub rt: bool,
    #[arg(long)]
    pub no_rt: bool,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds until the optimiser publishes its gains (default: 30 % of the run, at most 0.5 s).
    #[arg(long)]
    pub gain_delay: Option<f64>,
    /// Start a sensor, EKF, controller or optimiser again when it dies before the end (at most
    /// `MAX_RESTARTS` times each).
    #[arg(long)]
    pub restart: bool,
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

/// The processes of a run, in start order (the plant last: it paces the loop once all are up).
pub const PROCESSES: [&str; 5] = ["sensor", "ekf", "controller", "optimiser", "plant"];
const LOOP_PROCESSES: [&str; 4] = ["plant", "sensor", "ekf", "controller"];
/// Histograms in the summary: (name, process that recorded it).
const HISTOGRAMS: [(&str, &str); 6] = [
    ("wake", "plant"),
    ("sensor", "sensor"),
    ("ekf", "ekf"),
    ("controller", "controller"),
    ("e2e", "plant"),
    ("swap", "controller"),
];

/// A resolved `run`: what the processes get on their command lines.
#[derive(Debug, Clone)]
pub struct Plan {
    pub scenario: String,
    pub run_id: String,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub wait: WaitStrategy,
    pub out: PathBuf,
    pub pin: bool,
    pub rt: bool,
    pub seed: u64,
    pub gain_delay: Option<f64>,
    pub restart: bool,
}

impl Plan {
    pub fn from_args(a: &Args) -> Result<Self, CliError> {
        let sc = Scenario::load(&a.scenario)?;
        let rate_hz = a.rate_hz.unwrap_or(sc.runtime.rate_hz);
        validate_rate("--rate-hz", rate_hz).map_err(|e| CliError::Input(e.to_string()))?;
        let duration_s = a.duration.unwrap_or(sc.runtime.duration_s);
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(CliError::Input(format!(
                "--duration: must be a finite number of seconds > 0, got {duration_s}"
            )));
        }
        if let Some(d) = a.gain_delay
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(CliError::Input(format!(
                "--gain-delay: must be a finite number of seconds >= 0, got {d}"
            )));
        }
        let wait = a.wait.unwrap_or(sc.runtime.wait);
        let run_id = a.run_id.clone().unwrap_or_else(|| {
            let ms = SystemTime::now()
                .duration_since(SystemTime::UNIX_EPOCH)
                .unwrap_or_default()
                .as_millis();
            format!("{}-{ms}", std::process::id())
        });
        transport::validate_run_id(&run_id)
            .map_err(|e| CliError::Input(format!("--run-id: {e}")))?;
        let out = a
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&run_id));
        std::fs::create_dir_all(&out)
            .map_err(|e| CliError::Failed(format!("cannot create {}: {e}", out.display())))?;
        let out = out.canonicalize().unwrap_or(out);
        Ok(Self {
            scenario: a.scenario.clone(),
            run_id,
            rate_hz,
            duration_s,
            wait,
            out,
            pin: !a.no_pin && (a.pin || wait != WaitStrategy::Event),
            rt: !a.no_rt && (a.rt || wait == WaitStrategy::Hybrid),
            seed: a.seed,
            gain_delay: a.gain_delay,
            restart: a.restart,
        })
    }

    /// The arguments every service of this run gets (`seed_offset` varies a restarted sensor's
    /// noise).
    fn command_line(&self, seed_offset: u64) -> Vec<String> {
        let mut v = vec![
            "--scenario".into(),
            self.scenario.clone(),
            "--run-id".into(),
            self.run_id.clone(),
            "--rate-hz".into(),
            self.rate_hz.to_string(),
            "--duration".into(),
            self.duration_s.to_string(),
            "--wait".into(),
            self.wait.as_str().into(),
            "--out".into(),
            self.out.display().to_string(),
            "--seed".into(),
            self.seed.wrapping_add(seed_offset).to_string(),
        ];
        if self.pin {
            v.push("--pin".into());
        }
        if self.rt {
            v.push("--rt".into());
        }
        if let Some(d) = self.gain_delay {
            v.extend(["--gain-delay".into(), d.to_string()]);
        }
        v
    }
}

/// Where the service binaries are: next to the running executable (or its parent, for test
/// and bench executables under `target/<profile>/deps`).
pub fn service_binary(name: &str) -> Result<PathBuf, CliError> {
    let exe = std::env::current_exe().map_err(|e| CliError::Failed(format!("current_exe: {e}")))?;
    let file = format!("obsloop-{name}{}", std::env::consts::EXE_SUFFIX);
    let dir = exe.parent().unwrap_or(Path::new("."));
    for d in [Some(dir), dir.parent()].into_iter().flatten() {
        let p = d.join(&file);
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(CliError::Failed(format!(
        "{file} not found next to {}: build all binaries (cargo build --release)",
        exe.display()
    )))
}

pub fn main(args: Args) -> Result<(), CliError> {
    let plan = Plan::from_args(&args)?;
    let summary = launch(&plan)?;
    if args.json {
        super::print_json(&summary);
    } else {
        print_table(&summary);
    }
    let failed: Vec<String> = summary["processes"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|p| p["exit_code"].as_i64() != Some(0))
        .map(|p| format!("{} ({})", p["name"].as_str().unwrap_or(""), p["exit_code"]))
        .collect();
    if !failed.is_empty() {
        return Err(CliError::Failed(format!(
            "processes failed: {}",
            failed.join(", ")
        )));
    }
    Ok(())
}
