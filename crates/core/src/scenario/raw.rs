//! The file as written: serde reads it strictly (unknown fields are errors, per table and per
//! measurement kind). Shapes and values are checked afterwards, in [`super::validate`].

use serde::{Deserialize, Deserializer};

use super::WaitStrategy;
use crate::gains::GainsTable;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawScenario {
    pub name: String,
    pub system: RawSystem,
    pub measurement: RawMeasurement,
    pub gains: GainsTable,
    pub cost: RawCost,
    #[serde(default)]
    pub optimiser: RawOptimiser,
    #[serde(default)]
    pub ekf: RawEkf,
    #[serde(default)]
    pub runtime: RawRuntime,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawSystem {
    pub a: Vec<Vec<f64>>,
    pub b: Vec<Vec<f64>>,
    pub q: Vec<Vec<f64>>,
    pub r: Vec<Vec<f64>>,
}

/// `[measurement]`, tagged by `kind`: each kind takes its own parameters and no others.
#[derive(Debug, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub(super) enum RawMeasurement {
    Ratio {
        num: Vec<usize>,
        den: Vec<usize>,
        noise_std: Vec<f64>,
    },
    Bearing {
        beacons: Vec<Vec<f64>>,
        noise_std: Vec<f64>,
    },
    Range {
        beacons: Vec<Vec<f64>>,
        noise_std: Vec<f64>,
    },
    Linear {
        c: Vec<Vec<f64>>,
        noise_std: Vec<f64>,
    },
    /// Any other `kind`: refused in validation, where the message can name `measurement.kind`
    /// (serde's own "unknown variant" error would point at the line but not name the key).
    #[serde(other)]
    Unknown,
}

impl RawMeasurement {
    /// `noise_std` of a known kind (empty for [`Self::Unknown`], which validation refuses).
    pub fn into_noise_std(self) -> Vec<f64> {
        match self {
            Self::Ratio { noise_std, .. }
            | Self::Bearing { noise_std, .. }
            | Self::Range { noise_std, .. }
            | Self::Linear { noise_std, .. } => noise_std,
            Self::Unknown => Vec::new(),
        }
    }
}

/// The kinds [`RawMeasurement`] accepts, for messages.
pub(super) const MEASUREMENT_KINDS: &str = "ratio, bearing, range or linear";

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawCost {
    pub x0: Vec<f64>,
    pub eps: f64,
    pub tf: f64,
    pub alpha: f64,
    pub w: f64,
    #[serde(default, deserialize_with = "cost_objective")]
    pub objective: Option<crate::choices::Objective>,
    #[serde(default, deserialize_with = "cost_x0_set")]
    pub x0_set: Option<RawX0Set>,
    pub aggregate: Option<String>,
}

/// `cost.x0_set` (and `x0_set` of an `--x0-set` file) as written: a list of states, or a table
/// `{ kind = "box", lo, hi, count, seed }` / `{ kind = "ball", center, radius, count, seed }`.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum RawX0Set {
    /// The states, listed.
    List(Vec<Vec<f64>>),
    /// A box or ball to sample the states from.
    Sampled(RawSampledSet),
}

/// The table form of [`RawX0Set`]; the fields each kind needs are checked in validation.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSampledSet {
    pub kind: String,
    pub lo: Option<Vec<f64>>,
    pub hi: Option<Vec<f64>>,
    pub center: Option<Vec<f64>>,
    pub radius: Option<f64>,
    pub count: Option<i64>,
    pub seed: Option<u64>,
}

/// What an `x0_set` may be, for the messages (serde's untagged error names no form).
pub(super) const X0_SET_FORMS: &str = "a list of states [[x, ...], ...] or a table { kind = \"box\", lo = [...], hi = [...], count = N, seed = S } or { kind = \"ball\", center = [...], radius = r, count = N, seed = S }";

/// `cost.x0_set` with its key and the accepted forms in the message.
fn cost_x0_set<'de, D: Deserializer<'de>>(d: D) -> Result<Option<RawX0Set>, D::Error> {
    Option::<RawX0Set>::deserialize(d)
        .map_err(|_| serde::de::Error::custom(format_args!("cost.x0_set: expected {X0_SET_FORMS}")))
}

/// An `--x0-set FILE`: the set, and optionally its aggregate.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawX0SetFile {
    #[serde(deserialize_with = "file_x0_set")]
    pub x0_set: RawX0Set,
    pub aggregate: Option<String>,
}

fn file_x0_set<'de, D: Deserializer<'de>>(d: D) -> Result<RawX0Set, D::Error> {
    RawX0Set::deserialize(d)
        .map_err(|_| serde::de::Error::custom(format_args!("x0_set: expected {X0_SET_FORMS}")))
}

/// `cost.objective` with its key in the message (toml prints no key).
fn cost_objective<'de, D: Deserializer<'de>>(
    d: D,
) -> Result<Option<crate::choices::Objective>, D::Error> {
    Option::<crate::choices::Objective>::deserialize(d).map_err(|e| {
        serde::de::Error::custom(format_args!("cost.objective: {}", e.to_string().trim_end()))
    })
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawOptimiser {
    pub k1_bounds: Option<[f64; 2]>,
    pub k2_bounds: Option<[f64; 2]>,
    pub k3_bounds: Option<[f64; 2]>,
    pub k4_bounds: Option<[f64; 2]>,
    pub start: Option<GainsTable>,
    pub restarts: Option<usize>,
    pub max_iterations: Option<usize>,
    pub gradient: Option<crate::choices::GradientMethod>,
    #[serde(default, deserialize_with = "optimiser_mode")]
    pub mode: Option<ModeName>,
    pub replan_period: Option<f64>,
    pub horizon: Option<f64>,
    pub margin: Option<f64>,
    pub stop_sigmas: Option<f64>,
    pub stop_index: Option<f64>,
}

/// `optimiser.mode` as written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub(super) enum ModeName {
    #[default]
    Once,
    Receding,
}

/// `optimiser.mode` with its key in the message (toml prints no key).
fn optimiser_mode<'de, D: Deserializer<'de>>(d: D) -> Result<Option<ModeName>, D::Error> {
    Option::<ModeName>::deserialize(d).map_err(|e| {
        serde::de::Error::custom(format_args!("optimiser.mode: {}", e.to_string().trim_end()))
    })
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawEkf {
    pub sample_period: Option<f64>,
    pub p0: Option<Vec<Vec<f64>>>,
    pub x_hat0_scale: Option<f64>,
    pub x_hat0_offset: Option<Vec<f64>>,
    pub process_noise: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawRuntime {
    pub rate_hz: Option<f64>,
    pub duration_s: Option<f64>,
    pub stale_after: Option<u32>,
    #[serde(default, deserialize_with = "runtime_record")]
    pub record: Option<bool>,
    #[serde(default, deserialize_with = "runtime_wait")]
    pub wait: Option<WaitStrategy>,
    pub external: Option<Vec<String>>,
}

/// `runtime.wait` with its key in the message: toml points at the bad value but prints no key.
fn runtime_wait<'de, D: Deserializer<'de>>(d: D) -> Result<Option<WaitStrategy>, D::Error> {
    Option::<WaitStrategy>::deserialize(d).map_err(|e| {
        serde::de::Error::custom(format_args!("runtime.wait: {}", e.to_string().trim_end()))
    })
}

/// `runtime.record` with its key in the message, as for `runtime.wait`.
fn runtime_record<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    Option::<bool>::deserialize(d).map_err(|e| {
        serde::de::Error::custom(format_args!("runtime.record: {}", e.to_string().trim_end()))
    })
}
