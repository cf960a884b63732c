//! The results of `obsloop evaluate` and `obsloop optimise` as JSON values, computed here in the
//! library so the command line and the Python package (`python/`) return the same numbers from
//! the same code: the commands only print them, the package converts them to Python objects.

use nalgebra::{Dim, Matrix, RawStorage};
use serde_json::{Value, json};

use crate::Error;
use crate::admission::RateBounds;
use crate::controller::tv_opt_ctrl;
use crate::cost::{
    CostWeights, Evaluation, Gramian, Measures, Objective, ObjectiveReport, objective_report,
    scenario_evaluator,
};
use crate::gains::{GAIN_NAMES, GainsTable};
use crate::optimiser::{
    Progress, SolverKind, Synthesis, SynthesisError, SynthesisOptions, available_threads,
    optimise_scenario,
};
use crate::scenario::{Scenario, SizedScenario, WithDims, validate_rate};
use crate::sensitivity::gradient;

/// `--x0-set FILE` and `--aggregate` of `evaluate` and `optimise`, applied to `sc` (the file's
/// `aggregate` first, the flag over it).
pub fn apply_x0_set(
    sc: &mut Scenario,
    file: Option<&str>,
    aggregate: Option<&str>,
) -> Result<(), Error> {
    if let Some(path) = file {
        sc.set_x0_set_file(path)
            .map_err(|e| Error::Input(format!("--x0-set {e}")))?;
    }
    if let Some(a) = aggregate {
        sc.set_aggregate("--aggregate", a)
            .map_err(|e| Error::Input(e.to_string()))?;
    }
    Ok(())
}

/// `--rate-hz` of `evaluate` and `optimise`, or the scenario's `[runtime] rate_hz` (the rate
/// `obsloop run` defaults to), checked as `run` checks it.
pub fn rate_hz(arg: Option<f64>, sc: &Scenario) -> Result<f64, Error> {
    let r = arg.unwrap_or(sc.runtime.rate_hz);
    validate_rate("--rate-hz", r).map_err(|e| Error::Input(e.to_string()))?;
    Ok(r)
}

/// The sampled-data bound as JSON: `rate_hz`, `k1_max` per input, `refused` (null: admitted).
pub fn bound_json(rb: &RateBounds) -> Value {
    json!({ "rate_hz": rb.rate_hz, "k1_max": rb.k1_max, "refused": rb.refused })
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
    type Output = Result<Value, Error>;
    fn run<N: nalgebra::Dim, NU: crate::dims::InputDim, M: nalgebra::Dim>(
        self,
        f: &SizedScenario<N, NU, M>,
    ) -> Self::Output
    where
        nalgebra::DefaultAllocator: crate::dims::Alloc<N, NU, M>,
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
            crate::ode::Tolerances::DEFAULT,
        )
        .map_err(|e| Error::Failed(format!("integration failed: {e}")))?;
        let ev: Evaluation<N> = scenario_evaluator(s)
            .evaluate(&s.gains)
            .map_err(|e| Error::Failed(format!("integration failed: {e}")))?;
        let u0 = tv_opt_ctrl(&s.lqr, s.gains.as_array(), &s.x0);
        let grad = gradient(s, &s.gains)
            .map_err(|e| Error::Failed(format!("sensitivity integration failed: {e}")))?;
        let d = &grad.dj_dk;
        let g = &ev.gramian;
        let (bound, _) = RateBounds::of(s, self.1, &s.gains);
        let set = robust_json(
            s,
            CostWeights::from(&s.cost),
            s.gains.as_array(),
            crate::ode::Tolerances::DEFAULT,
            available_threads(),
        )?;
        let mut out = json!({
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
        });
        if let Some(set) = set {
            out["x0_set"] = set;
        }
        Ok(out)
    }
}

/// The `x0_set` block of `evaluate` and `optimise` when the scenario has an initial-state set
/// (`None` otherwise): the aggregate `J` and its gradient at gains `k`, and the spread over the
/// starts — per start (columns in set order) its state, `J`, `λ_min(W)`, Theorem 1 margin and
/// weight in the aggregate, and their minimum, mean and maximum.
pub fn robust_json<N: Dim, NU: crate::dims::InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    weights: CostWeights,
    k: &crate::gains::GainRows<f64, NU>,
    tol: crate::ode::Tolerances,
    threads: usize,
) -> Result<Option<Value>, Error>
where
    nalgebra::DefaultAllocator: crate::dims::Alloc<N, NU, M>,
{
    let Some((states, aggregate)) = crate::robust::scenario_set(s) else {
        return Ok(None);
    };
    let mut template = crate::sensitivity::scenario_sensitivity(s);
    template.weights = weights;
    template.tol = tol;
    template.method = s.optimiser.gradient;
    let r = crate::robust::RobustSet::new(states, aggregate, threads)
        .gradient(&template, k)
        .map_err(|e| Error::Failed(format!("integration failed on the x0 set: {e}")))?;
    let col = |f: &dyn Fn(&crate::sensitivity::Gradient<N, NU>) -> f64| -> Vec<f64> {
        r.per_start.iter().map(f).collect()
    };
    let j = col(&|g| g.evaluation.j);
    let min_eig = col(&|g| g.evaluation.gramian.min_eig);
    let margin = col(&|g| g.evaluation.theorem1_margin);
    let d = &r.total.dj_dk;
    Ok(Some(json!({
        "aggregate": aggregate.to_string(),
        "count": j.len(),
        "j": r.total.evaluation.j,
        "gradient": { "k1": d[0].as_slice(), "k2": d[1].as_slice(), "k3": d[2].as_slice(), "k4": d[3].as_slice() },
        "j_spread": spread(&j),
        "min_eig_spread": spread(&min_eig),
        "theorem1_margin_spread": spread(&margin),
        "theorem1_violated": margin.iter().any(|m| *m <= 0.0),
        "per_start": {
            "x0": s.cost.x0_set.clone().unwrap_or_default(),
            "j": j,
            "min_eig": min_eig,
            "theorem1_margin": margin,
            "weight": r.weights,
        },
    })))
}

/// `{min, mean, max}` of `v` (not empty).
fn spread(v: &[f64]) -> Value {
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    json!({ "min": min, "mean": v.iter().sum::<f64>() / v.len() as f64, "max": max })
}

/// `obsloop evaluate --json`: the LQR solution, `u(x0)`, `J` and its gradient, the empirical
/// observability Gramian and its measures, the sampled-data bound at `rate_hz` and the
/// Theorem 1 margin of the scenario's gains (under `objective` instead of the scenario's).
pub fn evaluate(sc: &Scenario, objective: Option<Objective>, rate_hz: f64) -> Result<Value, Error> {
    sc.with_dims(Evaluate(objective, rate_hz))?
}

/// What `obsloop optimise` takes beyond the scenario (its flags; `None`: the scenario's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OptimiseRequest {
    /// The minimiser (`--method`).
    pub method: SolverKind,
    /// Perturbed starts beyond the first (`--restarts`).
    pub restarts: Option<usize>,
    /// Iteration limit of each start (`--max-iterations`).
    pub max_iterations: Option<usize>,
    /// Seed of the perturbed starts (`--seed`).
    pub seed: u64,
    /// Threads the starts run on (`--threads`; `None`: every core).
    pub threads: Option<usize>,
    /// The Gramian measure `J` rewards (`--objective`).
    pub objective: Option<Objective>,
    /// Whether the result's Hessian is checked ([`SynthesisOptions::hessian`]).
    pub hessian: bool,
    /// The loop rate whose sampled-data bound clips the `k1` box (see [`rate_hz`]).
    pub rate_hz: f64,
}

impl OptimiseRequest {
    /// The command's defaults at `rate_hz`.
    pub fn at_rate(rate_hz: f64) -> Self {
        Self {
            method: SolverKind::ProjectedBfgs,
            restarts: None,
            max_iterations: None,
            seed: SynthesisOptions::default().seed,
            threads: None,
            objective: None,
            hessian: true,
            rate_hz,
        }
    }
}

struct Optimise<'a> {
    req: &'a OptimiseRequest,
    on_progress: &'a mut dyn FnMut(&Progress),
}

fn gramian_json<N: nalgebra::Dim>(g: &Gramian<N>) -> Value
where
    nalgebra::DefaultAllocator:
        nalgebra::allocator::Allocator<N, N> + nalgebra::allocator::Allocator<N>,
{
    json!({ "trace": g.trace, "min_eig": g.min_eig, "max_eig": g.max_eig, "det": g.det })
}

fn table_json(t: &GainsTable) -> Value {
    json!({ "k1": t.k1, "k2": t.k2, "k3": t.k3, "k4": t.k4 })
}

fn report<N: nalgebra::Dim, NU: crate::dims::InputDim, M: nalgebra::Dim>(
    s: &SizedScenario<N, NU, M>,
    r: &Synthesis<N, NU>,
    measures: [&ObjectiveReport; 2],
    elapsed: f64,
    threads: usize,
) -> Value
where
    nalgebra::DefaultAllocator: crate::dims::Alloc<N, NU, M>,
{
    let name = |&(j, i): &(usize, usize)| format!("{}[{i}]", GAIN_NAMES[j]);
    let finite = |v: f64| if v.is_finite() { json!(v) } else { json!(null) };
    json!({
        "scenario": s.name,
        "method": r.method.as_str(),
        "threads": threads,
        "k": table_json(&r.gains.to_table()),
        "j": r.optimum.j,
        "j_lqr": r.lqr.j,
        "objective": r.weights.objective.as_str(),
        "measures_opt": objective_report_json(measures[0]),
        "measures_lqr": objective_report_json(measures[1]),
        "gramian_opt": gramian_json(&r.optimum.gramian),
        "gramian_lqr": gramian_json(&r.lqr.gramian),
        "gradient": r.gradient.iter().map(|row| row.as_slice().to_vec()).collect::<Vec<_>>(),
        "projected_gradient": r.projected_gradient,
        "termination": r.termination.as_str(),
        "iterations": r.iterations,
        "evaluations": r.evaluations,
        "hessian_min_eig": finite(r.hessian.min_eig),
        "hessian_max_eig": finite(r.hessian.max_eig),
        "hessian_curvature": r.hessian.curvature.as_str(),
        "hessian_free": r.hessian.free.iter().map(name).collect::<Vec<_>>(),
        "hessian_inert": r.hessian.inert.iter().map(name).collect::<Vec<_>>(),
        "w": r.weights.w,
        "alpha": r.weights.alpha,
        "w_initial": s.cost.w,
        "weight_halvings": r.weight_halvings,
        "theorem1_ok": r.theorem1_ok,
        "theorem1_margin": r.optimum.theorem1_margin,
        "x_final": r.optimum.x_final.as_slice(),
        "starts": r.starts.iter().map(|o| json!({
            "start": o.start, "j": o.j, "iterations": o.iterations, "termination": o.termination.as_str(),
        })).collect::<Vec<_>>(),
        "elapsed_s": elapsed,
    })
}

impl WithDims for Optimise<'_> {
    type Output = Result<(Value, GainsTable), Error>;
    fn run<N: nalgebra::Dim, NU: crate::dims::InputDim, M: nalgebra::Dim>(
        self,
        f: &SizedScenario<N, NU, M>,
    ) -> Self::Output
    where
        nalgebra::DefaultAllocator: crate::dims::Alloc<N, NU, M>,
    {
        let req = self.req;
        // The box within the loop's sampled-data bound: no result the run would refuse.
        let mut s = crate::admission::clipped_to_rate(f, req.rate_hz);
        if let Some(o) = req.objective {
            s.cost.objective = o;
        }
        if let Some(r) = req.restarts {
            s.optimiser.restarts = r;
        }
        if let Some(m) = req.max_iterations {
            if m == 0 {
                return Err(Error::Input("--max-iterations: must be at least 1".into()));
            }
            s.optimiser.max_iterations = m;
        }
        if req.threads == Some(0) {
            return Err(Error::Input("--threads: must be at least 1".into()));
        }
        let defaults = SynthesisOptions::default();
        let opts = SynthesisOptions {
            method: req.method,
            seed: req.seed,
            threads: req.threads.unwrap_or(defaults.threads),
            hessian: req.hessian,
            ..defaults
        };
        let t0 = std::time::Instant::now();
        let r = optimise_scenario(&s, &opts, self.on_progress).map_err(|e| match e {
            SynthesisError::StartOutside { .. } | SynthesisError::Gains(_) => {
                Error::Input(format!("scenario: {e}"))
            }
            SynthesisError::Integration { .. } | SynthesisError::NonFiniteEstimate => {
                Error::Failed(e.to_string())
            }
        })?;
        let elapsed = t0.elapsed().as_secs_f64();
        let all = |g| {
            objective_report(&s.lqr, &s.model, r.weights, s.x0.clone(), g, opts.tol)
                .map_err(|e| Error::Failed(format!("integration failed: {e}")))
        };
        let (m_opt, m_lqr) = (all(&r.gains)?, all(&crate::gains::Gains::lqr(s.lqr.p()))?);
        let mut v = report(&s, &r, [&m_opt, &m_lqr], elapsed, opts.threads);
        if let Some(set) = robust_json(&s, r.weights, r.gains.as_array(), opts.tol, opts.threads)? {
            v["x0_set"] = set;
        }
        let (bound, _) = RateBounds::of(&s, req.rate_hz, &r.gains);
        v["sampled_bound"] = bound_json(&bound);
        v["k1_box"] = json!(s.optimiser.bounds[0]);
        Ok((v, r.gains.to_table()))
    }
}

/// `obsloop optimise --json` and the optimised gains: minimises `J` over the scenario's
/// `[optimiser]` box clipped to the sampled-data bound at `req.rate_hz`; `on_progress` sees every
/// iteration (the command's progress bar).
pub fn optimise(
    sc: &Scenario,
    req: &OptimiseRequest,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<(Value, GainsTable), Error> {
    sc.with_dims(Optimise { req, on_progress })?
}
