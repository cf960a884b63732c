//! The only code in the tree that touches iceoryx2's ports (the processes, the tests, the
//! benches, the C ABI read and write through it): [`Input`] subscribes to a topic and reads it,
//! [`Output`] publishes on one. Each is typed by its [`Message`], and refuses a topic that does
//! not carry it.
//!
//! Each [`Input`] counts what it hands out by sequence number ([`Input::seq`]: lost, out of
//! order, duplicated), so every reader of a loop topic gets the same bookkeeping.
//!
//! [`Input::take`] gives the oldest queued sample and [`Input::drain`] hands every queued one to
//! a closure, by value and in arrival order, each returned to the publisher before it is
//! handled (so a slow handler never holds the publisher's memory). [`Input::take_sample`] is the
//! one way to look at a sample in place, for the readers that must not copy it out (the
//! allocation tests, the raw-hop benchmark). [`Output::send`] writes into a sample loaned ahead
//! ([`Output::loan_ahead`]), sends it and bumps the topic's wake counter, as iceoryx2's examples
//! pair a publisher with its notifier behind one send.

use std::cell::Cell;
use std::mem::MaybeUninit;

use iceoryx2::node::Node;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{LoanError, SendError};
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::Service;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as TopicFactory;

use crate::transport::pool_rc::Ipc;
use crate::transport::sequence::SeqCheck;
use crate::transport::wake::Wake;
use crate::wire::error::TransportError;
use crate::wire::message::Message;
use crate::wire::topics::{Topic, service_name};
use obsloop_core::error::Error;

/// A topic's subscriber, read only through [`Input::take`], [`Input::drain`],
/// [`Input::try_drain`] and [`Input::take_sample`]. `S` is obsloop's [`Ipc`] everywhere but in
/// the test that compares it with iceoryx2's own `ipc::Service` (`tests/pool_rc_alloc.rs`).
pub struct Input<M: Message, S: Service = Ipc> {
    sub: Subscriber<S, M, ()>,
    /// Every sample handed out, counted by its sequence number ([`Input::seq`]).
    seq: Cell<SeqCheck>,
    /// What the input is, in errors (`receive <what>: ...`).
    what: &'static str,
}

impl<M: Message, S: Service> Input<M, S> {
    /// Subscribes to `topic` of run `run_id` on `node`; `what` names it in errors.
    pub fn open(
        node: &Node<S>,
        run_id: &str,
        topic: Topic,
        what: &'static str,
    ) -> Result<Self, Error> {
        Self::subscribe(&open_topic::<S, M>(node, run_id, topic)?, what)
    }

    /// Subscribes to the topic `factory` opened (kept by a caller that also watches who is
    /// connected); `what` names it in errors.
    pub fn subscribe(factory: &TopicFactory<S, M, ()>, what: &'static str) -> Result<Self, Error> {
        let sub = factory
            .subscriber_builder()
            .create()
            .map_err(|e| Error::Failed(format!("subscriber for {what}: {e:?}")))?;
        Ok(Self {
            sub,
            seq: Cell::new(SeqCheck::default()),
            what,
        })
    }

    /// The oldest queued sample by value, or `None`. Allocates nothing unless iceoryx2 fails.
    #[inline]
    pub fn take(&self) -> Result<Option<M>, Error> {
        Ok(self.take_sample()?.map(|s| *s.payload()))
    }

    /// The oldest queued sample itself, or `None`: iceoryx2's zero-copy view of the payload in
    /// the publisher's shared memory (it derefs to `M`), held from the publisher until it is
    /// dropped. For a reader that must look without copying the payload out: the allocation
    /// tests' receive cycle and the benchmark's raw hop. A stage uses [`Input::take`] or
    /// [`Input::drain`], which never hold a sample. Allocates nothing unless iceoryx2 fails.
    #[inline]
    pub fn take_sample(&self) -> Result<Option<Sample<S, M, ()>>, Error> {
        let what = self.what;
        let sample = self
            .sub
            .receive()
            .map_err(|e| Error::Failed(format!("receive {what}: {e:?}")))?;
        if let Some(s) = &sample {
            let mut seq = self.seq.get();
            seq.count(s.payload().stamp().map(|h| h.seq));
            self.seq.set(seq);
        }
        Ok(sample)
    }

    /// The sequence bookkeeping of every sample handed out so far.
    #[inline]
    pub fn seq(&self) -> SeqCheck {
        self.seq.get()
    }

    /// Hands every queued sample to `each`, stopping at the first error it returns; the number
    /// handed.
    #[inline]
    pub fn try_drain<E: From<Error>>(
        &self,
        mut each: impl FnMut(M) -> Result<(), E>,
    ) -> Result<usize, E> {
        let mut handed = 0;
        while let Some(msg) = self.take()? {
            each(msg)?;
            handed += 1;
        }
        Ok(handed)
    }

    /// [`Input::try_drain`] with a handler that cannot fail.
    #[inline]
    pub fn drain(&self, mut each: impl FnMut(M)) -> Result<usize, Error> {
        self.try_drain(|msg| {
            each(msg);
            Ok::<(), Error>(())
        })
    }

    /// Whether a sample is queued (what the polling wait strategies ask).
    #[inline]
    pub fn has_samples(&self) -> bool {
        self.sub.has_samples().unwrap_or(false)
    }
}

/// A topic's publisher: [`Output::send`] loans (or takes the sample loaned ahead), writes, sends
/// and bumps the wake counter when the topic has one. Allocates nothing per send after warm-up
/// (over [`Ipc`]).
pub struct Output<M: Message, S: Service = Ipc> {
    publ: Publisher<S, M, ()>,
    /// The topic's wake counter (`event` strategy), bumped after each send.
    wake: Option<Wake>,
    /// The next sample, loaned ahead ([`Output::loan_ahead`]).
    loaned: Cell<Option<SampleMutUninit<S, MaybeUninit<M>, ()>>>,
    /// What the output is, in errors (`send <what>: ...`).
    what: &'static str,
}

/// Why a send did not go out.
enum Refused {
    Loan(LoanError),
    Send(SendError),
}

impl<M: Message, S: Service> Output<M, S> {
    /// Publishes on `topic` of run `run_id` from `node`, bumping its wake counter after each
    /// send when `wake`; `what` names it in errors. A topic that already has its publishers is
    /// refused by name.
    pub fn open(
        node: &Node<S>,
        run_id: &str,
        topic: Topic,
        wake: bool,
        what: &'static str,
    ) -> Result<Self, Error> {
        Self::create(
            &open_topic::<S, M>(node, run_id, topic)?,
            run_id,
            topic,
            wake,
            what,
        )
    }

    /// [`Output::open`] on the topic `factory` opened (kept by a caller that also counts who
    /// is connected).
    pub fn create(
        factory: &TopicFactory<S, M, ()>,
        run_id: &str,
        topic: Topic,
        wake: bool,
        what: &'static str,
    ) -> Result<Self, Error> {
        let wake = match wake {
            true => Some(Wake::open(run_id, topic)?),
            false => None,
        };
        Ok(Self {
            publ: publisher(factory, run_id, topic)?,
            wake,
            loaned: Cell::new(None),
            what,
        })
    }

    /// Loans the next sample now, off the data path: a loan first reclaims the chunks the
    /// subscribers have returned, which costs more than the rest of a send. A failed loan is
    /// retried at the next send, where its error is reported.
    #[inline]
    pub fn loan_ahead(&self) {
        let loaned = self.loaned.take().or_else(|| self.publ.loan_uninit().ok());
        self.loaned.set(loaned);
    }

    /// Sends `msg` after `stamp` has had the last word on it (the runner's publish time, taken
    /// once the sample is in hand); returns what went out.
    #[inline]
    pub fn send_stamped(&self, msg: M, stamp: impl FnOnce(&mut M)) -> Result<M, Error> {
        let what = self.what;
        self.put(msg, stamp).map_err(|e| match e {
            Refused::Loan(e) => Error::Failed(format!("loan {what}: {e:?}")),
            Refused::Send(e) => Error::Failed(format!("send {what}: {e:?}")),
        })
    }

    /// Sends `msg` as it is.
    #[inline]
    pub fn send(&self, msg: M) -> Result<(), Error> {
        self.send_stamped(msg, |_| {}).map(drop)
    }

    /// Sends `msg` as it is; whether it went out. For a sender that only counts failures
    /// (telemetry), so a failure costs no error text.
    #[inline]
    pub fn offer(&self, msg: M) -> bool {
        self.put(msg, |_| {}).is_ok()
    }

    #[inline]
    fn put(&self, mut msg: M, stamp: impl FnOnce(&mut M)) -> Result<M, Refused> {
        let sample = match self.loaned.take() {
            Some(s) => s,
            None => self.publ.loan_uninit().map_err(Refused::Loan)?,
        };
        stamp(&mut msg);
        sample.write_payload(msg).send().map_err(Refused::Send)?;
        if let Some(w) = &self.wake {
            w.notify();
        }
        Ok(msg)
    }

    /// Hands queued samples (the topic's history) to subscribers that joined since.
    pub fn update_connections(&self) {
        let _ = self.publ.update_connections();
    }
}

/// Opens (or creates) a topic with the run's one set of QoS settings: every opener must ask for
/// the same, so they live here only. A payload `M` that the topic does not carry is refused.
pub fn open_topic<S: Service, M: Message>(
    node: &Node<S>,
    run_id: &str,
    topic: Topic,
) -> Result<TopicFactory<S, M, ()>, TransportError> {
    let name = topic.service_name(run_id);
    if !M::carries(topic) {
        return Err(TransportError::Ipc {
            what: format!("open {name}"),
            message: format!(
                "it carries {}, not {}",
                topic.payload_name(),
                M::struct_name()
            ),
        });
    }
    let q = topic.qos();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<M>()
        .enable_safe_overflow(q.safe_overflow)
        .history_size(q.history)
        .subscriber_max_buffer_size(q.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(q.subscriber_max_borrowed_samples)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .open_or_create()
        .map_err(|e| open_error::<S, M>(node, &name, e))
}

/// The payload type the existing service `name` holds, as `` `type` (N bytes, alignment A) ``;
/// `None` if there is no such service or its static config cannot be read.
pub fn held_payload<S: Service>(node: &Node<S>, name: &str) -> Option<String> {
    use iceoryx2::service::messaging_pattern::MessagingPattern;
    use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as Held;
    let name = service_name(name).ok()?;
    let details = S::details(&name, node.config(), MessagingPattern::PublishSubscribe).ok()??;
    let Held::PublishSubscribe(c) = details.static_details.messaging_pattern() else {
        return None;
    };
    let p = &c.message_type_details().payload;
    Some(format!(
        "`{}` ({} bytes, alignment {})",
        p.type_name(),
        p.size(),
        p.alignment()
    ))
}

/// An open failure, in one line; a payload that differs from the contract's names both sides.
fn open_error<S: Service, M: Message>(
    node: &Node<S>,
    name: &str,
    e: PublishSubscribeOpenOrCreateError,
) -> TransportError {
    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as Open;
    let message = match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(Open::IncompatibleTypes) => {
            let held = held_payload(node, name).unwrap_or_else(|| "another payload type".into());
            format!(
                "it holds {held}, this side's is `{}` ({} bytes, alignment {}, contract v{}): \
                 regenerate the other side's types with `obsloop schema`",
                M::contract_name(),
                size_of::<M>(),
                align_of::<M>(),
                crate::wire::msg::CONTRACT_VERSION
            )
        }
        other => format!("{other:?}"),
    };
    TransportError::Ipc {
        what: format!("open {name}"),
        message,
    }
}

/// A publisher on `topic`; a topic that already has its one publisher is refused by name.
pub fn publisher<S: Service, M: Message>(
    factory: &TopicFactory<S, M, ()>,
    run_id: &str,
    topic: Topic,
) -> Result<Publisher<S, M, ()>, TransportError> {
    factory.publisher_builder().create().map_err(|e| {
        let name = topic.service_name(run_id);
        let message = match e {
            PublisherCreateError::ExceedsMaxSupportedPublishers => format!(
                "{name} already has its {} publisher(s): is another process (an external {} \
                 without `--external`, or a second run with this run id) publishing on it?",
                topic.qos().max_publishers,
                topic.as_str()
            ),
            other => format!("{other:?}"),
        };
        TransportError::Ipc {
            what: format!("publisher on {name}"),
            message,
        }
    })
}
