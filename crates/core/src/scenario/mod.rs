//! Scenario files (TOML): the system, the measurement, the gains and the cost settings of one
//! experiment, plus optional `[optimiser]`, `[ekf]` and `[runtime]` tables.
//!
//! Parsing has two layers: serde reads the file strictly into the `raw` types (unknown fields are
//! errors), then `validate` checks every shape and value, table by table, and names the field at
//! fault. The result is dynamically sized; [`Scenario::with_dims`] hands it to generic code at
//! fixed sizes for the [`COMPILED_DIMS`], at run-time sizes for any other within
//! [`crate::dims::LIMITS`].

use std::fmt;
use std::path::Path;

use nalgebra::{Const, DMatrix, DefaultAllocator, Dim, Dyn, OMatrix, OVector, U1};
use serde::{Deserialize, Serialize};

use crate::dims::{Alloc, InputDim, sized};
use crate::gains::{GainError, Gains, GainsTable};
use crate::lqr::CareError;
use crate::measurement::{Beacons, Bearing, Linear, Model, Range, Ratio};
use crate::system::{LinearSystem, Lqr};

mod raw;
mod validate;

pub use raw::RawX0Set;
pub use validate::external_roles;

/// The built-in scenarios, by name.
pub const BUILTIN: [(&str, &str); 4] = [
    (
        "holonomic",
        include_str!("../../../../scenarios/holonomic.toml"),
    ),
    (
        "consensus",
        include_str!("../../../../scenarios/consensus.toml"),
    ),
    (
        "auv-range",
        include_str!("../../../../scenarios/auv-range.toml"),
    ),
    (
        "auv-range-3d",
        include_str!("../../../../scenarios/auv-range-3d.toml"),
    ),
];

/// The `--scenario` help of every command, naming the built-ins from [`BUILTIN`].
pub fn scenario_help() -> String {
    let names: Vec<&str> = BUILTIN.iter().map(|(n, _)| *n).collect();
    format!(
        "Built-in scenario name ({}) or path to a scenario TOML file",
        names.join(", ")
    )
}

/// The one list of the `(n, p, m)` = (states, inputs, outputs) sizes compiled in at fixed
/// (`Const`) sizes, the fast path for the small built-in examples: it generates
/// [`COMPILED_DIMS`] and the dispatch behind [`Scenario::with_dims`]. Every other size within
/// [`crate::dims::LIMITS`] runs the same generic code at run-time (`Dyn`) sizes, so adding a size
/// here is a speed decision only.
macro_rules! compiled_dims {
    ($(($n:literal, $nu:literal, $m:literal)),+ $(,)?) => {
        /// The `(n, p, m)` combinations compiled in at fixed sizes (see [`crate::dims`]).
        pub const COMPILED_DIMS: [(usize, usize, usize); [$(($n, $nu, $m)),+].len()] =
            [$(($n, $nu, $m)),+];

        /// Runs `v` on `sc`: at fixed sizes if they are compiled in, else at run-time sizes.
        fn dispatch<V: WithDims>(sc: &Scenario, v: V) -> Result<V::Output, ScenarioError> {
            match (sc.n(), sc.p(), sc.m()) {
                $(($n, $nu, $m) => Ok(v.run(&SizedScenario::<Const<$n>, Const<$nu>, Const<$m>>::new(
                    sc, Const, Const, Const,
                )?)),)+
                (n, p, m) => Ok(v.run(&SizedScenario::new(sc, Dyn(n), Dyn(p), Dyn(m))?)),
            }
        }
    };
}

compiled_dims!(
    (1, 1, 1),
    (2, 1, 1),
    (2, 2, 1),
    (2, 2, 2),
    (2, 2, 3),
    (3, 1, 2),
    (3, 3, 2),
    (3, 3, 3),
    (4, 2, 1),
    (4, 2, 2),
    (4, 2, 3),
    (6, 3, 2),
    (6, 3, 3),
);

/// A scenario that could not be read: the field at fault and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    /// The text is not valid TOML or does not match the file's schema.
    #[error("{source_name}: {message}")]
    Parse {
        /// The path or built-in name the text came from.
        source_name: String,
        /// The TOML parser's message.
        message: String,
    },
    /// A field's value is out of its domain or inconsistent with another.
    #[error("{field}: {message}")]
    Field {
        /// The field at fault, dotted (`cost.x0`, `gains.k1[0]`).
        field: String,
        /// What was expected.
        message: String,
    },
    /// Neither a built-in scenario name nor a `.toml` path.
    #[error(
        "unknown scenario `{0}`: give a built-in name (holonomic, consensus, auv-range, auv-range-3d) or a path to a .toml file"
    )]
    Unknown(String),
    /// The scenario file could not be read.
    #[error("cannot read {path}: {message}")]
    Io {
        /// The file's path.
        path: String,
        /// The I/O error.
        message: String,
    },
}

impl ScenarioError {
    fn field(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Field {
            field: field.into(),
            message: message.into(),
        }
    }
}

impl From<GainError> for ScenarioError {
    fn from(e: GainError) -> Self {
        let field = match &e {
            GainError::Length { name, .. } => format!("gains.{name}"),
            GainError::NonFinite { name, index, .. }
            | GainError::OutOfRange { name, index, .. } => {
                format!("gains.{name}[{index}]")
            }
        };
        Self::field(field, e.to_string())
    }
}

impl From<CareError> for ScenarioError {
    fn from(e: CareError) -> Self {
        Self::field("system", e.to_string())
    }
}

// ---------------------------------------------------------------------------------------------
// The validated scenario.

/// Which measurement model, with its parameters as read.
#[derive(Debug, Clone, PartialEq)]
pub enum MeasurementSpec {
    /// `y_j = x[num_j] / x[den_j]` (eq. `NL_obs` and its generalisations).
    Ratio {
        /// Numerator state index of each output.
        num: Vec<usize>,
        /// Denominator state index of each output.
        den: Vec<usize>,
    },
    /// The planar angle from each beacon to the vehicle.
    Bearing {
        /// Beacon positions (`z` 0 for 2-D beacons).
        beacons: Vec<[f64; 3]>,
        /// 2 or 3: how many leading states are the vehicle's position.
        dim: usize,
    },
    /// The distance from each beacon to the vehicle.
    Range {
        /// Beacon positions (`z` 0 for 2-D beacons).
        beacons: Vec<[f64; 3]>,
        /// 2 or 3: how many leading states are the vehicle's position.
        dim: usize,
    },
    /// `y = Cx`.
    Linear {
        /// The output matrix `C` (`m×n`).
        c: DMatrix<f64>,
    },
}

/// `[cost]`: the settings of eqs. `EmpObsGram`, `l1_l2_costs` and `ModCost`.
#[derive(Debug, Clone, PartialEq)]
pub struct CostSettings {
    /// Initial state `x0` of eq. `AugStateEq`, the start of the synthesis and of the simulation.
    pub x0: Vec<f64>,
    /// Perturbation size ε of the empirical Gramian.
    pub eps: f64,
    /// Horizon `t_f`.
    pub tf: f64,
    /// Discount rate α of `l2`.
    pub alpha: f64,
    /// Weight `w` of the observability term.
    pub w: f64,
    /// Which measure of the Gramian the cost rewards (default: the paper's trace).
    pub objective: crate::choices::Objective,
    /// `x0_set`: the initial states a robust design's `J` is aggregated over (`None`: the
    /// paper's single `x0`). `x0` stays the nominal start of the EKF study and the simulation.
    pub x0_set: Option<Vec<Vec<f64>>>,
    /// `aggregate`: how the per-start `J` of `x0_set` are combined (default the mean).
    pub aggregate: crate::choices::Aggregate,
}

/// `[optimiser]`: the box the gains are searched in, and where the search starts.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimiserSettings {
    /// `bounds[j] = [lo, hi]` for gain `k_{j+1}`, every input alike.
    pub bounds: [[f64; 2]; 4],
    /// The gains the search starts from.
    pub start: GainsTable,
    /// Additional starts beyond `start`, derived from it with broken symmetry.
    pub restarts: usize,
    /// Iteration limit of each start's search.
    pub max_iterations: usize,
    /// How the gradient is computed (`gradient = "forward" | "adjoint" | "auto"`, default
    /// `auto`: see [`crate::choices::GradientMethod`]).
    pub gradient: crate::choices::GradientMethod,
    /// Whether the optimiser process plans once or re-plans from the live estimate.
    pub mode: OptimiserMode,
}

/// `optimiser.mode`: what the optimiser process does during a run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum OptimiserMode {
    /// Optimise once from `cost.x0` and publish that set (the paper's offline synthesis).
    #[default]
    Once,
    /// After that, re-plan every `replan_period` from the EKF's estimate (receding horizon).
    Receding(Receding),
}

impl OptimiserMode {
    /// The name as written in files.
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Once => "once",
            Self::Receding(_) => "receding",
        }
    }
}

/// The settings of `optimiser.mode = "receding"`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Receding {
    /// Seconds between replan starts (`optimiser.replan_period`).
    pub replan_period: f64,
    /// The cost horizon `t_f` of each replan, in seconds (`optimiser.horizon`; default `cost.tf`).
    pub horizon: f64,
    /// A replan's gains are published only if they lower `J` by this fraction of `|J|` of the
    /// gains in force (`optimiser.margin`), so noise in the estimate does not churn versions.
    pub margin: f64,
    /// A replan is skipped while `‖x̂‖ ≤ stop_sigmas·‖σ‖` (`optimiser.stop_sigmas`): inside that
    /// ball the estimate cannot tell the state from the origin, and a replan would optimise
    /// the noise.
    pub stop_sigmas: f64,
    /// A replan is skipped while the live scale-free index `λ_min` is at least this
    /// (`optimiser.stop_index`; infinite: never): the loop already sees every direction.
    pub stop_index: f64,
}

impl Receding {
    /// `optimiser.replan_period` when not given (s).
    pub const DEFAULT_REPLAN_PERIOD: f64 = 1.0;
    /// `optimiser.margin` when not given.
    pub const DEFAULT_MARGIN: f64 = 0.01;
    /// `optimiser.stop_sigmas` when not given: the 3σ ball.
    pub const DEFAULT_STOP_SIGMAS: f64 = 3.0;
    /// `optimiser.stop_index` when not given.
    pub const DEFAULT_STOP_INDEX: f64 = f64::INFINITY;
    /// Every setting at its default (`horizon` is `cost.tf` in a scenario).
    pub const DEFAULT: Self = Self {
        replan_period: Self::DEFAULT_REPLAN_PERIOD,
        horizon: 10.0,
        margin: Self::DEFAULT_MARGIN,
        stop_sigmas: Self::DEFAULT_STOP_SIGMAS,
        stop_index: Self::DEFAULT_STOP_INDEX,
    };
}

/// `[ekf]`: the paper's EKF study settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfSettings {
    /// Sample period `T` of the discrete EKF, in seconds.
    pub sample_period: f64,
    /// Initial error covariance `P0` (`n×n`).
    pub p0: DMatrix<f64>,
    /// `x̂0 = x_hat0_scale · x0 + x_hat0_offset` (paper: 1.25, no offset).
    pub x_hat0_scale: f64,
    /// Added to the scaled `x0` (default zeros): an initial error off the ray through `x0`,
    /// where a scale alone cannot put it.
    pub x_hat0_offset: Vec<f64>,
    /// Spectral density `q` of white process noise, `Qc = q·I` (0: none).
    pub process_noise: f64,
}

/// How downstream processes wait for their input: `runtime.wait` in a scenario file, `--wait` on
/// the command lines (one spelling for both: `event`, `spin`, `hybrid`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitStrategy {
    /// Sleep on the topic's futex wake counter; the publisher bumps it after each sample.
    Event,
    /// Busy polling.
    Spin,
    /// Time-triggered (the default): sleep until just before the input is due, then poll.
    Hybrid,
}

impl WaitStrategy {
    /// The name as written in files and on command lines.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Event => "event",
            Self::Spin => "spin",
            Self::Hybrid => "hybrid",
        }
    }
}

impl crate::names::Named for WaitStrategy {
    const ALL: &'static [Self] = &[Self::Event, Self::Spin, Self::Hybrid];
    fn name(self) -> &'static str {
        self.as_str()
    }
}

/// The same names as files and command lines take ([`crate::names::Named`]).
impl std::str::FromStr for WaitStrategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        crate::names::Named::parse_name(s)
    }
}

impl fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `[runtime]`: the real-time loop.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeSettings {
    /// Loop rate, in Hz (at most [`MAX_RATE_HZ`]).
    pub rate_hz: f64,
    /// Length of a run, in seconds.
    pub duration_s: f64,
    /// An input older than this many periods is stale.
    pub stale_after: u32,
    /// How downstream stages wait for their input.
    pub wait: WaitStrategy,
    /// Loop stages run by outside processes (`obsloop run --external`): the launcher starts the
    /// others and waits for these to connect.
    pub external: Vec<crate::process::Process>,
    /// Record every topic of the run (`obsloop run --record`).
    pub record: bool,
}

/// Highest loop rate accepted: beyond it a tick is shorter than one cross-process hop here.
pub const MAX_RATE_HZ: f64 = 100_000.0;

/// A validated scenario file: the plant, its measurement, the gains and every table's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// `name`, as written in the file.
    pub name: String,
    /// `[system]`: `A`, `B`, `Q`, `R` of eq. `LTI_NL_h` and `CARE`.
    pub system: LinearSystem,
    /// `[measurement]`: the output function `h`.
    pub measurement: MeasurementSpec,
    /// Standard deviation of each output's measurement noise; its length is `m`.
    pub noise_std: Vec<f64>,
    /// `[gains]`: the gains `k1..k4` of eq. `TV_opt_ctrl` the loop starts with.
    pub gains: GainsTable,
    /// `[cost]`.
    pub cost: CostSettings,
    /// `[optimiser]`.
    pub optimiser: OptimiserSettings,
    /// `[ekf]`.
    pub ekf: EkfSettings,
    /// `[runtime]`.
    pub runtime: RuntimeSettings,
}

impl Scenario {
    /// Parses and validates a scenario. `source_name` (a path or a built-in name) prefixes
    /// syntax errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, ScenarioError> {
        let raw: raw::RawScenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            source_name: source_name.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        validate::scenario(raw)
    }

    /// A built-in name or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        Self::from_toml(&source_text(name_or_path)?, name_or_path)
    }

    /// The number of states `n`.
    pub fn n(&self) -> usize {
        self.system.n()
    }
    /// The number of inputs `p`.
    pub fn p(&self) -> usize {
        self.system.p()
    }
    /// The number of outputs `m`.
    pub fn m(&self) -> usize {
        self.noise_std.len()
    }

    /// Replaces `[cost] x0_set` (and, when given, `aggregate`) with `raw`, checked as the file's
    /// table is; `field` names it in errors (`--x0-set FILE: x0_set`).
    pub fn set_x0_set(
        &mut self,
        field: &str,
        raw: &RawX0Set,
        aggregate: Option<&str>,
    ) -> Result<(), ScenarioError> {
        self.cost.x0_set = Some(validate::x0_set(field, raw, self.n(), &self.cost.x0)?);
        if let Some(a) = aggregate {
            self.cost.aggregate = validate::aggregate("aggregate", Some(a))?;
        }
        Ok(())
    }

    /// [`Scenario::set_x0_set`] from an `--x0-set FILE`: TOML with `x0_set` (a list of states or
    /// a box/ball table, as `[cost] x0_set`) and optionally `aggregate`.
    pub fn set_x0_set_file(&mut self, path: &str) -> Result<(), ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            path: path.to_string(),
            message: e.to_string(),
        })?;
        let raw: raw::RawX0SetFile = toml::from_str(&text).map_err(|e| ScenarioError::Parse {
            source_name: path.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        let field = format!("{path}: x0_set");
        self.set_x0_set(&field, &raw.x0_set, None)?;
        if let Some(a) = &raw.aggregate {
            self.cost.aggregate = validate::aggregate(&format!("{path}: aggregate"), Some(a))?;
        }
        Ok(())
    }

    /// Sets `[cost] aggregate` (`field` names it in errors); refused without an `x0_set`.
    pub fn set_aggregate(&mut self, field: &str, a: &str) -> Result<(), ScenarioError> {
        if self.cost.x0_set.is_none() {
            return Err(ScenarioError::field(
                field,
                "only used with an initial-state set (cost.x0_set or --x0-set)",
            ));
        }
        self.cost.aggregate = validate::aggregate(field, Some(a))?;
        Ok(())
    }

    /// Runs `v` at this scenario's sizes (fixed at compile time when they are compiled in).
    pub fn with_dims<V: WithDims>(&self, v: V) -> Result<V::Output, ScenarioError> {
        dispatch(self, v)
    }
}

/// The TOML text of a built-in name or a file: what [`Scenario::load`] parses, so a recording can
/// keep a copy from which the run's stages are rebuilt exactly.
pub fn source_text(name_or_path: &str) -> Result<String, ScenarioError> {
    if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
        return Ok(text.to_string());
    }
    let path = Path::new(name_or_path);
    if !path.exists() {
        return Err(ScenarioError::Unknown(name_or_path.to_string()));
    }
    std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
        path: name_or_path.to_string(),
        message: e.to_string(),
    })
}

/// FNV-1a (64 bit) of a scenario's text: stamps recordings so a replay can tell that its
/// scenario copy is the one the run loaded. Stable across machines and crate versions.
pub fn text_hash(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Checks a loop rate (`field` names it in the error): finite, > 0 and at most [`MAX_RATE_HZ`].
pub fn validate_rate(field: &str, rate_hz: f64) -> Result<(), ScenarioError> {
    if rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ {
        Ok(())
    } else {
        Err(ScenarioError::field(
            field,
            format!("must be in (0, {MAX_RATE_HZ}] Hz, got {rate_hz}"),
        ))
    }
}

/// The scenario at its sizes (`Const` or `Dyn`): what every generic algorithm receives.
#[derive(Debug, Clone)]
pub struct SizedScenario<N: Dim, NU: Dim, M: Dim>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The scenario's name.
    pub name: String,
    /// The system with its `CARE` solution `P`.
    pub lqr: Lqr<N, NU>,
    /// The measurement `h`.
    pub model: Model<N, M>,
    /// Standard deviation of each output's noise.
    pub noise_std: OVector<f64, M>,
    /// The validated `[gains]`.
    pub gains: Gains<NU>,
    /// `cost.x0`.
    pub x0: OVector<f64, N>,
    /// `[cost]`.
    pub cost: CostSettings,
    /// `[optimiser]`.
    pub optimiser: OptimiserSettings,
    /// `[ekf]`.
    pub ekf: EkfSettings,
    /// `ekf.p0` at the state's size.
    pub p0: OMatrix<f64, N, N>,
    /// `[runtime]`.
    pub runtime: RuntimeSettings,
}

impl<const N: usize, const NU: usize, const M: usize> SizedScenario<Const<N>, Const<NU>, Const<M>> {
    /// The scenario at these compile-time sizes (tests and benches name them).
    ///
    /// # Panics
    /// If the scenario's sizes are not `(N, NU, M)`.
    pub fn fixed(sc: &Scenario) -> Result<Self, ScenarioError> {
        Self::new(sc, Const, Const, Const)
    }
}

impl<N: Dim, NU: Dim, M: Dim> SizedScenario<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// # Panics
    /// If the scenario's sizes are not `(n, p, m)` (a dispatch bug).
    pub fn new(sc: &Scenario, n: N, p: NU, m: M) -> Result<Self, ScenarioError> {
        assert_eq!(
            (sc.n(), sc.p(), sc.m()),
            (n.value(), p.value(), m.value()),
            "SizedScenario::new: dimension dispatch mismatch"
        );
        let model = match &sc.measurement {
            MeasurementSpec::Ratio { num, den } => Model::Ratio(Ratio {
                num: num.clone(),
                den: den.clone(),
            }),
            MeasurementSpec::Bearing { beacons, dim } => Model::Bearing(Bearing(Beacons {
                at: beacons.clone(),
                dim: *dim,
            })),
            MeasurementSpec::Range { beacons, dim } => Model::Range(Range(Beacons {
                at: beacons.clone(),
                dim: *dim,
            })),
            MeasurementSpec::Linear { c } => Model::Linear(Linear { c: sized(c, m, n) }),
        };
        Ok(Self {
            name: sc.name.clone(),
            lqr: Lqr::new(&sc.system, n, p)?,
            model,
            noise_std: OVector::from_column_slice_generic(m, U1, &sc.noise_std),
            gains: Gains::from_table_at(p, &sc.gains)?,
            x0: OVector::from_column_slice_generic(n, U1, &sc.cost.x0),
            cost: sc.cost.clone(),
            optimiser: sc.optimiser.clone(),
            ekf: sc.ekf.clone(),
            p0: sized(&sc.ekf.p0, n, n),
            runtime: sc.runtime.clone(),
        })
    }

    /// The number of states, inputs and outputs.
    pub fn dims(&self) -> (N, NU, M) {
        (self.lqr.n(), self.lqr.p(), self.noise_std.shape_generic().0)
    }

    /// The optimiser's start as a validated gain set.
    pub fn start_gains(&self) -> Gains<NU> {
        Gains::from_table_at(self.lqr.p(), &self.optimiser.start).expect("validated at load")
    }
}

/// Generic code run at a scenario's sizes (see [`Scenario::with_dims`]): `Const` for the
/// compiled-in ones, `Dyn` otherwise.
pub trait WithDims {
    /// What the generic code returns.
    type Output;
    /// Runs on `s`, at whatever sizes the dispatch chose.
    fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>) -> Self::Output
    where
        DefaultAllocator: Alloc<N, NU, M>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wait_strategy_names_round_trip() {
        for w in [
            WaitStrategy::Event,
            WaitStrategy::Spin,
            WaitStrategy::Hybrid,
        ] {
            assert_eq!(w.as_str().parse::<WaitStrategy>(), Ok(w));
            assert_eq!(w.to_string(), w.as_str());
            let toml = format!("w = \"{w}\"");
            #[derive(Deserialize)]
            struct T {
                w: WaitStrategy,
            }
            assert_eq!(toml::from_str::<T>(&toml).unwrap().w, w);
        }
        assert!("nap".parse::<WaitStrategy>().is_err());
    }

    /// A loadable scenario of `n` states, `p` inputs and `m` linear outputs.
    fn toml_of_size(n: usize, p: usize, m: usize) -> String {
        let mat = |r: usize, c: usize, d: f64| {
            let rows: Vec<String> = (0..r)
                .map(|i| {
                    let row: Vec<String> = (0..c)
                        .map(|j| format!("{:?}", if i == j { d } else { 0.0 }))
                        .collect();
                    format!("[{}]", row.join(", "))
                })
                .collect();
            format!("[{}]", rows.join(", "))
        };
        let ones = |k: usize, v: &str| vec![v; k].join(", ");
        format!(
            "name = \"size\"\n[system]\na = {}\nb = {}\nq = {}\nr = {}\n\
             [measurement]\nkind = \"linear\"\nc = {}\nnoise_std = [{}]\n\
             [gains]\nk1 = [{z}]\nk2 = [{z}]\nk3 = [{z}]\nk4 = [{z}]\n\
             [cost]\nx0 = [{}]\neps = 0.01\ntf = 1.0\nalpha = 1.0\nw = 1.0\n",
            mat(n, n, -1.0),
            mat(n, p, 1.0),
            mat(n, n, 1.0),
            mat(p, p, 1.0),
            mat(m, n, 1.0),
            ones(m, "0.1"),
            ones(n, "1.0"),
            z = ones(p, "0.0"),
        )
    }

    struct Sizes;
    impl WithDims for Sizes {
        type Output = (usize, usize, usize);
        fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>) -> Self::Output
        where
            DefaultAllocator: Alloc<N, NU, M>,
        {
            let (n, p, m) = s.dims();
            assert_eq!(
                N::try_to_usize().is_some(),
                COMPILED_DIMS.contains(&(n.value(), p.value(), m.value()))
            );
            (n.value(), p.value(), m.value())
        }
    }

    #[test]
    fn every_size_loads_and_dispatches_at_its_size() {
        let others = [(5, 2, 3), (5, 1, 1), (8, 3, 8), (50, 16, 50)];
        for (n, p, m) in COMPILED_DIMS.into_iter().chain(others) {
            let sc = Scenario::from_toml(&toml_of_size(n, p, m), "size").unwrap();
            assert_eq!(sc.with_dims(Sizes).unwrap(), (n, p, m));
        }
    }

    #[test]
    fn a_size_over_a_limit_is_refused_naming_the_field_and_the_limit() {
        for ((n, p, m), field) in [
            ((51, 1, 1), "system.a: states n = 51"),
            ((4, 17, 1), "system.b: inputs p = 17"),
            ((4, 2, 51), "measurement: outputs m = 51"),
        ] {
            let e = Scenario::from_toml(&toml_of_size(n, p, m), "size").unwrap_err();
            assert!(e.to_string().starts_with(field), "{e}");
            assert!(e.to_string().contains("limit of"), "{e}");
        }
    }
}
