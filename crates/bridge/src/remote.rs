//! The far ends: push a signed gain set to a run through its bridge and wait for the verdict,
//! or watch what the bridge sends out. Neither touches iceoryx2: on another host there is no
//! shared memory of the run to touch.

use std::time::{Duration, Instant};

use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use obsloop_core::error::Error;
use obsloop_runtime::clock::now_ns;
use obsloop_runtime::gain_status::next_version;
use obsloop_runtime::poll::poll_until;

use super::auth::sign;
use super::wire::{GainSetBody, Refusal, RemoteEstimate, RemoteStatus, RemoteTopic, SignedGains};

type Sub = Subscriber<RingChannelHandler<Sample>>;

fn subscribe(session: &Session, key: String) -> Result<Sub, Error> {
    session
        .declare_subscriber(key)
        .with(RingChannel::new(64))
        .wait()
        .map_err(|e| Error::Failed(format!("zenoh subscriber: {e}")))
}

fn next<T: serde::de::DeserializeOwned>(sub: &Sub) -> Option<T> {
    while let Ok(Some(s)) = sub.try_recv() {
        if let Ok(v) = serde_json::from_slice(&s.payload().to_bytes()) {
            return Some(v);
        }
    }
    None
}

/// A gain set to push: the four lists, one value per input.
#[derive(Debug, Clone)]
pub struct Push<'a> {
    pub run_id: &'a str,
    pub peer: &'a str,
    pub key: &'a [u8],
    pub k: [Vec<f64>; 4],
    /// Default: one above the highest version the controller reports.
    pub version: Option<u64>,
    pub timeout: Duration,
}

/// What became of a pushed set.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Verdict {
    pub version: u64,
    pub status: RemoteStatus,
    /// Sender's clock at publication → the bridge's report reaching us (s).
    pub round_trip_s: f64,
}

/// Publishes `p` signed, then waits for the controller's verdict on it (or the bridge's refusal).
pub fn push(session: &Session, p: &Push) -> Result<Verdict, Error> {
    let status = subscribe(session, RemoteTopic::GainStatus.key(p.run_id))?;
    let refusals = subscribe(session, RemoteTopic::Refusals.key(p.run_id))?;
    let start = Instant::now();
    let pending = |what: &str| {
        Error::Failed(format!(
            "no {what} from run `{}`'s bridge within {:.1} s: is `obsloop bridge` running and \
             reachable?",
            p.run_id,
            p.timeout.as_secs_f64()
        ))
    };
    // The bridge's heartbeat says which versions are taken, and that the link is up.
    let first: RemoteStatus =
        wait_for(&status, start, p.timeout, |_| true).ok_or_else(|| pending("gain status"))?;
    let version = match p.version {
        Some(v) => v,
        None => next_version(p.run_id, first.max_seen_version)?,
    };
    let body = GainSetBody {
        run_id: p.run_id.into(),
        version,
        t_pub_ns: now_ns(),
        k1: p.k[0].clone(),
        k2: p.k[1].clone(),
        k3: p.k[2].clone(),
        k4: p.k[3].clone(),
    };
    let body = serde_json::to_string(&body).map_err(Error::failed("gain set body"))?;
    let signed = SignedGains {
        peer: p.peer.into(),
        mac: sign(p.key, body.as_bytes()),
        body,
    };
    let sent = Instant::now();
    session
        .put(
            RemoteTopic::Gains.key(p.run_id),
            serde_json::to_vec(&signed).unwrap_or_default(),
        )
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| Error::Failed(format!("zenoh put: {e}")))?;
    loop {
        if let Some(r) = next::<Refusal>(&refusals)
            && r.peer == p.peer
            && r.version.is_none_or(|v| v == version)
        {
            return Err(Error::Failed(format!(
                "the bridge refused v{version} ({}): {}",
                r.reason.as_str(),
                r.detail
            )));
        }
        let judged = |s: &RemoteStatus| s.version == version && s.outcome != "pending";
        if let Some(s) = wait_for(&status, sent, Duration::from_millis(20), judged) {
            return Ok(Verdict {
                version,
                status: s,
                round_trip_s: sent.elapsed().as_secs_f64(),
            });
        }
        if sent.elapsed() > p.timeout {
            return Err(pending(&format!("verdict on v{version}")));
        }
    }
}

/// Waits up to `timeout` after `since` for a sample of `sub` that passes `ok`.
fn wait_for<T: serde::de::DeserializeOwned>(
    sub: &Sub,
    since: Instant,
    timeout: Duration,
    ok: impl Fn(&T) -> bool,
) -> Option<T> {
    poll_until(since + timeout, Duration::from_millis(2), || {
        std::iter::from_fn(|| next::<T>(sub)).find(|v| ok(v))
    })
}

/// One line of `obsloop watch`: what arrived, on which topic.
#[derive(Debug, Clone, serde::Serialize)]
#[serde(tag = "topic", rename_all = "snake_case")]
pub enum Seen {
    Estimate(RemoteEstimate),
    GainStatus(RemoteStatus),
    Refusals(Refusal),
}

/// Takes the next sample of one subscriber, as what it is.
type Decode = fn(&Sub) -> Option<Seen>;

/// Calls `each` for every sample the bridge sends out, until `each` returns `false`, `until`
/// passes or a signal arrives.
pub fn watch(
    session: &Session,
    run_id: &str,
    until: Option<Instant>,
    mut each: impl FnMut(Seen) -> bool,
) -> Result<(), Error> {
    let feeds: [(Sub, Decode); 3] = [
        (
            subscribe(session, RemoteTopic::Estimate.key(run_id))?,
            |s| next(s).map(Seen::Estimate),
        ),
        (
            subscribe(session, RemoteTopic::GainStatus.key(run_id))?,
            |s| next(s).map(Seen::GainStatus),
        ),
        (
            subscribe(session, RemoteTopic::Refusals.key(run_id))?,
            |s| next(s).map(Seen::Refusals),
        ),
    ];
    loop {
        let mut any = false;
        for (sub, decode) in &feeds {
            while let Some(seen) = decode(sub) {
                any = true;
                if !each(seen) {
                    return Ok(());
                }
            }
        }
        if until.is_some_and(|u| Instant::now() >= u) || obsloop_runtime::signal::stop_requested() {
            return Ok(());
        }
        if !any {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}
