//! Everything the loop's processes agree on: the iceoryx2 service names (all under one run id,
//! so parallel runs and tests never meet), the fixed-size `#[repr(C)]` payloads, and the
//! quality-of-service settings each topic is opened with.
//!
//! Data path per plant tick `k`: `state` (plant) → `measurement` (sensor) → `estimate` (EKF) →
//! `control` (controller) → plant, applied over `[t_k, t_{k+1}]`. Each topic has a companion
//! event service for the `event` wait strategy. Gain sets travel on `gains`; the controller
//! keeps the outcome of the latest one (accepted or rejected, and why) on the `gain_status`
//! blackboard, which anyone can read at any time without the controller doing anything.
//!
//! Every payload carries the plant tick's sequence number and its CLOCK_MONOTONIC sample time,
//! so any process can measure a stage delay with one subtraction.

use core::fmt::Debug;

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::prelude::{CallbackProgression, FileName, NodeState, SemanticString};
use iceoryx2::prelude::{ServiceName, ZeroCopySend};
use iceoryx2::service::Service;
use iceoryx2::service::port_factory::blackboard::PortFactory as BoardFactory;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as TopicFactory;

/// The iceoryx2 service type every obsloop process uses: `ipc::Service` with its per-sample
/// reference count taken from a recycling pool, so publishing allocates nothing after warm-up
/// (`crate::pool_rc`). Shared memory is laid out as with `ipc::Service`, so the two interoperate.
pub use crate::pool_rc::Ipc;

/// Largest state, input or output dimension a message can carry.
pub const MAX_DIM: usize = 8;
/// Longest reason text a gain status carries (longer ones are truncated at a char boundary).
pub const REASON_LEN: usize = 160;
/// Longest run id: it becomes part of every shared-memory file name.
pub const MAX_RUN_ID_LEN: usize = 48;

/// `Header::flags`: the plant's final tick; every stage forwards it and then exits.
pub const FLAG_LAST: u32 = 1;
/// `Header::flags`: the sensor could not measure (`Reading::valid == false`).
pub const FLAG_INVALID: u32 = 2;

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("run id `{0}` must be 1..={MAX_RUN_ID_LEN} characters of [A-Za-z0-9_-]")]
    RunId(String),
    #[error("a message carries at most {MAX_DIM} values, got {0}")]
    TooLong(usize),
    #[error("iceoryx2 {what}: {message}")]
    Ipc { what: String, message: String },
}

fn ipc<E: Debug>(what: impl Into<String>) -> impl FnOnce(E) -> TransportError {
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

/// A fixed-capacity vector of `f64` (the used length plus `MAX_DIM` slots).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("obsloop::Vec8")]
pub struct Vec8 {
    pub len: u32,
    pub _pad: u32,
    pub v: [f64; MAX_DIM],
}

impl Default for Vec8 {
    fn default() -> Self {
        Self {
            len: 0,
            _pad: 0,
            v: [0.0; MAX_DIM],
        }
    }
}

impl Vec8 {
    pub fn from_slice(s: &[f64]) -> Result<Self, TransportError> {
        if s.len() > MAX_DIM {
            return Err(TransportError::TooLong(s.len()));
        }
        let mut v = Self {
            len: s.len() as u32,
            ..Self::default()
        };
        v.v[..s.len()].copy_from_slice(s);
        Ok(v)
    }

    /// Copies a statically sized vector in; `K ≤ MAX_DIM` is checked at compile time.
    #[inline]
    pub fn set<const K: usize>(&mut self, x: &nalgebra::SVector<f64, K>) {
        const { assert!(K <= MAX_DIM) };
        self.len = K as u32;
        self.v[..K].copy_from_slice(x.as_slice());
    }

    /// The first `K` values; `None` if this vector does not hold exactly `K`.
    #[inline]
    pub fn get<const K: usize>(&self) -> Option<nalgebra::SVector<f64, K>> {
        (self.len as usize == K && K <= MAX_DIM)
            .then(|| nalgebra::SVector::<f64, K>::from_column_slice(&self.v[..K]))
    }

    pub fn as_slice(&self) -> &[f64] {
        &self.v[..(self.len as usize).min(MAX_DIM)]
    }
}

/// What every loop message starts with.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("obsloop::Header")]
pub struct Header {
    /// The plant tick this message belongs to.
    pub seq: u64,
    /// The tick's scheduled time `t0 + seq·T` (CLOCK_MONOTONIC ns): downstream stages derive
    /// their wake-up schedule from it.
    pub t_tick_ns: u64,
    /// When the plant sampled the state (CLOCK_MONOTONIC ns).
    pub t_sample_ns: u64,
    /// When this message's stage published it (CLOCK_MONOTONIC ns).
    pub t_pub_ns: u64,
    /// When the previous stage published its input (0 for the plant).
    pub t_prev_pub_ns: u64,
    /// The tick period (ns).
    pub period_ns: u64,
    pub flags: u32,
    pub _pad: u32,
}

impl Header {
    pub fn is_last(&self) -> bool {
        self.flags & FLAG_LAST != 0
    }
}

impl StateMsg {
    /// The plant's message for tick `seq` of `ticks`, due at `t_tick_ns` and sampled at
    /// `t_sample_ns` (`t_pub_ns` is the publisher's to set).
    pub fn for_tick<const N: usize, const NU: usize>(
        seq: u64,
        ticks: u64,
        (t_tick_ns, t_sample_ns, period_ns): (u64, u64, u64),
        x: &nalgebra::SVector<f64, N>,
        u_applied: &nalgebra::SVector<f64, NU>,
    ) -> Self {
        let mut m = Self {
            h: Header {
                seq,
                t_tick_ns,
                t_sample_ns,
                period_ns,
                flags: if seq + 1 == ticks { FLAG_LAST } else { 0 },
                ..Header::default()
            },
            ..Self::default()
        };
        m.x.set(x);
        m.u_applied.set(u_applied);
        m
    }
}

/// Plant → sensor: the true state `x_k` and the control applied over `[t_{k−1}, t_k]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("obsloop::StateMsg")]
pub struct StateMsg {
    pub h: Header,
    pub x: Vec8,
    pub u_applied: Vec8,
}

/// Sensor → EKF: `y_k = h(x_k) + v_k` (`FLAG_INVALID` if unmeasurable) and the forwarded control.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("obsloop::MeasurementMsg")]
pub struct MeasurementMsg {
    pub h: Header,
    pub y: Vec8,
    pub u_applied: Vec8,
}

/// EKF → controller: `x̂_k`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("obsloop::EstimateMsg")]
pub struct EstimateMsg {
    pub h: Header,
    pub x_hat: Vec8,
    pub sigma: Vec8,
}

/// Controller → plant: `u_k`, and which gain set computed it.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("obsloop::ControlMsg")]
pub struct ControlMsg {
    pub h: Header,
    pub u: Vec8,
    pub gain_version: u64,
}

/// A versioned gain set, not yet validated: `k[j][i]` is `k_{j+1}` of input `i < inputs`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("obsloop::GainsMsg")]
pub struct GainsMsg {
    /// Must exceed every version the controller has seen, or the set is refused.
    pub version: u64,
    pub t_pub_ns: u64,
    pub inputs: u32,
    pub _pad: u32,
    pub k: [[f64; MAX_DIM]; 4],
}

impl GainsMsg {
    /// The four lists as slices (`inputs` long), ready for `Gains::from_slices`.
    pub fn slices(&self) -> Option<[&[f64]; 4]> {
        let n = self.inputs as usize;
        (n <= MAX_DIM).then(|| {
            [
                &self.k[0][..n],
                &self.k[1][..n],
                &self.k[2][..n],
                &self.k[3][..n],
            ]
        })
    }

    pub fn from_lists(version: u64, k: [&[f64]; 4]) -> Result<Self, TransportError> {
        let n = k[0].len();
        let mut m = Self {
            version,
            t_pub_ns: 0,
            inputs: n as u32,
            _pad: 0,
            k: [[0.0; MAX_DIM]; 4],
        };
        for (j, list) in k.iter().enumerate() {
            if list.len() > MAX_DIM || list.len() != n {
                return Err(TransportError::TooLong(list.len()));
            }
            m.k[j][..n].copy_from_slice(list);
        }
        Ok(m)
    }
}

/// Controller → whoever pushed gains: the outcome of the latest gain set (blackboard entry
/// [`STATUS_KEY`] of `gain_status`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("obsloop::GainStatusMsg")]
pub struct GainStatusMsg {
    /// The version in use.
    pub active_version: u64,
    /// The highest version ever received (accepted or not): the next push must exceed it.
    pub max_seen_version: u64,
    /// The version this status is about.
    pub version: u64,
    /// [`STATUS_REJECTED`], [`STATUS_IN_EFFECT`] or [`STATUS_PENDING`] (accepted, no control
    /// computed with it yet).
    pub accepted: u32,
    pub reason_len: u32,
    /// The tick whose control first used it (accepted only).
    pub tick: u64,
    /// Gain publish → first control computed with it (ns; accepted only).
    pub latency_ns: u64,
    pub reason: [u8; REASON_LEN],
}

impl Default for GainStatusMsg {
    fn default() -> Self {
        Self {
            active_version: 0,
            max_seen_version: 0,
            version: 0,
            accepted: 0,
            reason_len: 0,
            tick: 0,
            latency_ns: 0,
            reason: [0; REASON_LEN],
        }
    }
}

impl GainStatusMsg {
    /// Stores `text`, truncated to `REASON_LEN` bytes at a char boundary; no allocation.
    pub fn set_reason(&mut self, text: &str) {
        let mut end = text.len().min(REASON_LEN);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.reason[..end].copy_from_slice(&text.as_bytes()[..end]);
        self.reason_len = end as u32;
    }

    pub fn reason(&self) -> &str {
        let n = (self.reason_len as usize).min(REASON_LEN);
        core::str::from_utf8(&self.reason[..n]).unwrap_or("")
    }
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

    /// The companion event service that wakes the topic's subscriber (`event` strategy).
    pub fn event_name(self, run_id: &str) -> String {
        format!("obsloop/{run_id}/{}/event", self.as_str())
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

fn service_name(s: &str) -> Result<ServiceName, TransportError> {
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

/// Opens (or creates) a topic's companion event service.
pub fn open_event<S: Service>(
    node: &Node<S>,
    run_id: &str,
    topic: Topic,
) -> Result<EventFactory<S>, TransportError> {
    let name = topic.event_name(run_id);
    node.service_builder(&service_name(&name)?)
        .event()
        .max_notifiers(4)
        .max_listeners(4)
        .max_nodes(16)
        .open_or_create()
        .map_err(ipc(format!("open {name}")))
}

pub const STATUS_REJECTED: u32 = 0;
pub const STATUS_IN_EFFECT: u32 = 1;
pub const STATUS_PENDING: u32 = 2;

/// The key of the one entry on the `gain_status` blackboard.
pub const STATUS_KEY: u64 = 0;

/// Creates the `gain_status` blackboard (the controller does, once per run).
pub fn create_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<BoardFactory<S, u64>, TransportError> {
    let name = Topic::GainStatus.service_name(run_id);
    node.service_builder(&service_name(&name)?)
        .blackboard_creator::<u64>()
        .max_readers(8)
        .max_nodes(16)
        .add::<GainStatusMsg>(STATUS_KEY, GainStatusMsg::default())
        .create()
        .map_err(ipc(format!("create {name}")))
}

/// The controller's view of `gain_status`: created, or, when a restarted controller finds the
/// board still held open by a reader (the optimiser), opened. Either way the writer slot is free:
/// dead-node cleanup released the dead controller's.
pub fn create_or_open_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<BoardFactory<S, u64>, TransportError> {
    create_gain_status(node, run_id).or_else(|created| {
        open_gain_status(node, run_id).map_err(|opened| TransportError::Ipc {
            what: Topic::GainStatus.service_name(run_id),
            message: format!("neither created ({created}) nor opened ({opened})"),
        })
    })
}

/// The controller's latest gain status, read without keeping the board open: only the
/// controller holds `gain_status` for long, so when it dies the board goes with it and a
/// restarted controller can create a fresh one (iceoryx2 0.10 never frees the entry's writer
/// slot of a writer killed with SIGKILL).
pub fn read_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<GainStatusMsg, TransportError> {
    let board = open_gain_status(node, run_id)?;
    let reader = board
        .reader_builder()
        .create()
        .map_err(ipc("gain status reader"))?;
    let entry = reader
        .entry::<GainStatusMsg>(&STATUS_KEY)
        .map_err(ipc("gain status entry"))?;
    Ok(*entry.get())
}

/// Removes what dead nodes of `config` left behind; returns how many were cleaned.
pub fn cleanup_dead_nodes(config: &Config) -> usize {
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::<Ipc>::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Whether any node of `config` is alive.
pub fn any_node_alive(config: &Config) -> bool {
    let mut alive = false;
    let _ = Node::<Ipc>::list(config, |state| {
        alive |= matches!(state, NodeState::Alive(_));
        CallbackProgression::Continue
    });
    alive
}

/// The run ids that have shared-memory files under `shm_dir` (`/dev/shm`).
pub fn runs_in(shm_dir: &std::path::Path) -> Vec<String> {
    let mut ids: Vec<String> = std::fs::read_dir(shm_dir)
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let rest = name.strip_prefix("iox2_obsloop.")?;
                    let id = rest.split('.').next()?;
                    validate_run_id(id).is_ok().then(|| id.to_string())
                })
                .collect()
        })
        .unwrap_or_default();
    ids.sort();
    ids.dedup();
    ids
}

/// A run whose shared memory changed this recently may still be starting its first node.
const STARTING_UP: std::time::Duration = std::time::Duration::from_secs(10);

/// The run's files under `shm_dir` (none if it cannot be read).
fn run_files(shm_dir: &std::path::Path, run_id: &str) -> impl Iterator<Item = std::fs::DirEntry> {
    let prefix = resource_prefix(run_id);
    std::fs::read_dir(shm_dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(move |e| e.file_name().to_string_lossy().starts_with(&prefix))
}

/// Whether any of the run's files under `shm_dir` was modified within `age`.
fn touched_within(shm_dir: &std::path::Path, run_id: &str, age: std::time::Duration) -> bool {
    run_files(shm_dir, run_id).any(|e| {
        e.metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_none_or(|d| d < age)
    })
}

/// Clears what crashed runs left: for every run in `/dev/shm` with no live node, dead nodes'
/// resources are removed and then the run's last management segment. Returns the run ids
/// cleared. A run with any live process, or touched in the last `STARTING_UP`, is left alone.
pub fn clear_crashed_runs() -> Vec<String> {
    let shm = std::path::Path::new("/dev/shm");
    let mut cleared = Vec::new();
    for id in runs_in(shm) {
        let Ok(c) = config(&id) else { continue };
        if any_node_alive(&c) || touched_within(shm, &id, STARTING_UP) {
            continue;
        }
        cleanup_dead_nodes(&c);
        if !any_node_alive(&c) {
            remove_run_segments(shm, &id);
            cleared.push(id);
        }
    }
    cleared
}

/// Removes the iceoryx2 management segment of a run whose processes have all exited (iceoryx2
/// keeps one per resource prefix for good; ours names the run).
pub fn remove_run_segments(shm_dir: &std::path::Path, run_id: &str) {
    for e in run_files(shm_dir, run_id) {
        if e.file_name().to_string_lossy().ends_with(".global_mgmt") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Removes every file of a run that only this process used and whose nodes are gone (tests and
/// benchmarks that run iceoryx2 in-process).
pub fn remove_run_files(shm_dir: &std::path::Path, run_id: &str) {
    for e in run_files(shm_dir, run_id) {
        let _ = std::fs::remove_file(e.path());
    }
}

/// Opens the `gain_status` blackboard; fails while no controller of the run has created it.
pub fn open_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<BoardFactory<S, u64>, TransportError> {
    let name = Topic::GainStatus.service_name(run_id);
    node.service_builder(&service_name(&name)?)
        .blackboard_opener::<u64>()
        .max_readers(8)
        .max_nodes(16)
        .open()
        .map_err(ipc(format!("open {name}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_are_found_by_their_prefix_and_fresh_ones_spared() {
        let dir = std::env::temp_dir().join(format!("obsloop-runs-in-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for f in [
            "iox2_obsloop.run-a.abc.data",
            "iox2_obsloop.run-a.def.global_mgmt",
            "iox2_obsloop.run_b.x",
            "iox2_other.run-c.x",
            "unrelated",
        ] {
            std::fs::write(dir.join(f), b"").unwrap();
        }
        assert_eq!(runs_in(&dir), ["run-a", "run_b"]);
        let hour = std::time::Duration::from_secs(3600);
        assert!(touched_within(&dir, "run-a", hour));
        assert!(!touched_within(&dir, "run-a", std::time::Duration::ZERO));
        assert!(!touched_within(&dir, "run-c", hour));
        remove_run_segments(&dir, "run-a");
        assert!(!dir.join("iox2_obsloop.run-a.def.global_mgmt").exists());
        assert!(dir.join("iox2_obsloop.run-a.abc.data").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn run_ids_are_checked() {
        assert!(validate_run_id("t-123_a").is_ok());
        for bad in ["", "a/b", "a b", &"x".repeat(MAX_RUN_ID_LEN + 1)] {
            assert!(validate_run_id(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn names_carry_the_run_id() {
        assert_eq!(Topic::Control.service_name("r1"), "obsloop/r1/control");
        assert_eq!(Topic::State.event_name("r1"), "obsloop/r1/state/event");
    }

    #[test]
    fn vec8_round_trip_and_length_check() {
        let x = nalgebra::SVector::<f64, 3>::new(1.0, 2.0, 3.0);
        let mut v = Vec8::default();
        v.set(&x);
        assert_eq!(v.get::<3>(), Some(x));
        assert_eq!(v.get::<2>(), None);
        assert!(Vec8::from_slice(&[0.0; MAX_DIM + 1]).is_err());
    }

    #[test]
    fn gains_message_slices_and_reason_truncation() {
        let m =
            GainsMsg::from_lists(3, [&[1.0, 2.0], &[3.0, 4.0], &[5.0, 6.0], &[7.0, 8.0]]).unwrap();
        assert_eq!(m.slices().unwrap()[2], &[5.0, 6.0]);
        assert!(GainsMsg::from_lists(1, [&[1.0], &[1.0, 2.0], &[1.0], &[1.0]]).is_err());
        let mut s = GainStatusMsg::default();
        s.set_reason(&"é".repeat(REASON_LEN));
        assert!(s.reason().len() <= REASON_LEN && s.reason().chars().all(|c| c == 'é'));
    }
}
