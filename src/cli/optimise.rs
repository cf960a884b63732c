//! `obsloop optimise`: synthesise the gains `k1…k4` by minimising `J` (eq. `ModCost`) over the
//! scenario's `[optimiser]` box with forward-sensitivity gradients, and compare with LQR.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use serde_json::Value;

use obsloop::cost::Objective;
use obsloop::gains::{GAIN_NAMES, GainsTable};
use obsloop::optimiser::{Progress, SolverKind, SynthesisOptions};
use obsloop::report::{OptimiseRequest, rate_hz};
use obsloop::scenario::Scenario;

use super::evaluate::{print_bound, print_measures};
use super::{CliError, print_json};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A built-in scenario's name or a scenario TOML file's path.
    #[arg(long, default_value = "holonomic", help = obsloop::scenario::scenario_help())]
    pub scenario: String,
    /// Print one JSON object instead of a table (and no progress bar).
    #[arg(long)]
    pub json: bool,
    /// Write the optimised gains as a `[gains]` table to this TOML file (usable as a scenario's
    /// gains and by `obsloop gains push`).
    #[arg(long, value_name = "GAINS.toml")]
    pub out: Option<PathBuf>,
    /// Solver: `bfgs` (projected quasi-Newton) or `pg` (projected gradient).
    #[arg(long, value_parser = super::named::<SolverKind>(), default_value = "bfgs")]
    pub method: SolverKind,
    /// Perturbed starts beyond `[optimiser] start` (default: the scenario's `restarts`).
    #[arg(long)]
    pub restarts: Option<usize>,
    /// Iteration limit per start (default: the scenario's `max_iterations`).
    #[arg(long)]
    pub max_iterations: Option<usize>,
    /// Seed of the perturbed starts.
    #[arg(long, default_value_t = SynthesisOptions::default().seed)]
    pub seed: u64,
    /// Most threads the starts run on (default: every core). The gains do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Skip the result's second-order check (the Hessian on the free gains: two gradients per
    /// free gain, most of the time from a few states on); the curvature is then `unchecked`.
    #[arg(long)]
    pub no_hessian: bool,
    /// Observability objective to optimise (default: the scenario's `cost.objective`, else
    /// `trace`, the paper's).
    #[arg(long, value_parser = super::named::<Objective>())]
    pub objective: Option<Objective>,
    /// Loop rate whose sampled-data bound clips the `k1` box and is reported (default: the
    /// scenario's `[runtime] rate_hz`, as `obsloop run` uses).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// A set of initial states to aggregate `J` over instead of `cost.x0` alone: TOML with
    /// `x0_set` (a list of states, or a box/ball table as `[cost] x0_set`) and optionally
    /// `aggregate`; replaces the scenario's `[cost] x0_set`.
    #[arg(long, value_name = "FILE")]
    pub x0_set: Option<String>,
    /// How the per-start `J` of the set are combined: `mean`, `max` (smooth, `max:TEMPERATURE`)
    /// or `cvar:LEVEL` (e.g. `cvar:0.9`; default: the file's, the scenario's, else `mean`).
    #[arg(long)]
    pub aggregate: Option<String>,
    /// Push the result to run RUN_ID on another host, through its `obsloop bridge` (with
    /// `--zenoh`, `--peer`, `--key-file`).
    #[cfg(feature = "zenoh")]
    #[arg(long, value_name = "RUN_ID")]
    pub push: Option<String>,
    #[cfg(feature = "zenoh")]
    #[command(flatten)]
    pub remote: super::bridge::RemotePushArgs,
}

/// Refuses an `--out` whose directory does not exist before any work is done.
fn check_out(path: &Path) -> Result<(), CliError> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(CliError::Input(format!(
            "--out {}: directory {} does not exist",
            path.display(),
            dir.display()
        )));
    }
    if path.is_dir() {
        return Err(CliError::Input(format!(
            "--out {}: is a directory",
            path.display()
        )));
    }
    Ok(())
}

/// Writes the `[gains]` file through a temporary file and a rename, so a failure never leaves a
/// half-written gain set behind.
fn write_gains(path: &Path, gains: &GainsTable, v: &Value) -> Result<(), CliError> {
    #[derive(serde::Serialize)]
    struct GainFile<'a> {
        gains: &'a GainsTable,
    }
    let body = toml::to_string(&GainFile { gains })
        .map_err(|e| CliError::Failed(format!("--out: {e}")))?;
    let text = format!(
        "# obsloop optimise --scenario {}: J = {} (J_lqr = {}), w = {}, alpha = {}\n{body}",
        v["scenario"].as_str().unwrap_or(""),
        v["j"],
        v["j_lqr"],
        v["w"],
        v["alpha"],
    );
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            CliError::Failed(format!("--out {}: {e}", path.display()))
        })
}

pub fn main(args: Args) -> Result<(), CliError> {
    if let Some(p) = &args.out {
        check_out(p)?;
    }
    #[cfg(feature = "zenoh")]
    match &args.push {
        Some(run_id) => drop(args.remote.check(run_id)?),
        None if args.remote.zenoh.is_set() => {
            return Err(CliError::Input("--zenoh: needs --push RUN_ID".into()));
        }
        None => {}
    }
    let mut sc = Scenario::load(&args.scenario)?;
    obsloop::report::apply_x0_set(&mut sc, args.x0_set.as_deref(), args.aggregate.as_deref())?;
    let rate_hz = rate_hz(args.rate_hz, &sc)?;
    let req = OptimiseRequest {
        method: args.method,
        restarts: args.restarts,
        max_iterations: args.max_iterations,
        seed: args.seed,
        threads: args.threads,
        objective: args.objective,
        hessian: !args.no_hessian,
        rate_hz,
    };
    let bar = if args.json || !std::io::stderr().is_terminal() {
        ProgressBar::hidden()
    } else {
        let restarts = args.restarts.unwrap_or(sc.optimiser.restarts);
        let iterations = args.max_iterations.unwrap_or(sc.optimiser.max_iterations);
        let style = ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        ProgressBar::new(((restarts + 1) * iterations) as u64).with_style(style)
    };
    let mut round = 0;
    let mut on_progress = |p: &Progress| {
        if p.round != round {
            round = p.round;
            bar.set_length((p.starts * p.max_iterations) as u64);
        }
        bar.set_position((p.start * p.max_iterations + p.iteration) as u64);
        bar.set_message(format!(
            "start {}/{} w={} J={:.6} best={:.6}",
            p.start + 1,
            p.starts,
            p.w,
            p.f,
            p.best
        ));
    };
    let result = obsloop::report::optimise(&sc, &req, &mut on_progress);
    bar.finish_and_clear();
    let (out, gains) = result?;
    if let Some(p) = &args.out {
        write_gains(p, &gains, &out)?;
    }
    if args.json {
        print_json(&out);
    } else {
        print_table(&out, args.out.as_deref());
    }
    #[cfg(feature = "zenoh")]
    if let Some(run_id) = &args.push {
        let k = [&gains.k1, &gains.k2, &gains.k3, &gains.k4].map(|l| l.to_vec());
        args.remote.push(run_id, k, None, 5.0)?;
    }
    Ok(())
}

fn print_table(v: &Value, out: Option<&Path>) {
    let num = |x: &Value| {
        x.as_f64()
            .map_or_else(|| x.to_string(), |f| format!("{f:.6e}"))
    };
    let list = |x: &Value| match x {
        Value::Array(a) => format!("[{}]", a.iter().map(num).collect::<Vec<_>>().join(", ")),
        other => other.to_string(),
    };
    println!(
        "scenario {} ({}, {})",
        v["scenario"].as_str().unwrap_or(""),
        v["method"].as_str().unwrap_or(""),
        v["termination"].as_str().unwrap_or("")
    );
    for k in GAIN_NAMES {
        println!("{k:<22} {}", list(&v["k"][k]));
    }
    println!(
        "{:<22} {}   (J_lqr {})",
        "j",
        num(&v["j"]),
        num(&v["j_lqr"])
    );
    for (label, key) in [
        ("gramian_opt", "gramian_opt"),
        ("gramian_lqr", "gramian_lqr"),
    ] {
        println!(
            "{label:<22} trace {}  min_eig {}",
            num(&v[key]["trace"]),
            num(&v[key]["min_eig"])
        );
    }
    println!(
        "{:<22} {} ({}; free {}; inert {})",
        "hessian_min_eig",
        num(&v["hessian_min_eig"]),
        v["hessian_curvature"].as_str().unwrap_or(""),
        v["hessian_free"],
        v["hessian_inert"]
    );
    println!(
        "{:<22} {}  alpha {}  (w was {}, halved {} times)",
        "w",
        num(&v["w"]),
        num(&v["alpha"]),
        num(&v["w_initial"]),
        v["weight_halvings"]
    );
    print_bound(&v["sampled_bound"]);
    if v["theorem1_ok"].as_bool() == Some(false) {
        println!(
            "  warning: l1 - w*l2 < 0 on the horizon even after lowering w: Theorem 1's condition fails"
        );
    }
    println!(
        "{:<22} {}  ({} evaluations)",
        "iterations", v["iterations"], v["evaluations"]
    );
    print_measures(&v["measures_opt"], v["objective"].as_str().unwrap_or(""));
    println!("LQR:");
    print_measures(&v["measures_lqr"], v["objective"].as_str().unwrap_or(""));
    println!("{:<22} {}", "x_final", list(&v["x_final"]));
    super::evaluate::print_x0_set(&v["x0_set"]);
    println!(
        "{:<22} {:.3} s",
        "elapsed",
        v["elapsed_s"].as_f64().unwrap_or(0.0)
    );
    if let Some(p) = out {
        println!("gains written to {}", p.display());
    }
}
