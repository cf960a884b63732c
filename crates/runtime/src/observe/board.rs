//! The live view of a running loop (`obsloop top`, `obsloop run --live`): a [`Board`] of the
//! newest telemetry sample of every process, read from the `telemetry/<process>` topics only
//! (never from files the stages write). Its rendering is `obsloop::view::draw` (ratatui stays out
//! of the runtime); the terminal itself (raw mode, keys, the refresh) is the command's
//! (`src/cli/top.rs`).

use iceoryx2::node::Node;
use iceoryx2::prelude::PortFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as TopicFactory;

use obsloop_core::error::Error;

use crate::transport::pool_rc::Ipc;
use crate::transport::ports::{Input, open_topic};
use crate::wire::msg::TelemetryMsg;
use crate::wire::stage_topics::Process;
use crate::wire::topics::Topic;

/// Plant samples kept to find the one of the EKF's tick.
const PLANT_RECENT: usize = 32;

/// The newest telemetry of each process of a run.
pub struct Board {
    subs: Vec<(Process, Input<TelemetryMsg>)>,
    /// The topics, to count their publishers.
    topics: Vec<TopicFactory<Ipc, TelemetryMsg, ()>>,
    /// By `Process::index`.
    latest: [Option<TelemetryMsg>; 6],
    /// The plant's recent samples, by `tick % PLANT_RECENT`.
    plant: [Option<TelemetryMsg>; PLANT_RECENT],
    /// Samples received so far, all processes.
    pub received: u64,
}

impl Board {
    /// Subscribes to every process's telemetry topic of `run_id` (each keeps its newest sample
    /// for a late reader, so the board fills on the first poll).
    pub fn attach(node: &Node<Ipc>, run_id: &str) -> Result<Self, Error> {
        let topics = Process::BY_INDEX
            .into_iter()
            .map(|p| open_topic::<_, TelemetryMsg>(node, run_id, Topic::Telemetry(p)))
            .collect::<Result<Vec<_>, _>>()?;
        let subs = Process::BY_INDEX
            .into_iter()
            .zip(&topics)
            .map(|(p, t)| Ok((p, Input::subscribe(t, Topic::Telemetry(p).as_str())?)))
            .collect::<Result<_, Error>>()?;
        Ok(Self {
            subs,
            topics,
            latest: [None; 6],
            plant: [None; PLANT_RECENT],
            received: 0,
        })
    }

    /// A board fed by [`Board::ingest`] only (from another transport: `top --zenoh`).
    pub fn detached() -> Self {
        Self {
            subs: Vec::new(),
            topics: Vec::new(),
            latest: [None; 6],
            plant: [None; PLANT_RECENT],
            received: 0,
        }
    }

    /// Takes every queued sample.
    pub fn poll(&mut self) -> Result<(), Error> {
        self.poll_with(|_| {})
    }

    /// Takes every queued sample, handing each to `each` too (the bridge forwards them).
    pub fn poll_with(&mut self, mut each: impl FnMut(&TelemetryMsg)) -> Result<(), Error> {
        for i in 0..self.subs.len() {
            // `take`: `ingest` needs the rest of `self` between samples.
            while let Some(t) = self.subs[i].1.take()? {
                each(&t);
                self.ingest(t);
            }
        }
        Ok(())
    }

    /// Files one sample under its sender (`TelemetryMsg::process`); an unknown sender is
    /// ignored.
    pub fn ingest(&mut self, t: TelemetryMsg) {
        let Some(&p) = Process::BY_INDEX.get(t.process as usize) else {
            return;
        };
        self.received += 1;
        self.latest[p.index()] = Some(t);
        if p == Process::Plant {
            self.plant[(t.tick as usize) % PLANT_RECENT] = Some(t);
        }
    }

    /// The newest sample of `p`.
    pub fn latest(&self, p: Process) -> Option<&TelemetryMsg> {
        self.latest[p.index()].as_ref()
    }

    /// The loop is over: the plant (the loop's clock) sent its last sample, every loop stage
    /// that ever reported has, or every process that reported is gone (killed).
    pub fn loop_over(&self) -> bool {
        if self
            .latest(Process::Plant)
            .is_some_and(TelemetryMsg::is_last)
        {
            return true;
        }
        let publishers: usize = self
            .topics
            .iter()
            .map(|t| t.dynamic_config().number_of_publishers())
            .sum();
        if self.received > 0 && publishers == 0 && !self.topics.is_empty() {
            return true;
        }
        let mut seen = Process::LOOP
            .iter()
            .filter_map(|&p| self.latest(p))
            .peekable();
        seen.peek().is_some() && seen.all(TelemetryMsg::is_last)
    }

    /// `‖x̂ − x‖`, `3‖σ‖` and the tick, where the EKF's newest sample has a plant sample of the
    /// same tick (both sample at the same tick multiples).
    pub fn estimate_error(&self) -> Option<EstimateError> {
        let ekf = self.latest(Process::Ekf)?;
        let plant = self.plant[(ekf.tick as usize) % PLANT_RECENT]
            .as_ref()
            .filter(|p| p.tick == ekf.tick)?;
        let (x, x_hat, sigma) = (plant.x.as_slice(), ekf.x.as_slice(), ekf.sigma.as_slice());
        if x.len() != x_hat.len() || x.is_empty() {
            return None;
        }
        let norm = |v: &mut dyn Iterator<Item = f64>| v.map(|e| e * e).sum::<f64>().sqrt();
        let error = norm(&mut x.iter().zip(x_hat).map(|(a, b)| a - b));
        let three_sigma = 3.0 * norm(&mut sigma.iter().copied());
        let worst = x
            .iter()
            .zip(x_hat)
            .zip(sigma)
            .map(|((a, b), s)| (a - b).abs() / (3.0 * s))
            .fold(0.0, f64::max);
        Some(EstimateError {
            tick: ekf.tick,
            error,
            three_sigma,
            worst_ratio: worst,
        })
    }
}

/// The estimate against the truth at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateError {
    /// The tick both samples are for.
    pub tick: u64,
    /// `‖x̂ − x‖`.
    pub error: f64,
    /// `3‖σ‖`.
    pub three_sigma: f64,
    /// `max_i |x̂_i − x_i| / 3σ_i`: above 1, some state is outside its 3σ band.
    pub worst_ratio: f64,
}
