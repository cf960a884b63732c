//! The loop of a pass-through stage (sensor, EKF): wait for input with the run's strategy,
//! drain every queued sample in order, run the stage on each, publish, until the plant's last
//! tick has passed through. Inputs are forwarded even when late (the EKF must see every
//! measurement in order); a quiet input is flagged stale and its recovery logged.

use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use obsloop::transport::Ipc;
use obsloop::transport::{
    ControlMsg, EstimateMsg, Header, MeasurementMsg, StateMsg, Topic, open_event, open_topic,
};

use obsloop::fault::Watchdog;

use super::args::{ServiceError, Settings, failed};
use super::clock::now_ns;
use super::layout::Role;
use super::schedule::{End, Schedule};
use super::telemetry::Hist;
use super::waiter::Outcome;

/// A loop payload: it starts with a [`Header`].
pub trait Stamped: Copy + core::fmt::Debug + ZeroCopySend + Default + 'static {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Stamped for $t {
            fn header(&self) -> &Header { &self.h }
            fn header_mut(&mut self) -> &mut Header { &mut self.h }
        }
    )*};
}
stamped!(StateMsg, MeasurementMsg, EstimateMsg, ControlMsg);

/// Sequence bookkeeping of one input: gaps are lost samples, steps back are out of order.
#[derive(Debug, Default, Clone, Copy)]
pub struct SeqCheck {
    expected: Option<u64>,
    pub lost: u64,
    pub out_of_order: u64,
    pub received: u64,
}

impl SeqCheck {
    #[inline]
    pub fn see(&mut self, seq: u64) {
        match self.expected {
            Some(e) if seq > e => self.lost += seq - e,
            Some(e) if seq < e => self.out_of_order += 1,
            _ => {}
        }
        self.expected = Some(seq.max(self.expected.unwrap_or(0)) + 1);
        self.received += 1;
    }
}

pub struct RelayStats {
    pub delay: Hist,
    pub seq: SeqCheck,
    pub published: u64,
    pub watch: Watchdog,
    pub end: End,
    pub last: Header,
    pub rss: super::telemetry::LoopRss,
}

impl RelayStats {
    /// The counters every relay reports.
    pub fn report(&self, input: Topic) -> serde_json::Value {
        let counters = serde_json::json!({
            "received": self.seq.received,
            "published": self.published,
            "gaps": self.seq.lost,
            "out_of_order": self.seq.out_of_order,
            "stale_episodes": self.watch.episodes,
            "faults": super::telemetry::faults_json(input.as_str(), &self.watch),
            "end": format!("{:?}", self.end),
        });
        super::telemetry::merged(counters, self.rss.json())
    }
}

/// Runs the stage `f` on every input until the last tick (or a stop, or the run's end).
pub fn run<In: Stamped, Out: Stamped>(
    node: &Node<Ipc>,
    s: &Settings,
    role: Role,
    input: Topic,
    output: Topic,
    hist_name: &'static str,
    mut f: impl FnMut(&In) -> Out,
) -> Result<RelayStats, ServiceError> {
    let run_id = s.run_id();
    let sub = open_topic::<_, In>(node, run_id, input)?
        .subscriber_builder()
        .create()
        .map_err(failed("subscriber"))?;
    let publ = open_topic::<_, Out>(node, run_id, output)?
        .publisher_builder()
        .create()
        .map_err(failed("publisher"))?;
    let notifier: Option<Notifier<Ipc>> = match s.wait {
        obsloop::scenario::WaitStrategy::Event => Some(
            open_event(node, run_id, output)?
                .notifier_builder()
                .create()
                .map_err(failed("notifier"))?,
        ),
        _ => None,
    };
    let mut waiter = super::stage::waiter(node, s, role, input)?;
    let mut stats = RelayStats {
        delay: Hist::new(hist_name),
        seq: SeqCheck::default(),
        published: 0,
        watch: Watchdog::new(s.scenario.runtime.stale_after),
        end: End::LastTick,
        last: Header::default(),
        rss: super::telemetry::LoopRss::new(s.rate_hz, s.ticks),
    };
    let mut schedule = Schedule::new(s.ticks);
    super::telemetry::announce_ready(&s.out, role.name(), serde_json::json!({}))
        .map_err(|e| ServiceError::Failed(format!("write ready file: {e}")))?;
    let mut finished = false;
    while !finished {
        match waiter.wait(|| sub.has_samples().unwrap_or(false)) {
            Outcome::Ready => {}
            Outcome::Idle => {
                if let Some((k, now)) = schedule.now() {
                    stats.watch.check(k, now);
                    if schedule.past_end(now) {
                        stats.end = End::RunOver;
                        break;
                    }
                }
                continue;
            }
            Outcome::Stop => {
                stats.end = End::Stop;
                break;
            }
            Outcome::Silent => {
                stats.end = End::NeverStarted;
                break;
            }
        }
        while let Some(sample) = sub.receive().map_err(failed("receive"))? {
            let msg = *sample.payload();
            drop(sample);
            let h = *msg.header();
            stats.seq.see(h.seq);
            stats.rss.see(h.seq);
            schedule.see(&h);
            if let Some((k, now)) = schedule.now() {
                stats.watch.fresh(h.seq, k, now);
            }
            waiter.saw(&h);
            let mut out = f(&msg);
            {
                let oh = out.header_mut();
                *oh = Header {
                    t_prev_pub_ns: h.t_pub_ns,
                    flags: oh.flags | h.flags,
                    ..h
                };
                oh.t_pub_ns = now_ns();
            }
            let t_pub = out.header().t_pub_ns;
            publ.loan_uninit()
                .map_err(failed("loan"))?
                .write_payload(out)
                .send()
                .map_err(failed("send"))?;
            stats.published += 1;
            if let Some(n) = &notifier {
                let _ = n.notify();
            }
            stats.delay.record_between(h.t_pub_ns, t_pub);
            stats.last = *out.header();
            if h.is_last() {
                finished = true;
            }
        }
    }
    stats.rss.finish();
    Ok(stats)
}
