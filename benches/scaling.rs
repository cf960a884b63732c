//! How the cost of each computation grows with the system size, all at run-time (`Dyn`) sizes:
//! `u(x)`, one EKF step, one `J`, one `J` + gradient by the forward sensitivities and by the
//! adjoint, and one single-start optimisation (a fixed budget of `OPT_ITERATIONS` iterations)
//! with the forward gradient and with `gradient = "auto"` (with the result's Hessian check, as
//! `obsloop optimise` runs it, and the search alone, `--no-hessian`), for n = 2, 4, 8, 16, 24, 32, 48
//! states, p = ⌈n/2⌉ inputs and m = ⌊n/2⌋ (at least 1) linear outputs. Prints a table and the
//! observed growth exponent `d log t / d log n` between successive sizes.
//!
//! `cargo bench --bench scaling` (several minutes; `-- --quick` stops at n = 16, `-- --all` also
//! runs the slow forward columns beyond their default sizes, `-- --json` also writes
//! `runs/bench-scaling-<unix seconds>.json`).

use std::hint::black_box;
use std::time::{Duration, Instant};

use nalgebra::{DMatrix, DVector, Dyn};

use obsloop::controller::tv_opt_ctrl_into;
use obsloop::cost::{CostEvaluator, CostWeights, Objective};
use obsloop::ekf::{Ekf, EkfInput, Estimate};
use obsloop::gains::{GainRows, Gains};
use obsloop::measurement::{Linear, Model};
use obsloop::optimiser::{SynthesisOptions, optimise_gains};
use obsloop::plant::Discrete;
use obsloop::rng::SplitMix64;
use obsloop::scenario::Scenario;
use obsloop::sensitivity::{GradientMethod, SensitivityEvaluator};
use obsloop::stage::Stage;
use obsloop::system::{LinearSystem, Lqr};
use serde_json::json;

/// Iterations of the single-start optimisation.
const OPT_ITERATIONS: usize = 10;

/// Mean seconds per call of `f`, over at least `budget` of wall time (and at least one call).
fn time(budget: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let (t0, mut calls) = (Instant::now(), 0u64);
    while calls == 0 || t0.elapsed() < budget {
        f();
        calls += 1;
    }
    t0.elapsed().as_secs_f64() / calls as f64
}

struct Case {
    lqr: Lqr<Dyn, Dyn>,
    model: Model<Dyn, Dyn>,
    sys: LinearSystem,
    x0: DVector<f64>,
    gains: GainRows<f64, Dyn>,
}

/// A chain of `n/2` double integrators (an odd `n` adds one integrator), each input on one
/// velocity, outputs the first `m` positions.
fn case(n: usize) -> Case {
    let (p, m) = (n.div_ceil(2), (n / 2).max(1));
    let mut a = DMatrix::zeros(n, n);
    let mut b = DMatrix::zeros(n, p);
    for i in 0..n / 2 {
        a[(2 * i, 2 * i + 1)] = 1.0;
        a[(2 * i, 2 * (i + 1) % n)] = 0.1;
        b[(2 * i + 1, i)] = 1.0;
    }
    if !n.is_multiple_of(2) {
        b[(n - 1, p - 1)] = 1.0;
    }
    let sys = LinearSystem {
        a,
        b,
        q: DMatrix::identity(n, n),
        r: DMatrix::identity(p, p),
    };
    let mut rng = SplitMix64(n as u64);
    let c = DMatrix::from_fn(m, n, |j, i| {
        if i == 2 * j {
            1.0
        } else {
            0.1 * rng.uniform(-1.0, 1.0)
        }
    });
    let ranges = [(0.2, 0.8), (0.5, 2.0), (-2.0, 2.0), (0.2, 1.2)];
    Case {
        lqr: Lqr::new(&sys, Dyn(n), Dyn(p)).unwrap(),
        model: Model::Linear(Linear { c }),
        x0: DVector::from_fn(n, |i, _| 1.0 + 0.5 * (i % 3) as f64),
        gains: ranges.map(|(lo, hi)| DVector::from_fn(p, |_, _| rng.uniform(lo, hi))),
        sys,
    }
}

fn weights() -> CostWeights {
    CostWeights {
        eps: 0.01,
        state_scale: 1.0,
        tf: 5.0,
        alpha: 1.0,
        w: 1.0,
        objective: Objective::Trace,
    }
}

/// The measured columns, in table order.
const NAMES: [&str; 9] = [
    "u(x)",
    "EKF step",
    "J",
    "J+grad forward",
    "J+grad adjoint",
    "adjoint/J",
    "optimisation forward",
    "optimisation auto",
    "search auto",
];

/// Which of the slow columns a size runs.
#[derive(Clone, Copy)]
struct Heavy {
    forward_gradient: bool,
    optimise_forward: bool,
    optimise: bool,
}

/// Seconds of one single-start `OPT_ITERATIONS`-iteration optimisation from the case's gains,
/// with the result's Hessian check or (`hessian` false) the search alone.
fn optimisation(c: &Case, gradient: GradientMethod, hessian: bool) -> f64 {
    let mut settings = Scenario::load("holonomic").unwrap().optimiser;
    settings.start = Gains::from_rows(c.gains.clone()).unwrap().to_table();
    settings.restarts = 0;
    settings.max_iterations = OPT_ITERATIONS;
    settings.gradient = gradient;
    let opts = SynthesisOptions {
        hessian,
        ..SynthesisOptions::default()
    };
    let t0 = Instant::now();
    let syn = optimise_gains(
        &c.lqr,
        &c.model,
        weights(),
        c.x0.clone(),
        &settings,
        &opts,
        &mut |_| {},
    );
    let t = t0.elapsed().as_secs_f64();
    black_box(syn.map(|s| s.optimum.j).unwrap_or(f64::NAN));
    t
}

fn row(n: usize, budget: Duration, heavy: Heavy) -> [f64; NAMES.len()] {
    let c = case(n);
    let (p, m) = (c.sys.p(), c.model_outputs());
    let k = &c.gains;
    let mut u = DVector::zeros(p);
    let t_u = time(budget, || {
        tv_opt_ctrl_into(&c.lqr, k, black_box(&c.x0), &mut u);
        black_box(&u);
    });

    let disc = Discrete::new(&c.sys.a, &c.sys.b, 0.01, 0.001);
    let noise = DVector::from_element(m, 0.01);
    let mut ekf: Ekf<Dyn, Dyn, Dyn> = Ekf::new(
        c.model.clone(),
        disc,
        &noise,
        c.x0.clone(),
        DMatrix::identity(n, n),
    );
    let mut input = EkfInput::zeros(Dyn(p), Dyn(m));
    let mut est = Estimate::zeros(Dyn(n), Dyn(m));
    let mut tick = 0u64;
    let t_ekf = time(budget, || {
        tick += 1;
        input.seq = tick;
        input.valid = true;
        input.y.fill(if tick.is_multiple_of(2) { 1.0 } else { 0.9 });
        input
            .u
            .fill(if tick.is_multiple_of(2) { 0.1 } else { -0.1 });
        ekf.step(&input, &mut est);
        black_box(&est);
    });

    let g = Gains::from_rows(k.clone()).unwrap();
    let mut ev = CostEvaluator::new(&c.lqr, &c.model, weights(), c.x0.clone());
    let t_j = time(budget, || {
        black_box(ev.evaluate(&g).unwrap().j);
    });
    let mut sens = SensitivityEvaluator::new(&c.lqr, &c.model, weights(), c.x0.clone());
    let mut grad = |method| {
        sens.method = method;
        time(budget, || {
            black_box(sens.evaluate(&g).unwrap().j());
        })
    };
    let t_fwd = if heavy.forward_gradient {
        grad(GradientMethod::Forward)
    } else {
        f64::NAN
    };
    let t_adj = grad(GradientMethod::Adjoint);
    let t_opt_fwd = if heavy.optimise_forward {
        optimisation(&c, GradientMethod::Forward, true)
    } else {
        f64::NAN
    };
    let (t_opt, t_search) = if heavy.optimise {
        (
            optimisation(&c, GradientMethod::Auto, true),
            optimisation(&c, GradientMethod::Auto, false),
        )
    } else {
        (f64::NAN, f64::NAN)
    };
    [
        t_u,
        t_ekf,
        t_j,
        t_fwd,
        t_adj,
        t_adj / t_j,
        t_opt_fwd,
        t_opt,
        t_search,
    ]
}

trait Outputs {
    fn model_outputs(&self) -> usize;
}

impl Outputs for Case {
    fn model_outputs(&self) -> usize {
        match &self.model {
            Model::Linear(l) => l.c.nrows(),
            _ => unreachable!("the scaling cases are linear"),
        }
    }
}

fn fmt(t: f64) -> String {
    if t.is_nan() {
        "—".into()
    } else if t < 1e-6 {
        format!("{:.0} ns", t * 1e9)
    } else if t < 1e-3 {
        format!("{:.1} µs", t * 1e6)
    } else if t < 1.0 {
        format!("{:.2} ms", t * 1e3)
    } else {
        format!("{:.2} s", t)
    }
}

fn main() {
    let arg = |a: &str| std::env::args().any(|x| x == a);
    let (quick, all, json) = (arg("--quick"), arg("--all"), arg("--json"));
    let sizes: &[usize] = if quick {
        &[2, 4, 8, 16]
    } else {
        &[2, 4, 8, 16, 24, 32, 48]
    };
    let mut rows = Vec::new();
    println!("| n | p | m | {} |", NAMES.join(" | "));
    println!("|---|---|---|{}", "---|".repeat(NAMES.len()));
    for &n in sizes {
        // The forward sensitivities grow like n⁴ at p ∝ n: beyond n = 32 (and their
        // optimisation beyond 16) only with `--all`.
        let heavy = Heavy {
            forward_gradient: n <= 32 || all,
            optimise_forward: n <= 16 || all,
            optimise: n <= 32 || all,
        };
        let r = row(n, Duration::from_millis(300), heavy);
        let cells: Vec<String> = r
            .iter()
            .enumerate()
            .map(|(i, t)| if i == 5 { format!("{t:.2}") } else { fmt(*t) })
            .collect();
        println!(
            "| {n} | {} | {} | {} |",
            n.div_ceil(2),
            (n / 2).max(1),
            cells.join(" | ")
        );
        rows.push((n, r));
    }
    println!("\ngrowth exponent d log t / d log n between successive sizes:");
    println!("| n | {} |", NAMES.join(" | "));
    println!("|---|{}", "---|".repeat(NAMES.len()));
    let mut exponents = Vec::new();
    for w in rows.windows(2) {
        let ((n0, a), (n1, b)) = (&w[0], &w[1]);
        let ratio = (*n1 as f64 / *n0 as f64).ln();
        let e: Vec<f64> = (0..NAMES.len())
            .map(|i| (b[i] / a[i]).ln() / ratio)
            .collect();
        let cells: Vec<String> = e.iter().map(|v| format!("{v:.2}")).collect();
        println!("| {n0}→{n1} | {} |", cells.join(" | "));
        exponents.push((*n0, *n1, e));
    }
    if json {
        write_json(&rows, &exponents);
    }
}

/// `runs/bench-scaling-<unix seconds>.json`: every row in seconds (`null` where not run) and
/// the growth exponents.
fn write_json(rows: &[(usize, [f64; NAMES.len()])], exponents: &[(usize, usize, Vec<f64>)]) {
    let num = |v: f64| if v.is_finite() { json!(v) } else { json!(null) };
    let obj = |vals: &[f64]| -> serde_json::Map<String, serde_json::Value> {
        NAMES
            .iter()
            .zip(vals)
            .map(|(k, v)| (k.to_string(), num(*v)))
            .collect()
    };
    let report = json!({
        "units": "seconds per call (adjoint/J: a ratio)",
        "case": "chain of double integrators, p = ceil(n/2), m = max(floor(n/2), 1) linear outputs",
        "optimisation_iterations": OPT_ITERATIONS,
        "threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
        "rows": rows.iter().map(|(n, r)| {
            let mut o = obj(r);
            o.insert("n".into(), json!(n));
            o.insert("p".into(), json!(n.div_ceil(2)));
            o.insert("m".into(), json!((n / 2).max(1)));
            o
        }).collect::<Vec<_>>(),
        "growth_exponents": exponents.iter().map(|(a, b, e)| {
            let mut o = obj(e);
            o.insert("from_n".into(), json!(a));
            o.insert("to_n".into(), json!(b));
            o
        }).collect::<Vec<_>>(),
    });
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let _ = std::fs::create_dir_all("runs");
    let path = std::path::PathBuf::from("runs").join(format!("bench-scaling-{secs}.json"));
    match std::fs::write(
        &path,
        serde_json::to_string_pretty(&report).unwrap_or_default(),
    ) {
        Ok(()) => println!("\nwritten to {}", path.display()),
        Err(e) => eprintln!("could not write {}: {e}", path.display()),
    }
}
