//! The live view of a running loop (`obsloop top`, `obsloop run --live`): a [`Board`] of the
//! newest telemetry sample of every process, read from the `telemetry/<process>` topics only
//! (never from files the stages write), and [`draw`], which renders it with ratatui. The
//! terminal itself (raw mode, keys, the refresh) is the command's (`src/cli/top.rs`); tests draw
//! the same board on ratatui's `TestBackend`.

use iceoryx2::node::Node;
use iceoryx2::prelude::PortFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as TopicFactory;
use ratatui::Frame;
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Modifier, Style};
use ratatui::text::Line;
use ratatui::widgets::{Block, Paragraph, Row, Table};

use crate::error::Error;

use super::msg::{LatencyStats, TelemetryMsg};
use super::ports::Input;
use super::topics::{Topic, open_topic};
use super::{Ipc, Process};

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
            .map(|(p, t)| {
                let sub = t
                    .subscriber_builder()
                    .create()
                    .map_err(Error::failed("telemetry subscriber"))?;
                Ok((p, Input::new(sub, "receive telemetry")))
            })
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
    pub tick: u64,
    /// `‖x̂ − x‖`.
    pub error: f64,
    /// `3‖σ‖`.
    pub three_sigma: f64,
    /// `max_i |x̂_i − x_i| / 3σ_i`: above 1, some state is outside its 3σ band.
    pub worst_ratio: f64,
}

/// The table's rows: the four stages, then the end-to-end latency.
const STAGES: [Process; 4] = Process::LOOP;

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

fn latency_cells(s: &LatencyStats) -> [String; 3] {
    if s.count == 0 {
        return ["-".into(), "-".into(), "-".into()];
    }
    [us(s.p50_ns), us(s.p99_ns), us(s.max_ns)]
}

/// One table row: name, ticks, last-second and all-run p50/p99/max, lost, stale, misses.
fn row(name: &str, t: Option<&TelemetryMsg>, e2e: bool) -> Row<'static> {
    let Some(t) = t else {
        return Row::new(vec![name.to_string(), "(no telemetry)".into()]);
    };
    let (w, a) = if e2e {
        (&t.e2e_window, &t.e2e_total)
    } else {
        (&t.window, &t.total)
    };
    let mut cells = vec![name.to_string(), t.ticks.to_string()];
    cells.extend(latency_cells(w));
    cells.extend(latency_cells(a));
    if e2e {
        cells.extend(["".into(), "".into(), "".into()]);
    } else {
        cells.extend([t.lost.to_string(), t.stale.to_string()]);
        cells.push(if t.from() == Some(Process::Plant) {
            t.deadline_misses.to_string()
        } else {
            "".into()
        });
    }
    if t.is_last() {
        cells.push("ended".into());
    }
    Row::new(cells)
}

fn sci(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.3e}")
    } else {
        format!("{v}")
    }
}

/// The lines under the table: gains, estimate error, observability index, Theorem 1.
fn status_lines(b: &Board, now_ns: u64) -> Vec<Line<'static>> {
    let mut lines = Vec::new();
    let gains = match b.latest(Process::Controller) {
        Some(c) if c.gain_changed_ns > 0 => format!(
            "gains: v{} in effect since tick {} ({:.1} s ago)",
            c.gain_version,
            c.gain_changed_tick,
            now_ns.saturating_sub(c.gain_changed_ns) as f64 * 1e-9
        ),
        Some(c) => format!("gains: v{} (the scenario's, never swapped)", c.gain_version),
        None => "gains: (no controller telemetry)".into(),
    };
    lines.push(Line::from(gains));
    lines.push(Line::from(match b.estimate_error() {
        Some(e) => format!(
            "estimate at tick {}: ‖x̂ − x‖ {} vs 3σ {} ({}; worst state at {:.2} of its 3σ)",
            e.tick,
            sci(e.error),
            sci(e.three_sigma),
            if e.worst_ratio <= 1.0 {
                "inside"
            } else {
                "OUTSIDE"
            },
            e.worst_ratio
        ),
        None => "estimate: (waiting for plant and EKF samples of one tick)".into(),
    }));
    lines.push(Line::from(match b.latest(Process::Ekf) {
        Some(e) => format!(
            "observability index (EKF, 1 s window, state x/‖x̂‖): λ_min {}  cond {}  (raw λ_min {})",
            sci(e.obs_lambda_min_rel),
            sci(e.obs_cond),
            sci(e.obs_lambda_min)
        ),
        None => "observability index: (no EKF telemetry)".into(),
    }));
    if let Some(r) = b.latest(Process::Recorder) {
        lines.push(Line::from(format!(
            "recorder: {} state records, {} sequence gaps, {} dropped after a write error",
            r.ticks, r.lost, r.stale
        )));
    }
    lines.push(Line::from(match b.latest(Process::Optimiser) {
        Some(o) => format!(
            "Theorem 1 margin of v{} (offline: min over [0, t_f] of l1 − w·l2 from x0): {}",
            o.gain_version,
            sci(o.theorem1_margin)
        ),
        None => "Theorem 1 margin: (no optimiser telemetry)".into(),
    }));
    lines
}

/// Renders the board: a header, the latency table, the status lines.
pub fn draw(frame: &mut Frame, b: &Board, run_id: &str, now_ns: u64) {
    let [head, table, status] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(8),
        Constraint::Min(4),
    ])
    .areas(frame.area());
    let state = if b.loop_over() {
        "loop over"
    } else {
        "running"
    };
    frame.render_widget(
        Paragraph::new(format!(
            "obsloop top: run {run_id} ({state}; {} samples; q quits)",
            b.received
        )),
        head,
    );
    let header = Row::new(vec![
        "stage", "ticks", "p50 1s", "p99 1s", "max 1s", "p50 all", "p99 all", "max all", "lost",
        "stale", "misses",
    ])
    .style(Style::new().add_modifier(Modifier::BOLD));
    let mut rows: Vec<Row> = STAGES
        .iter()
        .map(|&p| row(p.name(), b.latest(p), false))
        .collect();
    rows.push(row("e2e", b.latest(Process::Controller), true));
    let widths = [Constraint::Length(10)]
        .into_iter()
        .chain([Constraint::Length(8); 10])
        .chain([Constraint::Length(6)]);
    frame.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::bordered().title("latency µs (stage: input → output; plant: wake-up)")),
        table,
    );
    frame.render_widget(Paragraph::new(status_lines(b, now_ns)), status);
}
