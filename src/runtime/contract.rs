//! The message contract as data: every payload's layout (type name, size, alignment, each field
//! with its offset and type), every topic of a run (service name, payload, QoS, wake counter)
//! and the iceoryx2 configuration an outside process must use. `obsloop schema` prints it as
//! JSON, as a Python module of `ctypes.Structure`s, or as a C header with `_Static_assert`s.
//!
//! The layouts are read from the Rust types themselves (`size_of`, `align_of`, `offset_of!`), so
//! the contract cannot drift from what the processes send. The contract version is part of
//! every payload's iceoryx2 type name (`obsloop::v3::StateMsg`): iceoryx2 refuses to connect two
//! sides whose type names differ, so a process built for another version cannot join a run.

use serde::Serialize;

use super::gain_status::STATUS_KEY;
use super::msg::{
    ControlMsg, EstimateMsg, FLAG_INVALID, FLAG_LAST, GainStatusMsg, GainsMsg, Header, MAX_DIM,
    MeasurementMsg, REASON_LEN, StateMsg, Values,
};
use super::msg::{LatencyStats, TELEMETRY_LAST, TelemetryMsg};
use super::topics::{Qos, Topic, resource_prefix};

pub use super::msg::CONTRACT_VERSION;

/// [`fingerprint`] of the layouts of [`CONTRACT_VERSION`]: a test fails when a layout changes
/// and the version does not. v2: every vector holds 32 values (was 8), for `obsloop run` at up to
/// 32 states and outputs. v3: the estimate and telemetry carry the scale-free index
/// `obs_lambda_min_rel` (issue 29), and the gain-status outcome 3 is "no set yet".
pub const LAYOUT_FINGERPRINT: u64 = 0x6a7c_0758_77df_f889;

/// The iceoryx2 release both sides must run (its shared-memory layout is not stable across
/// releases).
pub const ICEORYX2_VERSION: &str = "0.10.0";

/// A field's type.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Ty {
    U8,
    U32,
    U64,
    F64,
    /// `len` elements of `of`.
    Array {
        of: Box<Ty>,
        len: usize,
    },
    /// Another payload struct, by its Rust name.
    Struct(&'static str),
}

/// A type that can appear in a payload.
pub trait Kind {
    fn ty() -> Ty;
}

macro_rules! prim {
    ($($t:ty => $v:ident),*) => {$(
        impl Kind for $t {
            fn ty() -> Ty { Ty::$v }
        }
    )*};
}
prim!(u8 => U8, u32 => U32, u64 => U64, f64 => F64);

impl<T: Kind, const N: usize> Kind for [T; N] {
    fn ty() -> Ty {
        Ty::Array {
            of: Box::new(T::ty()),
            len: N,
        }
    }
}

/// One field of a payload.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    #[serde(rename = "type")]
    pub ty: Ty,
}

/// One payload struct.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TypeDesc {
    /// The Rust (and Python, and C) struct name.
    pub name: &'static str,
    /// What iceoryx2 compares: must be identical on both sides.
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<Field>,
}

/// Declares the field list of each `#[repr(C)]` payload (checked against the struct: a field
/// left out leaves a hole the layout test finds).
macro_rules! describe {
    ($($t:ident { $($f:ident: $ft:ty),* $(,)? })*) => {
        $(impl Kind for $t {
            fn ty() -> Ty { Ty::Struct(stringify!($t)) }
        })*

        /// Every payload, each after the structs it contains.
        pub fn types() -> Vec<TypeDesc> {
            vec![$(TypeDesc {
                name: stringify!($t),
                type_name: super::msg::type_name::<$t>(),
                size: size_of::<$t>(),
                align: align_of::<$t>(),
                fields: vec![$(Field {
                    name: stringify!($f),
                    offset: core::mem::offset_of!($t, $f),
                    size: size_of::<$ft>(),
                    ty: <$ft as Kind>::ty(),
                }),*],
            }),*]
        }
    };
}

describe! {
    Header {
        seq: u64, t_tick_ns: u64, t_sample_ns: u64, t_pub_ns: u64, t_prev_pub_ns: u64,
        period_ns: u64, flags: u32, _pad: u32,
    }
    Values { len: u32, _pad: u32, v: [f64; MAX_DIM] }
    StateMsg { h: Header, x: Values, u_applied: Values }
    MeasurementMsg { h: Header, y: Values, u_applied: Values }
    EstimateMsg {
        h: Header, x_hat: Values, sigma: Values, obs_lambda_min: f64, obs_lambda_min_rel: f64,
        obs_cond: f64,
    }
    ControlMsg { h: Header, u: Values, gain_version: u64 }
    GainsMsg { version: u64, t_pub_ns: u64, inputs: u32, _pad: u32, k: [[f64; MAX_DIM]; 4] }
    GainStatusMsg {
        active_version: u64, max_seen_version: u64, version: u64, outcome: u32,
        reason_len: u32, tick: u64, latency_ns: u64, reason: [u8; REASON_LEN],
    }
    LatencyStats { count: u64, p50_ns: u64, p99_ns: u64, max_ns: u64 }
    TelemetryMsg {
        process: u32, flags: u32, sample: u64, t_pub_ns: u64, ticks: u64, tick: u64,
        window: LatencyStats, total: LatencyStats, e2e_window: LatencyStats,
        e2e_total: LatencyStats, deadline_misses: u64, lost: u64, stale: u64,
        gain_version: u64, gain_changed_tick: u64, gain_changed_ns: u64, x: Values,
        sigma: Values, obs_lambda_min: f64, obs_lambda_min_rel: f64, obs_cond: f64,
        theorem1_margin: f64,
    }
}

/// FNV-1a of every payload's name, size, alignment and fields (offsets and types): what a
/// contract version stands for.
pub fn fingerprint() -> u64 {
    let text = serde_json::to_string(&types()).unwrap_or_default();
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One topic of a run.
#[derive(Debug, Clone, Serialize)]
pub struct TopicDesc {
    pub topic: &'static str,
    pub service_name: String,
    /// `publish_subscribe`, or `blackboard` (key type `u64`, one entry at `blackboard_key`).
    pub pattern: &'static str,
    pub payload: &'static str,
    pub type_name: &'static str,
    /// Who publishes (writes) it and who subscribes (reads).
    pub publisher: &'static str,
    pub subscribers: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub qos: Option<Qos>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blackboard_key: Option<u64>,
    /// The `event` strategy's futex counter: bump it (atomic add, `FUTEX_WAKE`) after each
    /// sample; waited on by the subscriber. Unused under `hybrid` and `spin`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wake_file: Option<String>,
}

/// The iceoryx2 configuration an outside process must use.
#[derive(Debug, Clone, Serialize)]
pub struct IpcConfig {
    pub iceoryx2_version: &'static str,
    /// `ipc` (obsloop's own service type shares its shared-memory layout).
    pub service_type: &'static str,
    pub prefix: String,
    pub root_path: String,
}

/// The whole contract of one run.
#[derive(Debug, Clone, Serialize)]
pub struct Contract {
    pub contract_version: u32,
    /// [`fingerprint`]: equal on both sides if their layouts are.
    pub layout_fingerprint: String,
    pub run_id: String,
    pub config: IpcConfig,
    pub constants: Constants,
    pub types: Vec<TypeDesc>,
    pub topics: Vec<TopicDesc>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Constants {
    pub max_dim: usize,
    pub reason_len: usize,
    pub flag_last: u32,
    pub flag_invalid: u32,
    pub telemetry_last: u32,
}

/// Who publishes and who reads each topic.
fn ends(t: Topic) -> (&'static str, &'static str) {
    match t {
        Topic::State => ("plant", "sensor"),
        Topic::Measurement => ("sensor", "ekf"),
        Topic::Estimate => ("ekf", "controller"),
        Topic::Control => ("controller", "plant"),
        Topic::Gains => ("optimiser, obsloop gains push", "controller"),
        Topic::GainStatus => ("controller", "optimiser, obsloop gains push"),
        Topic::Telemetry(p) => (p.name(), "obsloop top"),
    }
}

impl Contract {
    /// The contract of run `run_id` (the service names and file names carry it).
    pub fn of(run_id: &str) -> Self {
        let config = super::topics::config(run_id).unwrap_or_default();
        let topics = Topic::ALL
            .into_iter()
            .chain(Topic::TELEMETRY)
            .map(|t| {
                let (publisher, subscribers) = ends(t);
                let board = t == Topic::GainStatus;
                TopicDesc {
                    topic: t.as_str(),
                    service_name: t.service_name(run_id),
                    pattern: if board {
                        "blackboard"
                    } else {
                        "publish_subscribe"
                    },
                    payload: t.payload_name(),
                    type_name: t.payload_type(),
                    publisher,
                    subscribers,
                    qos: (!board).then(|| t.qos()),
                    blackboard_key: board.then_some(STATUS_KEY),
                    wake_file: Topic::LOOP
                        .contains(&t)
                        .then(|| super::wake::path(run_id, t).display().to_string()),
                }
            })
            .collect();
        Self {
            contract_version: CONTRACT_VERSION,
            layout_fingerprint: format!("{:016x}", fingerprint()),
            run_id: run_id.to_string(),
            config: IpcConfig {
                iceoryx2_version: ICEORYX2_VERSION,
                service_type: "ipc",
                prefix: resource_prefix(run_id),
                root_path: config.global.root_path().to_string(),
            },
            constants: Constants {
                max_dim: MAX_DIM,
                reason_len: REASON_LEN,
                flag_last: FLAG_LAST,
                flag_invalid: FLAG_INVALID,
                telemetry_last: TELEMETRY_LAST,
            },
            types: types(),
            topics,
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// A Python module: one `ctypes.Structure` per payload (with the `type_name()` iceoryx2's
    /// Python binding asks for), the constants, and the topics with their QoS.
    pub fn to_python(&self) -> String {
        super::contract_gen::python(self)
    }

    /// A C header: one struct per payload, `_Static_assert`s on every size, alignment and
    /// offset, and the service names.
    pub fn to_c(&self) -> String {
        super::contract_gen::c(self)
    }
}
