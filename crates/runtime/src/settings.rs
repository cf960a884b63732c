//! The run's settings: `obsloop run`'s arguments resolved once against the scenario's
//! `[runtime]` table, with one validation, into [`Settings`]. The launcher writes them to
//! `<run dir>/run.json` ([`RunConfig`], inside the outside-process contract's `RunInfo`); every
//! service is started with only that directory and rebuilds the same [`Settings`] from the file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use obsloop_core::error::Error;
use obsloop_core::names::Named;
use obsloop_core::scenario::{Scenario, WaitStrategy, validate_rate};

use crate::wire::error::TransportError;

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
    #[arg(long, default_value = "holonomic", help = obsloop_core::scenario::scenario_help())]
    pub scenario: String,
    /// Run length in seconds (default: the scenario's `runtime.duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Loop rate (default: the scenario's `runtime.rate_hz`).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    #[arg(long, value_parser = <WaitStrategy as Named>::parse_name,
          help = format!("How downstream stages wait: {} (default: the scenario's `runtime.wait`)",
                         WaitStrategy::names()))]
    /// How downstream stages wait (default: the scenario's `runtime.wait`).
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

/// One service process: its run's directory, whose `run.json` says everything else (written by
/// `obsloop run`, or by `obsloop run --prepare` to start the services by hand).
#[derive(Debug, Clone, clap::Parser)]
pub struct ServiceArgs {
    /// The run directory holding `run.json`.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Added to the run's noise seed (a restarted sensor's noise differs from the first's).
    #[arg(long, default_value_t = 0)]
    pub seed_offset: u64,
}

/// The run as the launcher resolved it: `run.json`'s `config`. Services read it instead of
/// parsing a command line, and never reload the scenario file: its text is here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    /// The scenario as named on the command line (a built-in name or a path).
    pub scenario: String,
    /// Its TOML text when the run was resolved.
    pub scenario_text: String,
    /// Loop rate (Hz).
    pub rate_hz: f64,
    /// Run length (s).
    pub duration_s: f64,
    /// How downstream stages wait.
    pub wait: WaitStrategy,
    /// Noise seed.
    pub seed: u64,
    /// `--gain-delay` as given (s; `None`: the default of [`Settings::gain_delay_s`]).
    pub gain_delay_s: Option<f64>,
    /// How long a stage waits for what it needs (s).
    pub connect_timeout_s: f64,
    /// Whether a recorder joins the run.
    pub record: bool,
    /// Whether processes pin to their layout's cores.
    pub pin: bool,
    /// Whether processes run SCHED_FIFO with their memory locked.
    pub rt: bool,
}

/// The resolved settings of a run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The scenario as named (a built-in's name or a file's path).
    pub scenario_name: String,
    /// The noise seed (a restarted sensor's offset added).
    pub seed: u64,
    /// `--gain-delay` as given (s; `None`: the default of [`Settings::gain_delay_s`]).
    pub gain_delay: Option<f64>,
    /// How long a stage waits for what it needs before giving up (s, `--connect-timeout`).
    pub connect_timeout_s: f64,
    /// The run's id, which prefixes its service and file names.
    pub run_id: String,
    /// The scenario, loaded and validated.
    pub scenario: Scenario,
    /// The loop rate, in Hz.
    pub rate_hz: f64,
    /// The tick period, in ns.
    pub period_ns: u64,
    /// The run's length, in seconds.
    pub duration_s: f64,
    /// Ticks of the run.
    pub ticks: u64,
    /// How downstream stages wait for their input.
    pub wait: WaitStrategy,
    /// The run directory.
    pub out: PathBuf,
    /// Whether processes pin to their layout's cores.
    pub pin: bool,
    /// Whether processes run SCHED_FIFO with their memory locked.
    pub rt: bool,
    /// `--record` or `[runtime] record`.
    pub record: bool,
    /// The scenario's TOML text, as loaded once (what [`RunConfig`] and a recording keep).
    pub scenario_text: String,
}

/// `v` for the option `field` as a span of seconds within [`obsloop_core::dims::MAX_SECONDS`] (what
/// every duration, timeout and delay of the runtime and the CLI is checked with); bad input
/// names the field and the value.
pub fn seconds(field: &str, v: f64, allow_zero: bool) -> Result<f64, Error> {
    obsloop_core::dims::check_seconds(v, allow_zero)
        .map_err(|e| Error::Input(format!("{field}: {e}")))
}

impl Settings {
    /// Checks every argument against the scenario and creates the run directory.
    pub fn resolve(args: LoopArgs, run_id: String, pin: bool, rt: bool) -> Result<Self, Error> {
        let text = obsloop_core::scenario::source_text(&args.scenario)?;
        let scenario = Scenario::from_toml(&text, &args.scenario)?;
        Self::resolve_loaded(args, text, scenario, run_id, pin, rt)
    }

    /// The settings a service rebuilds from its run's [`RunConfig`] (in `run_dir`), checked as
    /// the launcher checked them; `seed_offset` is added to the noise seed.
    pub fn from_config(
        c: &RunConfig,
        run_id: String,
        run_dir: &Path,
        seed_offset: u64,
    ) -> Result<Self, Error> {
        let args = LoopArgs {
            scenario: c.scenario.clone(),
            duration: Some(c.duration_s),
            rate_hz: Some(c.rate_hz),
            wait: Some(c.wait),
            out: Some(run_dir.to_path_buf()),
            seed: c.seed.wrapping_add(seed_offset),
            gain_delay: c.gain_delay_s,
            connect_timeout: c.connect_timeout_s,
            record: c.record,
        };
        let scenario = Scenario::from_toml(&c.scenario_text, &c.scenario)?;
        let text = c.scenario_text.clone();
        Self::checked(args, text, scenario, run_id, c.pin, c.rt, Source::RunFile)
    }

    /// What `run.json` keeps of these settings.
    pub fn config(&self) -> RunConfig {
        RunConfig {
            scenario: self.scenario_name.clone(),
            scenario_text: self.scenario_text.clone(),
            rate_hz: self.rate_hz,
            duration_s: self.duration_s,
            wait: self.wait,
            seed: self.seed,
            gain_delay_s: self.gain_delay,
            connect_timeout_s: self.connect_timeout_s,
            record: self.record,
            pin: self.pin,
            rt: self.rt,
        }
    }

    /// [`Settings::resolve`] of a scenario the caller has loaded already: its text and that
    /// text parsed (the launcher reads the scenario's runtime defaults before it resolves).
    pub fn resolve_loaded(
        args: LoopArgs,
        text: String,
        scenario: Scenario,
        run_id: String,
        pin: bool,
        rt: bool,
    ) -> Result<Self, Error> {
        Self::checked(args, text, scenario, run_id, pin, rt, Source::CommandLine)
    }

    /// Every check of the settings against the scenario; creates the run directory.
    fn checked(
        args: LoopArgs,
        text: String,
        scenario: Scenario,
        run_id: String,
        pin: bool,
        rt: bool,
        from: Source,
    ) -> Result<Self, Error> {
        crate::wire::topics::validate_run_id(&run_id)?;
        let (n, p, m) = (scenario.n(), scenario.p(), scenario.m());
        if let Some((field, message)) =
            obsloop_core::dims::exceeded(&obsloop_core::dims::RUN_LIMITS, n, p, m)
        {
            return Err(Error::Input(format!(
                "scenario: {field}: {message} of obsloop run (the message capacity)"
            )));
        }
        let rate_hz = args.rate_hz.unwrap_or(scenario.runtime.rate_hz);
        validate_rate(from.name("--rate-hz", "run.json: rate_hz"), rate_hz)
            .map_err(|e| Error::Input(e.to_string()))?;
        if let Some(reason) = obsloop_core::admission::scenario_bounds(&scenario, rate_hz)?.refused
        {
            return Err(Error::Input(format!("scenario: {reason}")));
        }
        for (field, v, allow_zero) in [
            (
                from.name("--duration", "run.json: duration_s"),
                args.duration,
                false,
            ),
            (
                from.name("--gain-delay", "run.json: gain_delay_s"),
                args.gain_delay,
                true,
            ),
            (
                from.name("--connect-timeout", "run.json: connect_timeout_s"),
                Some(args.connect_timeout),
                false,
            ),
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
            scenario_name: args.scenario,
            seed: args.seed,
            gain_delay: args.gain_delay,
            connect_timeout_s: args.connect_timeout,
            run_id,
            scenario,
            rate_hz,
            duration_s,
            wait,
            out,
            pin,
            rt,
            scenario_text: text,
        })
    }

    /// The run's id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// How long a stage waits for what it needs before giving up (`--connect-timeout`).
    pub fn connect_timeout_ns(&self) -> u64 {
        (self.connect_timeout_s * 1e9) as u64
    }

    /// When the optimiser publishes: `--gain-delay`, else 30 % of the run, at most 0.5 s.
    pub fn gain_delay_s(&self) -> f64 {
        self.gain_delay.unwrap_or((0.3 * self.duration_s).min(0.5))
    }

    /// The command line that starts a service of this run (`seed_offset` varies a restarted
    /// sensor's noise): the run directory only, since `run.json` says the rest.
    pub fn service_command_line(&self, seed_offset: u64) -> Vec<String> {
        let mut v = vec!["--run-dir".to_string(), self.out.display().to_string()];
        if seed_offset != 0 {
            v.extend(["--seed-offset".into(), seed_offset.to_string()]);
        }
        v
    }
}

/// Where a run's settings came from, so a bad value is named as its source spells it: the
/// launcher's command line (`--rate-hz`) or a service's `run.json` (`run.json: rate_hz`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    CommandLine,
    RunFile,
}

impl Source {
    /// The name of a setting whose flag is `flag` and whose `run.json` field is `field`.
    fn name(self, flag: &'static str, field: &'static str) -> &'static str {
        match self {
            Self::CommandLine => flag,
            Self::RunFile => field,
        }
    }
}

/// A run's directory when `--out` is not given: `runs/<run id>`.
pub fn default_out(run_id: &str) -> PathBuf {
    PathBuf::from("runs").join(run_id)
}

/// The `event` strategy's futex timeout: how often a stage with no input wakes to check for an
/// idle slot (staleness, the run's end).
///
/// Longer than a period, on purpose: a wake-up cancels the timeout's timer, and when that timer is
/// the core's earliest the kernel reprograms the timer hardware on the spot, on the data path (what
/// it cost: docs/measurements/2026-12-15-loop-latency.md). The plant's next tick is always less
/// than a period away, so a timeout beyond it is never the earliest when a sample arrives.
pub fn event_timeout_ns(period_ns: u64) -> u64 {
    period_ns.saturating_mul(2).max(EVENT_TIMEOUT_MIN_NS)
}

/// The shortest `event` futex timeout (see [`event_timeout_ns`]).
pub const EVENT_TIMEOUT_MIN_NS: u64 = 20_000_000;
