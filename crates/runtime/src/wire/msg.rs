//! The payloads of the loop's topics: fixed-size `#[repr(C)]` structs (the message contract
//! every process shares; external processes must match their layout byte for byte).
//!
//! Every loop payload starts with a [`Header`] carrying the plant tick's sequence number and its
//! CLOCK_MONOTONIC sample time, so any process can measure a stage delay with one subtraction.
//!
//! The recorded payloads also derive `serde::Serialize` and `schemars::JsonSchema`: their JSON
//! form and its schema (`obsloop export --mcap`) come from these definitions, not from a second
//! description. In JSON a [`Values`] is the array of its `len` used values, `_pad` fields are
//! left out, a gain status's reason is its text, and a non-finite `f64` is `null`.

use iceoryx2::prelude::ZeroCopySend;
use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OVector};

use crate::wire::error::TransportError;

/// The message contract's version: bumped whenever a payload's layout changes (it is in every
/// type name, `crate::outside::contract`), and stamped on
/// every recording (`crate::recording::record`) so old recordings are refused, not misread.
pub const CONTRACT_VERSION: u32 = 3;

/// A payload whose bytes are all it is: `#[repr(C)]`, no implicit padding (every gap is an
/// explicit `_pad` field), only integers, floats and arrays of them. Any byte pattern of its size
/// is then a valid value, so a recording can store it as raw bytes and read it back.
///
/// # Safety
/// Implement only for types that satisfy the above.
pub unsafe trait Plain: Copy + Default + core::fmt::Debug + ZeroCopySend + 'static {}

// SAFETY: each is #[repr(C)] of u64/u32/u8/f64 fields and arrays, padded explicitly (checked by
// `record::tests::payloads_have_no_implicit_padding`).
unsafe impl Plain for StateMsg {}
unsafe impl Plain for MeasurementMsg {}
unsafe impl Plain for EstimateMsg {}
unsafe impl Plain for ControlMsg {}
unsafe impl Plain for GainsMsg {}
unsafe impl Plain for GainStatusMsg {}
unsafe impl Plain for LatencyStats {}
unsafe impl Plain for TelemetryMsg {}

/// A payload's iceoryx2 type name (its `#[type_name]`, which carries [`CONTRACT_VERSION`]): what
/// two sides must agree on to connect.
pub fn type_name<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the static string of the derive; the payloads are
    // #[repr(C)] with one layout in every obsloop process, which is all it asks of callers.
    unsafe { <T as ZeroCopySend>::type_name() }
}

/// Largest state, input or output dimension a message can carry (the run limits of
/// [`obsloop_core::dims::RUN_LIMITS`] are this capacity).
pub const MAX_DIM: usize = obsloop_core::dims::MAX_RUN_DIM;
/// Longest reason text a gain status carries (longer ones are truncated at a char boundary).
pub const REASON_LEN: usize = 160;

/// `Header::flags`: the plant's final tick; every stage forwards it and then exits.
pub const FLAG_LAST: u32 = 1;
/// `Header::flags`: the sensor could not measure (`Reading::valid == false`).
pub const FLAG_INVALID: u32 = 2;

/// What one payload field means, for whoever writes or reads it from outside: `obsloop schema`
/// prints it beside the field's offset (`crate::outside::contract`), and the generated Python module and
/// C header carry it as a comment. One table per payload, right after the struct it describes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FieldDoc {
    /// The field's name in the struct.
    #[serde(skip)]
    pub field: &'static str,
    /// What the field holds.
    pub meaning: &'static str,
    /// Empty for a dimensionless field.
    pub unit: &'static str,
    /// Who fills it in.
    pub writer: &'static str,
    /// What a writer must put there, and what a reader does with it.
    pub rule: &'static str,
}

/// A [`FieldDoc`]: field, unit, writer, meaning, rule.
const fn doc(
    field: &'static str,
    unit: &'static str,
    writer: &'static str,
    meaning: &'static str,
    rule: &'static str,
) -> FieldDoc {
    FieldDoc {
        field,
        meaning,
        unit,
        writer,
        rule,
    }
}

/// An explicit padding field.
const fn pad(field: &'static str) -> FieldDoc {
    doc(
        field,
        "",
        "the publisher",
        "padding (every gap in a payload is an explicit field)",
        "write 0; never read",
    )
}

/// Units of the clock every timestamp is read from.
const MONO_NS: &str = "ns, CLOCK_MONOTONIC";

/// A fixed-capacity vector of `f64` (the used length plus `MAX_DIM` slots).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("obsloop::v3::Values")]
pub struct Values {
    /// How many entries of `v` are the vector.
    pub len: u32,
    /// Padding, written 0.
    pub _pad: u32,
    /// The entries; those past `len` are not read.
    pub v: [f64; MAX_DIM],
}

/// [`Values`], field by field.
pub const VALUES_DOC: &[FieldDoc] = &[
    doc(
        "len",
        "count",
        "the publisher",
        "how many entries of `v` are the vector",
        "must equal the dimension of the field that holds it (x, x_hat, sigma: n; u, \
         u_applied: p; y: m, the run's `n`, `p`, `m`); a vector of another length is invalid \
         input to the stage that reads it",
    ),
    pad("_pad"),
    doc(
        "v",
        "those of the vector",
        "the publisher",
        "the entries v[0], …, v[len − 1]",
        "finite f64 (NaN or ±inf is invalid input); the slots from `len` on are not part of \
         the vector (write 0)",
    ),
];

impl Default for Values {
    fn default() -> Self {
        Self {
            len: 0,
            _pad: 0,
            v: [0.0; MAX_DIM],
        }
    }
}

/// The used values only: the slots past `len` are not part of the vector.
impl serde::Serialize for Values {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.as_slice())
    }
}

impl schemars::JsonSchema for Values {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Values".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "type": "array",
            "maxItems": MAX_DIM,
            // serde_json writes a non-finite value as null.
            "items": {"type": ["number", "null"]},
        })
    }
}

/// `[u8; N]` text up to its first NUL (serde has no impl for arrays this long).
fn nul_terminated<S: serde::Serializer, const N: usize>(
    b: &[u8; N],
    s: S,
) -> Result<S::Ok, S::Error> {
    let end = b.iter().position(|&c| c == 0).unwrap_or(N);
    s.serialize_str(&String::from_utf8_lossy(&b[..end]))
}

impl Values {
    /// The vector `s`; [`TransportError::TooLong`] beyond `MAX_DIM` entries.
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

    /// Copies a vector in. Its length is at most `MAX_DIM` by the run limits checked at
    /// start-up; anything beyond is not carried (the loop must not panic).
    #[inline]
    pub fn set<D: Dim>(&mut self, x: &OVector<f64, D>)
    where
        DefaultAllocator: Allocator<D>,
    {
        let k = x.len().min(MAX_DIM);
        self.len = k as u32;
        self.v[..k].copy_from_slice(&x.as_slice()[..k]);
    }

    /// Copies the values into `out` (no allocation); `false`, leaving `out` as it was, if this
    /// vector does not hold exactly `out.len()`.
    #[inline]
    pub fn get_into<D: Dim>(&self, out: &mut OVector<f64, D>) -> bool
    where
        DefaultAllocator: Allocator<D>,
    {
        let k = out.len();
        let ok = self.len as usize == k && k <= MAX_DIM;
        if ok {
            out.as_mut_slice().copy_from_slice(&self.v[..k]);
        }
        ok
    }

    /// The values as a new vector of `d` entries; `None` if this vector does not hold `d`.
    pub fn get<D: Dim>(&self, d: D) -> Option<OVector<f64, D>>
    where
        DefaultAllocator: Allocator<D>,
    {
        let mut out = OVector::zeros_generic(d, nalgebra::U1);
        self.get_into(&mut out).then_some(out)
    }

    /// The `len` entries in use.
    pub fn as_slice(&self) -> &[f64] {
        &self.v[..(self.len as usize).min(MAX_DIM)]
    }

    /// Exactly `len` values, all finite: what a stage accepts from upstream.
    #[inline]
    pub fn finite_of_len(&self, len: usize) -> bool {
        self.len as usize == len && len <= MAX_DIM && self.v[..len].iter().all(|v| v.is_finite())
    }
}

/// What every loop message starts with.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema,
)]
#[type_name("obsloop::v3::Header")]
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
    /// [`FLAG_LAST`], [`FLAG_INVALID`]; every stage ORs in its input's.
    pub flags: u32,
    /// Padding, written 0.
    #[serde(skip)]
    pub _pad: u32,
}

/// [`Header`], field by field: the plant writes it, every later stage copies its input's and
/// sets only `t_pub_ns`, `t_prev_pub_ns` and (the sensor) `FLAG_INVALID`.
pub const HEADER_DOC: &[FieldDoc] = &[
    doc(
        "seq",
        "tick",
        "the plant; every later stage copies its input's",
        "the plant tick k this message belongs to",
        "the plant numbers its ticks 0, 1, …, ticks − 1 (run.last_seq), one state per tick, \
         none skipped or repeated; a gap counts as lost samples, a step back as out of order",
    ),
    doc(
        "t_tick_ns",
        MONO_NS,
        "the plant; every later stage copies its input's",
        "when tick `seq` was due",
        "exactly t0 + seq·period_ns (rules.tick0 says where t0 falls); the stages take their \
         wake-up schedule and each input's staleness from it",
    ),
    doc(
        "t_sample_ns",
        MONO_NS,
        "the plant; every later stage copies its input's",
        "when the plant took the state x of this tick",
        "the clock read once x_k is known, before publishing; e2e latency (summary \
         latency_us.e2e) is the control's t_pub_ns minus this",
    ),
    doc(
        "t_pub_ns",
        MONO_NS,
        "every stage, its own",
        "when this message was published",
        "the clock read just before the send (never copied from the input)",
    ),
    doc(
        "t_prev_pub_ns",
        MONO_NS,
        "every stage",
        "when the stage before published the input this message answers",
        "the plant writes 0; a forwarding stage writes its input's t_pub_ns",
    ),
    doc(
        "period_ns",
        "ns",
        "the plant; every later stage copies its input's",
        "the tick period T",
        "run.period_ns, never 0",
    ),
    doc(
        "flags",
        "bit set",
        "the plant (FLAG_LAST), the sensor (FLAG_INVALID); every stage ORs in its input's",
        "FLAG_LAST (1): the run's last tick; FLAG_INVALID (2): the sensor could not measure \
         this state",
        "the plant sets FLAG_LAST on seq = ticks − 1 only; a stage that forwards FLAG_LAST \
         then exits; with FLAG_INVALID the EKF skips the update (y is not read); other bits: 0",
    ),
    pad("_pad"),
];

impl Header {
    /// Whether this is the plant's last tick ([`FLAG_LAST`]).
    pub fn is_last(&self) -> bool {
        self.flags & FLAG_LAST != 0
    }
}

impl StateMsg {
    /// The plant's message for tick `seq` of `ticks`, due at `t_tick_ns` and sampled at
    /// `t_sample_ns` (`t_pub_ns` is the publisher's to set).
    pub fn for_tick<N: Dim, NU: Dim>(
        seq: u64,
        ticks: u64,
        (t_tick_ns, t_sample_ns, period_ns): (u64, u64, u64),
        x: &OVector<f64, N>,
        u_applied: &OVector<f64, NU>,
    ) -> Self
    where
        DefaultAllocator: Allocator<N> + Allocator<NU>,
    {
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
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema,
)]
#[type_name("obsloop::v3::StateMsg")]
pub struct StateMsg {
    /// The tick's header.
    pub h: Header,
    /// The true state `x_k` (`n` entries).
    pub x: Values,
    /// The control applied over `[t_{k−1}, t_k]` (`p` entries).
    pub u_applied: Values,
}

/// [`StateMsg`], field by field.
pub const STATE_MSG_DOC: &[FieldDoc] = &[
    doc(
        "h",
        "",
        "the plant",
        "the tick's header (HEADER_DOC)",
        "t_prev_pub_ns = 0; FLAG_LAST on the last tick",
    ),
    doc(
        "x",
        "the state's",
        "the plant",
        "the plant's true state x_k at t_tick_ns",
        "len n; x_0 = run.x0; x_k = Φ·x_{k−1} + Γ·u_applied, the exact zero-order hold of \
         ẋ = Ax + Bu over one period (Φ = e^{AT}, Γ = ∫_0^T e^{As} ds·B; run.a, run.b, \
         run.period_ns), plus process noise if run.process_noise > 0",
    ),
    doc(
        "u_applied",
        "the input's",
        "the plant",
        "the control the plant applied over [t_{k−1}, t_k], which took x_{k−1} to x_k",
        "len p; all zeros at tick 0; at tick k the `u` of the newest ControlMsg with seq < k \
         received by t_k (normally the controller's message for tick k − 1), zeros while the \
         controls are stale (none newer than run.stale_after ticks: the safe action); the EKF \
         predicts with it",
    ),
];

/// Sensor → EKF: `y_k = h(x_k) + v_k` (`FLAG_INVALID` if unmeasurable) and the forwarded control.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema,
)]
#[type_name("obsloop::v3::MeasurementMsg")]
pub struct MeasurementMsg {
    /// The state's header, forwarded.
    pub h: Header,
    /// The reading `y_k` (`m` entries; not read with `FLAG_INVALID`).
    pub y: Values,
    /// The state's `u_applied`, forwarded.
    pub u_applied: Values,
}

/// [`MeasurementMsg`], field by field.
pub const MEASUREMENT_MSG_DOC: &[FieldDoc] = &[
    doc(
        "h",
        "",
        "the sensor",
        "the state's header, forwarded",
        "copied from the StateMsg; t_prev_pub_ns = its t_pub_ns; t_pub_ns its own; \
         FLAG_INVALID added when h(x) is undefined or x is not finite or not n long",
    ),
    doc(
        "y",
        "the output's",
        "the sensor",
        "the reading y_k = h(x_k) + v_k, v_k ~ N(0, diag(run.noise_std)²)",
        "len m = len(run.noise_std); h is run.measurement; with FLAG_INVALID it is not read \
         (len may be 0)",
    ),
    doc(
        "u_applied",
        "the input's",
        "the sensor",
        "the state's u_applied, forwarded unchanged",
        "len p; the EKF predicts from tick k − 1 to k with it",
    ),
];

/// EKF → controller: `x̂_k`, `σ`, and the live observability index (`Ekf::observability_index`,
/// refreshed at 10 Hz or every tick below it, held in between).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema,
)]
#[type_name("obsloop::v3::EstimateMsg")]
pub struct EstimateMsg {
    /// The measurement's header, forwarded.
    pub h: Header,
    /// The estimate `x̂_k` (`n` entries).
    pub x_hat: Values,
    /// `σ_i = √P_ii` (`n` entries).
    pub sigma: Values,
    /// λ_min of the windowed information matrix (raw: in `1/x²`, grows like `1/‖x̂‖²` for a
    /// bearing near the origin).
    #[schemars(with = "Option<f64>")]
    pub obs_lambda_min: f64,
    /// λ_min of the information about the normalised state `x/‖x̂‖` (`ObservabilityIndex::
    /// lambda_min_rel`): scale-free, what `top`, `watch` and `plot` show.
    #[schemars(with = "Option<f64>")]
    pub obs_lambda_min_rel: f64,
    /// Its condition number (infinite while λ_min ≤ 0, `null` in JSON then; the same for both).
    #[schemars(with = "Option<f64>")]
    pub obs_cond: f64,
}

/// [`EstimateMsg`], field by field.
pub const ESTIMATE_MSG_DOC: &[FieldDoc] = &[
    doc(
        "h",
        "",
        "the EKF",
        "the measurement's header, forwarded",
        "copied; t_prev_pub_ns = the measurement's t_pub_ns",
    ),
    doc(
        "x_hat",
        "the state's",
        "the EKF",
        "the estimate x̂_k after the update with y_k",
        "len n, finite (the controller holds, publishing nothing, on any other)",
    ),
    doc(
        "sigma",
        "the state's",
        "the EKF",
        "σ_k = √diag P_k, the estimate's standard deviation per state",
        "len n",
    ),
    doc(
        "obs_lambda_min",
        "1/(state unit)²",
        "the EKF",
        "λ_min of the windowed observability information matrix (raw)",
        "refreshed at 10 Hz (every tick below 10 Hz), held between; informative only",
    ),
    doc(
        "obs_lambda_min_rel",
        "",
        "the EKF",
        "λ_min of the information about the normalised state x/‖x̂‖: scale-free",
        "as obs_lambda_min; what `top`, `watch` and `plot` show",
    ),
    doc(
        "obs_cond",
        "",
        "the EKF",
        "the information matrix's condition number",
        "+inf while λ_min ≤ 0 (null in JSON)",
    ),
];

/// Controller → plant: `u_k`, and which gain set computed it.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema,
)]
#[type_name("obsloop::v3::ControlMsg")]
pub struct ControlMsg {
    /// The estimate's header, forwarded.
    pub h: Header,
    /// The control `u_k` (`p` entries).
    pub u: Values,
    /// The gain set that computed `u` (0: the scenario's own).
    pub gain_version: u64,
}

/// [`ControlMsg`], field by field.
pub const CONTROL_MSG_DOC: &[FieldDoc] = &[
    doc(
        "h",
        "",
        "the controller",
        "the estimate's header, forwarded: seq k is the tick whose state this control answers",
        "copied; t_prev_pub_ns = the estimate's t_pub_ns; e2e latency = t_pub_ns − t_sample_ns",
    ),
    doc(
        "u",
        "the input's",
        "the controller",
        "u_k = the feedback law at x̂_k with the gain set in force",
        "len p, finite; due before t_{k+1}: the plant then applies it over [t_k, t_{k+1}] \
         (u_applied of tick k + 1); a later one is a deadline miss, applied from the next \
         tick it reaches if no newer one came",
    ),
    doc(
        "gain_version",
        "",
        "the controller",
        "the version of the gain set that computed u",
        "0 for the scenario's own gains; then each accepted GainsMsg.version",
    ),
];

/// A versioned gain set, not yet validated: `k[j][i]` is `k_{j+1}` of input `i < inputs`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema)]
#[type_name("obsloop::v3::GainsMsg")]
pub struct GainsMsg {
    /// Must exceed every version the controller has seen, or the set is refused.
    pub version: u64,
    /// When the set was published (CLOCK_MONOTONIC ns).
    pub t_pub_ns: u64,
    /// How many inputs the set is for (the run's `p`).
    pub inputs: u32,
    /// Padding, written 0.
    #[serde(skip)]
    pub _pad: u32,
    /// All `MAX_DIM` slots of each list; the first `inputs` are the set.
    pub k: [[f64; MAX_DIM]; 4],
}

/// [`GainsMsg`], field by field.
pub const GAINS_MSG_DOC: &[FieldDoc] = &[
    doc(
        "version",
        "",
        "the optimiser, `obsloop gains push`",
        "this set's version",
        "must exceed every version the controller has seen (gain_status.max_seen_version), \
         or the set is rejected",
    ),
    doc(
        "t_pub_ns",
        MONO_NS,
        "the publisher",
        "when the set was published",
        "the clock read just before the send; the swap latency is measured from it",
    ),
    doc(
        "inputs",
        "count",
        "the publisher",
        "how many inputs the set is for",
        "must equal the run's p",
    ),
    pad("_pad"),
    doc(
        "k",
        "",
        "the publisher",
        "the gains: k[j][i] is k_{j+1} of input i",
        "the first `inputs` slots of each of the 4 lists are the set (finite, validated as \
         a scenario's [gains]); the rest: 0",
    ),
];

impl Default for GainsMsg {
    fn default() -> Self {
        Self {
            version: 0,
            t_pub_ns: 0,
            inputs: 0,
            _pad: 0,
            k: [[0.0; MAX_DIM]; 4],
        }
    }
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

    /// Gain set `version` from the lists `k1…k4` (all of one length, at most `MAX_DIM`).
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
/// [`crate::transport::gain_status::STATUS_KEY`] of `gain_status`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, schemars::JsonSchema)]
#[type_name("obsloop::v3::GainStatusMsg")]
pub struct GainStatusMsg {
    /// The version in use.
    pub active_version: u64,
    /// The highest version ever received (accepted or not): the next push must exceed it.
    pub max_seen_version: u64,
    /// The version this status is about.
    pub version: u64,
    /// A [`GainOutcome`] as `u32` (an enum field could hold an invalid value written by an
    /// external process): read it with [`GainStatusMsg::outcome`].
    pub outcome: u32,
    /// The length of `reason`'s text, in bytes.
    pub reason_len: u32,
    /// The tick whose control first used it (accepted only).
    pub tick: u64,
    /// Gain publish → first control computed with it (ns; accepted only).
    pub latency_ns: u64,
    /// Why the set was refused (UTF-8, NUL-padded).
    #[serde(serialize_with = "nul_terminated")]
    #[schemars(with = "String")]
    pub reason: [u8; REASON_LEN],
}

/// [`GainStatusMsg`], field by field.
pub const GAIN_STATUS_MSG_DOC: &[FieldDoc] = &[
    doc(
        "active_version",
        "",
        "the controller",
        "the gain version in use",
        "",
    ),
    doc(
        "max_seen_version",
        "",
        "the controller",
        "the highest version ever received, accepted or not",
        "the next push must exceed it",
    ),
    doc(
        "version",
        "",
        "the controller",
        "the version this status is about",
        "",
    ),
    doc(
        "outcome",
        "",
        "the controller",
        "0 rejected, 1 in effect, 2 pending (accepted, not used yet), 3 no set yet",
        "any other value is not an obsloop controller's",
    ),
    doc(
        "reason_len",
        "bytes",
        "the controller",
        "the length of `reason`'s text",
        "at most REASON_LEN",
    ),
    doc(
        "tick",
        "tick",
        "the controller",
        "the tick whose control first used the set",
        "accepted sets only (else 0)",
    ),
    doc(
        "latency_ns",
        "ns",
        "the controller",
        "gain publish → first control computed with it",
        "accepted sets only (else 0)",
    ),
    doc(
        "reason",
        "UTF-8",
        "the controller",
        "why the set was rejected",
        "reason_len bytes of text, zeros after",
    ),
];

impl Default for GainStatusMsg {
    fn default() -> Self {
        Self {
            active_version: 0,
            max_seen_version: 0,
            version: 0,
            outcome: GainOutcome::NoSet as u32,
            reason_len: 0,
            tick: 0,
            latency_ns: 0,
            reason: [0; REASON_LEN],
        }
    }
}

impl GainStatusMsg {
    /// What became of the set; `None` for a value no obsloop controller writes.
    pub fn outcome(&self) -> Option<GainOutcome> {
        GainOutcome::from_u32(self.outcome)
    }

    /// Stores `text`, truncated to `REASON_LEN` bytes at a char boundary; no allocation.
    pub fn set_reason(&mut self, text: &str) {
        let mut end = text.len().min(REASON_LEN);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.reason[..end].copy_from_slice(&text.as_bytes()[..end]);
        // Zeroed past the text, so the bytes read as text up to the first NUL too (JSON).
        self.reason[end..].fill(0);
        self.reason_len = end as u32;
    }

    /// The reason's text (empty if it is not UTF-8).
    pub fn reason(&self) -> &str {
        let n = (self.reason_len as usize).min(REASON_LEN);
        core::str::from_utf8(&self.reason[..n]).unwrap_or("")
    }
}

/// What became of a gain set (`GainStatusMsg::outcome`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainOutcome {
    /// Refused; the set before stays in force.
    Rejected = 0,
    /// In force: a control was computed with it.
    InEffect = 1,
    /// Accepted, no control computed with it yet.
    Pending = 2,
    /// The board before the first set reached the controller (version 0).
    NoSet = 3,
}

impl GainOutcome {
    /// The outcome a `GainStatusMsg::outcome` holds (`None` for another value).
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Rejected),
            1 => Some(Self::InEffect),
            2 => Some(Self::Pending),
            3 => Some(Self::NoSet),
            _ => None,
        }
    }

    /// As `watch` and `export` print it.
    pub fn label(self) -> &'static str {
        match self {
            Self::Rejected => "rejected",
            Self::InEffect => "in_effect",
            Self::Pending => "pending",
            Self::NoSet => "no set yet",
        }
    }
}

/// `TelemetryMsg::flags`: the process's last sample (its loop is over).
pub const TELEMETRY_LAST: u32 = 1;

/// Latency percentiles of one histogram (ns; all 0 while it is empty).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("obsloop::v3::LatencyStats")]
pub struct LatencyStats {
    /// Samples in the histogram.
    pub count: u64,
    /// Median, in ns.
    pub p50_ns: u64,
    /// 99th percentile, in ns.
    pub p99_ns: u64,
    /// Largest sample, in ns.
    pub max_ns: u64,
}

/// [`LatencyStats`], field by field.
pub const LATENCY_STATS_DOC: &[FieldDoc] = &[
    doc(
        "count",
        "count",
        "the sending process",
        "samples in the histogram",
        "",
    ),
    doc(
        "p50_ns",
        "ns",
        "the sending process",
        "median",
        "0 while empty",
    ),
    doc(
        "p99_ns",
        "ns",
        "the sending process",
        "99th percentile",
        "0 while empty",
    ),
    doc(
        "max_ns",
        "ns",
        "the sending process",
        "largest sample",
        "0 while empty",
    ),
];

/// Process → `obsloop top`: what one process of the loop looks like now, published on its own
/// topic (`telemetry/<process>`) about ten times a second, after the tick's output. Fields a
/// process does not know stay at their defaults: zero counts, empty vectors, NaN indices.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("obsloop::v3::TelemetryMsg")]
pub struct TelemetryMsg {
    /// The sender: `Process::index` (plant 0, sensor 1, ekf 2, controller 3, optimiser 4,
    /// recorder 5).
    pub process: u32,
    /// [`TELEMETRY_LAST`].
    pub flags: u32,
    /// This sample's number (0, 1, …).
    pub sample: u64,
    /// When it was published (CLOCK_MONOTONIC ns).
    pub t_pub_ns: u64,
    /// Inputs handled (a downstream stage) or ticks run (the plant).
    pub ticks: u64,
    /// The newest plant tick the process has seen; the vectors below are for this tick.
    pub tick: u64,
    /// The stage's own latency (input publish → output publish; the plant's wake-up
    /// lateness) over the last completed second.
    pub window: LatencyStats,
    /// The same since the start.
    pub total: LatencyStats,
    /// Plant sample → control published (the controller only), over the last completed second.
    pub e2e_window: LatencyStats,
    /// The same since the start.
    pub e2e_total: LatencyStats,
    /// Ticks whose control arrived late or never (the plant only).
    pub deadline_misses: u64,
    /// Input samples lost (sequence gaps).
    pub lost: u64,
    /// Inputs stale on arrival.
    pub stale: u64,
    /// The gain version in force.
    pub gain_version: u64,
    /// The tick it took effect (0 while never changed).
    pub gain_changed_tick: u64,
    /// When it took effect (CLOCK_MONOTONIC ns; 0 while never changed).
    pub gain_changed_ns: u64,
    /// The plant's true state `x`, or the EKF's estimate `x̂` (at `tick`).
    pub x: Values,
    /// The EKF's `σ` (at `tick`).
    pub sigma: Values,
    /// The EKF's observability index `λ_min` (`EstimateMsg::obs_lambda_min`).
    pub obs_lambda_min: f64,
    /// Its scale-free `λ_min` (`EstimateMsg::obs_lambda_min_rel`).
    pub obs_lambda_min_rel: f64,
    /// The information matrix's condition number (`EstimateMsg::obs_cond`).
    pub obs_cond: f64,
    /// The optimiser's Theorem 1 margin `min_t (l1 − w·l2)` of the set `gain_version`,
    /// computed offline from `x0` over `[0, t_f]` (not measured online: see docs/live-view.md).
    pub theorem1_margin: f64,
}

/// [`TelemetryMsg`], field by field. No outside process has to publish telemetry: only
/// `obsloop top` reads it, and shows nothing for a process that sends none.
pub const TELEMETRY_MSG_DOC: &[FieldDoc] = &[
    doc(
        "process",
        "",
        "the sending process",
        "its index: plant 0, sensor 1, ekf 2, controller 3, optimiser 4, recorder 5",
        "",
    ),
    doc(
        "flags",
        "bit set",
        "the sending process",
        "TELEMETRY_LAST (1): its last sample",
        "",
    ),
    doc(
        "sample",
        "count",
        "the sending process",
        "this sample's number, 0, 1, …",
        "",
    ),
    doc(
        "t_pub_ns",
        MONO_NS,
        "the sending process",
        "when it was published",
        "",
    ),
    doc(
        "ticks",
        "count",
        "the sending process",
        "inputs handled (a downstream stage) or ticks run (the plant)",
        "",
    ),
    doc(
        "tick",
        "tick",
        "the sending process",
        "the newest plant tick it has seen; x and sigma are for it",
        "",
    ),
    doc(
        "window",
        "",
        "the sending process",
        "its own latency (input publish → output publish; the plant's wake-up lateness) over \
         the last completed second",
        "",
    ),
    doc(
        "total",
        "",
        "the sending process",
        "the same since the start",
        "",
    ),
    doc(
        "e2e_window",
        "",
        "the controller",
        "plant sample → control published, over the last completed second",
        "",
    ),
    doc(
        "e2e_total",
        "",
        "the controller",
        "the same since the start",
        "",
    ),
    doc(
        "deadline_misses",
        "count",
        "the plant",
        "ticks whose control arrived late or never",
        "",
    ),
    doc(
        "lost",
        "count",
        "the sending process",
        "input samples lost (sequence gaps)",
        "",
    ),
    doc(
        "stale",
        "count",
        "the sending process",
        "inputs stale on arrival",
        "",
    ),
    doc(
        "gain_version",
        "",
        "the controller, the plant",
        "the gain version in force",
        "",
    ),
    doc(
        "gain_changed_tick",
        "tick",
        "the controller, the plant",
        "the tick it took effect",
        "0 while never changed",
    ),
    doc(
        "gain_changed_ns",
        MONO_NS,
        "the controller",
        "when it took effect",
        "0 while never changed",
    ),
    doc(
        "x",
        "the state's",
        "the plant, the EKF",
        "the true state x (plant) or the estimate x̂ (EKF) at `tick`",
        "empty (len 0) from other processes",
    ),
    doc(
        "sigma",
        "the state's",
        "the EKF",
        "σ at `tick`",
        "empty from other processes",
    ),
    doc(
        "obs_lambda_min",
        "1/(state unit)²",
        "the EKF",
        "as EstimateMsg.obs_lambda_min",
        "NaN from other processes",
    ),
    doc(
        "obs_lambda_min_rel",
        "",
        "the EKF",
        "as EstimateMsg.obs_lambda_min_rel",
        "NaN from other processes",
    ),
    doc(
        "obs_cond",
        "",
        "the EKF",
        "as EstimateMsg.obs_cond",
        "NaN from other processes",
    ),
    doc(
        "theorem1_margin",
        "",
        "the optimiser",
        "Theorem 1's margin min_t (l1 − w·l2) of the set gain_version, computed offline from \
         x0 over [0, t_f]",
        "NaN from other processes",
    ),
];

impl Default for TelemetryMsg {
    fn default() -> Self {
        Self {
            process: 0,
            flags: 0,
            sample: 0,
            t_pub_ns: 0,
            ticks: 0,
            tick: 0,
            window: LatencyStats::default(),
            total: LatencyStats::default(),
            e2e_window: LatencyStats::default(),
            e2e_total: LatencyStats::default(),
            deadline_misses: 0,
            lost: 0,
            stale: 0,
            gain_version: 0,
            gain_changed_tick: 0,
            gain_changed_ns: 0,
            x: Values::default(),
            sigma: Values::default(),
            obs_lambda_min: f64::NAN,
            obs_lambda_min_rel: f64::NAN,
            obs_cond: f64::NAN,
            theorem1_margin: f64::NAN,
        }
    }
}

impl TelemetryMsg {
    /// The process that sent it; `None` for a value no obsloop process writes.
    pub fn from(&self) -> Option<obsloop_core::process::Process> {
        obsloop_core::process::Process::BY_INDEX
            .get(self.process as usize)
            .copied()
    }

    /// Whether this is the process's last sample ([`TELEMETRY_LAST`]).
    pub fn is_last(&self) -> bool {
        self.flags & TELEMETRY_LAST != 0
    }
}
