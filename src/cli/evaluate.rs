//! `obsloop evaluate`: the LQR solution, `u(x0)`, `J`, the empirical observability Gramian and
//! the Theorem 1 margin of a scenario's gains.

use serde_json::Value;

use obsloop::cost::Objective;
use obsloop::report::rate_hz;
use obsloop::scenario::Scenario;

use super::{CliError, print_json};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A built-in scenario's name or a scenario TOML file's path.
    #[arg(long, default_value = "holonomic", help = obsloop::scenario::scenario_help())]
    pub scenario: String,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Observability objective of `J` (default: the scenario's `cost.objective`, else `trace`).
    #[arg(long, value_parser = super::named::<Objective>())]
    pub objective: Option<Objective>,
    /// Loop rate whose sampled-data bound on `k1` is reported (default: the scenario's
    /// `[runtime] rate_hz`, as `obsloop run` uses).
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
}

/// The `sampled_bound` block of [`obsloop::report::bound_json`] as text.
pub fn print_bound(v: &Value) {
    let k1_max: Vec<String> = v["k1_max"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|b| format!("{:.6e}", b.as_f64().unwrap_or(f64::NAN)))
                .collect()
        })
        .unwrap_or_default();
    println!(
        "{:<22} [{}] at {} Hz",
        "k1_max",
        k1_max.join(", "),
        v["rate_hz"].as_f64().unwrap_or(f64::NAN)
    );
    if let Some(reason) = v["refused"].as_str() {
        println!("  refused at this rate: {reason}");
    }
}

pub fn main(args: Args) -> Result<(), CliError> {
    let mut sc = Scenario::load(&args.scenario)?;
    obsloop::report::apply_x0_set(&mut sc, args.x0_set.as_deref(), args.aggregate.as_deref())?;
    let rate = rate_hz(args.rate_hz, &sc)?;
    let out = obsloop::report::evaluate(&sc, args.objective, rate)?;
    if args.json {
        print_json(&out);
    } else {
        print_table(&out);
    }
    Ok(())
}

fn print_table(v: &Value) {
    let line = |k: &str, val: &Value| println!("{k:<22} {}", compact(val));
    println!("scenario {}", v["scenario"].as_str().unwrap_or(""));
    for k in ["p", "k_lqr", "care_residual", "x0", "u_x0", "j"] {
        line(k, &v[k]);
    }
    print_measures(&v["measures"], v["objective"].as_str().unwrap_or(""));
    for k in ["k1", "k2", "k3", "k4"] {
        line(&format!("dJ/d{k}"), &v["gradient"][k]);
    }
    for k in ["trace", "min_eig", "det", "cond", "matrix"] {
        line(&format!("gramian.{k}"), &v["gramian"][k]);
    }
    print_bound(&v["sampled_bound"]);
    line("theorem1_margin", &v["theorem1_margin"]);
    if v["theorem1_violated"].as_bool() == Some(true) {
        println!(
            "  warning: l1 - w*l2 < 0 on the horizon: Theorem 1's condition fails; lower cost.w or raise cost.alpha"
        );
    }
    line("x_final", &v["x_final"]);
    print_x0_set(&v["x0_set"]);
}

/// The `x0_set` block of [`obsloop::report::robust_json`] as text (nothing without a set).
pub fn print_x0_set(v: &Value) {
    if v.is_null() {
        return;
    }
    let num = |x: &Value| {
        x.as_f64()
            .map_or_else(|| x.to_string(), |f| format!("{f:.6e}"))
    };
    println!(
        "x0 set: {} states, aggregate {}: J {}",
        v["count"],
        v["aggregate"].as_str().unwrap_or(""),
        num(&v["j"])
    );
    for (label, key) in [
        ("J", "j_spread"),
        ("lambda_min(W)", "min_eig_spread"),
        ("theorem1_margin", "theorem1_margin_spread"),
    ] {
        let s = &v[key];
        println!(
            "  {label:<20} min {}  mean {}  max {}",
            num(&s["min"]),
            num(&s["mean"]),
            num(&s["max"])
        );
    }
    let p = &v["per_start"];
    println!(
        "  {:>5}  {:<28} {:>13} {:>13} {:>13} {:>9}",
        "start", "x0", "J", "lambda_min", "margin", "weight"
    );
    let empty = Vec::new();
    let x0 = p["x0"].as_array().unwrap_or(&empty);
    for (i, x) in x0.iter().enumerate() {
        println!(
            "  {i:>5}  {:<28} {:>13} {:>13} {:>13} {:>9.3e}",
            compact(x),
            num(&p["j"][i]),
            num(&p["min_eig"][i]),
            num(&p["theorem1_margin"][i]),
            p["weight"][i].as_f64().unwrap_or(f64::NAN)
        );
    }
    if v["theorem1_violated"].as_bool() == Some(true) {
        println!(
            "  warning: l1 - w*l2 < 0 on the horizon from some start: Theorem 1's condition fails there"
        );
    }
}

/// The `measures` block of [`obsloop::report::objective_report_json`] as text.
pub fn print_measures(m: &Value, objective: &str) {
    let num = |x: &Value| {
        x.as_f64()
            .map_or_else(|| "inf".to_string(), |f| format!("{f:.6e}"))
    };
    println!("objective              {objective}");
    let j = &m["j_by_objective"];
    println!(
        "J by objective         trace {}  min_eig {}  log_det {}  inv_trace {}",
        num(&j["trace"]),
        num(&j["min_eig"]),
        num(&j["log_det"]),
        num(&j["inv_trace"])
    );
    for (label, key) in [("W", "gramian"), ("W_alpha", "discounted_gramian")] {
        let g = &m[key];
        println!(
            "{label:<22} trace {}  min_eig {}  log_det {}  tr_inv {}  cond {}",
            num(&g["trace"]),
            num(&g["min_eig"]),
            num(&g["log_det"]),
            num(&g["inv_trace"]),
            num(&g["cond"])
        );
    }
}

fn compact(v: &Value) -> String {
    match v {
        Value::Number(n) => n
            .as_f64()
            .map_or_else(|| n.to_string(), |f| format!("{f:.6e}")),
        Value::Array(a) => format!("[{}]", a.iter().map(compact).collect::<Vec<_>>().join(", ")),
        other => other.to_string(),
    }
}
