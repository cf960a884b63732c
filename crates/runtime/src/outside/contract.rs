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

use crate::transport::gain_status::STATUS_KEY;
use crate::wire::msg::{
    ControlMsg, EstimateMsg, FLAG_INVALID, FLAG_LAST, FieldDoc, GainStatusMsg, GainsMsg, Header,
    MAX_DIM, MeasurementMsg, REASON_LEN, StateMsg, Values,
};
use crate::wire::msg::{LatencyStats, TELEMETRY_LAST, TelemetryMsg};
use crate::wire::topics::{Qos, Topic, resource_prefix};

pub use crate::wire::msg::CONTRACT_VERSION;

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
    /// `uint8`.
    U8,
    /// `uint32`, native endian.
    U32,
    /// `uint64`, native endian.
    U64,
    /// IEEE 754 `double`, native endian.
    F64,
    /// `len` elements of `of`.
    Array {
        /// The element type.
        of: Box<Ty>,
        /// The number of elements.
        len: usize,
    },
    /// Another payload struct, by its Rust name.
    Struct(&'static str),
}

/// A type that can appear in a payload.
pub trait Kind {
    /// Its [`Ty`].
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

/// One field of a payload: its layout, and what it means ([`FieldDoc`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Field {
    /// The field's name.
    pub name: &'static str,
    /// Byte offset from the start of the struct.
    pub offset: usize,
    /// Size in bytes.
    pub size: usize,
    /// Its type.
    #[serde(rename = "type")]
    pub ty: Ty,
    /// Its unit, writer and meaning.
    #[serde(flatten)]
    pub doc: FieldDoc,
}

/// One payload struct.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TypeDesc {
    /// The Rust (and Python, and C) struct name.
    pub name: &'static str,
    /// What iceoryx2 compares: must be identical on both sides.
    pub type_name: &'static str,
    /// `size_of`, in bytes.
    pub size: usize,
    /// `align_of`, in bytes.
    pub align: usize,
    /// Every field, in declaration order.
    pub fields: Vec<Field>,
}

/// Declares the field list of each `#[repr(C)]` payload (checked against the struct: a field
/// left out leaves a hole the layout test finds).
macro_rules! describe {
    ($($t:ident = $doc:ident { $($f:ident: $ft:ty),* $(,)? })*) => {
        $(impl Kind for $t {
            fn ty() -> Ty { Ty::Struct(stringify!($t)) }
        })*

        /// Every payload's field table, by payload name.
        pub fn doc_tables() -> Vec<(&'static str, &'static [FieldDoc])> {
            vec![$((stringify!($t), crate::wire::msg::$doc)),*]
        }

        /// Every payload, each after the structs it contains.
        pub fn types() -> Vec<TypeDesc> {
            vec![$(TypeDesc {
                name: stringify!($t),
                type_name: crate::wire::msg::type_name::<$t>(),
                size: size_of::<$t>(),
                align: align_of::<$t>(),
                fields: vec![$(Field {
                    name: stringify!($f),
                    offset: core::mem::offset_of!($t, $f),
                    size: size_of::<$ft>(),
                    ty: <$ft as Kind>::ty(),
                    doc: doc_of(crate::wire::msg::$doc, stringify!($f)),
                }),*],
            }),*]
        }
    };
}

describe! {
    Header = HEADER_DOC {
        seq: u64, t_tick_ns: u64, t_sample_ns: u64, t_pub_ns: u64, t_prev_pub_ns: u64,
        period_ns: u64, flags: u32, _pad: u32,
    }
    Values = VALUES_DOC { len: u32, _pad: u32, v: [f64; MAX_DIM] }
    StateMsg = STATE_MSG_DOC { h: Header, x: Values, u_applied: Values }
    MeasurementMsg = MEASUREMENT_MSG_DOC { h: Header, y: Values, u_applied: Values }
    EstimateMsg = ESTIMATE_MSG_DOC {
        h: Header, x_hat: Values, sigma: Values, obs_lambda_min: f64, obs_lambda_min_rel: f64,
        obs_cond: f64,
    }
    ControlMsg = CONTROL_MSG_DOC { h: Header, u: Values, gain_version: u64 }
    GainsMsg = GAINS_MSG_DOC { version: u64, t_pub_ns: u64, inputs: u32, _pad: u32, k: [[f64; MAX_DIM]; 4] }
    GainStatusMsg = GAIN_STATUS_MSG_DOC {
        active_version: u64, max_seen_version: u64, version: u64, outcome: u32,
        reason_len: u32, tick: u64, latency_ns: u64, reason: [u8; REASON_LEN],
    }
    LatencyStats = LATENCY_STATS_DOC { count: u64, p50_ns: u64, p99_ns: u64, max_ns: u64 }
    TelemetryMsg = TELEMETRY_MSG_DOC {
        process: u32, flags: u32, sample: u64, t_pub_ns: u64, ticks: u64, tick: u64,
        window: LatencyStats, total: LatencyStats, e2e_window: LatencyStats,
        e2e_total: LatencyStats, deadline_misses: u64, lost: u64, stale: u64,
        gain_version: u64, gain_changed_tick: u64, gain_changed_ns: u64, x: Values,
        sigma: Values, obs_lambda_min: f64, obs_lambda_min_rel: f64, obs_cond: f64,
        theorem1_margin: f64,
    }
}

/// `field`'s entry in a payload's table (an empty one if it has none: a test finds that).
fn doc_of(table: &[FieldDoc], field: &str) -> FieldDoc {
    table
        .iter()
        .find(|d| d.field == field)
        .copied()
        .unwrap_or_default()
}

/// A payload's layout alone, as [`fingerprint`] hashes it (the field meanings are not layout).
#[derive(Serialize)]
struct Layout<'a> {
    name: &'a str,
    type_name: &'a str,
    size: usize,
    align: usize,
    fields: Vec<FieldLayout<'a>>,
}

#[derive(Serialize)]
struct FieldLayout<'a> {
    name: &'a str,
    offset: usize,
    size: usize,
    #[serde(rename = "type")]
    ty: &'a Ty,
}

/// FNV-1a of every payload's name, size, alignment and fields (offsets and types): what a
/// contract version stands for.
pub fn fingerprint() -> u64 {
    let types = types();
    let layouts: Vec<Layout> = types
        .iter()
        .map(|t| Layout {
            name: t.name,
            type_name: t.type_name,
            size: t.size,
            align: t.align,
            fields: t
                .fields
                .iter()
                .map(|f| FieldLayout {
                    name: f.name,
                    offset: f.offset,
                    size: f.size,
                    ty: &f.ty,
                })
                .collect(),
        })
        .collect();
    let text = serde_json::to_string(&layouts).unwrap_or_default();
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One topic of a run.
#[derive(Debug, Clone, Serialize)]
pub struct TopicDesc {
    /// The topic's short name (`state`, `telemetry/plant`, …).
    pub topic: &'static str,
    /// The iceoryx2 service name (it carries the run id).
    pub service_name: String,
    /// `publish_subscribe`, or `blackboard` (key type `u64`, one entry at `blackboard_key`).
    pub pattern: &'static str,
    /// The payload struct's name.
    pub payload: &'static str,
    /// The payload's iceoryx2 type name.
    pub type_name: &'static str,
    /// Who publishes (writes) it and who subscribes (reads).
    pub publisher: &'static str,
    /// Who subscribes (reads).
    pub subscribers: &'static str,
    /// The service's QoS (publish-subscribe only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub qos: Option<Qos>,
    /// The one entry's key (blackboard only).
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
    /// The iceoryx2 release to build against ([`ICEORYX2_VERSION`]).
    pub iceoryx2_version: &'static str,
    /// `ipc` (obsloop's own service type shares its shared-memory layout).
    pub service_type: &'static str,
    /// The run's shared-memory file-name prefix.
    pub prefix: String,
    /// The directory iceoryx2 keeps its files in.
    pub root_path: String,
}

/// The whole contract of one run.
#[derive(Debug, Clone, Serialize)]
pub struct Contract {
    /// [`CONTRACT_VERSION`].
    pub contract_version: u32,
    /// [`fingerprint`]: equal on both sides if their layouts are.
    pub layout_fingerprint: String,
    /// The run id the service names carry.
    pub run_id: String,
    /// The iceoryx2 configuration.
    pub config: IpcConfig,
    /// The flags and sizes the payloads use.
    pub constants: Constants,
    /// What no single field says: when tick 0 goes out, staleness, the end, the wake counter.
    pub rules: Rules,
    /// Every payload, each after the structs it contains.
    pub types: Vec<TypeDesc>,
    /// Every topic of a run, telemetry included.
    pub topics: Vec<TopicDesc>,
    /// The run's parameters (its `run.json`): `null` for the contract alone (no `--run-id`).
    pub run: Option<crate::observe::report::RunInfo>,
}

/// The loop's rules for an outside process, as `obsloop schema --json` prints them.
#[derive(Debug, Clone, Serialize)]
pub struct Rules {
    /// When an outside process may start and how it opens its ports.
    pub start: &'static str,
    /// When the plant sends tick 0.
    pub tick0: &'static str,
    /// What happens at each tick.
    pub ticks: &'static str,
    /// How a forwarding stage stamps its output.
    pub forward: &'static str,
    /// When an input is stale and what then happens.
    pub staleness: &'static str,
    /// How a run ends.
    pub end: &'static str,
    /// The telemetry topics (optional for an outside process).
    pub telemetry: &'static str,
    /// The `event` strategy's wake counters.
    pub wake: crate::transport::wake::WakeSpec,
}

/// [`Rules`] of this build (the tick-0 rule is [`crate::pipeline::schedule::first_tick_ns`]'s).
pub fn rules() -> Rules {
    Rules {
        start: "start an outside process once the launcher has written the run directory's \
                run.json (printed as `run` by `obsloop schema --run-id ID --json`); open every \
                topic with its qos, and subscribe to your input before you create your \
                publisher (a publisher on a topic then means its stage is listening)",
        tick0: "the plant sends tick 0 only when the whole chain is connected, or the first \
                ticks are lost: wait until every loop topic has at least run.wait_for[topic] \
                publishers and subscribers (your own ports included). Then choose t0 at least \
                20 ms ahead, on the 1 ms grid plus half of g = gcd(period_ns, 1 000 000): \
                t0 = ceil((now + 20 ms) / 1 ms)·1 ms + g/2 (CLOCK_MONOTONIC ns). Any t0 works; \
                this one keeps every tick g/2 clear of the kernel's 1 ms scheduler tick",
        ticks: "tick k (0 ≤ k ≤ run.last_seq = run.ticks − 1) is due at t_k = t0 + k·period_ns: \
                at t_k the plant takes the newest control with seq < k, advances x over \
                [t_{k−1}, t_k] with it (x_0 = run.x0, no step at tick 0) and publishes x_k \
                with FLAG_LAST on the last tick; a plant that runs late still stamps \
                t_tick_ns = t_k",
        forward: "a forwarding stage (sensor, EKF, controller) publishes one output per input, \
                  in order: the input's header with t_prev_pub_ns = the input's t_pub_ns, \
                  t_pub_ns its own, flags ORed",
        staleness: "an input for tick j is stale at tick k when k − j > run.stale_after; the \
                    controller drops a stale estimate, the plant applies zero control while \
                    its controls are stale; a stage whose upstream keeps its publisher but \
                    sends nothing for longer is reported silent",
        end: "every stage exits after it has forwarded FLAG_LAST; the plant waits a few \
              periods (at least 20 ms) after its last tick so the last control can arrive",
        telemetry: "optional: the telemetry/<process> topics feed `obsloop top` only; an outside \
                    process need not publish there (its row then stays empty)",
        wake: crate::transport::wake::spec(),
    }
}

/// The contract's constants.
#[derive(Debug, Clone, Serialize)]
pub struct Constants {
    /// [`MAX_DIM`]: the capacity of every `Values`.
    pub max_dim: usize,
    /// [`REASON_LEN`]: the bytes of a gain status's reason.
    pub reason_len: usize,
    /// [`FLAG_LAST`]: `Header::flags` of the plant's last tick.
    pub flag_last: u32,
    /// [`FLAG_INVALID`]: `Header::flags` of a reading the sensor could not make.
    pub flag_invalid: u32,
    /// [`TELEMETRY_LAST`]: `TelemetryMsg::flags` of a process's last sample.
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
        let config = crate::wire::topics::config(run_id).unwrap_or_default();
        let topics = crate::wire::message::every_topic()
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
                    wake_file: Topic::LOOP.contains(&t).then(|| {
                        crate::transport::wake::path(run_id, t)
                            .display()
                            .to_string()
                    }),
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
            rules: rules(),
            types: types(),
            topics,
            run: None,
        }
    }

    /// The contract with the run's parameters, as the launcher wrote them to `run.json`.
    pub fn with_run(mut self, run: crate::observe::report::RunInfo) -> Self {
        self.run = Some(run);
        self
    }

    /// The contract as pretty-printed JSON (`obsloop schema --json`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}
