//! The live view's rendering (`obsloop top`, `obsloop run --live`): a run's telemetry
//! [`Board`] drawn with ratatui as a header, the latency table and the status lines. The board
//! itself is the runtime's (`obsloop_runtime::top`); tests draw it on ratatui's `TestBackend`.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Modifier, Style};
use ratatui::text::Line;
use ratatui::widgets::{Block, Paragraph, Row, Table};

use obsloop_runtime::Process;
use obsloop_runtime::msg::{LatencyStats, TelemetryMsg};
use obsloop_runtime::top::Board;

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
