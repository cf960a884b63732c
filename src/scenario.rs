//! Scenario files (TOML): the system, the measurement, the gains and the cost settings of one
//! experiment, plus optional `[optimiser]`, `[ekf]` and `[runtime]` tables.
//!
//! Parsing has two layers: serde reads the file strictly (unknown fields are errors), then
//! [`Scenario::from_toml`] checks every shape and value and names the field at fault. The result
//! is dynamically sized; [`Scenario::with_dims`] hands it to generic code at compile-time sizes.

use std::f64::consts::FRAC_PI_2;
use std::path::Path;

use nalgebra::{DMatrix, SMatrix, SVector};
use serde::Deserialize;

use crate::gains::{GAIN_NAMES, GainError, Gains, GainsTable};
use crate::lqr::CareError;
use crate::measurement::{Beacons, Bearing, Linear, Model, Range, Ratio};
use crate::system::{LinearSystem, Lqr};

/// The built-in scenarios, by name.
pub const BUILTIN: [(&str, &str); 2] = [
    ("holonomic", include_str!("../scenarios/holonomic.toml")),
    ("consensus", include_str!("../scenarios/consensus.toml")),
];

/// The `(n, p, m)` = (states, inputs, outputs) combinations compiled into obsloop. Hot paths use
/// fixed-size matrices, so each supported size is a separate instantiation.
pub const SUPPORTED_DIMS: [(usize, usize, usize); 12] = [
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
    (6, 3, 3),
];

/// A scenario that could not be read: the field at fault and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    #[error("{source_name}: {message}")]
    Parse {
        source_name: String,
        message: String,
    },
    #[error("{field}: {message}")]
    Field { field: String, message: String },
    #[error(
        "unknown scenario `{0}`: give a built-in name (holonomic, consensus) or a path to a .toml file"
    )]
    Unknown(String),
    #[error("cannot read {path}: {message}")]
    Io { path: String, message: String },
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
// The file as written.

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    system: RawSystem,
    measurement: RawMeasurement,
    gains: GainsTable,
    cost: RawCost,
    #[serde(default)]
    optimiser: RawOptimiser,
    #[serde(default)]
    ekf: RawEkf,
    #[serde(default)]
    runtime: RawRuntime,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSystem {
    a: Vec<Vec<f64>>,
    b: Vec<Vec<f64>>,
    q: Vec<Vec<f64>>,
    r: Vec<Vec<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMeasurement {
    kind: String,
    num: Option<Vec<usize>>,
    den: Option<Vec<usize>>,
    beacons: Option<Vec<Vec<f64>>>,
    c: Option<Vec<Vec<f64>>>,
    noise_std: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCost {
    x0: Vec<f64>,
    eps: f64,
    tf: f64,
    alpha: f64,
    w: f64,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOptimiser {
    k1_bounds: Option<[f64; 2]>,
    k2_bounds: Option<[f64; 2]>,
    k3_bounds: Option<[f64; 2]>,
    k4_bounds: Option<[f64; 2]>,
    start: Option<GainsTable>,
    restarts: Option<usize>,
    max_iterations: Option<usize>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEkf {
    sample_period: Option<f64>,
    p0: Option<Vec<Vec<f64>>>,
    x_hat0_scale: Option<f64>,
    process_noise: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRuntime {
    rate_hz: Option<f64>,
    duration_s: Option<f64>,
    stale_after: Option<u32>,
    wait: Option<String>,
}

// ---------------------------------------------------------------------------------------------
// The validated scenario.

/// Which measurement model, with its parameters as read.
#[derive(Debug, Clone, PartialEq)]
pub enum MeasurementSpec {
    Ratio { num: Vec<usize>, den: Vec<usize> },
    Bearing { beacons: Vec<[f64; 3]>, dim: usize },
    Range { beacons: Vec<[f64; 3]>, dim: usize },
    Linear { c: DMatrix<f64> },
}

/// `[cost]`: the settings of eqs. `EmpObsGram`, `l1_l2_costs` and `ModCost`.
#[derive(Debug, Clone, PartialEq)]
pub struct CostSettings {
    pub x0: Vec<f64>,
    /// Perturbation size ε of the empirical Gramian.
    pub eps: f64,
    /// Horizon `t_f`.
    pub tf: f64,
    /// Discount rate α of `l2`.
    pub alpha: f64,
    /// Weight `w` of the observability term.
    pub w: f64,
}

/// `[optimiser]`: the box the gains are searched in, and where the search starts.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimiserSettings {
    /// `bounds[j] = [lo, hi]` for gain `k_{j+1}`, every input alike.
    pub bounds: [[f64; 2]; 4],
    pub start: GainsTable,
    /// Additional starts beyond `start`, derived from it with broken symmetry.
    pub restarts: usize,
    pub max_iterations: usize,
}

/// `[ekf]`: the paper's EKF study settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfSettings {
    pub sample_period: f64,
    pub p0: DMatrix<f64>,
    /// `x̂0 = x_hat0_scale · x0` (paper: 1.25).
    pub x_hat0_scale: f64,
    /// Spectral density `q` of white process noise, `Qc = q·I` (0: none).
    pub process_noise: f64,
}

/// How downstream processes wait for their input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitStrategy {
    Event,
    Spin,
    Hybrid,
}

impl WaitStrategy {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "event" => Some(Self::Event),
            "spin" => Some(Self::Spin),
            "hybrid" => Some(Self::Hybrid),
            _ => None,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Event => "event",
            Self::Spin => "spin",
            Self::Hybrid => "hybrid",
        }
    }
}

/// `[runtime]`: the real-time loop.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeSettings {
    pub rate_hz: f64,
    pub duration_s: f64,
    /// An input older than this many periods is stale.
    pub stale_after: u32,
    pub wait: WaitStrategy,
}

/// Highest loop rate accepted: beyond it a tick is shorter than one cross-process hop here.
pub const MAX_RATE_HZ: f64 = 100_000.0;

#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: String,
    pub system: LinearSystem,
    pub measurement: MeasurementSpec,
    pub noise_std: Vec<f64>,
    pub gains: GainsTable,
    pub cost: CostSettings,
    pub optimiser: OptimiserSettings,
    pub ekf: EkfSettings,
    pub runtime: RuntimeSettings,
}

fn matrix(
    field: &str,
    rows: &[Vec<f64>],
    shape: (usize, usize),
) -> Result<DMatrix<f64>, ScenarioError> {
    let (nr, nc) = shape;
    let got: Vec<usize> = rows.iter().map(Vec::len).collect();
    if rows.len() != nr || got.iter().any(|&c| c != nc) {
        return Err(ScenarioError::field(
            field,
            format!(
                "expected a {nr}x{nc} matrix (a list of {nr} rows of {nc} numbers), got {} rows of lengths {got:?}",
                rows.len()
            ),
        ));
    }
    for (i, row) in rows.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            if !v.is_finite() {
                return Err(ScenarioError::field(
                    format!("{field}[{i}][{j}]"),
                    format!("{v} is not finite"),
                ));
            }
        }
    }
    Ok(DMatrix::from_fn(nr, nc, |i, j| rows[i][j]))
}

fn finite_positive(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ScenarioError::field(
            field,
            format!("must be a finite number > 0, got {v}"),
        ))
    }
}

fn finite_nonneg(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(ScenarioError::field(
            field,
            format!("must be a finite number >= 0, got {v}"),
        ))
    }
}

fn list(field: &str, v: &[f64], len: usize) -> Result<(), ScenarioError> {
    if v.len() != len {
        return Err(ScenarioError::field(
            field,
            format!("expected {len} values, got {}", v.len()),
        ));
    }
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(ScenarioError::field(
            format!("{field}[{i}]"),
            format!("{x} is not finite"),
        ));
    }
    Ok(())
}

fn beacons(
    raw: Option<&Vec<Vec<f64>>>,
    m: usize,
    n: usize,
) -> Result<(Vec<[f64; 3]>, usize), ScenarioError> {
    let field = "measurement.beacons";
    let rows = raw.ok_or_else(|| {
        ScenarioError::field(
            field,
            "required for kind bearing/range: a list of [x, y] or [x, y, z] positions",
        )
    })?;
    if rows.is_empty() {
        return Err(ScenarioError::field(field, "needs at least one beacon"));
    }
    let dim = rows[0].len();
    if !(dim == 2 || dim == 3) || rows.iter().any(|r| r.len() != dim) {
        return Err(ScenarioError::field(
            field,
            "every beacon must be [x, y] or every beacon [x, y, z]",
        ));
    }
    if dim > n {
        return Err(ScenarioError::field(
            field,
            format!("{dim}-D beacons need at least {dim} states, the system has {n}"),
        ));
    }
    if rows.len() != m {
        return Err(ScenarioError::field(
            field,
            format!(
                "{} beacons but measurement.noise_std has {m} outputs: one output per beacon",
                rows.len()
            ),
        ));
    }
    let mut out = Vec::with_capacity(m);
    for (j, r) in rows.iter().enumerate() {
        let mut b = [0.0; 3];
        for (d, v) in r.iter().enumerate() {
            if !v.is_finite() {
                return Err(ScenarioError::field(
                    format!("{field}[{j}][{d}]"),
                    format!("{v} is not finite"),
                ));
            }
            b[d] = *v;
        }
        out.push(b);
    }
    Ok((out, dim))
}

impl Scenario {
    /// Parses and validates a scenario. `source_name` (a path or a built-in name) prefixes
    /// syntax errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, ScenarioError> {
        let raw: RawScenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            source_name: source_name.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        Self::validate(raw)
    }

    /// A built-in name or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::from_toml(text, name);
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            return Err(ScenarioError::Unknown(name_or_path.to_string()));
        }
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            path: name_or_path.to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml(&text, name_or_path)
    }

    fn validate(raw: RawScenario) -> Result<Self, ScenarioError> {
        let s = &raw.system;
        let n = s.a.len();
        if n == 0 {
            return Err(ScenarioError::field(
                "system.a",
                "must have at least one row",
            ));
        }
        let a = matrix("system.a", &s.a, (n, n))?;
        let p = s.b.first().map_or(0, Vec::len);
        if p == 0 {
            return Err(ScenarioError::field(
                "system.b",
                format!("expected an {n}xp matrix with p >= 1 inputs"),
            ));
        }
        let b = matrix("system.b", &s.b, (n, p))?;
        let q = matrix("system.q", &s.q, (n, n))?;
        let r = matrix("system.r", &s.r, (p, p))?;
        let system = LinearSystem { a, b, q, r };

        let me = &raw.measurement;
        let m = me.noise_std.len();
        if m == 0 {
            return Err(ScenarioError::field(
                "measurement.noise_std",
                "needs one value per output (at least one)",
            ));
        }
        for (j, v) in me.noise_std.iter().enumerate() {
            finite_positive(&format!("measurement.noise_std[{j}]"), *v)?;
        }
        let unused = |field: &str, present: bool| {
            if present {
                Err(ScenarioError::field(
                    format!("measurement.{field}"),
                    format!("is not used by kind = \"{}\"", me.kind),
                ))
            } else {
                Ok(())
            }
        };
        let measurement = match me.kind.as_str() {
            "ratio" => {
                unused("beacons", me.beacons.is_some())?;
                unused("c", me.c.is_some())?;
                let num = me.num.clone().ok_or_else(|| {
                    ScenarioError::field("measurement.num", "required for kind = \"ratio\"")
                })?;
                let den = me.den.clone().ok_or_else(|| {
                    ScenarioError::field("measurement.den", "required for kind = \"ratio\"")
                })?;
                for (field, idx) in [("measurement.num", &num), ("measurement.den", &den)] {
                    if idx.len() != m {
                        return Err(ScenarioError::field(
                            field,
                            format!(
                                "expected {m} indices (one per output, as measurement.noise_std), got {}",
                                idx.len()
                            ),
                        ));
                    }
                    if let Some((j, i)) = idx.iter().enumerate().find(|(_, i)| **i >= n) {
                        return Err(ScenarioError::field(
                            format!("{field}[{j}]"),
                            format!(
                                "state index {i} out of range: the system has {n} states (0-based)"
                            ),
                        ));
                    }
                }
                if let Some(j) = (0..m).find(|&j| num[j] == den[j]) {
                    return Err(ScenarioError::field(
                        format!("measurement.num[{j}]"),
                        "equals measurement.den: x/x is constant",
                    ));
                }
                MeasurementSpec::Ratio { num, den }
            }
            kind @ ("bearing" | "range") => {
                unused("num", me.num.is_some())?;
                unused("den", me.den.is_some())?;
                unused("c", me.c.is_some())?;
                let (beacons, dim) = beacons(me.beacons.as_ref(), m, n)?;
                if kind == "bearing" {
                    if n < 2 {
                        return Err(ScenarioError::field(
                            "measurement.kind",
                            "bearing needs a planar position x[0..2]: at least 2 states",
                        ));
                    }
                    MeasurementSpec::Bearing { beacons, dim }
                } else {
                    MeasurementSpec::Range { beacons, dim }
                }
            }
            "linear" => {
                unused("num", me.num.is_some())?;
                unused("den", me.den.is_some())?;
                unused("beacons", me.beacons.is_some())?;
                let c = me.c.as_ref().ok_or_else(|| {
                    ScenarioError::field("measurement.c", "required for kind = \"linear\"")
                })?;
                MeasurementSpec::Linear {
                    c: matrix("measurement.c", c, (m, n))?,
                }
            }
            other => {
                return Err(ScenarioError::field(
                    "measurement.kind",
                    format!("unknown kind \"{other}\": expected ratio, bearing, range or linear"),
                ));
            }
        };

        if !SUPPORTED_DIMS.contains(&(n, p, m)) {
            return Err(ScenarioError::field(
                "system",
                format!(
                    "n = {n} states, p = {p} inputs, m = {m} outputs is not a size obsloop is built for; supported (n, p, m): {SUPPORTED_DIMS:?}"
                ),
            ));
        }

        let gains = raw.gains;
        validate_gains_for(&gains, p)?;

        let c = &raw.cost;
        list("cost.x0", &c.x0, n)?;
        let cost = CostSettings {
            x0: c.x0.clone(),
            eps: finite_positive("cost.eps", c.eps)?,
            tf: finite_positive("cost.tf", c.tf)?,
            alpha: finite_nonneg("cost.alpha", c.alpha)?,
            w: finite_nonneg("cost.w", c.w)?,
        };
        if c.x0.iter().all(|v| *v == 0.0) {
            return Err(ScenarioError::field(
                "cost.x0",
                "must not be the origin: the Gramian and the cost are trivial there",
            ));
        }

        let o = &raw.optimiser;
        let defaults = [[0.0, 1.0], [0.5, 20.0], [-5.0, 5.0], [0.0, FRAC_PI_2]];
        let given = [o.k1_bounds, o.k2_bounds, o.k3_bounds, o.k4_bounds];
        let mut bounds = defaults;
        for j in 0..4 {
            if let Some([lo, hi]) = given[j] {
                let field = format!("optimiser.{}_bounds", GAIN_NAMES[j]);
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return Err(ScenarioError::field(
                        field,
                        format!("expected [lo, hi] with finite lo <= hi, got [{lo}, {hi}]"),
                    ));
                }
                let legal = [
                    [0.0, f64::INFINITY],
                    [0.0, f64::INFINITY],
                    [f64::NEG_INFINITY, f64::INFINITY],
                    [0.0, FRAC_PI_2],
                ][j];
                if lo < legal[0] || hi > legal[1] {
                    return Err(ScenarioError::field(
                        field,
                        format!(
                            "[{lo}, {hi}] leaves the valid range [{}, {}] of {}",
                            legal[0], legal[1], GAIN_NAMES[j]
                        ),
                    ));
                }
                bounds[j] = [lo, hi];
            }
        }
        let start = match &o.start {
            Some(t) => {
                validate_gains_for(t, p).map_err(|e| match e {
                    ScenarioError::Field { field, message } => ScenarioError::field(
                        field.replacen("gains", "optimiser.start", 1),
                        message.replacen("gains", "optimiser.start", 1),
                    ),
                    other => other,
                })?;
                t.clone()
            }
            None => default_start(p),
        };
        let optimiser = OptimiserSettings {
            bounds,
            start,
            restarts: o.restarts.unwrap_or(3),
            max_iterations: o.max_iterations.unwrap_or(100),
        };

        let e = &raw.ekf;
        let p0 = match &e.p0 {
            Some(rows) => matrix("ekf.p0", rows, (n, n))?,
            None => DMatrix::identity(n, n),
        };
        if p0.clone().cholesky().is_none()
            || (&p0 - p0.transpose()).abs().max() > 1e-12 * p0.abs().max()
        {
            return Err(ScenarioError::field(
                "ekf.p0",
                "must be symmetric positive definite",
            ));
        }
        let ekf = EkfSettings {
            sample_period: finite_positive("ekf.sample_period", e.sample_period.unwrap_or(0.05))?,
            p0,
            x_hat0_scale: {
                let v = e.x_hat0_scale.unwrap_or(1.25);
                if !v.is_finite() {
                    return Err(ScenarioError::field(
                        "ekf.x_hat0_scale",
                        format!("{v} is not finite"),
                    ));
                }
                v
            },
            process_noise: finite_nonneg("ekf.process_noise", e.process_noise.unwrap_or(0.0))?,
        };

        let rt = &raw.runtime;
        let rate_hz = rt.rate_hz.unwrap_or(1000.0);
        validate_rate("runtime.rate_hz", rate_hz)?;
        let wait = match &rt.wait {
            None => WaitStrategy::Hybrid,
            Some(w) => WaitStrategy::parse(w).ok_or_else(|| {
                ScenarioError::field(
                    "runtime.wait",
                    format!("unknown strategy \"{w}\": expected event, spin or hybrid"),
                )
            })?,
        };
        let stale_after = rt.stale_after.unwrap_or(3);
        if stale_after == 0 {
            return Err(ScenarioError::field(
                "runtime.stale_after",
                "must be at least 1 period",
            ));
        }
        let runtime = RuntimeSettings {
            rate_hz,
            duration_s: finite_positive("runtime.duration_s", rt.duration_s.unwrap_or(10.0))?,
            stale_after,
            wait,
        };

        let sc = Self {
            name: raw.name,
            system,
            measurement,
            noise_std: me.noise_std.clone(),
            gains,
            cost,
            optimiser,
            ekf,
            runtime,
        };
        // Solving eq. `CARE` here makes a non-stabilisable system or an indefinite Q/R a load error.
        sc.system.solve_care()?;
        Ok(sc)
    }

    pub fn n(&self) -> usize {
        self.system.n()
    }
    pub fn p(&self) -> usize {
        self.system.p()
    }
    pub fn m(&self) -> usize {
        self.noise_std.len()
    }

    /// Runs `v` with this scenario's sizes fixed at compile time.
    pub fn with_dims<V: WithDims>(&self, v: V) -> Result<V::Output, ScenarioError> {
        macro_rules! arms {
            ($(($n:literal, $p:literal, $m:literal)),*) => {
                match (self.n(), self.p(), self.m()) {
                    $(($n, $p, $m) => Ok(v.run(&SizedScenario::<$n, $p, $m>::new(self)?)),)*
                    (n, p, m) => Err(ScenarioError::field("system", format!("(n, p, m) = ({n}, {p}, {m}) is not compiled in"))),
                }
            };
        }
        arms!(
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
            (6, 3, 3)
        )
    }
}

/// Checks a gain rate for the loop.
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

fn validate_gains_for(t: &GainsTable, p: usize) -> Result<(), ScenarioError> {
    let lists = [&t.k1, &t.k2, &t.k3, &t.k4];
    for (j, l) in lists.iter().enumerate() {
        if l.len() != p {
            return Err(GainError::Length {
                name: GAIN_NAMES[j],
                expected: p,
                got: l.len(),
            }
            .into());
        }
    }
    // Validate through the one real validator, at whatever size `p` is.
    macro_rules! check {
        ($($p:literal),*) => {
            match p {
                $($p => { Gains::<$p>::from_table(t)?; })*
                _ => {}
            }
        };
    }
    check!(1, 2, 3);
    Ok(())
}

/// A start for the optimiser that breaks the symmetry between inputs (identical gains on every
/// input keep `holonomic` on the unobservable ray through `x0`).
fn default_start(p: usize) -> GainsTable {
    GainsTable {
        k1: (0..p).map(|i| 0.5 / (1.0 + 4.0 * i as f64)).collect(),
        k2: vec![1.0; p],
        k3: vec![1.0; p],
        k4: vec![0.5; p],
    }
}

/// The scenario at compile-time sizes: what every generic algorithm receives.
#[derive(Debug, Clone)]
pub struct SizedScenario<const N: usize, const NU: usize, const M: usize> {
    pub name: String,
    pub lqr: Lqr<N, NU>,
    pub model: Model<N, M>,
    pub noise_std: SVector<f64, M>,
    pub gains: Gains<NU>,
    pub x0: SVector<f64, N>,
    pub cost: CostSettings,
    pub optimiser: OptimiserSettings,
    pub ekf: EkfSettings,
    pub p0: SMatrix<f64, N, N>,
    pub runtime: RuntimeSettings,
}

impl<const N: usize, const NU: usize, const M: usize> SizedScenario<N, NU, M> {
    /// # Panics
    /// If the scenario's sizes are not `(N, P, M)` (a dispatch bug).
    pub fn new(sc: &Scenario) -> Result<Self, ScenarioError> {
        assert_eq!(
            (sc.n(), sc.p(), sc.m()),
            (N, NU, M),
            "SizedScenario::new: dimension dispatch mismatch"
        );
        let model = match &sc.measurement {
            MeasurementSpec::Ratio { num, den } => Model::Ratio(Ratio {
                num: std::array::from_fn(|j| num[j]),
                den: std::array::from_fn(|j| den[j]),
            }),
            MeasurementSpec::Bearing { beacons, dim } => Model::Bearing(Bearing(Beacons {
                at: std::array::from_fn(|j| beacons[j]),
                dim: *dim,
            })),
            MeasurementSpec::Range { beacons, dim } => Model::Range(Range(Beacons {
                at: std::array::from_fn(|j| beacons[j]),
                dim: *dim,
            })),
            MeasurementSpec::Linear { c } => Model::Linear(Linear {
                c: c.fixed_view::<M, N>(0, 0).into_owned(),
            }),
        };
        Ok(Self {
            name: sc.name.clone(),
            lqr: Lqr::new(&sc.system)?,
            model,
            noise_std: SVector::from_column_slice(&sc.noise_std),
            gains: Gains::from_table(&sc.gains)?,
            x0: SVector::from_column_slice(&sc.cost.x0),
            cost: sc.cost.clone(),
            optimiser: sc.optimiser.clone(),
            ekf: sc.ekf.clone(),
            p0: sc.ekf.p0.fixed_view::<N, N>(0, 0).into_owned(),
            runtime: sc.runtime.clone(),
        })
    }

    /// The optimiser's start as a validated gain set.
    pub fn start_gains(&self) -> Gains<NU> {
        Gains::from_table(&self.optimiser.start).expect("validated at load")
    }
}

/// Generic code run at a scenario's compile-time sizes (see [`Scenario::with_dims`]).
pub trait WithDims {
    type Output;
    fn run<const N: usize, const NU: usize, const M: usize>(
        self,
        s: &SizedScenario<N, NU, M>,
    ) -> Self::Output;
}
