//! The command line every service shares, resolved against the scenario's `[runtime]` table.

use std::path::PathBuf;

use obsloop::scenario::{Scenario, WaitStrategy, validate_rate};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Failed(String),
}

impl ServiceError {
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Input(_) => 2,
            Self::Failed(_) => 1,
        }
    }
}

/// Maps an iceoryx2 (or any `Debug`) error to a runtime failure that says what was being done.
pub fn failed<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ServiceError {
    move |e| ServiceError::Failed(format!("{what}: {e:?}"))
}

impl From<obsloop::transport::TransportError> for ServiceError {
    fn from(e: obsloop::transport::TransportError) -> Self {
        match e {
            obsloop::transport::TransportError::RunId(_) => Self::Input(e.to_string()),
            other => Self::Failed(other.to_string()),
        }
    }
}

/// One loop process. Start each by hand with the same `--run-id` (and scenario, rate, wait) to
/// run the loop without `obsloop run`.
#[derive(Debug, Clone, clap::Parser)]
pub struct ServiceArgs {
    /// Built-in scenario name or path to a scenario TOML.
    #[arg(long, default_value = "holonomic")]
    pub scenario: String,
    /// Names every service of the run; processes of one loop share it.
    #[arg(long)]
    pub run_id: String,
    /// Loop rate (default: the scenario's `runtime.rate_hz`).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// Run length in seconds (plant only; default `runtime.duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// event, spin or hybrid (default `runtime.wait`).
    #[arg(long, value_enum)]
    pub wait: Option<WaitStrategy>,
    /// Where telemetry goes (default `runs/<run-id>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pin to the layout's core.
    #[arg(long)]
    pub pin: bool,
    /// SCHED_FIFO at the layout's priority, and mlockall.
    #[arg(long)]
    pub rt: bool,
    /// Noise seed (sensor; plant with process noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Optimiser only: seconds before the first gain set is published.
    #[arg(long)]
    pub gain_delay: Option<f64>,
}

/// The resolved settings of one service.
#[derive(Debug, Clone)]
pub struct Settings {
    pub args: ServiceArgs,
    pub scenario: Scenario,
    pub rate_hz: f64,
    pub period_ns: u64,
    pub duration_s: f64,
    pub ticks: u64,
    pub wait: WaitStrategy,
    pub out: PathBuf,
}

impl Settings {
    pub fn resolve(args: ServiceArgs) -> Result<Self, ServiceError> {
        obsloop::transport::validate_run_id(&args.run_id)?;
        let scenario = Scenario::load(&args.scenario)
            .map_err(|e| ServiceError::Input(format!("scenario: {e}")))?;
        let rate_hz = args.rate_hz.unwrap_or(scenario.runtime.rate_hz);
        validate_rate("--rate-hz", rate_hz).map_err(|e| ServiceError::Input(e.to_string()))?;
        let duration_s = args.duration.unwrap_or(scenario.runtime.duration_s);
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(ServiceError::Input(format!(
                "--duration: must be a finite number of seconds > 0, got {duration_s}"
            )));
        }
        let wait = args.wait.unwrap_or(scenario.runtime.wait);
        let period_ns = (1e9 / rate_hz).round() as u64;
        let ticks = (duration_s * rate_hz).round().max(1.0) as u64;
        let out = args
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&args.run_id));
        std::fs::create_dir_all(&out)
            .map_err(|e| ServiceError::Failed(format!("cannot create {}: {e}", out.display())))?;
        Ok(Self {
            args,
            scenario,
            rate_hz,
            period_ns,
            duration_s,
            ticks,
            wait,
            out,
        })
    }

    pub fn run_id(&self) -> &str {
        &self.args.run_id
    }
}
