//! `obsloop evaluate`: the LQR solution, `u(x0)`, `J`, the empirical observability Gramian and
//! the Theorem 1 margin of a scenario's gains.

use nalgebra::{Dim, Matrix, RawStorage};
use serde_json::{Value, json};

use obsloop::admission::RateBounds;
use obsloop::controller::tv_opt_ctrl;
use obsloop::cost::{
    CostWeights, Evaluation, Measures, Objective, ObjectiveReport, objective_report,
    scenario_evaluator,
};
use obsloop::scenario::{Scenario, SizedScenario, WithDims, validate_rate};
use obsloop::sensitivity::gradient;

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

/// `--rate-hz` of `evaluate` and `optimise`, or the scenario's `[runtime] rate_hz` (the rate
/// `obsloop run` defaults to), checked as `run` checks it.
pub fn rate_hz(arg: Option<f64>, sc: &Scenario) -> Result<f64, CliError> {
    let r = arg.unwrap_or(sc.runtime.rate_hz);
    validate_rate("--rate-hz", r).map_err(|e| CliError::Input(e.to_string()))?;
    Ok(r)
}

/// The sampled-data bound as JSON: `rate_hz`, `k1_max` per input, `refused` (null: admitted).
pub fn bound_json(rb: &RateBounds) -> Value {
    json!({ "rate_hz": rb.rate_hz, "k1_max": rb.k1_max, "refused": rb.refused })
}

/// The `sampled_bound` block of [`bound_json`] as text.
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

fn finite_or_null(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { json!(null) }
}

/// [`Measures`] as JSON (`cond` null when infinite).
pub fn measures_json(m: &Measures) -> Value {
    json!({
        "trace": m.trace, "min_eig": m.min_eig, "log_det": m.log_det,
        "inv_trace": finite_or_null(m.inv_trace), "cond": finite_or_null(m.cond),
    })
}

/// `J` under every objective and every measure of both Gramians.
pub fn objective_report_json(r: &ObjectiveReport) -> Value {
    let j: serde_json::Map<String, Value> = Objective::ALL
        .iter()
        .map(|o| (o.as_str().to_string(), json!(r.j_of(*o))))
        .collect();
    json!({
        "j_by_objective": j,
        "gramian": measures_json(&r.gramian),
        "discounted_gramian": measures_json(&r.discounted),
    })
}

/// A matrix as a list of rows, the scenario files' layout.
pub fn rows<R: Dim, C: Dim, S: RawStorage<f64, R, C>>(m: &Matrix<f64, R, C, S>) -> Value {
    Value::from(
        (0..m.nrows())
            .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect::<Vec<_>>())
            .collect::<Vec<_>>(),
    )
}

struct Evaluate(Option<Objective>, f64);

impl WithDims for Evaluate {
    type Output = Result<Value, CliError>;
    fn run<N: nalgebra::Dim, NU: obsloop::dims::InputDim, M: nalgebra::Dim>(
        self,
        f: &SizedScenario<N, NU, M>,
    ) -> Self::Output
    where
        nalgebra::DefaultAllocator: obsloop::dims::Alloc<N, NU, M>,
    {
        let mut s = f.clone();
        if let Some(o) = self.0 {
            s.cost.objective = o;
        }
        let s = &s;
        let all = objective_report(
            &s.lqr,
            &s.model,
            CostWeights::from(&s.cost),
            s.x0.clone(),
            &s.gains,
            obsloop::ode::Tolerances::DEFAULT,
        )
        .map_err(|e| CliError::Failed(format!("integration failed: {e}")))?;
        let ev: Evaluation<N> = scenario_evaluator(s)
            .evaluate(&s.gains)
            .map_err(|e| CliError::Failed(format!("integration failed: {e}")))?;
        let u0 = tv_opt_ctrl(&s.lqr, s.gains.as_array(), &s.x0);
        let grad = gradient(s, &s.gains)
            .map_err(|e| CliError::Failed(format!("sensitivity integration failed: {e}")))?;
        let d = &grad.dj_dk;
        let g = &ev.gramian;
        let (bound, _) = RateBounds::of(s, self.1, &s.gains);
        Ok(json!({
            "scenario": s.name,
            "n": s.lqr.a.nrows(), "p_inputs": s.lqr.b.ncols(), "m": s.noise_std.len(),
            "p": rows(&s.lqr.p),
            "k_lqr": rows(&s.lqr.k),
            "care_residual": s.lqr.care_residual,
            "x0": s.x0.as_slice(),
            "gains": s.gains.to_table(),
            "u_x0": u0.as_slice(),
            "j": ev.j,
            "objective": s.cost.objective.as_str(),
            "measures": objective_report_json(&all),
            "gramian": {
                "trace": g.trace, "min_eig": g.min_eig, "max_eig": g.max_eig,
                "det": g.det, "cond": if g.cond.is_finite() { json!(g.cond) } else { json!(null) },
                "matrix": rows(&g.matrix),
            },
            "gradient": { "k1": d[0].as_slice(), "k2": d[1].as_slice(), "k3": d[2].as_slice(), "k4": d[3].as_slice() },
            "sampled_bound": bound_json(&bound),
            "theorem1_margin": ev.theorem1_margin,
            "theorem1_margin_t": ev.theorem1_margin_t,
            "theorem1_violated": ev.theorem1_violated(),
            "x_final": ev.x_final.as_slice(),
            "integrator": { "method": "DOP853", "steps": ev.stats.steps, "rejected": ev.stats.rejected, "rhs_evals": ev.stats.rhs_evals },
        }))
    }
}

pub fn main(args: Args) -> Result<(), CliError> {
    let sc = Scenario::load(&args.scenario)?;
    let rate = rate_hz(args.rate_hz, &sc)?;
    let out = sc.with_dims(Evaluate(args.objective, rate))??;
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

/// The `measures` block of [`objective_report_json`] as text.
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
