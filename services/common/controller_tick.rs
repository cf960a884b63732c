//! The controller process's per-tick path, callable from a test: take a new gain set at the
//! tick boundary (validated, O(1) swap, no allocation), then compute and publish
//! `u = −(R⁻¹+S(x̂))BᵀPx̂` for every queued estimate, in sequence order.
//!
//! An estimate more than `stale_after` ticks old (a backlog after a stall, a restarted EKF's
//! queue) is not acted on: no control is published for it, it is counted, and the input is
//! flagged stale until a fresh estimate arrives. The plant then holds zero input by itself.
//!
//! Gain sets arrive over an iceoryx2 topic, so the publisher never holds anything the controller
//! waits on. A set is refused (reason on stderr and in `gain_status`, counted, last good gains
//! kept) if its version does not exceed every version seen before, or if `Gains::from_slices`
//! rejects it.

use core::fmt::Write as _;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::blackboard::PortFactory as BoardFactory;
use nalgebra::SVector;
use obsloop::controller::Controller;
use obsloop::fault::Watchdog;
use obsloop::gains::Gains;
use obsloop::stage::Stage;
use obsloop::transport::Ipc;
use obsloop::transport::{
    ControlMsg, EstimateMsg, GainStatusMsg, GainsMsg, Header, REASON_LEN, STATUS_KEY, Topic,
    create_or_open_gain_status, open_event, open_topic,
};

use super::args::{ServiceError, failed};
use super::clock::now_ns;
use super::relay::SeqCheck;
use super::schedule::Schedule;
use super::telemetry::Hist;

/// Gain swaps remembered for the report (later ones are still applied, just not listed).
pub const MAX_SWAPS: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SwapRecord {
    pub version: u64,
    /// The tick whose control was the first computed with this set.
    pub tick: u64,
    pub latency_ns: u64,
}

pub struct ControllerTick<const N: usize, const NU: usize> {
    ctrl: Controller<N, NU>,
    estimates: Subscriber<Ipc, EstimateMsg, ()>,
    gains: Subscriber<Ipc, GainsMsg, ()>,
    controls: Publisher<Ipc, ControlMsg, ()>,
    // Field order is drop order: the entry handle before its writer before the service.
    status: EntryHandleMut<Ipc, u64, GainStatusMsg>,
    _status_writer: Writer<Ipc, u64>,
    _status_board: BoardFactory<Ipc, u64>,
    notifier: Option<Notifier<Ipc>>,
    version: u64,
    max_seen: u64,
    /// An accepted set not yet used: (version, its publish time).
    pending: Option<(u64, u64)>,
    u: SVector<f64, NU>,
    /// Estimate publish → control publish.
    pub delay: Hist,
    /// Gain publish → first control computed with it.
    pub swap: Hist,
    pub swaps: heapless::Vec<SwapRecord, MAX_SWAPS>,
    pub rejected: u64,
    /// Estimates received: gaps, steps back and count.
    pub seq: SeqCheck,
    pub bad_estimates: u64,
    /// Estimates not acted on because they were stale on arrival.
    pub stale_estimates: u64,
    pub processed: u64,
    pub finished: bool,
    pub last: Header,
    pub watch: Watchdog,
    schedule: Schedule,
}

type Board = (
    BoardFactory<Ipc, u64>,
    Writer<Ipc, u64>,
    EntryHandleMut<Ipc, u64, GainStatusMsg>,
);

/// How long a restarted controller waits for a dead predecessor's board to go away.
const BOARD_WAIT_NS: u64 = 2_000_000_000;

/// The `gain_status` board with this controller as its one writer. A predecessor killed with
/// SIGKILL keeps the entry's writer slot taken for as long as the board exists; the board goes
/// away once no reader holds it (readers only open it for a read), so retry until then.
fn status_board(node: &Node<Ipc>, run_id: &str) -> Result<Board, ServiceError> {
    let t0 = now_ns();
    loop {
        let attempt = (|| {
            let board = create_or_open_gain_status(node, run_id)?;
            let writer = board
                .writer_builder()
                .create()
                .map_err(failed("gain status writer"))?;
            let entry = writer
                .entry::<GainStatusMsg>(&STATUS_KEY)
                .map_err(failed("gain status entry"))?;
            Ok::<_, ServiceError>((board, writer, entry))
        })();
        match attempt {
            Ok(b) => return Ok(b),
            Err(e) if now_ns() - t0 > BOARD_WAIT_NS => return Err(e),
            Err(_) => {
                obsloop::transport::cleanup_dead_nodes(node.config());
                super::clock::sleep_until_ns(now_ns() + 10_000_000);
            }
        }
    }
}

impl<const N: usize, const NU: usize> ControllerTick<N, NU> {
    /// Opens the controller's ports on `node` (`notify`: also wake the plant's listener) for a
    /// run of `ticks` ticks whose inputs go stale after `stale_after`.
    pub fn new(
        node: &Node<Ipc>,
        run_id: &str,
        ctrl: Controller<N, NU>,
        notify: bool,
        ticks: u64,
        stale_after: u32,
    ) -> Result<Self, ServiceError> {
        let est = open_topic::<_, EstimateMsg>(node, run_id, Topic::Estimate)?;
        let gains = open_topic::<_, GainsMsg>(node, run_id, Topic::Gains)?;
        let ctl = open_topic::<_, ControlMsg>(node, run_id, Topic::Control)?;
        let (board, writer, status) = status_board(node, run_id)?;
        let notifier = if notify {
            Some(
                open_event(node, run_id, Topic::Control)?
                    .notifier_builder()
                    .create()
                    .map_err(failed("control notifier"))?,
            )
        } else {
            None
        };
        Ok(Self {
            ctrl,
            estimates: est
                .subscriber_builder()
                .create()
                .map_err(failed("estimate subscriber"))?,
            gains: gains
                .subscriber_builder()
                .create()
                .map_err(failed("gains subscriber"))?,
            controls: ctl
                .publisher_builder()
                .create()
                .map_err(failed("control publisher"))?,
            status,
            _status_writer: writer,
            _status_board: board,
            notifier,
            version: 0,
            max_seen: 0,
            pending: None,
            u: SVector::zeros(),
            delay: Hist::new("controller"),
            swap: Hist::new("swap"),
            swaps: heapless::Vec::new(),
            rejected: 0,
            seq: SeqCheck::default(),
            bad_estimates: 0,
            stale_estimates: 0,
            processed: 0,
            finished: false,
            last: Header::default(),
            watch: Watchdog::new(stale_after),
            schedule: Schedule::new(ticks),
        })
    }

    pub fn gain_version(&self) -> u64 {
        self.version
    }

    pub fn gains(&self) -> &Gains<NU> {
        self.ctrl.gains()
    }

    /// Whether an estimate is queued (what the wait strategies poll).
    #[inline]
    pub fn estimates_ready(&self) -> bool {
        self.estimates.has_samples().unwrap_or(false)
    }

    /// A tick slot passed without an estimate: flags the input stale when it is. Returns whether
    /// the run's end has passed (upstream gone for good).
    pub fn idle(&mut self) -> bool {
        match self.schedule.now() {
            Some((k, now)) => {
                self.watch.check(k, now);
                self.schedule.past_end(now)
            }
            None => false,
        }
    }

    /// One tick: gains first (the tick boundary), then every queued estimate. Returns how many
    /// controls were published.
    #[inline]
    pub fn tick(&mut self) -> Result<usize, ServiceError> {
        self.take_gains()?;
        let mut n = 0;
        while let Some(sample) = self
            .estimates
            .receive()
            .map_err(failed("receive estimate"))?
        {
            let est = *sample.payload();
            drop(sample);
            if self.on_estimate(&est)? {
                n += 1;
            }
        }
        Ok(n)
    }

    /// Returns whether a control was published for `est`.
    #[inline]
    fn on_estimate(&mut self, est: &EstimateMsg) -> Result<bool, ServiceError> {
        let seq = est.h.seq;
        self.seq.see(seq);
        if est.h.is_last() {
            self.finished = true;
        }
        self.schedule.see(&est.h);
        if let Some((k, now)) = self.schedule.now() {
            if self.watch.is_stale(seq, k) {
                self.stale_estimates += 1;
                self.watch.check(k, now);
                return Ok(false);
            }
            self.watch.fresh(seq, k, now);
        }
        match est.x_hat.get::<N>() {
            // Controller::step turns a non-finite estimate into zero control.
            Some(x_hat) => self.ctrl.step(&x_hat, &mut self.u),
            None => {
                self.bad_estimates += 1;
                self.u.fill(0.0);
            }
        }
        let mut msg = ControlMsg {
            h: Header {
                t_prev_pub_ns: est.h.t_pub_ns,
                ..est.h
            },
            gain_version: self.version,
            ..ControlMsg::default()
        };
        msg.u.set(&self.u);
        msg.h.t_pub_ns = now_ns();
        let sample = self
            .controls
            .loan_uninit()
            .map_err(failed("loan control"))?;
        sample
            .write_payload(msg)
            .send()
            .map_err(failed("send control"))?;
        if let Some(n) = &self.notifier {
            let _ = n.notify();
        }
        self.delay.record_between(est.h.t_pub_ns, msg.h.t_pub_ns);
        self.processed += 1;
        self.last = msg.h;
        if let Some((version, t_pub)) = self.pending.take() {
            let latency_ns = msg.h.t_pub_ns.saturating_sub(t_pub);
            self.swap.record_ns(latency_ns);
            let _ = self.swaps.push(SwapRecord {
                version,
                tick: seq,
                latency_ns,
            });
            let mut st = self.status_base(version, true);
            st.tick = seq;
            st.latency_ns = latency_ns;
            self.send_status(st)?;
        }
        Ok(true)
    }

    fn status_base(&self, version: u64, accepted: bool) -> GainStatusMsg {
        GainStatusMsg {
            active_version: self.version,
            max_seen_version: self.max_seen,
            version,
            accepted: accepted as u32,
            ..GainStatusMsg::default()
        }
    }

    fn send_status(&self, st: GainStatusMsg) -> Result<(), ServiceError> {
        self.status.update_with_copy(st);
        Ok(())
    }

    fn take_gains(&mut self) -> Result<(), ServiceError> {
        while let Some(sample) = self.gains.receive().map_err(failed("receive gains"))? {
            let msg = *sample.payload();
            drop(sample);
            let mut reason = heapless::String::<REASON_LEN>::new();
            let previous_max = self.max_seen;
            self.max_seen = self.max_seen.max(msg.version);
            let verdict = if msg.version <= previous_max {
                let _ = write!(
                    reason,
                    "version {} is not above {previous_max}, the highest seen",
                    msg.version
                );
                None
            } else {
                match msg.slices().map(Gains::<NU>::from_slices) {
                    Some(Ok(g)) => Some(g),
                    Some(Err(e)) => {
                        let _ = write!(reason, "{e}");
                        None
                    }
                    None => {
                        let _ =
                            write!(reason, "{} inputs is more than a message holds", msg.inputs);
                        None
                    }
                }
            };
            match verdict {
                Some(g) => {
                    self.ctrl.set_gains(g);
                    self.version = msg.version;
                    self.pending = Some((msg.version, msg.t_pub_ns));
                    let mut st = self.status_base(msg.version, false);
                    st.accepted = obsloop::transport::STATUS_PENDING;
                    self.send_status(st)?;
                }
                None => {
                    self.rejected += 1;
                    eprintln!(
                        "obsloop-controller: gain set v{} rejected: {reason}",
                        msg.version
                    );
                    let mut st = self.status_base(msg.version, false);
                    st.set_reason(&reason);
                    self.send_status(st)?;
                }
            }
        }
        Ok(())
    }
}
