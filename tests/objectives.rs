//! Observability objectives beyond the paper's trace (`[cost] objective`): the gradient of
//! `J = ∫ l1 dt − w·φ(W_α(t_f))` from the forward sensitivities against 6th-order central
//! differences of `J`, finiteness at a singular Gramian, and what optimising each buys.

use nalgebra::Const;
use obsloop::cost::{CostEvaluator, CostWeights, Measures, Objective, objective_report};
use obsloop::gains::Gains;
use obsloop::gains::{arrays, rows};
use obsloop::ode::Tolerances;
use obsloop::optimiser::{SynthesisOptions, optimise_gains};
use obsloop::rng::SplitMix64;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensitivity::SensitivityEvaluator;
use obsloop::sim::{HOLONOMIC_HAND_TUNED, SimOptions, simulate};

/// A planar double integrator (position, velocity per axis) with one range to a beacon away
/// from the origin: size (4, 2, 1). Stabilisable (B actuates both velocities).
const RANGE_4_2_1: &str = r#"
name = "double-integrator-range"
[system]
a = [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
b = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
q = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
r = [[1.0, 0.0], [0.0, 1.0]]
[measurement]
kind = "range"
beacons = [[1.0, -2.0]]
noise_std = [0.01]
[gains]
k1 = [0.0, 0.0]
k2 = [0.0, 0.0]
k3 = [0.0, 0.0]
k4 = [0.0, 0.0]
[cost]
x0 = [3.0, 1.0, 0.0, 0.0]
eps = 0.01
tf = 6.0
alpha = 1.0
w = 2.0
"#;

fn sized<const N: usize, const NU: usize, const M: usize>(
    sc: &Scenario,
) -> SizedScenario<Const<N>, Const<NU>, Const<M>> {
    SizedScenario::fixed(sc).unwrap()
}

fn weights<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<Const<N>, Const<NU>, Const<M>>,
    objective: Objective,
) -> CostWeights {
    CostWeights {
        objective,
        ..CostWeights::from(&s.cost)
    }
}

fn random_gains<const NU: usize>(rng: &mut SplitMix64) -> [[f64; NU]; 4] {
    let ranges = [(0.1, 1.0), (0.5, 5.0), (-3.0, 3.0), (0.1, 1.4)];
    let per_input: [[f64; 4]; NU] =
        std::array::from_fn(|_| ranges.map(|(lo, hi)| rng.uniform(lo, hi)));
    std::array::from_fn(|j| std::array::from_fn(|i| per_input[i][j]))
}

/// Sixth-order central differences of `J` (the f64 cost evaluator, tight tolerances).
fn fd_gradient<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<Const<N>, Const<NU>, Const<M>>,
    w: CostWeights,
    k: &[[f64; NU]; 4],
) -> [[f64; NU]; 4] {
    let mut ev = CostEvaluator::new(&s.lqr, &s.model, w, s.x0);
    ev.tol = Tolerances::TIGHT;
    arrays(&ev.central_difference_gradient(&rows(*k), 2e-3).unwrap())
}

fn check<const N: usize, const NU: usize, const M: usize>(sc: &Scenario, seed: u64) {
    let s = sized::<N, NU, M>(sc);
    let mut rng = SplitMix64(seed);
    let k = random_gains::<NU>(&mut rng);
    for objective in Objective::ALL {
        let w = weights(&s, objective);
        let mut sens = SensitivityEvaluator::new(&s.lqr, &s.model, w, s.x0);
        sens.tol = Tolerances::TIGHT;
        let g = sens.evaluate_raw(&rows(k)).unwrap();
        let mut ev = CostEvaluator::new(&s.lqr, &s.model, w, s.x0);
        ev.tol = Tolerances::TIGHT;
        let j = ev.evaluate(&Gains::new(k).unwrap()).unwrap().j;
        assert!(
            (g.j() - j).abs() <= 1e-9 * j.abs().max(1.0),
            "{} {objective}: J {} vs {j}",
            s.name,
            g.j()
        );
        let fd = fd_gradient(&s, w, &k);
        let scale = fd.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut worst = 0.0f64;
        for (a, f) in g.dj_dk.iter().flatten().zip(fd.iter().flatten()) {
            worst = worst.max((a - f).abs() / f.abs().max(1e-3 * scale));
        }
        println!(
            "{} {objective}: J = {j:.6}, worst relative gradient error {worst:.2e}",
            s.name
        );
        assert!(
            worst <= 1e-6,
            "{} {objective}: ad {:?} fd {fd:?} ({worst:e})",
            s.name,
            g.dj_dk
        );
    }
}

#[test]
fn gradient_matches_central_differences_holonomic() {
    check::<2, 2, 1>(&Scenario::load("holonomic").unwrap(), 11);
}

#[test]
fn gradient_matches_central_differences_consensus() {
    check::<3, 1, 2>(&Scenario::load("consensus").unwrap(), 12);
}

#[test]
fn gradient_matches_central_differences_double_integrator_range() {
    let sc = Scenario::from_toml(RANGE_4_2_1, "inline").unwrap();
    check::<4, 2, 1>(&sc, 13);
}

#[test]
fn trace_objective_is_the_papers_cost() {
    // `trace` keeps the old code path; the other objectives' J, rebuilt from their own
    // integration, give back the paper's J when φ is replaced by tr W_α.
    let s = sized::<2, 2, 1>(&Scenario::load("holonomic").unwrap());
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    let r = objective_report(
        &s.lqr,
        &s.model,
        CostWeights::from(&s.cost),
        s.x0,
        &g,
        Tolerances::TIGHT,
    )
    .unwrap();
    let mut ev = CostEvaluator::new(&s.lqr, &s.model, weights(&s, Objective::LogDet), s.x0);
    ev.tol = Tolerances::TIGHT;
    let e = ev.evaluate(&g).unwrap();
    let wa = e.discounted.unwrap();
    let (phi, _) = obsloop::cost::objective_phi(Objective::LogDet, &wa.matrix);
    let l1_integral = e.j + s.cost.w * phi;
    let j_trace = l1_integral - s.cost.w * wa.trace;
    assert!(
        (j_trace - r.j_of(Objective::Trace)).abs() < 1e-8,
        "{j_trace} vs {}",
        r.j_of(Objective::Trace)
    );
}

#[test]
fn log_objectives_are_the_closed_form_log_means_and_shift_under_scaling() {
    use nalgebra::{Matrix3, Rotation3, Vector3};
    // W = R diag(a, b, c) Rᵀ with a rotation R, so the eigenvectors are not the axes.
    let (a, b, c): (f64, f64, f64) = (0.5, 2.0, 8.0);
    let r = Rotation3::from_euler_angles(0.3, -0.7, 1.1).into_inner();
    let w = r * Matrix3::from_diagonal(&Vector3::new(a, b, c)) * r.transpose();
    let phi = |o, m: &Matrix3<f64>| obsloop::cost::objective_phi(o, m);
    let closed = [
        (Objective::LogDet, (a * b * c).ln() / 3.0),
        (
            Objective::InvTrace,
            (3.0 / (1.0 / a + 1.0 / b + 1.0 / c)).ln(),
        ),
    ];
    for (o, want) in closed {
        let (got, _) = phi(o, &w);
        assert!((got - want).abs() < 1e-9, "{o}: {got} vs {want}");
    }
    // The smooth minimum lies between n^{−1/q}·λ_min and λ_min, at λ_min for a distinct one.
    let (m, _) = phi(Objective::MinEig, &w);
    let q = obsloop::cost::MIN_EIG_POWER;
    assert!(m <= a.ln() + 1e-10 && m >= a.ln() - 3f64.ln() / q, "{m}");
    assert!((m - a.ln()).abs() < 1e-9, "{m}: (a/b)^q is negligible here");
    // Scaling W (the output's units) by s shifts each log objective by ln s, so the optimal
    // gains do not depend on it; the gradient scales by 1/s.
    let s = 7.0;
    for o in [Objective::LogDet, Objective::InvTrace, Objective::MinEig] {
        let ((p1, g1), (p2, g2)) = (phi(o, &w), phi(o, &(w * s)));
        assert!((p2 - p1 - s.ln()).abs() < 1e-9, "{o}: {p1} → {p2}");
        assert!((g2 * s - g1).norm() < 1e-9 * g1.norm(), "{o}");
    }
}

#[test]
fn singular_gramian_gives_finite_cost_and_gradient() {
    // Pure LQR on holonomic from [4, 4]: the state stays on its bearing ray, W is singular.
    let s = sized::<2, 2, 1>(&Scenario::load("holonomic").unwrap());
    for objective in Objective::ALL {
        let mut sens = SensitivityEvaluator::new(&s.lqr, &s.model, weights(&s, objective), s.x0);
        let g = sens.evaluate(&Gains::LQR).unwrap();
        let m = Measures::of(&g.evaluation.gramian);
        assert!(
            m.min_eig.abs() < 1e-10 * m.trace,
            "{objective}: not singular: {m:?}"
        );
        assert!(g.j().is_finite(), "{objective}: J = {}", g.j());
        assert!(
            g.dj_dk.iter().flatten().all(|v| v.is_finite()),
            "{objective}: {:?}",
            g.dj_dk
        );
        assert!(m.log_det.is_finite() && m.inv_trace.is_finite(), "{m:?}");
    }
}

/// `obsloop::sim` EKF runs, control on the estimate: RMS estimate error over the last 20 %.
fn ekf_error(
    s: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    g: Gains<Const<2>>,
    seeds: &[u64],
) -> f64 {
    let mut sum = 0.0;
    for &seed in seeds {
        let opts = SimOptions {
            seed,
            use_estimate: true,
            ..SimOptions::default()
        };
        sum += simulate(s, g, &opts)
            .unwrap()
            .summary
            .estimate_error_rms_last20;
    }
    sum / seeds.len() as f64
}

fn optimise(
    s: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    objective: Objective,
) -> Gains<Const<2>> {
    optimise_gains(
        &s.lqr,
        &s.model,
        weights(s, objective),
        s.x0,
        &s.optimiser,
        &SynthesisOptions::default(),
        &mut |_| {},
    )
    .unwrap()
    .gains
}

/// Every measure of `g` on holonomic at the scenario's weights.
fn report(
    s: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    g: &Gains<Const<2>>,
) -> obsloop::cost::ObjectiveReport {
    objective_report(
        &s.lqr,
        &s.model,
        CostWeights::from(&s.cost),
        s.x0,
        g,
        Tolerances::DEFAULT,
    )
    .unwrap()
}

/// The comparison table of docs/synthesis.md: `cargo test --release --test objectives --
/// --ignored --nocapture comparison_table`.
#[test]
#[ignore = "prints the comparison table of docs/synthesis.md (a few seconds)"]
fn comparison_table() {
    let mut s = sized::<2, 2, 1>(&Scenario::load("holonomic").unwrap());
    // Optional overrides, to explore: OBJECTIVES_W (cost.w), OBJECTIVES_K1_MAX (k1 bound),
    // OBJECTIVES_RESTARTS (optimiser.restarts).
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(w) = env("OBJECTIVES_W") {
        s.cost.w = w;
    }
    if let Some(k1) = env("OBJECTIVES_K1_MAX") {
        s.optimiser.bounds[0][1] = k1;
    }
    if let Some(r) = env("OBJECTIVES_RESTARTS") {
        s.optimiser.restarts = r as usize;
    }
    println!("w = {}, k1 ∈ {:?}", s.cost.w, s.optimiser.bounds[0]);
    let seeds = [1u64]; // `obsloop reproduce`'s default seed
    let seeds10: Vec<u64> = (1..=10).collect();
    let mut rows: Vec<(String, Gains<Const<2>>)> = vec![("LQR".into(), Gains::LQR)];
    for o in Objective::ALL {
        rows.push((format!("optimised: {o}"), optimise(&s, o)));
    }
    rows.push((
        "hand-tuned".into(),
        Gains::new(HOLONOMIC_HAND_TUNED).unwrap(),
    ));
    println!(
        "| gains | J (trace) | J (own) | λ_min W | log det W | tr W | λ_min W_α | EKF RMS last 20 %, seed 1 | mean seeds 1–10 |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (i, (name, g)) in rows.iter().enumerate() {
        let r = report(&s, g);
        let own = if (1..=4).contains(&i) {
            format!("{:.4}", r.j_of(Objective::ALL[i - 1]))
        } else {
            "–".into()
        };
        println!(
            "| {name} | {:.4} | {own} | {:.3e} | {:.2} | {:.3} | {:.3e} | {:.3e} | {:.3e} |",
            r.j_of(Objective::Trace),
            r.gramian.min_eig,
            r.gramian.log_det,
            r.gramian.trace,
            r.discounted.min_eig,
            ekf_error(&s, *g, &seeds),
            ekf_error(&s, *g, &seeds10),
        );
        println!("  k = {:?}", g.as_array());
    }
}

#[test]
fn log_objectives_lift_lambda_min_and_cut_the_estimate_error_against_trace() {
    // The issue-15 bar on holonomic from x0 = [4, 4]: optimising min_eig or log_det gives at least
    // 10× the trace optimum's λ_min(W) and at least 5× lower EKF error (control on the estimate,
    // `obsloop reproduce`'s seed).
    let s = sized::<2, 2, 1>(&Scenario::load("holonomic").unwrap());
    let measure = |g: &Gains<Const<2>>| (report(&s, g).gramian.min_eig, ekf_error(&s, *g, &[1]));
    let (lam_trace, err_trace) = measure(&optimise(&s, Objective::Trace));
    for o in [Objective::MinEig, Objective::LogDet] {
        let (lam, err) = measure(&optimise(&s, o));
        assert!(
            lam >= 10.0 * lam_trace,
            "{o}: λ_min {lam:e} vs trace's {lam_trace:e}"
        );
        assert!(
            err * 5.0 <= err_trace,
            "{o}: EKF error {err:e} vs trace's {err_trace:e}"
        );
    }
}
