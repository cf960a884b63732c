//! The run's iceoryx2 names and quality of service: every service of a run is named under its
//! run id (so parallel runs and tests never meet), and every opener asks for the same QoS, so
//! those settings live here only.
//!
//! Data path per plant tick `k`: `state` (plant) → `measurement` (sensor) → `estimate` (EKF) →
//! `control` (controller) → plant, applied over `[t_k, t_{k+1}]`. Under the `event` wait strategy
//! each loop topic also has a wake counter (`super::wake`). Gain sets travel on `gains`; their
//! outcomes on the `gain_status` blackboard (`super::gain_status`).

use core::fmt::Debug;

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::prelude::{FileName, SemanticString};
use iceoryx2::prelude::{ServiceName, ZeroCopySend};
use iceoryx2::service::Service;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as TopicFactory;

use super::msg::MAX_DIM;

/// Longest run id: it becomes part of every shared-memory file name.
pub const MAX_RUN_ID_LEN: usize = 48;

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("run id `{0}` must be 1..={MAX_RUN_ID_LEN} characters of [A-Za-z0-9_-]")]
    RunId(String),
    #[error("a message carries at most {MAX_DIM} values, got {0}")]
    TooLong(usize),
    #[error("iceoryx2 {what}: {message}")]
    Ipc { what: String, message: String },
}

pub(crate) fn ipc<E: Debug>(what: impl Into<String>) -> impl FnOnce(E) -> TransportError {
    move |e| TransportError::Ipc {
        what: what.into(),
        message: format!("{e:?}"),
    }
}

/// Checks a run id: it names services and shared-memory files.
pub fn validate_run_id(run_id: &str) -> Result<(), TransportError> {
    let ok = !run_id.is_empty()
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
    State,
    Measurement,
    Estimate,
    Control,
    Gains,
    GainStatus,
}

impl Topic {
    pub const LOOP: [Topic; 4] = [
        Self::State,
        Self::Measurement,
        Self::Estimate,
        Self::Control,
    ];

    /// Every topic of a run: what a recording holds (`super::record`).
    pub const ALL: [Topic; 6] = [
        Self::State,
        Self::Measurement,
        Self::Estimate,
        Self::Control,
        Self::Gains,
        Self::GainStatus,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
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

    /// Gain sets keep the latest one for late joiners; loop topics keep none.
    fn history(self) -> usize {
        match self {
            Self::Gains => 1,
            _ => 0,
        }
    }
}

/// How many samples a subscriber queues before the oldest is overwritten: 0.4 s at 10 kHz,
/// deep enough to ride out the VM's stalls (and a SCHED_FIFO throttling period) unharmed.
pub const BUFFER: usize = 4096;

pub(crate) fn service_name(s: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(s).map_err(ipc(format!("service name {s}")))
}

/// Opens (or creates) a topic with the run's one set of QoS settings: every opener must ask for
/// the same, so they live here only.
pub fn open_topic<S: Service, T: Debug + ZeroCopySend>(
    node: &Node<S>,
    run_id: &str,
    topic: Topic,
) -> Result<TopicFactory<S, T, ()>, TransportError> {
    let name = topic.service_name(run_id);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(topic.history())
        .subscriber_max_buffer_size(BUFFER)
        .subscriber_max_borrowed_samples(4)
        .max_publishers(4)
        .max_subscribers(4)
        .max_nodes(16)
        .open_or_create()
        .map_err(ipc(format!("open {name}")))
}
