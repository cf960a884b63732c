//! What ties each payload of the contract ([`crate::wire::msg`]) to the topic that carries it
//! ([`Message`]) and, for the loop's four, to its header ([`Stamped`]). The binding is stated
//! here once: the ports ([`crate::transport::ports`]) refuse to open a topic for another payload, and
//! [`Topic::payload_type`] (what the contract and the outside processes are told) reads it back.

use core::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;

use crate::wire::msg::{ControlMsg, EstimateMsg, GainStatusMsg, GainsMsg, Header};
use crate::wire::msg::{MeasurementMsg, StateMsg, TelemetryMsg};
use crate::wire::topics::Topic;

/// A payload of the message contract: plain `#[repr(C)]` data that one kind of topic carries.
pub trait Message: Debug + ZeroCopySend + Copy + Default + 'static {
    /// The one topic that carries it; `None` for [`TelemetryMsg`], which every process
    /// publishes on a topic of its own ([`Topic::Telemetry`]).
    const TOPIC: Option<Topic>;

    /// Whether `topic` carries this payload.
    fn carries(topic: Topic) -> bool {
        Self::TOPIC == Some(topic)
    }

    /// The payload's iceoryx2 type name (`obsloop::v3::StateMsg`): both sides of a topic must
    /// name the same.
    fn contract_name() -> &'static str {
        crate::wire::msg::type_name::<Self>()
    }

    /// The loop header, for the loop's four payloads ([`Stamped`]); `None` for the others.
    fn stamp(&self) -> Option<&Header> {
        None
    }

    /// The payload's struct name (`StateMsg`), the last part of its type name.
    fn struct_name() -> &'static str {
        let t = Self::contract_name();
        t.rsplit("::").next().unwrap_or(t)
    }
}

/// A loop payload: it starts with a [`Header`].
pub trait Stamped: Message {
    /// The message's header.
    fn header(&self) -> &Header;
    /// The message's header, to stamp.
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! loop_messages {
    ($($t:ty => $topic:ident),*) => {$(
        impl Message for $t {
            const TOPIC: Option<Topic> = Some(Topic::$topic);
            #[inline]
            fn stamp(&self) -> Option<&Header> { Some(&self.h) }
        }
        impl Stamped for $t {
            #[inline]
            fn header(&self) -> &Header { &self.h }
            #[inline]
            fn header_mut(&mut self) -> &mut Header { &mut self.h }
        }
    )*};
}
loop_messages!(
    StateMsg => State,
    MeasurementMsg => Measurement,
    EstimateMsg => Estimate,
    ControlMsg => Control
);

impl Message for GainsMsg {
    const TOPIC: Option<Topic> = Some(Topic::Gains);
}

impl Message for GainStatusMsg {
    const TOPIC: Option<Topic> = Some(Topic::GainStatus);
}

impl Message for TelemetryMsg {
    const TOPIC: Option<Topic> = None;

    fn carries(topic: Topic) -> bool {
        matches!(topic, Topic::Telemetry(_))
    }
}

impl Topic {
    /// The payload's struct name (`StateMsg`), from the [`Message`] that the topic carries.
    pub fn payload_name(self) -> &'static str {
        payload_of(self).0
    }

    /// The payload's iceoryx2 type name (the contract's, `crate::outside::contract`), from the
    /// [`Message`] that the topic carries.
    pub fn payload_type(self) -> &'static str {
        payload_of(self).1
    }
}

/// The payload's `(struct name, type name)` of the one message that `topic` carries.
fn payload_of(topic: Topic) -> (&'static str, &'static str) {
    fn of<M: Message>(t: Topic) -> Option<(&'static str, &'static str)> {
        M::carries(t).then(|| (M::struct_name(), M::contract_name()))
    }
    of::<StateMsg>(topic)
        .or_else(|| of::<MeasurementMsg>(topic))
        .or_else(|| of::<EstimateMsg>(topic))
        .or_else(|| of::<ControlMsg>(topic))
        .or_else(|| of::<GainsMsg>(topic))
        .or_else(|| of::<GainStatusMsg>(topic))
        .or_else(|| of::<TelemetryMsg>(topic))
        // Unreachable: the test below finds a carrier for every topic.
        .unwrap_or(("", ""))
}

/// Every topic of a run, telemetry included (what the contract lists).
pub fn every_topic() -> impl Iterator<Item = Topic> {
    Topic::ALL.into_iter().chain(Topic::TELEMETRY)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::stage_topics::Process;

    fn carriers(t: Topic) -> usize {
        [
            StateMsg::carries(t),
            MeasurementMsg::carries(t),
            EstimateMsg::carries(t),
            ControlMsg::carries(t),
            GainsMsg::carries(t),
            GainStatusMsg::carries(t),
            TelemetryMsg::carries(t),
        ]
        .into_iter()
        .filter(|c| *c)
        .count()
    }

    #[test]
    fn every_topic_carries_exactly_one_payload() {
        for t in every_topic() {
            assert_eq!(carriers(t), 1, "{t:?}");
            let (name, ty) = payload_of(t);
            assert!(ty.ends_with(name) && !name.is_empty(), "{t:?}: {name} {ty}");
        }
        assert_eq!(payload_of(Topic::State).0, "StateMsg");
        assert_eq!(
            payload_of(Topic::Telemetry(Process::Recorder)).0,
            "TelemetryMsg"
        );
    }

    #[test]
    fn the_loop_topics_carry_the_loop_payloads_in_order() {
        let fixed = [
            StateMsg::TOPIC,
            MeasurementMsg::TOPIC,
            EstimateMsg::TOPIC,
            ControlMsg::TOPIC,
        ];
        assert_eq!(fixed, Topic::LOOP.map(Some));
    }
}
