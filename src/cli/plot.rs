//! `obsloop plot RUN_DIR --out DIR`: a run as PNGs.
//!
//! - `latency.png`: each histogram of the run (`<process>.hlog`) as an HdrHistogram percentile
//!   curve, the tail stretched: x is `log10(1/(1−p))` (1 = p90, 2 = p99, 3 = p99.9), y the
//!   latency in µs on a log scale;
//! - from a recording (`--record`): `estimate.png`, each state against its estimate with ±3σ;
//!   `controls.png`, the controls with each gain swap marked; `deadline_misses.png`, the misses
//!   accumulated over the run, counted from the recording as the ticks whose control was
//!   published after the next tick was due, or never (the plant's own count judges arrival, so
//!   the two can differ by the few controls that were published in time but arrived late);
//!   `observability.png`, the EKF's live observability index (λ_min and 1/cond of its windowed
//!   information matrix, `Ekf::information`) as the EKF published it.

use std::path::{Path, PathBuf};

use base64::Engine as _;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
use obsloop::runtime::Process;
use obsloop::runtime::replay::Recorded;
use obsloop::runtime::run_dir::RunDir;

use super::CliError;
use super::figures::{PALETTE, Panel, Series, draw};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A run directory (`obsloop run`; `--record` for the time-series plots).
    pub run_dir: PathBuf,
    /// Where the PNGs go (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

const SIZE: (u32, u32) = (1200, 700);

pub fn main(a: Args) -> Result<(), CliError> {
    std::fs::create_dir_all(&a.out)
        .map_err(|e| CliError::Failed(format!("cannot create {}: {e}", a.out.display())))?;
    let fail = CliError::Failed;
    let curves = latency_curves(&a.run_dir)?;
    if curves.is_empty() {
        return Err(CliError::Input(format!(
            "{}: no latency histograms (*.hlog) in it",
            a.run_dir.display()
        )));
    }
    let panel = Panel {
        title: "latency percentiles".into(),
        x_label: "percentile: log10(1/(1-p)), 1 = p90, 2 = p99, 3 = p99.9".into(),
        y_label: "log10 latency (µs)".into(),
        series: curves,
        ..Panel::default()
    };
    let mut written = vec![a.out.join("latency.png")];
    draw(&written[0], SIZE, (1, 1), &[panel]).map_err(fail)?;
    if RunDir::new(&a.run_dir).record().is_dir() {
        let rec = Recorded::load(&a.run_dir)?;
        for (name, grid, panels) in [
            ("estimate.png", (rec.scenario.n(), 1), estimate_panels(&rec)),
            ("controls.png", (1, 1), vec![controls_panel(&rec)]),
            ("deadline_misses.png", (1, 1), vec![misses_panel(&rec)]),
            ("observability.png", (1, 1), vec![observability_panel(&rec)]),
        ] {
            let path = a.out.join(name);
            draw(
                &path,
                (SIZE.0, SIZE.1.max(350 * grid.0 as u32)),
                grid,
                &panels,
            )
            .map_err(fail)?;
            written.push(path);
        }
    } else {
        eprintln!(
            "obsloop plot: {} has no recording: latency only (run with --record for the rest)",
            a.run_dir.display()
        );
    }
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

/// Every histogram in the run's `*.hlog` files, as one curve each.
fn latency_curves(dir: &Path) -> Result<Vec<Series>, CliError> {
    let mut out = Vec::new();
    for p in Process::LOOP {
        let path = RunDir::new(dir).histograms(p);
        let Ok(bytes) = std::fs::read(&path) else {
            continue;
        };
        for entry in IntervalLogIterator::new(&bytes) {
            let Ok(LogEntry::Interval(h)) = entry else {
                continue;
            };
            let tag = h.tag().map_or(p.name().to_string(), |t| t.as_str().into());
            let bad = |e: &dyn std::fmt::Debug| {
                CliError::Input(format!("{}: histogram {tag}: {e:?}", path.display()))
            };
            let raw = base64::engine::general_purpose::STANDARD
                .decode(h.encoded_histogram())
                .map_err(|e| bad(&e))?;
            let hist: Histogram<u64> = Deserializer::new()
                .deserialize(&mut raw.as_slice())
                .map_err(|e| bad(&e))?;
            if hist.is_empty() {
                continue;
            }
            let color = PALETTE[out.len() % PALETTE.len()];
            out.push(Series::line(tag, percentile_curve(&hist), color));
        }
    }
    Ok(out)
}

/// `(log10(1/(1−p)), log10 µs)` from p = 0 up to the histogram's resolution of its tail.
fn percentile_curve(h: &Histogram<u64>) -> Vec<(f64, f64)> {
    let top = (h.len() as f64).log10().max(0.5);
    (0..=200)
        .map(|i| top * f64::from(i) / 200.0)
        .map(|x| {
            let q = 1.0 - 10f64.powf(-x);
            let us = h.value_at_quantile(q) as f64 / 1000.0;
            (x, us.max(1e-3).log10())
        })
        .collect()
}

/// Seconds since the first tick, from a loop header.
fn seconds(rec: &Recorded, seq: u64) -> f64 {
    seq as f64 * rec.meta.period_ns as f64 * 1e-9
}

/// One panel per state: `x_i`, `x̂_i` and `x̂_i ± 3σ_i`.
fn estimate_panels(rec: &Recorded) -> Vec<Panel> {
    (0..rec.scenario.n())
        .map(|i| {
            let state = rec
                .states
                .iter()
                .filter_map(|(_, m)| Some((seconds(rec, m.h.seq), *m.x.as_slice().get(i)?)));
            let est = |k: f64| {
                rec.estimates
                    .iter()
                    .filter_map(move |(_, e)| {
                        let x = *e.x_hat.as_slice().get(i)?;
                        let s = *e.sigma.as_slice().get(i)?;
                        Some((seconds(rec, e.h.seq), x + k * s))
                    })
                    .collect::<Vec<_>>()
            };
            Panel {
                title: format!("state x{i} and its estimate"),
                x_label: "t (s)".into(),
                y_label: format!("x{i}"),
                series: vec![
                    Series::line(format!("x{i}"), state.collect(), PALETTE[6]),
                    Series::line(format!("x̂{i}"), est(0.0), PALETTE[0]),
                    Series::line("x̂ ± 3σ", est(3.0), PALETTE[1]).dashed(),
                    Series::line("", est(-3.0), PALETTE[1]).dashed(),
                ],
                ..Panel::default()
            }
        })
        .collect()
}

/// The controls, and a vertical line at each tick a new gain version was first used.
fn controls_panel(rec: &Recorded) -> Panel {
    let mut series: Vec<Series> = (0..rec.scenario.p())
        .map(|i| {
            let pts = rec
                .controls
                .iter()
                .filter_map(|(_, c)| Some((seconds(rec, c.h.seq), *c.u.as_slice().get(i)?)))
                .collect();
            Series::line(format!("u{i}"), pts, PALETTE[i % 6])
        })
        .collect();
    let all = || {
        rec.controls
            .iter()
            .flat_map(|(_, c)| c.u.as_slice().to_vec())
    };
    let lo = all().fold(f64::INFINITY, f64::min);
    let hi = all().fold(f64::NEG_INFINITY, f64::max);
    for (version, tick) in rec.swaps() {
        let t = seconds(rec, tick);
        series.push(
            Series::line(
                format!("gains v{version} in effect"),
                vec![(t, lo), (t, hi)],
                PALETTE[6],
            )
            .dashed()
            .width(1),
        );
    }
    Panel {
        title: "controls and gain swaps".into(),
        x_label: "t (s)".into(),
        y_label: "u".into(),
        series,
        ..Panel::default()
    }
}

/// Cumulative deadline misses: tick `k ≥ 1` misses when no control for `k − 1` was published
/// before tick `k` was due.
fn misses_panel(rec: &Recorded) -> Panel {
    let period = rec.meta.period_ns;
    let on_time: std::collections::HashSet<u64> = rec
        .controls
        .iter()
        .filter(|(_, c)| c.h.t_pub_ns <= c.h.t_tick_ns + period)
        .map(|(_, c)| c.h.seq)
        .collect();
    let mut missed = 0u64;
    let pts = rec
        .states
        .iter()
        .filter(|(_, s)| s.h.seq > 0)
        .map(|(_, s)| {
            missed += u64::from(!on_time.contains(&(s.h.seq - 1)));
            (seconds(rec, s.h.seq), missed as f64)
        })
        .collect();
    Panel {
        title: "deadline misses (from the recording)".into(),
        x_label: "t (s)".into(),
        y_label: "misses so far".into(),
        series: vec![Series::line("cumulative misses", pts, PALETTE[1])],
        ..Panel::default()
    }
}

/// log10 of the EKF's published λ_min and λ_min/λ_max over the run (where positive: a rank-
/// deficient start has none).
fn observability_panel(rec: &Recorded) -> Panel {
    let series = |f: fn(&obsloop::runtime::msg::EstimateMsg) -> f64| {
        rec.estimates
            .iter()
            .filter(|(_, e)| f(e) > 0.0 && f(e).is_finite())
            .map(|(_, e)| (seconds(rec, e.h.seq), f(e).log10()))
            .collect::<Vec<_>>()
    };
    Panel {
        title: "live observability index (EKF, windowed information)".into(),
        x_label: "t (s)".into(),
        y_label: "log10".into(),
        series: vec![
            Series::line(
                "λ_min of x/‖x̂‖",
                series(|e| e.obs_lambda_min_rel),
                PALETTE[0],
            ),
            Series::line("λ_min / λ_max", series(|e| 1.0 / e.obs_cond), PALETTE[1]),
        ],
        ..Panel::default()
    }
}
