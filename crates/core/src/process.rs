//! The processes of a run, by one name each: binaries, telemetry files, nodes, messages and
//! scenario files all spell them through [`Process`]. (Only names here: what each process does
//! is the runtime's, `obsloop_runtime`.)

use serde::{Deserialize, Serialize};

/// One process of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Process {
    /// The plant: integrates `ẋ = Ax + Bu` and paces the loop.
    Plant,
    /// The sensor: publishes `y = h(x) + v`.
    Sensor,
    /// The EKF: publishes the estimate `x̂`.
    Ekf,
    /// The controller: publishes `u` of eq. `TV_opt_ctrl`.
    Controller,
    /// The optimiser: synthesises gains and publishes them.
    Optimiser,
    /// The recorder: writes every topic of the run to disk.
    Recorder,
}

impl Process {
    /// Every process, in start order: the plant last, since it paces the loop once all are up.
    pub const ALL: [Process; 6] = [
        Self::Sensor,
        Self::Ekf,
        Self::Controller,
        Self::Optimiser,
        Self::Recorder,
        Self::Plant,
    ];
    /// The loop's stages, in data-path order.
    pub const LOOP: [Process; 4] = [Self::Plant, Self::Sensor, Self::Ekf, Self::Controller];

    /// `obsloop-<name>`, `<name>.json`, `<name>.ready`, the node name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Plant => "plant",
            Self::Sensor => "sensor",
            Self::Ekf => "ekf",
            Self::Controller => "controller",
            Self::Optimiser => "optimiser",
            Self::Recorder => "recorder",
        }
    }

    /// The process of [`Process::name`] `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// The executable: `obsloop-<name>`.
    pub fn binary(self) -> String {
        format!("obsloop-{}{}", self.name(), std::env::consts::EXE_SUFFIX)
    }

    /// Whether this is one of the four stages of [`Process::LOOP`].
    pub fn is_loop_stage(self) -> bool {
        matches!(
            self,
            Self::Plant | Self::Sensor | Self::Ekf | Self::Controller
        )
    }

    /// Whether a run starts this process: the recorder only when recording.
    pub fn starts_in(self, recording: bool) -> bool {
        self != Self::Recorder || recording
    }

    /// Every process by [`Process::index`].
    pub const BY_INDEX: [Process; 6] = [
        Self::Plant,
        Self::Sensor,
        Self::Ekf,
        Self::Controller,
        Self::Optimiser,
        Self::Recorder,
    ];

    /// Its number: which loop stages share a core on small hosts (`placement`), and the
    /// telemetry's `process` field.
    pub fn index(self) -> usize {
        match self {
            Self::Plant => 0,
            Self::Sensor => 1,
            Self::Ekf => 2,
            Self::Controller => 3,
            Self::Optimiser => 4,
            Self::Recorder => 5,
        }
    }
}

impl std::fmt::Display for Process {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Process {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::from_name(s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.iter().map(|p| p.name()).collect();
            format!("unknown process `{s}`: one of {}", names.join(", "))
        })
    }
}
