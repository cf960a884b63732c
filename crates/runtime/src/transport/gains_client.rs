//! The one way a process other than the controller hands the loop a gain set: the optimiser,
//! `obsloop gains push` and the bridge. The controller's `gain_status` board says which versions
//! are taken ([`GainsClient::next_version`]), [`GainsClient::publish`] stamps and sends a set,
//! and [`GainsClient::verdict`] reads the controller's judgement of it ([`GainsClient::await_verdict`]
//! waits for it).

use std::time::Duration;

use iceoryx2::node::Node;

use crate::sys::clock::now_ns;
use crate::sys::poll::poll_for;
use crate::transport::gain_status::{next_version, read_gain_status};
use crate::transport::pool_rc::Ipc;
use crate::transport::ports::Output;
use crate::wire::msg::{GainOutcome, GainStatusMsg, GainsMsg};
use crate::wire::topics::Topic;
use obsloop_core::error::Error;

/// A run's `gains` topic, published on.
pub struct GainsClient {
    out: Output<GainsMsg>,
    run_id: String,
}

impl GainsClient {
    /// Opens the run's `gains` topic as one of its publishers.
    pub fn open(node: &Node<Ipc>, run_id: &str) -> Result<Self, Error> {
        Ok(Self {
            out: Output::open(node, run_id, Topic::Gains, false, "gains")?,
            run_id: run_id.into(),
        })
    }

    /// The controller's board as it is now (an error until the controller has created it).
    pub fn status(&self, node: &Node<Ipc>) -> Result<GainStatusMsg, Error> {
        Ok(read_gain_status(node, &self.run_id)?)
    }

    /// One above both the highest version the controller has seen and `floor`; an error if the
    /// board cannot be read or no version can exceed them.
    pub fn next_version(&self, node: &Node<Ipc>, floor: u64) -> Result<u64, Error> {
        let seen = self.status(node)?.max_seen_version;
        next_version(&self.run_id, seen.max(floor))
    }

    /// Sends `msg` as `version`, stamped with its publication time now.
    pub fn publish(&self, mut msg: GainsMsg, version: u64) -> Result<(), Error> {
        msg.version = version;
        msg.t_pub_ns = now_ns();
        self.send(msg)
    }

    /// Sends `msg` as it is: version and publication time already set (the bridge keeps the
    /// remote sender's).
    pub fn send(&self, msg: GainsMsg) -> Result<(), Error> {
        self.out.send(msg)
    }

    /// Hands queued sets to subscribers that joined since (the controller after a restart).
    pub fn update_connections(&self) {
        self.out.update_connections();
    }

    /// The board, if the controller has judged `version` by now (in effect or refused).
    pub fn verdict(&self, node: &Node<Ipc>, version: u64) -> Option<GainStatusMsg> {
        let s = self.status(node).ok()?;
        (s.version == version && s.outcome() != Some(GainOutcome::Pending)).then_some(s)
    }

    /// [`GainsClient::verdict`] polled every 5 ms; `None` if there is none within `timeout`.
    pub fn await_verdict(
        &self,
        node: &Node<Ipc>,
        version: u64,
        timeout: Duration,
    ) -> Option<GainStatusMsg> {
        poll_for(timeout, Duration::from_millis(5), || {
            self.verdict(node, version)
        })
    }
}
