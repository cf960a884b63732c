//! `obsloop reproduce`: the paper's section 5 figures and a report with the comparison table.
//!
//! - `traj_holonomic.png` (Fig. ObsTrajs): phase portraits from `[±4, ±4]`, LQR vs augmented,
//!   the continuous-time closed loop `controller::closed_loop`, integrated by the cost's DOP853
//!   (`ode::Integrator`) and sampled every 10 ms.
//! - `controls_holonomic.png` (Fig. ObsCtrls): `u(t)` from `[4, 4]`, LQR solid, augmented dashed.
//! - `estimate_optimal*.png`, `estimate_LQR*.png` (Figs. estimate_optimal / estimate_LQR): EKF
//!   errors with ±3σ, and true vs estimated states, from `sim::simulate` with the paper's EKF
//!   settings; once with the controller on the EKF estimate, once on the true state.
//! - `consensus.png`: the consensus example's trajectories and `λ_min` of the empirical
//!   observability Gramian accumulated up to `t` (eq. `EmpObsGram`).
//! - `report.md`: the figures and the table (J, Gramian trace / λ_min, EKF figures).

use nalgebra::Const;
use std::fmt::Write as _;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use nalgebra::{SMatrix, SVector};
use obsloop::controller::{closed_loop, tv_opt_ctrl};
use obsloop::cost::{CostWeights, Evaluation, emp_obs_gram_integrand, scenario_evaluator};
use obsloop::gains::Gains;
use obsloop::ode::{Integrator, OdeError, OdeSystem, Scheme, Tolerances};
use obsloop::optimiser::{SynthesisOptions, optimise_gains};
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sim::{HOLONOMIC_HAND_TUNED, SimOptions, SimRun, SimSummary, simulate};

use super::CliError;
use super::figures::{PALETTE, Panel, Series, draw};
use super::simulate::{gains_for, read_gains_file};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Directory for the PNG figures and report.md (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Augmented gains for `holonomic` from a TOML file with a `[gains]` table; default: the
    /// hand-tuned `sim::HOLONOMIC_HAND_TUNED`.
    #[arg(long, value_name = "FILE.toml")]
    pub gains: Option<String>,
    /// Noise seed of the EKF runs.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Hand-tuned augmented gains for `consensus` (one input): `S` on the common mode only
/// (`BK` annihilates the disagreement), largest at the start (`k4 = π/2`).
pub const CONSENSUS_HAND_TUNED: [[f64; 1]; 4] =
    [[3.0], [0.5], [1.5], [std::f64::consts::FRAC_PI_2]];

/// Spacing of the samples the figures draw.
const SAMPLE_DT: f64 = 1e-2;

/// Samples of `ẏ = f(t, y)` on a grid of spacing about [`SAMPLE_DT`] over `[0, tf]` (both ends
/// included), integrated from one grid point to the next by DOP853 at the cost's
/// [`Tolerances::DEFAULT`], as `obsloop::cost` integrates `J`.
fn sample(y0: &[f64], tf: f64, sys: &mut impl OdeSystem) -> Result<Vec<(f64, Vec<f64>)>, OdeError> {
    let steps = ((tf / SAMPLE_DT).round() as usize).max(1);
    let mut ig = Integrator::new(Scheme::Dop853, y0.len());
    let mut y = y0.to_vec();
    let mut out = Vec::with_capacity(steps + 1);
    out.push((0.0, y.clone()));
    for k in 1..=steps {
        let (t0, t1) = (
            (k - 1) as f64 * tf / steps as f64,
            k as f64 * tf / steps as f64,
        );
        ig.integrate(sys, t0, t1, &mut y, Tolerances::DEFAULT, |_, _| {
            ControlFlow::Continue(())
        })?;
        out.push((t1, y.clone()));
    }
    Ok(out)
}

/// Samples `(t, x)` of the closed loop `ẋ = closed_loop(x)` from `x0` (see [`sample`]).
fn trajectory<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<Const<N>, Const<NU>, Const<M>>,
    gains: &Gains<Const<NU>>,
    x0: SVector<f64, N>,
) -> Result<Vec<(f64, SVector<f64, N>)>, CliError> {
    let k = gains.as_array();
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
        let x = SVector::<f64, N>::from_column_slice(y);
        dy.copy_from_slice(closed_loop(&s.lqr, k, &x).as_slice());
    };
    let path = sample(x0.as_slice(), s.cost.tf, &mut sys)
        .map_err(|e| CliError::Failed(format!("{}: trajectory from {x0:?}: {e}", s.name)))?;
    Ok(path
        .into_iter()
        .map(|(t, y)| (t, SVector::from_column_slice(&y)))
        .collect())
}

/// The empirical Gramian accumulated over `[0, t]`: `(t, trace, λ_min)` samples. The `2n`
/// perturbed trajectories (each under its own closed loop, as in eq. `ModCost`) and the
/// Gramian's integral are one ODE, so the quadrature is under the same error control.
///
/// Three states only: nalgebra's symmetric eigensolver needs a concrete size.
fn gramian_curve<const NU: usize, const M: usize>(
    s: &SizedScenario<Const<3>, Const<NU>, Const<M>>,
    gains: &Gains<Const<NU>>,
) -> Result<Vec<(f64, f64, f64)>, CliError> {
    const N: usize = 3;
    const TRAJ: usize = 2 * N * N;
    let eps = s.cost.eps;
    let k = gains.as_array();
    let pert = |y: &[f64]| -> obsloop::cost::Perturbed<f64, Const<N>> {
        SVector::from_fn(|i, _| {
            std::array::from_fn(|sgn| SVector::from_column_slice(&y[(2 * i + sgn) * N..][..N]))
        })
    };
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
        let p = pert(y);
        for (i, pair) in p.iter().enumerate() {
            for (sgn, x) in pair.iter().enumerate() {
                dy[(2 * i + sgn) * N..][..N].copy_from_slice(closed_loop(&s.lqr, k, x).as_slice());
            }
        }
        dy[TRAJ..].copy_from_slice(emp_obs_gram_integrand(&s.model, eps, &p).as_slice());
    };
    let mut y0 = vec![0.0; TRAJ + N * N];
    for i in 0..N {
        for (sgn, sign) in [1.0, -1.0].into_iter().enumerate() {
            let mut x0 = s.x0;
            x0[i] += sign * eps;
            y0[(2 * i + sgn) * N..][..N].copy_from_slice(x0.as_slice());
        }
    }
    let path = sample(&y0, s.cost.tf, &mut sys)
        .map_err(|e| CliError::Failed(format!("{}: Gramian curve: {e}", s.name)))?;
    Ok(path
        .iter()
        .map(|(t, y)| {
            let w = SMatrix::<f64, N, N>::from_column_slice(&y[TRAJ..]);
            let sym = (w + w.transpose()) * 0.5;
            (*t, sym.trace(), sym.symmetric_eigenvalues().min())
        })
        .collect())
}

fn series_of(
    points: &[(f64, SVector<f64, 2>)],
    label: &str,
    color: plotters::style::RGBColor,
) -> Series {
    Series::line(
        label,
        points.iter().map(|(_, x)| (x[0], x[1])).collect(),
        color,
    )
}

/// Rows = states; columns = (a) error with ±3σ, (a') the same on a log scale, (b) true vs
/// estimated.
fn ekf_panels(run: &SimRun, what: &str) -> Vec<Panel> {
    let n = run.x[0].len();
    let mut panels = Vec::new();
    for i in 0..n {
        let err: Vec<(f64, f64)> = run
            .t
            .iter()
            .zip(run.x.iter().zip(&run.x_hat))
            .map(|(t, (x, xh))| (*t, xh[i] - x[i]))
            .collect();
        let up: Vec<(f64, f64)> = run
            .t
            .iter()
            .zip(&run.sigma)
            .map(|(t, s)| (*t, 3.0 * s[i]))
            .collect();
        let down: Vec<(f64, f64)> = up.iter().map(|(t, v)| (*t, -v)).collect();
        let lim = up.iter().chain(&err).map(|q| q.1.abs()).fold(0.0, f64::max) * 1.1;
        panels.push(Panel {
            title: format!("(a) {what}: error in x{}", i + 1),
            x_label: "time t [s]".into(),
            y_label: format!("estimate − true, x{} [m]", i + 1),
            series: vec![
                Series::line("estimate error", err.clone(), PALETTE[0]),
                Series::line("±3σ", up.clone(), PALETTE[1]).dashed(),
                Series::line("", down, PALETTE[1]).dashed(),
            ],
            y_range: Some((-lim, lim)),
            ..Panel::default()
        });
        let log = |v: &[(f64, f64)]| -> Vec<(f64, f64)> {
            v.iter()
                .map(|(t, y)| (*t, y.abs().max(1e-12).log10()))
                .collect()
        };
        panels.push(Panel {
            title: format!("(a') {what}: |error| and 3σ, x{}", i + 1),
            x_label: "time t [s]".into(),
            y_label: format!("log10 of x{} error, 3σ [log10 m]", i + 1),
            series: vec![
                Series::line("|estimate error|", log(&err), PALETTE[0]).width(1),
                Series::line("3σ", log(&up), PALETTE[1]).dashed(),
            ],
            ..Panel::default()
        });
        let truth: Vec<(f64, f64)> = run.t.iter().zip(&run.x).map(|(t, x)| (*t, x[i])).collect();
        let est: Vec<(f64, f64)> = run
            .t
            .iter()
            .zip(&run.x_hat)
            .map(|(t, x)| (*t, x[i]))
            .collect();
        panels.push(Panel {
            title: format!("(b) {what}: x{} true vs estimated", i + 1),
            x_label: "time t [s]".into(),
            y_label: format!("x{} [m]", i + 1),
            series: vec![
                Series::line("true", truth, PALETTE[6]),
                Series::line("EKF estimate", est, PALETTE[2]).dashed(),
            ],
            ..Panel::default()
        });
    }
    panels
}

/// One gain set compared in the figures and tables.
struct Column<const NU: usize> {
    name: String,
    /// File-name tag of its EKF figures.
    tag: &'static str,
    gains: Gains<Const<NU>>,
    /// Where the gains came from, for the report.
    source: String,
}

/// What every column of a scenario yields.
struct Results<const N: usize> {
    eval: Evaluation<Const<N>>,
    /// Control on the estimate, on the true state.
    on_estimate: SimSummary,
    on_truth: SimSummary,
}

fn e3(v: f64) -> String {
    format!("{v:.3e}")
}

fn gains_text<const NU: usize>(g: &Gains<Const<NU>>) -> String {
    let k = g.as_array();
    let f = |row: &SVector<f64, NU>| {
        let v: Vec<String> = row.iter().map(|x| format!("{x:.4}")).collect();
        format!("[{}]", v.join(", "))
    };
    format!(
        "k1 = {}, k2 = {}, k3 = {}, k4 = {}",
        f(&k[0]),
        f(&k[1]),
        f(&k[2]),
        f(&k[3])
    )
}

/// The LQR column, the primary augmented set (`--gains`, else the optimiser, else hand-tuned),
/// and the hand-tuned set when it is not already the primary.
fn columns<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<Const<N>, Const<NU>, Const<M>>,
    given: Option<(Gains<Const<NU>>, String)>,
    hand_tuned: Gains<Const<NU>>,
    hand_tuned_name: &str,
) -> Vec<Column<NU>> {
    let mut cols = vec![Column {
        name: "LQR".into(),
        tag: "LQR",
        gains: Gains::LQR,
        source: "k1 = 0, so S ≡ 0".into(),
    }];
    let hand = Column {
        name: "hand-tuned".into(),
        tag: "handtuned",
        gains: hand_tuned,
        source: format!("hand-tuned (`{hand_tuned_name}`)"),
    };
    let primary = match given {
        Some((gains, source)) => Some(Column {
            name: "augmented (--gains)".into(),
            tag: "optimal",
            gains,
            source,
        }),
        None => {
            let opts = SynthesisOptions::default();
            match optimise_gains(
                &s.lqr,
                &s.model,
                CostWeights::from(&s.cost),
                s.x0,
                &s.optimiser,
                &opts,
                &mut |_| {},
            ) {
                Ok(syn) => Some(Column {
                    name: "optimised".into(),
                    tag: "optimal",
                    gains: syn.gains,
                    source: format!(
                        "from `obsloop::optimiser::optimise_gains` (default options: {}, seed {:#x}; {} starts; J = {:.4} at w = {}, \
                         Theorem 1 {}; Hessian: {})",
                        syn.method.as_str(),
                        opts.seed,
                        syn.starts.len(),
                        syn.optimum.j,
                        syn.weights.w,
                        if syn.theorem1_ok { "holds" } else { "violated" },
                        syn.hessian.curvature.as_str()
                    ),
                }),
                Err(e) => {
                    eprintln!(
                        "obsloop reproduce: {}: optimiser failed ({e}); using the hand-tuned gains",
                        s.name
                    );
                    None
                }
            }
        }
    };
    match primary {
        Some(p) => {
            let same = p.gains == hand.gains;
            cols.push(p);
            if !same {
                cols.push(hand);
            }
        }
        None => cols.push(Column {
            tag: "optimal",
            ..hand
        }),
    }
    cols
}

fn results<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<Const<N>, Const<NU>, Const<M>>,
    cols: &[Column<NU>],
    seed: u64,
) -> Result<Vec<(Results<N>, SimRun, SimRun)>, CliError> {
    let mut eval = scenario_evaluator(s);
    let mut out = Vec::new();
    for c in cols {
        let ev = eval
            .evaluate(&c.gains)
            .map_err(|e| CliError::Failed(format!("{}: cost of {}: {e}", s.name, c.name)))?;
        let run = |use_estimate| {
            let opts = SimOptions {
                seed,
                use_estimate,
                ..SimOptions::default()
            };
            simulate(s, c.gains, &opts).map_err(|e| CliError::Failed(e.to_string()))
        };
        let (a, b) = (run(true)?, run(false)?);
        out.push((
            Results {
                eval: ev,
                on_estimate: a.summary.clone(),
                on_truth: b.summary.clone(),
            },
            a,
            b,
        ));
    }
    Ok(out)
}

/// The comparison table of one scenario, one column per gain set.
fn table<const N: usize, const NU: usize>(cols: &[Column<NU>], res: &[Results<N>]) -> String {
    type Cell<const N: usize> = fn(&Results<N>) -> String;
    let rows: [(&str, Cell<N>); 13] = [
        (
            "J (eq. ModCost: ∫ l1 − w·l2 dt, scenario w, DOP853)",
            |r| format!("{:.4}", r.eval.j),
        ),
        ("Gramian trace (eq. EmpObsGram, over [0, t_f])", |r| {
            e3(r.eval.gramian.trace)
        }),
        ("Gramian λ_min", |r| e3(r.eval.gramian.min_eig)),
        ("Theorem 1 margin min_t (l1 − w·l2)", |r| {
            e3(r.eval.theorem1_margin)
        }),
        ("EKF prior error ‖x̂0 − x0‖", |r| {
            e3(r.on_estimate.estimate_error_initial)
        }),
        (
            "control on estimate: EKF RMS ‖x̂ − x‖, last 20 %",
            |r| e3(r.on_estimate.estimate_error_rms_last20),
        ),
        ("control on estimate: prior error / RMS last 20 %", |r| {
            format!(
                "{:.1}",
                r.on_estimate.estimate_error_initial / r.on_estimate.estimate_error_rms_last20
            )
        }),
        ("control on estimate: fraction inside 3σ", |r| {
            format!("{:.3}", r.on_estimate.inside_3sigma_fraction)
        }),
        ("control on estimate: ∫ l1 dt of the sampled loop", |r| {
            format!("{:.4}", r.on_estimate.j)
        }),
        ("control on estimate: final ‖x‖", |r| {
            e3(r.on_estimate
                .state_final
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt())
        }),
        (
            "control on true state: EKF RMS ‖x̂ − x‖, last 20 %",
            |r| e3(r.on_truth.estimate_error_rms_last20),
        ),
        ("control on true state: prior error / RMS last 20 %", |r| {
            format!(
                "{:.1}",
                r.on_truth.estimate_error_initial / r.on_truth.estimate_error_rms_last20
            )
        }),
        ("control on true state: fraction inside 3σ", |r| {
            format!("{:.3}", r.on_truth.inside_3sigma_fraction)
        }),
    ];
    let mut t = String::from("| quantity |");
    for c in cols {
        let _ = write!(t, " {} |", c.name);
    }
    t.push_str("\n|---|");
    for _ in cols {
        t.push_str("---:|");
    }
    t.push('\n');
    for (name, cell) in rows {
        let _ = write!(t, "| {name} |");
        for r in res {
            let _ = write!(t, " {} |", cell(r));
        }
        t.push('\n');
    }
    t
}

/// Line styles per column: LQR solid black, primary dashed blue, hand-tuned dashed orange.
fn style(i: usize) -> (plotters::style::RGBColor, bool) {
    [(PALETTE[6], false), (PALETTE[0], true), (PALETTE[1], true)][i.min(2)]
}

/// Fig. ObsTrajs: `traj_holonomic.png`, the closed loop from `[±4, ±4]` for every column.
fn fig_trajectories(
    h: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    cols: &[Column<2>],
    dir: &Path,
) -> Result<(), CliError> {
    let starts = [[4.0, 4.0], [-4.0, 4.0], [-4.0, -4.0], [4.0, -4.0]];
    let mut traj = Vec::new();
    for (ci, c) in cols.iter().enumerate() {
        let (color, dashed) = style(ci);
        for (si, x0) in starts.iter().enumerate() {
            let path = trajectory(h, &c.gains, SVector::<f64, 2>::from(*x0))?;
            let s = series_of(&path, if si == 0 { &c.name } else { "" }, color);
            traj.push(if dashed { s.dashed().mark_start() } else { s });
        }
    }
    draw(
        &dir.join("traj_holonomic.png"),
        (900, 860),
        (1, 1),
        &[Panel {
            title: "Holonomic vehicle, bearing y = x2/x1: trajectories from [±4, ±4]".into(),
            x_label: "x1 [m]".into(),
            y_label: "x2 [m]".into(),
            series: traj,
            equal_aspect: true,
            ..Panel::default()
        }],
    )
    .map_err(CliError::Failed)
}

/// Fig. ObsCtrls: `controls_holonomic.png`, `u(t)` from the scenario's `x0`.
fn fig_controls(
    h: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    cols: &[Column<2>],
    dir: &Path,
) -> Result<(), CliError> {
    let x0 = h.x0;
    let mut ctrl: [Vec<Series>; 2] = [Vec::new(), Vec::new()];
    for (ci, c) in cols.iter().enumerate() {
        let (color, dashed) = style(ci);
        let path = trajectory(h, &c.gains, x0)?;
        for (i, panel) in ctrl.iter_mut().enumerate() {
            let pts = path
                .iter()
                .map(|(t, x)| (*t, tv_opt_ctrl(&h.lqr, c.gains.as_array(), x)[i]))
                .collect();
            let s = Series::line(format!("u{} {}", i + 1, c.name), pts, color);
            panel.push(if dashed { s.dashed().width(3) } else { s });
        }
    }
    let [c1, c2] = ctrl;
    let ctrl_panel = |i: usize, series: Vec<Series>| Panel {
        title: format!(
            "u{i} from x0 = [{}, {}]: LQR solid, augmented dashed",
            x0[0], x0[1]
        ),
        x_label: "time t [s]".into(),
        y_label: format!("u{i} [m/s]"),
        series,
        ..Panel::default()
    };
    draw(
        &dir.join("controls_holonomic.png"),
        (1000, 900),
        (2, 1),
        &[ctrl_panel(1, c1), ctrl_panel(2, c2)],
    )
    .map_err(CliError::Failed)
}

/// Figs. estimate_optimal / estimate_LQR (and the hand-tuned set), both feedback modes:
/// `estimate_<tag>[_true_state].png`. Returns the report's markdown for them.
fn fig_ekf<const N: usize>(
    cols: &[Column<2>],
    res: &[(Results<N>, SimRun, SimRun)],
    dir: &Path,
) -> Result<String, CliError> {
    let mut md = String::new();
    for (c, (_, on_est, on_truth)) in cols.iter().zip(res) {
        for (run, suffix, mode) in [
            (on_est, "", "control on estimate"),
            (on_truth, "_true_state", "control on true state"),
        ] {
            let file = format!("estimate_{}{suffix}.png", c.tag);
            draw(
                &dir.join(&file),
                (1950, 1000),
                (2, 3),
                &ekf_panels(run, &format!("{}, {mode}", c.name)),
            )
            .map_err(CliError::Failed)?;
            let _ = write!(
                md,
                "**{}, {mode}:**\n\n![{} {mode}]({file})\n\n",
                c.name, c.name
            );
        }
    }
    Ok(md)
}

/// `consensus.png`: the agents' states and `λ_min` of the Gramian accumulated up to `t`.
/// Returns the report's check of the curve's end against the cost module's Gramian.
fn fig_consensus<const NU: usize, const M: usize>(
    cs: &SizedScenario<Const<3>, Const<NU>, Const<M>>,
    cols: &[Column<NU>],
    res: &[Results<3>],
    dir: &Path,
) -> Result<String, CliError> {
    let mut traj = Vec::new();
    let mut gram = Vec::new();
    let mut check = String::new();
    for (ci, c) in cols.iter().enumerate() {
        let (color, dashed) = style(ci);
        let path = trajectory(cs, &c.gains, cs.x0)?;
        for i in 0..3 {
            let s = Series::line(
                format!("x{} {}", i + 1, c.name),
                path.iter().map(|(t, x)| (*t, x[i])).collect(),
                PALETTE[i],
            );
            traj.push(match ci {
                0 => s,
                1 => s.dashed(),
                _ => s.dashed().width(1),
            });
        }
        let curve = gramian_curve(cs, &c.gains)?;
        let last = *curve.last().expect("non-empty");
        let _ = write!(
            check,
            "{}: {} (cost module: {}); ",
            c.name,
            e3(last.2),
            e3(res[ci].eval.gramian.min_eig)
        );
        let s = Series::line(
            c.name.clone(),
            curve
                .iter()
                .skip(1)
                .map(|(t, _, l)| (*t, l.max(1e-300).log10()))
                .collect(),
            color,
        );
        gram.push(if dashed { s.dashed() } else { s });
    }
    draw(
        &dir.join("consensus.png"),
        (1400, 600),
        (1, 2),
        &[
            Panel {
                title: "Consensus, 3 agents: states (LQR solid, augmented dashed)".into(),
                x_label: "time t [s]".into(),
                y_label: "agent state x_i [-]".into(),
                series: traj,
                ..Panel::default()
            },
            Panel {
                title: "Smallest eigenvalue of the empirical Gramian W(0, t)".into(),
                x_label: "time t [s]".into(),
                y_label: "log10 λ_min(W)".into(),
                series: gram,
                ..Panel::default()
            },
        ],
    )
    .map_err(CliError::Failed)?;
    Ok(check)
}

/// The report's list of gain sets.
fn sources<const NU: usize>(cols: &[Column<NU>]) -> String {
    let mut t = String::new();
    for c in cols {
        let _ = writeln!(
            t,
            "- **{}**: {} — {}",
            c.name,
            gains_text(&c.gains),
            c.source
        );
    }
    t
}

/// Everything `report.md` shows beyond the scenarios' settings.
struct Report<'a> {
    cols: &'a [Column<2>],
    res: &'a [Results<2>],
    ekf_md: String,
    c_cols: &'a [Column<1>],
    c_res: &'a [Results<3>],
    c_check: String,
}

/// `report.md`: both scenarios' gain sets, tables and figures.
fn report_md(
    args: &Args,
    h: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    r: &Report<'_>,
) -> String {
    let mut md = String::new();
    let _ = write!(
        md,
        "# obsloop reproduce: section 5 of the paper\n\n\
         Generated by `obsloop reproduce --out {out}{gflag}` (seed {seed}).\n\n\
         ## Holonomic vehicle, y = x2/x1\n\n\
         Gain sets:\n\n{src}\n\
         Without `--gains` the optimiser result is the primary augmented set; the hand-tuned set is shown next to it \
         because it was chosen for what the EKF needs (fast convergence and 3σ consistency over several seeds), \
         while the optimiser minimises the paper's J.\n\n\
         EKF settings (paper): x̂0 = {scale}·x0, P0 = I, sample period {dt} s, measurement noise σ = {sigma}, \
         horizon {tf} s, cost weights w = {w}, α = {alpha}. Loop order: plant → sensor → EKF (predict with u_(k−1), \
         update with y_k) → controller.\n\n\
         {tab}\n\
         ### Trajectories (Fig. ObsTrajs)\n\n![trajectories](traj_holonomic.png)\n\n\
         LQR (solid) drives every start straight along its bearing ray, where the range is unobservable; the augmented \
         controls (dashed, dot = start) leave the ray and return to the origin.\n\n\
         ### Controls (Fig. ObsCtrls)\n\n![controls](controls_holonomic.png)\n\n\
         ### EKF (Figs. estimate_optimal, estimate_LQR)\n\n\
         Each figure: (a) estimate error with ±3σ, (a') the same on a log scale, (b) true vs estimated state. With LQR \
         and the controller on the estimate, the range error along the ray is never corrected: the loop steers the \
         *estimate* to the origin, and passing near x1 = 0 the bearing becomes ill conditioned and can throw the filter \
         off entirely. With LQR on the true state the filter stays consistent but its σ along the ray never shrinks.\n\n\
         {ekf}\
         ## Consensus, 3 agents, y = [x2/x1, x3/x1]\n\n\
         Gain sets:\n\n{csrc}\n\
         {ctab}\n![consensus](consensus.png)\n\n\
         λ_min at t_f of the figure's curve (integrated from sample to sample) against the cost module's value \
         (one integration over [0, t_f]), both DOP853: {ccheck}\n\n\
         Under LQR the closed-loop Gramian is singular (λ_min at rounding level): any linear feedback maps x0 → c·x0 \
         to c·x(t), which leaves the ratios unchanged. The EKF nevertheless converges under LQR here, unlike for \
         the holonomic vehicle: it treats u as a known input, so its error evolves by the open-loop A (A ≠ 0), not by \
         the closed loop, and the common-mode error that A leaves is visible in the ratios. For the holonomic \
         vehicle A = 0, the error along the ray stays on the ray, and both notions agree.\n",
        out = args.out.display(),
        gflag = args
            .gains
            .as_ref()
            .map(|g| format!(" --gains {g}"))
            .unwrap_or_default(),
        seed = args.seed,
        src = sources(r.cols),
        scale = h.ekf.x_hat0_scale,
        dt = h.ekf.sample_period,
        sigma = h.noise_std[0],
        tf = h.cost.tf,
        w = h.cost.w,
        alpha = h.cost.alpha,
        tab = table(r.cols, r.res),
        ekf = r.ekf_md,
        csrc = sources(r.c_cols),
        ctab = table(r.c_cols, r.c_res),
        ccheck = r.c_check,
    );
    md
}

pub fn main(args: Args) -> Result<(), CliError> {
    std::fs::create_dir_all(&args.out)
        .map_err(|e| CliError::Input(format!("--out {}: {e}", args.out.display())))?;
    let dir = args.out.as_path();
    let fail = |e: String| CliError::Failed(e);

    let h: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic")?)?;
    let given = match &args.gains {
        Some(path) => Some((
            gains_for(
                Const::<2>,
                &read_gains_file(path)?,
                &format!("--gains {path}"),
            )?,
            format!("from `{path}`"),
        )),
        None => None,
    };
    let hand = Gains::new(HOLONOMIC_HAND_TUNED).map_err(|e| fail(e.to_string()))?;
    let cols = columns(&h, given, hand, "obsloop::sim::HOLONOMIC_HAND_TUNED");
    let res = results(&h, &cols, args.seed)?;
    fig_trajectories(&h, &cols, dir)?;
    fig_controls(&h, &cols, dir)?;
    let ekf_md = fig_ekf(&cols, &res, dir)?;

    let cs: SizedScenario<Const<3>, Const<1>, Const<2>> =
        SizedScenario::fixed(&Scenario::load("consensus")?)?;
    let c_hand = Gains::new(CONSENSUS_HAND_TUNED).map_err(|e| fail(e.to_string()))?;
    let c_cols = columns(
        &cs,
        None,
        c_hand,
        "CONSENSUS_HAND_TUNED in src/cli/reproduce.rs",
    );
    let c_res: Vec<Results<3>> = results(&cs, &c_cols, args.seed)?
        .into_iter()
        .map(|r| r.0)
        .collect();
    let c_check = fig_consensus(&cs, &c_cols, &c_res, dir)?;

    let res: Vec<Results<2>> = res.into_iter().map(|r| r.0).collect();
    let md = report_md(
        &args,
        &h,
        &Report {
            cols: &cols,
            res: &res,
            ekf_md,
            c_cols: &c_cols,
            c_res: &c_res,
            c_check,
        },
    );
    let report = dir.join("report.md");
    std::fs::write(&report, md).map_err(|e| fail(format!("{}: {e}", report.display())))?;
    println!("wrote {} (figures in {})", report.display(), dir.display());
    Ok(())
}
