//! `obsloop bridge`: one poll loop between a run's iceoryx2 services and Zenoh. It only reads
//! what the loop already publishes (its estimate subscriber's queue overwrites, so the EKF never
//! waits on it) and writes gain sets where any local push would, so the loop cannot tell it from
//! an idle observer, whatever the far side does. Zenoh puts never block (`CongestionControl::Drop`
//! for the outgoing topics).

use std::collections::BTreeMap;
use std::time::Duration;

use zenoh::Wait;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::Publisher as ZPublisher;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::{Session, pubsub};

use obsloop_core::error::Error;
use obsloop_runtime::clock::{Mono, now_ns};
use obsloop_runtime::gains_client::GainsClient;
use obsloop_runtime::msg::{EstimateMsg, GainStatusMsg};
use obsloop_runtime::ports::Input;
use obsloop_runtime::side::{self, Pace, SideProcess, Stopped};
use obsloop_runtime::top::Board;
use obsloop_runtime::topics::Topic;
use obsloop_runtime::{Ipc, Process, node, shm, signal};

use super::auth::PeerKeys;
use super::gate::GainGate;
use super::wire::{
    RemoteEstimate, RemoteStatus, RemoteTopic, STATUS_HEARTBEAT_S, encode_telemetry, telemetry_key,
};

/// How often the bridge looks at both sides.
pub const POLL: Duration = Duration::from_millis(5);

/// For how long after handing on a gain set the status board is read every poll.
const VERDICT_WATCH_NS: u64 = 1_000_000_000;
/// How long, at most, the bridge keeps forwarding telemetry after the run's last estimate: the
/// plant's last sample comes after it, and a remote `top` shows the plant ended only from that.
const TELEMETRY_DRAIN_NS: u64 = 1_000_000_000;

#[derive(Debug, Clone)]
pub struct BridgeOptions {
    pub run_id: String,
    /// Estimates per second sent out (the loop's rate is far above what a link should carry).
    pub estimate_rate_hz: f64,
    /// Who may send gain sets; empty refuses every one.
    pub peers: PeerKeys,
    /// Stop after this many seconds (default: when the run ends).
    pub duration_s: Option<f64>,
}

/// What the bridge did, printed when it stops.
#[derive(Debug, Default, serde::Serialize)]
pub struct BridgeReport {
    pub run_id: String,
    pub estimates_sent: u64,
    pub statuses_sent: u64,
    pub telemetry_sent: u64,
    pub gain_sets_forwarded: u64,
    pub refused: BTreeMap<&'static str, u64>,
    /// Puts Zenoh could not take (a congested or absent far side): dropped, never retried.
    pub zenoh_put_errors: u64,
    pub stopped_because: &'static str,
}

struct Out {
    status: ZPublisher<'static>,
    estimate: ZPublisher<'static>,
    refusals: ZPublisher<'static>,
    /// By `Process::index`.
    telemetry: Vec<ZPublisher<'static>>,
}

struct Local {
    estimates: Input<EstimateMsg>,
    gains: GainsClient,
    /// Every process's telemetry, as `obsloop top` reads it.
    telemetry: Board,
    node: iceoryx2::node::Node<Ipc>,
}

/// Runs the bridge until the run ends, a signal, or `duration_s`.
pub fn run(session: &Session, opts: &BridgeOptions) -> Result<BridgeReport, Error> {
    let bridge = Bridge::open(session, opts)?;
    let end = opts
        .duration_s
        .map(|s| Mono::now() + Duration::from_secs_f64(s));
    let (why, mut report) = side::drive(bridge, &mut Pace::free().until(end))?;
    report.stopped_because = match why {
        Stopped::Signal => "signal",
        Stopped::Deadline => "duration",
        Stopped::Done => "the run ended",
    };
    Ok(report)
}

/// The bridge with both sides open: the side process [`side::drive`] runs.
struct Bridge<'a> {
    state: Poll,
    local: Local,
    out: Out,
    gains_in: pubsub::Subscriber<RingChannelHandler<Sample>>,
    opts: &'a BridgeOptions,
    /// The run's last estimate has come, or its shared memory is gone.
    ended: bool,
}

impl<'a> Bridge<'a> {
    /// Attaches to run `opts.run_id` (an error if it is not live here) and declares the Zenoh
    /// side.
    fn open(session: &Session, opts: &'a BridgeOptions) -> Result<Self, Error> {
        let id = opts.run_id.as_str();
        shm::require_live(id)?;
        let local = open_local(id)?;
        let out = Out {
            status: declare(session, RemoteTopic::GainStatus.key(id))?,
            estimate: declare(session, RemoteTopic::Estimate.key(id))?,
            refusals: declare(session, RemoteTopic::Refusals.key(id))?,
            telemetry: Process::BY_INDEX
                .iter()
                .map(|p| declare(session, telemetry_key(id, p.name())))
                .collect::<Result<_, _>>()?,
        };
        let gains_in = session
            .declare_subscriber(RemoteTopic::Gains.key(id))
            .with(RingChannel::new(16))
            .wait()
            .map_err(|e| Error::Failed(format!("zenoh subscriber: {e}")))?;
        Ok(Self {
            state: Poll::new(opts),
            local,
            out,
            gains_in,
            opts,
            ended: false,
        })
    }
}

impl SideProcess for Bridge<'_> {
    type Report = BridgeReport;
    const POLL: Duration = POLL;

    fn done(&self) -> bool {
        self.ended
    }

    fn poll(&mut self) -> Result<(), Error> {
        let (local, out) = (&mut self.local, &self.out);
        self.ended = self.state.step(local, out, &self.gains_in, self.opts)?;
        Ok(())
    }

    /// Sleeps until the next poll, but wakes for a gain set: it goes on at once. Once the run
    /// has ended, returns at once: the driver stops.
    fn wait(&mut self, until: Mono) {
        if self.ended {
            return;
        }
        let timeout = until.since(Mono::now());
        if let Ok(Some(sample)) = self.gains_in.recv_timeout(timeout) {
            let payload = sample.payload().to_bytes();
            self.state.admit(&self.local, &self.out, &payload, now_ns());
        }
    }

    /// After the run's end: the telemetry still coming ([`Poll::drain_telemetry`]).
    fn finish(&mut self, why: Stopped) -> Result<(), Error> {
        match why {
            Stopped::Done => self.state.drain_telemetry(&mut self.local, &self.out),
            Stopped::Signal | Stopped::Deadline => Ok(()),
        }
    }

    fn report(self) -> BridgeReport {
        self.state.report
    }
}

fn open_local(id: &str) -> Result<Local, Error> {
    let node = node::create(id, "bridge")?;
    let estimates = Input::open(&node, id, Topic::Estimate, "estimate")?;
    let gains = GainsClient::open(&node, id)?;
    let telemetry = Board::attach(&node, id)?;
    Ok(Local {
        estimates,
        gains,
        telemetry,
        node,
    })
}

fn declare(session: &Session, key: String) -> Result<ZPublisher<'static>, Error> {
    session
        .declare_publisher(key)
        .congestion_control(CongestionControl::Drop)
        .wait()
        .map_err(|e| Error::Failed(format!("zenoh publisher: {e}")))
}

/// The bridge's state between polls.
struct Poll {
    gate: GainGate,
    report: BridgeReport,
    status: Option<GainStatusMsg>,
    next_status_read_ns: u64,
    next_heartbeat_ns: u64,
    watch_until_ns: u64,
    next_estimate_ns: u64,
    estimate_every_ns: u64,
    last_live_check_ns: u64,
    /// The plant's last telemetry sample has gone out.
    plant_done: bool,
}

impl Poll {
    fn new(opts: &BridgeOptions) -> Self {
        let rate = if opts.estimate_rate_hz > 0.0 {
            opts.estimate_rate_hz
        } else {
            10.0
        };
        Self {
            gate: GainGate::new(&opts.run_id, opts.peers.clone()),
            report: BridgeReport {
                run_id: opts.run_id.clone(),
                ..BridgeReport::default()
            },
            status: None,
            next_status_read_ns: 0,
            next_heartbeat_ns: 0,
            watch_until_ns: 0,
            next_estimate_ns: 0,
            estimate_every_ns: (1e9 / rate) as u64,
            last_live_check_ns: now_ns(),
            plant_done: false,
        }
    }

    /// One poll of both sides; `true` once the run has ended.
    fn step(
        &mut self,
        local: &mut Local,
        out: &Out,
        gains_in: &pubsub::Subscriber<RingChannelHandler<Sample>>,
        opts: &BridgeOptions,
    ) -> Result<bool, Error> {
        let now = now_ns();
        let last = self.forward_estimates(local, out, now);
        self.forward_telemetry(local, out)?;
        while let Ok(Some(sample)) = gains_in.try_recv() {
            self.admit(local, out, &sample.payload().to_bytes(), now);
        }
        self.forward_status(local, out, now);
        Ok(last || self.run_gone(opts, now))
    }

    /// Forwards every telemetry sample queued.
    fn forward_telemetry(&mut self, local: &mut Local, out: &Out) -> Result<(), Error> {
        let (mut sent, mut plant_done) = (0, false);
        local.telemetry.poll_with(|t| {
            plant_done |= t.process as usize == Process::Plant.index() && t.is_last();
            if let Some(z) = out.telemetry.get(t.process as usize) {
                sent += 1;
                if z.put(encode_telemetry(t)).wait().is_err() {
                    self.report.zenoh_put_errors += 1;
                }
            }
        })?;
        self.report.telemetry_sent += sent;
        self.plant_done |= plant_done;
        Ok(())
    }

    /// After the run's last estimate: telemetry until the plant's last sample has gone out (or
    /// [`TELEMETRY_DRAIN_NS`] passed, should the plant have died).
    fn drain_telemetry(&mut self, local: &mut Local, out: &Out) -> Result<(), Error> {
        let until = now_ns() + TELEMETRY_DRAIN_NS;
        loop {
            self.forward_telemetry(local, out)?;
            if self.plant_done || now_ns() >= until || signal::stop_requested() {
                return Ok(());
            }
            std::thread::sleep(POLL);
        }
    }

    /// Drains the estimate queue; sends the newest when one is due. `true` on the run's last.
    fn forward_estimates(&mut self, local: &Local, out: &Out, now: u64) -> bool {
        let mut newest = None;
        // A receive error ends the drain as an empty queue would: the next call tries again.
        let _ = local.estimates.drain(|e| newest = Some(e));
        let Some(e) = newest else { return false };
        if now >= self.next_estimate_ns || e.h.is_last() {
            self.next_estimate_ns = now + self.estimate_every_ns;
            let json = serde_json::to_vec(&RemoteEstimate::from(&e)).unwrap_or_default();
            self.put(&out.estimate, json);
            self.report.estimates_sent += 1;
        }
        e.h.is_last()
    }

    fn admit(&mut self, local: &Local, out: &Out, payload: &[u8], now: u64) {
        let max_seen = self.status.map_or(0, |s| s.max_seen_version);
        match self.gate.admit(payload, max_seen) {
            Ok(msg) => match local.gains.send(msg) {
                Ok(_) => {
                    self.report.gain_sets_forwarded += 1;
                    self.watch_until_ns = now + VERDICT_WATCH_NS;
                    self.next_status_read_ns = now;
                }
                Err(e) => eprintln!("obsloop bridge: could not hand on v{}: {e}", msg.version),
            },
            Err(refusal) => {
                eprintln!(
                    "obsloop bridge: refused a gain set from `{}` ({}): {}",
                    refusal.peer,
                    refusal.reason.as_str(),
                    refusal.detail
                );
                let json = serde_json::to_vec(&refusal).unwrap_or_default();
                self.put(&out.refusals, json);
            }
        }
        self.report.refused = self.gate.refused().clone();
    }

    /// Reads the status board (twice a second, every poll while a verdict is awaited) and sends
    /// it on change and as a heartbeat.
    fn forward_status(&mut self, local: &Local, out: &Out, now: u64) {
        if now < self.next_status_read_ns {
            return;
        }
        let watching = now < self.watch_until_ns;
        self.next_status_read_ns = now
            + if watching {
                POLL.as_nanos() as u64
            } else {
                500_000_000
            };
        let Ok(s) = local.gains.status(&local.node) else {
            return;
        };
        let changed = self.status != Some(s);
        if changed || now >= self.next_heartbeat_ns {
            self.status = Some(s);
            self.next_heartbeat_ns = now + (STATUS_HEARTBEAT_S * 1e9) as u64;
            let json = serde_json::to_vec(&RemoteStatus::from(&s)).unwrap_or_default();
            self.put(&out.status, json);
            self.report.statuses_sent += 1;
        }
    }

    fn put(&mut self, publisher: &ZPublisher<'static>, json: Vec<u8>) {
        if publisher.put(json).wait().is_err() {
            self.report.zenoh_put_errors += 1;
        }
    }

    /// Once a second: the run's shared memory is gone (the launcher cleaned up, or it crashed).
    fn run_gone(&mut self, opts: &BridgeOptions, now: u64) -> bool {
        if now < self.last_live_check_ns + 1_000_000_000 {
            return false;
        }
        self.last_live_check_ns = now;
        !shm::is_live(&opts.run_id)
    }
}
