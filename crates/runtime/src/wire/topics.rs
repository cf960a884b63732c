//! The run's iceoryx2 names and quality of service: every service of a run is named under its
//! run id (so parallel runs and tests never meet), and every opener asks for the same QoS, so
//! those settings live here only.
//!
//! Data path per plant tick `k`: `state` (plant) → `measurement` (sensor) → `estimate` (EKF) →
//! `control` (controller) → plant, applied over `[t_k, t_{k+1}]`. Under the `event` wait strategy
//! each loop topic also has a wake counter (`crate::transport::wake`). Gain sets travel on `gains`; their
//! outcomes on the `gain_status` blackboard (`crate::transport::gain_status`). Each process publishes a
//! small sample about itself on its own `telemetry/<process>` topic (`crate::observe::telemetry`), read
//! by `obsloop top`.

use core::fmt::Debug;

use iceoryx2::config::Config;
use iceoryx2::prelude::ServiceName;
use iceoryx2::prelude::{FileName, SemanticString};

use obsloop_core::process::Process;

pub(crate) use crate::wire::error::ipc;
pub use crate::wire::error::{MAX_RUN_ID_LEN, TransportError};

/// Checks a run id: it names services and shared-memory files.
pub fn validate_run_id(run_id: &str) -> Result<(), TransportError> {
    // A leading `-` would read as a flag on every service's command line.
    let ok = run_id
        .bytes()
        .next()
        .is_some_and(|b| b.is_ascii_alphanumeric())
        && run_id.len() <= MAX_RUN_ID_LEN
        && run_id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(TransportError::RunId(run_id.to_string()))
    }
}

/// The iceoryx2 configuration of one run: the default with the run id in the resource prefix, so
/// every shared-memory file of the run names it (leak checks can find them, runs cannot collide).
pub fn config(run_id: &str) -> Result<Config, TransportError> {
    validate_run_id(run_id)?;
    let mut c = Config::default();
    c.global.prefix = FileName::new(resource_prefix(run_id).as_bytes()).map_err(ipc("prefix"))?;
    Ok(c)
}

/// The start of every shared-memory file name of a run. Run ids cannot contain `.`, so one
/// run's prefix is never the start of another's.
pub fn resource_prefix(run_id: &str) -> String {
    format!("iox2_obsloop.{run_id}.")
}

/// The loop topics, in data-path order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// Plant → sensor: [`crate::wire::msg::StateMsg`].
    State,
    /// Sensor → EKF: [`crate::wire::msg::MeasurementMsg`].
    Measurement,
    /// EKF → controller: [`crate::wire::msg::EstimateMsg`].
    Estimate,
    /// Controller → plant: [`crate::wire::msg::ControlMsg`].
    Control,
    /// Optimiser (or `obsloop gains push`) → controller: [`crate::wire::msg::GainsMsg`].
    Gains,
    /// The controller's blackboard of the latest gain set's outcome: [`crate::wire::msg::GainStatusMsg`].
    GainStatus,
    /// A process's own telemetry ([`crate::wire::msg::TelemetryMsg`]).
    Telemetry(Process),
}

impl Topic {
    /// The data path's four topics, in order.
    pub const LOOP: [Topic; 4] = [
        Self::State,
        Self::Measurement,
        Self::Estimate,
        Self::Control,
    ];

    /// Every topic of a run: what a recording holds (`crate::recording::record`).
    pub const ALL: [Topic; 6] = [
        Self::State,
        Self::Measurement,
        Self::Estimate,
        Self::Control,
        Self::Gains,
        Self::GainStatus,
    ];

    /// Every process's telemetry topic (not recorded: `top` reads it live).
    pub const TELEMETRY: [Topic; 6] = [
        Self::Telemetry(Process::Plant),
        Self::Telemetry(Process::Sensor),
        Self::Telemetry(Process::Ekf),
        Self::Telemetry(Process::Controller),
        Self::Telemetry(Process::Optimiser),
        Self::Telemetry(Process::Recorder),
    ];

    /// The topic's short name (`state`, `telemetry/plant`, …): file names and service names.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Telemetry(p) => match p {
                Process::Plant => "telemetry/plant",
                Process::Sensor => "telemetry/sensor",
                Process::Ekf => "telemetry/ekf",
                Process::Controller => "telemetry/controller",
                Process::Optimiser => "telemetry/optimiser",
                Process::Recorder => "telemetry/recorder",
            },
            Self::State => "state",
            Self::Measurement => "measurement",
            Self::Estimate => "estimate",
            Self::Control => "control",
            Self::Gains => "gains",
            Self::GainStatus => "gain_status",
        }
    }

    /// `obsloop/<run id>/<topic>`.
    pub fn service_name(self, run_id: &str) -> String {
        format!("obsloop/{run_id}/{}", self.as_str())
    }

    /// The quality of service every opener of this topic asks for.
    pub fn qos(self) -> Qos {
        match self {
            // The latest set stays for late joiners; the optimiser, `gains push` and a
            // restarted optimiser may publish. A short queue: every subscriber maps each new
            // publisher's whole data segment (and under mlockall faults it in), which with the
            // loop's queue was 18 MB and stalled the controller on every `gains push`
            // (docs/measurements/2026-12-21-push.md).
            Self::Gains => Qos {
                history: 1,
                subscriber_max_buffer_size: GAINS_BUFFER,
                subscriber_max_borrowed_samples: 1,
                max_publishers: 4,
                ..Qos::LOOP
            },
            // The latest sample waits for a `top` that attaches late; a short queue is enough
            // for a reader at 5 Hz of a writer at 10 Hz, and bounds its memory.
            Self::Telemetry(_) => Qos {
                history: 1,
                subscriber_max_buffer_size: TELEMETRY_BUFFER,
                subscriber_max_borrowed_samples: 1,
                ..Qos::LOOP
            },
            _ => Qos::LOOP,
        }
    }
}

/// How many gain sets a subscriber queues: the controller takes them every tick, so this
/// only has to outlast a burst of publishers during one of the VM's stalls.
pub const GAINS_BUFFER: usize = 16;

/// How many telemetry samples a reader queues (over a second at the publishing rate).
pub const TELEMETRY_BUFFER: usize = 16;

/// A publish-subscribe topic's iceoryx2 settings: one value per topic, asked for by every
/// opener, obsloop's or an external process's (`obsloop schema`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Qos {
    /// Samples a late subscriber receives on connecting.
    pub history: usize,
    /// Samples a subscriber queues.
    pub subscriber_max_buffer_size: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_max_borrowed_samples: usize,
    /// Most publishers.
    pub max_publishers: usize,
    /// Most subscribers.
    pub max_subscribers: usize,
    /// Most nodes that may open the service.
    pub max_nodes: usize,
    /// A full queue overwrites its oldest sample instead of refusing the new one.
    pub safe_overflow: bool,
}

impl Qos {
    /// A loop hop: one publisher (its stage, or the external process standing in for it), no
    /// history, a deep queue; spare subscribers for observers (a recorder, a second EKF).
    pub const LOOP: Qos = Qos {
        history: 0,
        subscriber_max_buffer_size: BUFFER,
        subscriber_max_borrowed_samples: 4,
        max_publishers: 1,
        max_subscribers: 4,
        max_nodes: 16,
        safe_overflow: true,
    };
}

/// How many samples a subscriber queues before the oldest is overwritten: 0.4 s at 10 kHz,
/// deep enough to ride out the VM's stalls (and a SCHED_FIFO throttling period) unharmed.
pub const BUFFER: usize = 4096;

pub(crate) fn service_name(s: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(s).map_err(ipc(format!("service name {s}")))
}
