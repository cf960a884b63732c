//! The loop of a pass-through stage (sensor, EKF): wait for input with the run's strategy,
//! drain every queued sample in order, run the stage on each, publish, until the plant's last
//! tick has passed through.

use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use obsloop::transport::{
    ControlMsg, EstimateMsg, Header, MeasurementMsg, StateMsg, Topic, open_event, open_topic,
};

use super::args::{ServiceError, Settings, failed};
use super::clock::now_ns;
use super::layout::Role;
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
    pub outcome: Outcome,
    pub last: Header,
}

/// Runs the stage `f` on every input until the last tick (or a stop, or upstream silence).
pub fn run<In: Stamped, Out: Stamped>(
    node: &Node<ipc::Service>,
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
    let notifier: Option<Notifier<ipc::Service>> = match s.wait {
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
        outcome: Outcome::Ready,
        last: Header::default(),
    };
    let mut finished = false;
    while !finished {
        let outcome = waiter.wait(|| sub.has_samples().unwrap_or(false));
        if outcome != Outcome::Ready {
            stats.outcome = outcome;
            break;
        }
        while let Some(sample) = sub.receive().map_err(failed("receive"))? {
            let msg = *sample.payload();
            drop(sample);
            let h = *msg.header();
            stats.seq.see(h.seq);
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
    Ok(stats)
}
