//! The messages that cross hosts, as JSON over Zenoh, and where each one travels.

use serde::{Deserialize, Serialize};

use obsloop_runtime::contract::LAYOUT_FINGERPRINT;
use obsloop_runtime::msg::{EstimateMsg, GainOutcome, GainStatusMsg, TelemetryMsg};
use obsloop_runtime::record::{bytes_of, from_bytes};

/// The Zenoh-side topics of a run: `obsloop/<run id>/<name>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RemoteTopic {
    /// Remote → bridge → controller: a [`SignedGains`].
    Gains,
    /// Bridge → remote: [`RemoteStatus`], on every change and every [`STATUS_HEARTBEAT_S`].
    GainStatus,
    /// Bridge → remote: [`RemoteEstimate`], decimated to `--estimate-rate`.
    Estimate,
    /// Bridge → remote: a [`Refusal`] for every gain set the bridge refused.
    Refusals,
    /// Bridge → remote: each process's `TelemetryMsg` (10 Hz), under `telemetry/<process>`, as
    /// [`encode_telemetry`] bytes.
    Telemetry,
}

impl RemoteTopic {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Gains => "gains",
            Self::GainStatus => "gain_status",
            Self::Estimate => "estimate",
            Self::Refusals => "refusals",
            Self::Telemetry => "telemetry",
        }
    }

    /// The key expression: the same name as the run's iceoryx2 service.
    pub fn key(self, run_id: &str) -> String {
        format!("obsloop/{run_id}/{}", self.as_str())
    }
}

/// The key of `process`'s telemetry; `telemetry/*` matches them all.
pub fn telemetry_key(run_id: &str, process: &str) -> String {
    format!("{}/{process}", RemoteTopic::Telemetry.key(run_id))
}

/// A telemetry sample crosses as the contract's own bytes (the same layout `obsloop schema`
/// publishes) behind the layout fingerprint, so a `top` of another contract refuses it rather
/// than misreading it.
pub fn encode_telemetry(t: &TelemetryMsg) -> Vec<u8> {
    let mut b = LAYOUT_FINGERPRINT.to_le_bytes().to_vec();
    b.extend_from_slice(bytes_of(t));
    b
}

/// The sample of [`encode_telemetry`] bytes; `None` for another length or contract.
pub fn decode_telemetry(b: &[u8]) -> Option<TelemetryMsg> {
    let (fp, body) = b.split_at_checked(8)?;
    let same = fp == LAYOUT_FINGERPRINT.to_le_bytes() && body.len() == size_of::<TelemetryMsg>();
    same.then(|| from_bytes(body))
}

/// Seconds between repeats of an unchanged gain status, so a late joiner learns the versions.
pub const STATUS_HEARTBEAT_S: f64 = 0.5;

/// A gain set as its sender signed it: `mac` is HMAC-SHA256 of `body`'s exact bytes under the
/// key the bridge holds for `peer` (base64). `body` is a JSON [`GainSetBody`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedGains {
    pub peer: String,
    pub body: String,
    pub mac: String,
}

/// What is signed: the run it is meant for (a set signed for one run cannot be replayed into
/// another) and the version (one that is not new is refused).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainSetBody {
    pub run_id: String,
    pub version: u64,
    /// Sender's CLOCK_MONOTONIC ns (meaningful as a latency only on one host).
    pub t_pub_ns: u64,
    pub k1: Vec<f64>,
    pub k2: Vec<f64>,
    pub k3: Vec<f64>,
    pub k4: Vec<f64>,
}

/// The controller's gain status, as the `gain_status` board holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RemoteStatus {
    pub active_version: u64,
    pub max_seen_version: u64,
    pub version: u64,
    /// `in_effect`, `pending`, `rejected` or `no set yet` (`GainOutcome::label`).
    pub outcome: String,
    pub reason: String,
    pub tick: u64,
    pub latency_ns: u64,
}

impl From<&GainStatusMsg> for RemoteStatus {
    fn from(s: &GainStatusMsg) -> Self {
        let outcome = s.outcome().unwrap_or(GainOutcome::Rejected).label();
        Self {
            active_version: s.active_version,
            max_seen_version: s.max_seen_version,
            version: s.version,
            outcome: outcome.into(),
            reason: s.reason().into(),
            tick: s.tick,
            latency_ns: s.latency_ns,
        }
    }
}

/// One EKF estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RemoteEstimate {
    pub seq: u64,
    pub t_tick_ns: u64,
    pub x_hat: Vec<f64>,
    pub sigma: Vec<f64>,
    /// Scale-free (`EstimateMsg::obs_lambda_min_rel`), then the raw value.
    pub obs_lambda_min_rel: Option<f64>,
    pub obs_lambda_min: Option<f64>,
    pub obs_cond: Option<f64>,
}

impl From<&EstimateMsg> for RemoteEstimate {
    fn from(e: &EstimateMsg) -> Self {
        let finite = |v: f64| v.is_finite().then_some(v);
        Self {
            seq: e.h.seq,
            t_tick_ns: e.h.t_tick_ns,
            x_hat: e.x_hat.as_slice().to_vec(),
            sigma: e.sigma.as_slice().to_vec(),
            obs_lambda_min_rel: finite(e.obs_lambda_min_rel),
            obs_lambda_min: finite(e.obs_lambda_min),
            obs_cond: finite(e.obs_cond),
        }
    }
}

/// A gain set the bridge did not hand on, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Refusal {
    /// The claimed sender (empty when the message could not be read).
    pub peer: String,
    pub version: Option<u64>,
    pub reason: RefusalReason,
    pub detail: String,
}

/// Why a remote gain set was refused at the bridge (the controller's own validation comes after,
/// and its verdict travels on [`RemoteTopic::GainStatus`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefusalReason {
    /// Not a [`SignedGains`] with a [`GainSetBody`] inside.
    Malformed,
    /// `peer` is not in the bridge's accept list.
    UnknownPeer,
    /// The MAC does not match the body under that peer's key.
    BadSignature,
    /// Signed for another run.
    WrongRun,
    /// Not above every version already seen (a replay, or out of order).
    StaleVersion,
    /// Lists of unequal length, or more than a message holds.
    BadShape,
}

impl RefusalReason {
    pub const ALL: [Self; 6] = [
        Self::Malformed,
        Self::UnknownPeer,
        Self::BadSignature,
        Self::WrongRun,
        Self::StaleVersion,
        Self::BadShape,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Malformed => "malformed",
            Self::UnknownPeer => "unknown_peer",
            Self::BadSignature => "bad_signature",
            Self::WrongRun => "wrong_run",
            Self::StaleVersion => "stale_version",
            Self::BadShape => "bad_shape",
        }
    }
}
