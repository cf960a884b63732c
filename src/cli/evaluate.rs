//! `obsloop evaluate`: the LQR solution, `u(x0)`, `J`, the empirical observability Gramian and
//! the Theorem 1 margin of a scenario's gains.

use serde_json::Value;

use obsloop::cost::Objective;
use obsloop::report::rate_hz;
use obsloop::scenario::Scenario;

use super::{CliError, print_json};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Built-in scenario name (holonomic, consensus) or path to a TOML file.
    #[arg(long, default_value = "holonomic")]
    pub scenario: String,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Observability objective of `J` (default: the scenario's `cost.objective`, else `trace`).
    #[arg(long, value_enum)]
    pub objective: Option<Objective>,
    /// Loop rate whose sampled-data bound on `k1` is reported (default: the scenario's
    /// `[runtime] rate_hz`, as `obsloop run` uses).
    #[arg(long)]
    pub rate_hz: Option<f64>,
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
    let sc = Scenario::load(&args.scenario)?;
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
