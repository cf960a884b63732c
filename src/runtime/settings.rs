//! The run's settings, from one set of arguments shared by `obsloop run` and every service,
//! resolved against the scenario's `[runtime]` table with one validation.

use std::path::PathBuf;

use crate::error::Error;
use crate::scenario::{Scenario, WaitStrategy, validate_rate};

use super::topics::TransportError;

impl From<TransportError> for Error {
    fn from(e: TransportError) -> Self {
        match e {
            TransportError::RunId(_) => Self::Input(format!("--run-id: {e}")),
            other => Self::Failed(other.to_string()),
        }
    }
}

/// What every process of a run is started with (beyond its run id).
#[derive(Debug, Clone, clap::Args)]
pub struct LoopArgs {
    /// A built-in scenario's name or a scenario TOML file's path.
    #[arg(long, default_value = "holonomic", help = crate::scenario::scenario_help())]
    pub scenario: String,
    /// Run length in seconds (default: the scenario's `runtime.duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Loop rate (default: the scenario's `runtime.rate_hz`).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// How downstream stages wait (default: the scenario's `runtime.wait`).
    #[arg(long, value_enum)]
    pub wait: Option<WaitStrategy>,
    /// Run directory: telemetry and the summary (default `runs/<run-id>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Noise seed (sensor; plant with process noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds until the optimiser publishes its gains (default: 30 % of the run, at most 0.5 s).
    #[arg(long)]
    pub gain_delay: Option<f64>,
    /// Seconds a stage waits for the processes it needs (its upstream, or for the plant the
    /// whole chain, an external process included) before giving up.
    #[arg(long, default_value_t = 30.0)]
    pub connect_timeout: f64,
    /// Record every topic to `<out>/record/` (also `[runtime] record = true`): a recorder
    /// process joins the run, and the plant waits for it before its first tick.
    #[arg(long)]
    pub record: bool,
}

impl LoopArgs {
    /// The arguments of a bare command line for `scenario` (what clap gives with no flags).
    pub fn for_scenario(scenario: &str) -> Self {
        Self {
            scenario: scenario.into(),
            duration: None,
            rate_hz: None,
            wait: None,
            out: None,
            seed: 1,
            gain_delay: None,
            connect_timeout: 30.0,
            record: false,
        }
    }
}

/// One service process: start each by hand with the same `--run-id` (and scenario, rate, wait)
/// to run the loop without `obsloop run`.
#[derive(Debug, Clone, clap::Parser)]
pub struct ServiceArgs {
    #[command(flatten)]
    pub run: LoopArgs,
    /// Names every service of the run; processes of one loop share it.
    #[arg(long)]
    pub run_id: String,
    /// Pin to the layout's core.
    #[arg(long)]
    pub pin: bool,
    /// SCHED_FIFO at the layout's priority, and mlockall.
    #[arg(long)]
    pub rt: bool,
}

/// The resolved settings of a run.
#[derive(Debug, Clone)]
pub struct Settings {
    pub args: LoopArgs,
    pub run_id: String,
    pub scenario: Scenario,
    pub rate_hz: f64,
    pub period_ns: u64,
    pub duration_s: f64,
    pub ticks: u64,
    pub wait: WaitStrategy,
    pub out: PathBuf,
    pub pin: bool,
    pub rt: bool,
    /// `--record` or `[runtime] record`.
    pub record: bool,
}

/// `v` for the option `field` as a span of seconds within [`crate::dims::MAX_SECONDS`] (what
/// every duration, timeout and delay of the runtime and the CLI is checked with); bad input
/// names the field and the value.
pub fn seconds(field: &str, v: f64, allow_zero: bool) -> Result<f64, Error> {
    crate::dims::check_seconds(v, allow_zero).map_err(|e| Error::Input(format!("{field}: {e}")))
}

impl Settings {
    /// Checks every argument against the scenario and creates the run directory.
    pub fn resolve(args: LoopArgs, run_id: String, pin: bool, rt: bool) -> Result<Self, Error> {
        super::topics::validate_run_id(&run_id)?;
        let scenario = Scenario::load(&args.scenario)?;
        let (n, p, m) = (scenario.n(), scenario.p(), scenario.m());
        if let Some((field, message)) = crate::dims::exceeded(&crate::dims::RUN_LIMITS, n, p, m) {
            return Err(Error::Input(format!(
                "scenario: {field}: {message} of obsloop run (the message capacity)"
            )));
        }
        let rate_hz = args.rate_hz.unwrap_or(scenario.runtime.rate_hz);
        validate_rate("--rate-hz", rate_hz).map_err(|e| Error::Input(e.to_string()))?;
        if let Some(reason) = crate::admission::scenario_bounds(&scenario, rate_hz)?.refused {
            return Err(Error::Input(format!("scenario: {reason}")));
        }
        for (field, v, allow_zero) in [
            ("--duration", args.duration, false),
            ("--gain-delay", args.gain_delay, true),
            ("--connect-timeout", Some(args.connect_timeout), false),
        ] {
            v.map(|v| seconds(field, v, allow_zero)).transpose()?;
        }
        let duration_s = args.duration.unwrap_or(scenario.runtime.duration_s);
        let wait = args.wait.unwrap_or(scenario.runtime.wait);
        let out = args.out.clone().unwrap_or_else(|| default_out(&run_id));
        std::fs::create_dir_all(&out)
            .map_err(|e| Error::Failed(format!("cannot create {}: {e}", out.display())))?;
        let out = out.canonicalize().unwrap_or(out);
        Ok(Self {
            period_ns: (1e9 / rate_hz).round() as u64,
            record: args.record || scenario.runtime.record,
            ticks: (duration_s * rate_hz).round().max(1.0) as u64,
            args,
            run_id,
            scenario,
            rate_hz,
            duration_s,
            wait,
            out,
            pin,
            rt,
        })
    }

    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// How long a stage waits for what it needs before giving up (`--connect-timeout`).
    pub fn connect_timeout_ns(&self) -> u64 {
        (self.args.connect_timeout * 1e9) as u64
    }

    /// When the optimiser publishes: `--gain-delay`, else 30 % of the run, at most 0.5 s.
    pub fn gain_delay_s(&self) -> f64 {
        self.args
            .gain_delay
            .unwrap_or((0.3 * self.duration_s).min(0.5))
    }

    /// The command line that gives a service these settings (`seed_offset` varies a restarted
    /// sensor's noise).
    pub fn service_command_line(&self, seed_offset: u64) -> Vec<String> {
        let mut v: Vec<String> = [
            "--scenario",
            &self.args.scenario,
            "--run-id",
            &self.run_id,
            "--rate-hz",
            &self.rate_hz.to_string(),
            "--duration",
            &self.duration_s.to_string(),
            "--wait",
            self.wait.as_str(),
            "--out",
            &self.out.display().to_string(),
            "--seed",
            &self.args.seed.wrapping_add(seed_offset).to_string(),
            "--connect-timeout",
            &self.args.connect_timeout.to_string(),
        ]
        .map(String::from)
        .into();
        if self.pin {
            v.push("--pin".into());
        }
        if self.rt {
            v.push("--rt".into());
        }
        if self.record {
            v.push("--record".into());
        }
        if let Some(d) = self.args.gain_delay {
            v.extend(["--gain-delay".into(), d.to_string()]);
        }
        v
    }
}

/// A run's directory when `--out` is not given: `runs/<run id>`.
pub fn default_out(run_id: &str) -> PathBuf {
    PathBuf::from("runs").join(run_id)
}
