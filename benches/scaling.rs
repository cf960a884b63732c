//! How the cost of each computation grows with the system size, all at run-time (`Dyn`) sizes:
//! `u(x)`, one EKF step, one `J`, one `J` + gradient and one single-start optimisation (a fixed
//! budget of `OPT_ITERATIONS` iterations) for n = 2, 4, 8, 16, 32 states, p = ⌈n/2⌉ inputs and
//! m = ⌊n/2⌋ (at least 1) linear outputs. Prints a table and the observed growth exponent
//! `d log t / d log n` between successive sizes.
//!
//! `cargo bench --bench scaling` (a few minutes; `-- --quick` stops at n = 16, `-- --all` also
//! runs the optimisation at n = 32, which takes much longer).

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
use obsloop::sensitivity::SensitivityEvaluator;
use obsloop::stage::Stage;
use obsloop::system::{LinearSystem, Lqr};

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

fn row(n: usize, budget: Duration, optimise: bool) -> [f64; 5] {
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
    let t_grad = time(budget, || {
        black_box(sens.evaluate(&g).unwrap().j());
    });

    if !optimise {
        return [t_u, t_ekf, t_j, t_grad, f64::NAN];
    }
    let mut settings = Scenario::load("holonomic").unwrap().optimiser;
    settings.start = g.to_table();
    settings.restarts = 0;
    settings.max_iterations = OPT_ITERATIONS;
    let opts = SynthesisOptions::default();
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
    let t_opt = t0.elapsed().as_secs_f64();
    black_box(syn.map(|s| s.optimum.j).unwrap_or(f64::NAN));
    [t_u, t_ekf, t_j, t_grad, t_opt]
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
    let quick = std::env::args().any(|a| a == "--quick");
    let all = std::env::args().any(|a| a == "--all");
    let sizes: &[usize] = if quick {
        &[2, 4, 8, 16]
    } else {
        &[2, 4, 8, 16, 32]
    };
    let names = ["u(x)", "EKF step", "J", "J+gradient", "optimisation"];
    let mut rows = Vec::new();
    println!("| n | p | m | {} |", names.join(" | "));
    println!("|---|---|---|{}", "---|".repeat(names.len()));
    for &n in sizes {
        // The optimisation at n = 32 takes many minutes at run-time sizes: only with `--all`.
        let r = row(n, Duration::from_millis(300), n <= 16 || all);
        let cells: Vec<String> = r.iter().map(|t| fmt(*t)).collect();
        println!(
            "| {n} | {} | {} | {} |",
            n.div_ceil(2),
            (n / 2).max(1),
            cells.join(" | ")
        );
        rows.push((n, r));
    }
    println!("\ngrowth exponent d log t / d log n between successive sizes:");
    println!("| n | {} |", names.join(" | "));
    println!("|---|{}", "---|".repeat(names.len()));
    for w in rows.windows(2) {
        let ((n0, a), (n1, b)) = (&w[0], &w[1]);
        let ratio = (*n1 as f64 / *n0 as f64).ln();
        let e: Vec<String> = (0..names.len())
            .map(|i| format!("{:.2}", (b[i] / a[i]).ln() / ratio))
            .collect();
        println!("| {n0}→{n1} | {} |", e.join(" | "));
    }
}
