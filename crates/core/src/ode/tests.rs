//! Tests of the integrators: order conditions of the tableaux, observed orders, closed forms,
//! quadratures, observer and error behaviour.

use super::*;

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn rel_err(got: &[f64], want: &[f64]) -> f64 {
    let d: Vec<f64> = got.iter().zip(want).map(|(a, b)| a - b).collect();
    norm(&d) / norm(want)
}

fn run<S: OdeSystem + ?Sized>(
    method: Scheme,
    tol: Tolerances,
    sys: &mut S,
    t0: f64,
    tf: f64,
    y0: &[f64],
) -> (Vec<f64>, Stats) {
    let mut y = y0.to_vec();
    let stats = Integrator::new(method, y.len())
        .integrate(sys, t0, tf, &mut y, tol, |_, _| ControlFlow::Continue(()))
        .expect("integration failed");
    (y, stats)
}

// ---- Tableau checks -------------------------------------------------------------

fn dense(rows: &[&[(usize, f64)]], s: usize) -> Vec<Vec<f64>> {
    rows.iter()
        .map(|row| {
            let mut r = vec![0.0; s];
            for &(j, a) in *row {
                r[j] = a;
            }
            r
        })
        .collect()
}

fn weights(row: &[(usize, f64)], s: usize) -> Vec<f64> {
    dense(&[row], s).pop().unwrap()
}

struct Tree {
    order: usize,
    /// Elementwise product over the children of `A Φ(child)`.
    phi: Vec<f64>,
    gamma: f64,
}

/// All rooted trees up to `max_order`, each once, with the stage vectors of their
/// elementary weights (Butcher): the order conditions are `b·Φ(τ) = 1/γ(τ)`.
fn rooted_trees(a: &[Vec<f64>], max_order: usize) -> Vec<Tree> {
    let s = a.len();
    let mut trees = vec![Tree {
        order: 1,
        phi: vec![1.0; s],
        gamma: 1.0,
    }];
    let mut a_phi: Vec<Vec<f64>> = Vec::new();
    for n in 2..=max_order {
        while a_phi.len() < trees.len() {
            let p = &trees[a_phi.len()].phi;
            a_phi.push(
                a.iter()
                    .map(|r| r.iter().zip(p).map(|(x, y)| x * y).sum())
                    .collect(),
            );
        }
        let existing = trees.len();
        let mut new = Vec::new();
        // Children as a non-increasing sequence of tree indices makes each multiset,
        // hence each tree, appear once.
        #[allow(clippy::too_many_arguments)]
        fn children(
            trees: &[Tree],
            a_phi: &[Vec<f64>],
            max_idx: usize,
            remaining: usize,
            phi: Vec<f64>,
            gamma: f64,
            n: usize,
            out: &mut Vec<Tree>,
        ) {
            if remaining == 0 {
                out.push(Tree {
                    order: n,
                    phi,
                    gamma: gamma * n as f64,
                });
                return;
            }
            for i in 0..=max_idx {
                if trees[i].order > remaining {
                    continue;
                }
                let p: Vec<f64> = phi.iter().zip(&a_phi[i]).map(|(x, y)| x * y).collect();
                let g = gamma * trees[i].gamma;
                children(trees, a_phi, i, remaining - trees[i].order, p, g, n, out);
            }
        }
        children(
            &trees,
            &a_phi,
            existing - 1,
            n - 1,
            vec![1.0; s],
            1.0,
            n,
            &mut new,
        );
        trees.extend(new);
    }
    trees
}

/// Largest order up to which `b` satisfies every order condition with `A`
/// (`target` = 0 for error-estimator weights, which must annihilate every tree).
fn check_conditions(a: &[Vec<f64>], b: &[f64], max_order: usize, error_weights: bool) -> f64 {
    let mut worst: f64 = 0.0;
    for t in rooted_trees(a, max_order) {
        let lhs: f64 = b.iter().zip(&t.phi).map(|(x, y)| x * y).sum();
        let rhs = if error_weights { 0.0 } else { 1.0 / t.gamma };
        worst = worst.max((lhs - rhs).abs());
    }
    worst
}

fn dop853_a() -> Vec<Vec<f64>> {
    use dop853 as c;
    dense(&c::ROWS, 12)
}

fn dopri5_a() -> Vec<Vec<f64>> {
    use dopri5 as c;
    dense(&[&[], &c::A2, &c::A3, &c::A4, &c::A5, &c::A6, &c::B], 7)
}

#[test]
fn tree_enumeration_counts_match_oeis_a000081() {
    let a = dop853_a();
    let trees = rooted_trees(&a, 8);
    let counts: Vec<usize> = (1..=8)
        .map(|n| trees.iter().filter(|t| t.order == n).count())
        .collect();
    assert_eq!(counts, [1, 1, 2, 4, 9, 20, 48, 115]);
}

#[test]
fn row_sums_equal_nodes() {
    for (a, c) in [
        (dop853_a(), dop853::C.to_vec()),
        (dopri5_a(), dopri5::C.to_vec()),
    ] {
        for (row, &ci) in a.iter().zip(&c) {
            let sum: f64 = row.iter().sum();
            assert!((sum - ci).abs() < 1e-14, "row sum {sum} vs c = {ci}");
        }
    }
}

#[test]
fn dop853_satisfies_all_order_conditions() {
    let a = dop853_a();
    let worst = check_conditions(&a, &weights(&dop853::B, 12), 8, false);
    assert!(worst < 1e-13, "8th-order conditions violated by {worst:e}");
    // The embedded estimates: the 5th-order one annihilates all trees up to order 5,
    // the 3rd-order weights are a 3rd-order method.
    let worst = check_conditions(&a, &weights(&dop853::ER, 12), 5, true);
    assert!(worst < 1e-13, "5th-order estimator violated by {worst:e}");
    let worst = check_conditions(&a, &weights(&dop853::BHH, 12), 3, false);
    assert!(worst < 1e-14, "3rd-order weights violated by {worst:e}");
    // And the method is not accidentally of order 9 (the conditions do bite).
    assert!(check_conditions(&a, &weights(&dop853::B, 12), 9, false) > 1e-8);
    assert!(check_conditions(&a, &weights(&dop853::ER, 12), 6, true) > 1e-8);
}

#[test]
fn dopri5_satisfies_all_order_conditions() {
    let a = dopri5_a();
    let worst = check_conditions(&a, &weights(&dopri5::B, 7), 5, false);
    assert!(worst < 1e-14, "5th-order conditions violated by {worst:e}");
    let worst = check_conditions(&a, &weights(&dopri5::E, 7), 4, true);
    assert!(worst < 1e-14, "4th-order estimator violated by {worst:e}");
    assert!(check_conditions(&a, &weights(&dopri5::B, 7), 6, false) > 1e-8);
}

// ---- Observed order -------------------------------------------------------------

const KEPLER_E: f64 = 0.5;

fn kepler(_t: f64, y: &[f64], dy: &mut [f64]) {
    let r2 = y[0] * y[0] + y[1] * y[1];
    let r3 = r2 * r2.sqrt();
    dy[0] = y[2];
    dy[1] = y[3];
    dy[2] = -y[0] / r3;
    dy[3] = -y[1] / r3;
}

fn kepler_y0() -> [f64; 4] {
    let e = KEPLER_E;
    [1.0 - e, 0.0, 0.0, ((1.0 + e) / (1.0 - e)).sqrt()]
}

/// Spiral onto the unit circle, `r' = r(1 − r²)`, `θ' = 1`: a coupled nonlinear system
/// with a closed form and no periodicity that could let errors cancel.
fn spiral(_t: f64, y: &[f64], dy: &mut [f64]) {
    let g = 1.0 - y[0] * y[0] - y[1] * y[1];
    dy[0] = -y[1] + y[0] * g;
    dy[1] = y[0] + y[1] * g;
}

fn spiral_exact(t: f64, r0: f64) -> [f64; 2] {
    let r = 1.0 / (1.0 + (1.0 / (r0 * r0) - 1.0) * (-2.0 * t).exp()).sqrt();
    [r * t.cos(), r * t.sin()]
}

/// Least-squares slope of log(error) against log(h) over fixed-step runs.
fn observed_order(
    method: Scheme,
    sys: fn(f64, &[f64], &mut [f64]),
    y0: &[f64],
    tf: f64,
    exact: &[f64],
    step_counts: &[usize],
) -> f64 {
    let mut ig = Integrator::new(method, y0.len());
    let pts: Vec<(f64, f64)> = step_counts
        .iter()
        .map(|&n| {
            let mut y = y0.to_vec();
            ig.fixed_steps(&mut { sys }, 0.0, tf, &mut y, n);
            let err = rel_err(&y, exact);
            println!("{method:?} fixed N={n}: error {err:.3e}");
            ((tf / n as f64).ln(), err.ln())
        })
        .collect();
    let m = pts.len() as f64;
    let (sx, sy) = pts.iter().fold((0.0, 0.0), |(a, b), p| (a + p.0, b + p.1));
    let (mx, my) = (sx / m, sy / m);
    let num: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let den: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    num / den
}

#[test]
fn dop853_is_eighth_order() {
    // Step counts keep the error between ~1e-8 and ~1e-12, above round-off.
    let exact = spiral_exact(5.0, 0.5);
    let p = observed_order(
        Scheme::Dop853,
        spiral,
        &[0.5, 0.0],
        5.0,
        &exact,
        &[10, 14, 20, 28, 40],
    );
    println!("DOP853 observed order {p:.2}");
    assert!(p > 7.5 && p < 8.5, "observed order {p}");
}

#[test]
fn dopri5_is_fifth_order() {
    // Kepler orbit, e = 0.5, over one period: the exact end state is the initial one.
    let y0 = kepler_y0();
    let period = 2.0 * std::f64::consts::PI;
    let p = observed_order(
        Scheme::Dopri5,
        kepler,
        &y0,
        period,
        &y0,
        &[200, 283, 400, 566, 800],
    );
    println!("Dopri5 observed order {p:.2}");
    assert!(p > 4.6 && p < 5.6, "observed order {p}");
}

#[test]
fn rk4_is_fourth_order_and_needs_many_steps() {
    let y0 = kepler_y0();
    let period = 2.0 * std::f64::consts::PI;
    let mut scratch = [0.0; 20];
    let errs: Vec<f64> = [1000, 2000]
        .iter()
        .map(|&n| {
            let mut y = y0;
            rk4_fixed(&mut kepler, 0.0, period, &mut y, n, &mut scratch);
            rel_err(&y, &y0)
        })
        .collect();
    let p = (errs[0] / errs[1]).log2();
    println!("RK4 Kepler errors {errs:?}, order {p:.2}");
    assert!(p > 3.7 && p < 4.3, "RK4 order {p}");
    let (y, stats) = run(
        Scheme::Dop853,
        Tolerances::DEFAULT,
        &mut kepler,
        0.0,
        period,
        &y0,
    );
    println!(
        "DOP853 Kepler DEFAULT: error {:.3e}, {stats:?}",
        rel_err(&y, &y0)
    );
    // RK4 with 8000 evaluations is still less accurate than DOP853 at DEFAULT.
    assert!(errs[1] > rel_err(&y, &y0));
    assert!(stats.rhs_evals < 8000);
}

// ---- Accuracy against closed forms ------------------------------------------------

/// Runs both tolerances and checks the DEFAULT ≤ 1e-9 / TIGHT-is-better contract.
fn check_closed_form<S: OdeSystem + ?Sized>(name: &str, sys: &mut S, y0: &[f64], exact: &[f64]) {
    let mut errs = Vec::new();
    for tol in [Tolerances::DEFAULT, Tolerances::TIGHT] {
        let (y, stats) = run(Scheme::Dop853, tol, sys, 0.0, 10.0, y0);
        let e = rel_err(&y, exact);
        println!(
            "{name} DOP853 rtol={:e}: rel err {e:.3e}, {stats:?}",
            tol.rtol
        );
        errs.push(e);
        let (y, stats) = run(Scheme::Dopri5, tol, sys, 0.0, 10.0, y0);
        println!(
            "{name} Dopri5 rtol={:e}: rel err {:.3e}, {stats:?}",
            tol.rtol,
            rel_err(&y, exact)
        );
    }
    assert!(errs[0] <= 1e-9, "{name}: DEFAULT error {:e}", errs[0]);
    assert!(errs[1] < errs[0], "{name}: TIGHT not better ({errs:?})");
    assert!(errs[1] <= 1e-11, "{name}: TIGHT error {:e}", errs[1]);
}

#[test]
fn exponential_decay() {
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
    check_closed_form("decay", &mut sys, &[1.0], &[(-10.0f64).exp()]);
}

#[test]
fn harmonic_oscillator() {
    let w = 2.0;
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
        dy[0] = y[1];
        dy[1] = -w * w * y[0];
    };
    let exact = [(w * 10.0).cos(), -w * (w * 10.0).sin()];
    check_closed_form("oscillator", &mut sys, &[1.0, 0.0], &exact);
}

#[test]
fn non_normal_linear_system() {
    // y' = [[-1, 10], [0, -2]] y: transient growth before decay.
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
        dy[0] = -y[0] + 10.0 * y[1];
        dy[1] = -2.0 * y[1];
    };
    let (e1, e2) = ((-10.0f64).exp(), (-20.0f64).exp());
    let exact = [e1 + 10.0 * (e1 - e2), e2];
    check_closed_form("non-normal", &mut sys, &[1.0, 1.0], &exact);
}

/// The use the module is for: a decaying closed-loop state with its cost integral and
/// Gramian-like quadratures appended.
struct ClosedLoop {
    a: [[f64; 6]; 6],
}

impl ClosedLoop {
    const NX: usize = 6;
    const DIM: usize = 6 + 1 + 21;

    fn new() -> Self {
        // Skew part plus a negative diagonal: stable (A + Aᵀ < 0) and non-normal.
        let entry = |i: usize, j: usize| {
            if i == j {
                return -(0.3 + 0.25 * i as f64);
            }
            let (lo, hi) = (i.min(j), i.max(j));
            let s = 2.0 * (((lo * 31 + hi * 17) % 23) as f64 / 11.0 - 1.0);
            if i > j { s } else { -s }
        };
        let a = std::array::from_fn(|i| std::array::from_fn(|j| entry(i, j)));
        ClosedLoop { a }
    }

    fn y0() -> Vec<f64> {
        let mut y = vec![0.0; Self::DIM];
        y[..Self::NX].copy_from_slice(&[1.0, -0.5, 0.25, 0.8, -1.2, 0.3]);
        y
    }
}

impl OdeSystem for ClosedLoop {
    fn rhs(&mut self, _t: f64, y: &[f64], dy: &mut [f64]) {
        let x = &y[..Self::NX];
        for (d, row) in dy.iter_mut().zip(&self.a) {
            *d = row.iter().zip(x).map(|(a, b)| a * b).sum();
        }
        dy[Self::NX] = x.iter().map(|v| v * v).sum::<f64>() + (x[0] - x[3]).powi(2);
        let mut k = Self::NX + 1;
        for i in 0..Self::NX {
            for j in i..Self::NX {
                dy[k] = x[i] * x[j];
                k += 1;
            }
        }
    }
}

#[test]
fn quadratures_at_default_match_tight_to_1e_8() {
    let y0 = ClosedLoop::y0();
    let nx = ClosedLoop::NX;
    let (yd, sd) = run(
        Scheme::Dop853,
        Tolerances::DEFAULT,
        &mut ClosedLoop::new(),
        0.0,
        10.0,
        &y0,
    );
    let (yt, st) = run(
        Scheme::Dop853,
        Tolerances::TIGHT,
        &mut ClosedLoop::new(),
        0.0,
        10.0,
        &y0,
    );
    let (y5, s5) = run(
        Scheme::Dopri5,
        Tolerances::TIGHT,
        &mut ClosedLoop::new(),
        0.0,
        10.0,
        &y0,
    );
    let (y5d, s5d) = run(
        Scheme::Dopri5,
        Tolerances::DEFAULT,
        &mut ClosedLoop::new(),
        0.0,
        10.0,
        &y0,
    );
    let j_err = ((yd[nx] - yt[nx]) / yt[nx]).abs();
    let w_err = rel_err(&yd[nx + 1..], &yt[nx + 1..]);
    println!(
        "closed loop J = {:.6}, |x(10)| = {:.2e}",
        yt[nx],
        norm(&yt[..nx])
    );
    println!("closed loop DOP853 DEFAULT: J rel {j_err:.2e}, W rel {w_err:.2e}, {sd:?}");
    println!("closed loop DOP853 TIGHT: {st:?}");
    println!(
        "closed loop Dopri5 DEFAULT: J rel {:.2e}, W rel {:.2e}, {s5d:?}",
        ((y5d[nx] - yt[nx]) / yt[nx]).abs(),
        rel_err(&y5d[nx + 1..], &yt[nx + 1..])
    );
    let j5 = ((y5[nx] - yt[nx]) / yt[nx]).abs();
    let w5 = rel_err(&y5[nx + 1..], &yt[nx + 1..]);
    println!("closed loop Dopri5 TIGHT vs DOP853 TIGHT: J {j5:.2e}, W {w5:.2e}, {s5:?}");
    assert!(j_err <= 1e-8 && w_err <= 1e-8, "J {j_err:e}, W {w_err:e}");
    // Independent method at TIGHT: confirms the reference itself.
    assert!(j5 <= 1e-11 && w5 <= 1e-11, "J {j5:e}, W {w5:e}");
}

// ---- Cross-check of the two methods -----------------------------------------------

#[test]
fn methods_agree_on_nonlinear_problems_at_tight() {
    fn vdp(_t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = y[1];
        dy[1] = (1.0 - y[0] * y[0]) * y[1] - y[0];
    }
    fn lotka_volterra(_t: f64, y: &[f64], dy: &mut [f64]) {
        dy[0] = 1.5 * y[0] - y[0] * y[1];
        dy[1] = -3.0 * y[1] + y[0] * y[1];
    }
    type Rhs = fn(f64, &[f64], &mut [f64]);
    let cases: [(&str, Rhs, [f64; 2]); 2] = [
        ("Van der Pol", vdp, [2.0, 0.0]),
        ("Lotka-Volterra", lotka_volterra, [1.0, 1.0]),
    ];
    for (name, mut sys, y0) in cases {
        let (a, sa) = run(Scheme::Dop853, Tolerances::TIGHT, &mut sys, 0.0, 10.0, &y0);
        let (b, sb) = run(Scheme::Dopri5, Tolerances::TIGHT, &mut sys, 0.0, 10.0, &y0);
        let (d, sd) = run(
            Scheme::Dop853,
            Tolerances::DEFAULT,
            &mut sys,
            0.0,
            10.0,
            &y0,
        );
        let diff = rel_err(&a, &b);
        println!(
            "{name}: DOP853/Dopri5 TIGHT differ by {diff:.2e}; DEFAULT vs TIGHT {:.2e}; \
             DOP853 TIGHT {sa:?}, Dopri5 TIGHT {sb:?}, DOP853 DEFAULT {sd:?}",
            rel_err(&d, &a)
        );
        assert!(diff <= 1e-10, "{name}: methods differ by {diff:e}");
        assert!(rel_err(&d, &a) <= 1e-8);
    }
}

// ---- Driver behaviour -----------------------------------------------------------

#[test]
fn observer_sees_t0_monotone_times_and_exactly_tf() {
    for method in [Scheme::Dop853, Scheme::Dopri5] {
        for (t0, tf) in [(0.0, 10.0), (0.3, 0.7), (5.0, -2.0)] {
            let mut ig = Integrator::new(method, 2);
            let mut y = [1.0, 0.0];
            let mut times = Vec::new();
            let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
                dy[0] = y[1];
                dy[1] = -y[0];
            };
            let stats = ig
                .integrate(&mut sys, t0, tf, &mut y, Tolerances::DEFAULT, |t, _| {
                    times.push(t);
                    ControlFlow::Continue(())
                })
                .unwrap();
            assert_eq!(times[0], t0);
            assert_eq!(*times.last().unwrap(), tf, "must land exactly on tf");
            let dir = (tf - t0).signum();
            assert!(times.windows(2).all(|w| (w[1] - w[0]) * dir > 0.0));
            assert_eq!(times.len(), stats.steps + 1);
            // k1 and the initial-step probe, then per attempt: DOP853 11 stages plus
            // the FSAL derivative for accepted steps except the last; Dopri5 6 stages.
            let expected = match method {
                Scheme::Dop853 => 2 + 11 * (stats.steps + stats.rejected) + stats.steps - 1,
                Scheme::Dopri5 => 2 + 6 * (stats.steps + stats.rejected),
            };
            assert_eq!(stats.rhs_evals, expected, "{method:?} {stats:?}");
            assert!(rel_err(&y, &[(tf - t0).cos(), -(tf - t0).sin()]) < 1e-9);
        }
    }
}

#[test]
fn break_stops_early_with_observed_state() {
    let mut ig = Integrator::new(Scheme::Dop853, 1);
    let mut y = [1.0];
    let mut calls = 0;
    let mut seen = (0.0, 0.0);
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
    let stats = ig
        .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |t, y| {
            calls += 1;
            seen = (t, y[0]);
            if calls == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
    assert_eq!(calls, 3);
    assert_eq!(stats.steps, 2);
    assert!(seen.0 > 0.0 && seen.0 < 10.0);
    assert_eq!(y[0], seen.1);
    assert!((y[0] - (-seen.0).exp()).abs() < 1e-10);

    // Break at t0 takes no step at all.
    let mut y = [1.0];
    let stats = ig
        .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |_, _| {
            ControlFlow::Break(())
        })
        .unwrap();
    assert_eq!(stats, Stats::default());
    assert_eq!(y, [1.0]);
}

#[test]
fn empty_interval_observes_once() {
    let mut ig = Integrator::new(Scheme::Dop853, 1);
    let mut y = [2.0];
    let mut calls = 0;
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
    let stats = ig
        .integrate(&mut sys, 1.0, 1.0, &mut y, Tolerances::DEFAULT, |_, _| {
            calls += 1;
            ControlFlow::Continue(())
        })
        .unwrap();
    assert_eq!((calls, stats, y), (1, Stats::default(), [2.0]));
}

#[test]
fn workspace_reuse_is_deterministic() {
    let mut ig = Integrator::new(Scheme::Dop853, ClosedLoop::DIM);
    let mut sys = ClosedLoop::new();
    let mut results = Vec::new();
    for _ in 0..3 {
        let mut y = ClosedLoop::y0();
        let stats = ig
            .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |_, _| {
                ControlFlow::Continue(())
            })
            .unwrap();
        results.push((y, stats));
    }
    assert!(results.windows(2).all(|w| w[0] == w[1]));
}

#[test]
fn nan_from_rhs_is_reported_not_looped_on() {
    for method in [Scheme::Dop853, Scheme::Dopri5] {
        // NaN everywhere: caught at t0.
        let mut evals = 0;
        let mut sys = |_t: f64, _y: &[f64], dy: &mut [f64]| {
            evals += 1;
            dy[0] = f64::NAN;
        };
        let mut y = [1.0];
        let r = Integrator::new(method, 1).integrate(
            &mut sys,
            0.0,
            10.0,
            &mut y,
            Tolerances::DEFAULT,
            |_, _| ControlFlow::Continue(()),
        );
        assert_eq!(r, Err(OdeError::NonFinite { t: 0.0 }));
        assert_eq!(evals, 1);

        // NaN beyond t = 5: reported there, with bounded work.
        let mut evals = 0;
        let mut sys = |t: f64, y: &[f64], dy: &mut [f64]| {
            evals += 1;
            dy[0] = if t > 5.0 { f64::NAN } else { -y[0] };
        };
        let mut y = [1.0];
        let r = Integrator::new(method, 1).integrate(
            &mut sys,
            0.0,
            10.0,
            &mut y,
            Tolerances::DEFAULT,
            |_, _| ControlFlow::Continue(()),
        );
        match r {
            Err(OdeError::NonFinite { t }) => assert!(t <= 5.0 && t > 4.9, "t = {t}"),
            other => panic!("{method:?}: expected NonFinite, got {other:?}"),
        }
        println!("{method:?}: NaN for t > 5 reported after {evals} evaluations");
        assert!(evals < 20_000);
        assert!(y[0].is_finite());

        // NaN in the state itself.
        let mut y = [f64::NAN];
        let r = Integrator::new(method, 1).integrate(
            &mut |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0],
            0.0,
            10.0,
            &mut y,
            Tolerances::DEFAULT,
            |_, _| ControlFlow::Continue(()),
        );
        assert_eq!(r, Err(OdeError::NonFinite { t: 0.0 }));
    }
}

#[test]
fn finite_time_blow_up_fails_cleanly() {
    // y' = y², y(0) = 1 blows up at t = 1.
    for method in [Scheme::Dop853, Scheme::Dopri5] {
        let mut y = [1.0];
        let r = Integrator::new(method, 1).integrate(
            &mut |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = y[0] * y[0],
            0.0,
            2.0,
            &mut y,
            Tolerances::DEFAULT,
            |_, _| ControlFlow::Continue(()),
        );
        println!("{method:?} blow-up: {r:?}");
        match r {
            Err(OdeError::StepTooSmall { t, .. } | OdeError::NonFinite { t }) => {
                assert!((t - 1.0).abs() < 1e-3, "t = {t}")
            }
            other => panic!("expected failure near t = 1, got {other:?}"),
        }
    }
}

#[test]
fn pure_relative_tolerance_with_zero_start() {
    // atol = 0 and a quadrature starting at exactly 0 must not divide 0 by 0.
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
        dy[0] = -y[0];
        dy[1] = y[0] * y[0];
    };
    for method in [Scheme::Dop853, Scheme::Dopri5] {
        let (y, stats) = run(
            method,
            Tolerances::new(1e-10, 0.0),
            &mut sys,
            0.0,
            10.0,
            &[1.0, 0.0],
        );
        let exact = [(-10.0f64).exp(), (1.0 - (-20.0f64).exp()) / 2.0];
        assert!(
            (y[0] - exact[0]).abs() / exact[0] < 1e-9,
            "{method:?}: {y:?}"
        );
        assert!(
            (y[1] - exact[1]).abs() / exact[1] < 1e-9,
            "{method:?}: {y:?}"
        );
        assert!(stats.steps > 5);
    }
}

#[test]
fn max_steps_guard() {
    let mut ig = Integrator::new(Scheme::Dop853, 2).with_max_steps(5);
    let mut y = [1.0, 0.0];
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
        dy[0] = y[1];
        dy[1] = -y[0];
    };
    let r = ig.integrate(&mut sys, 0.0, 100.0, &mut y, Tolerances::TIGHT, |_, _| {
        ControlFlow::Continue(())
    });
    assert!(matches!(r, Err(OdeError::TooManySteps { max_steps: 5, t }) if t > 0.0));
}

#[test]
fn max_step_is_respected() {
    let mut ig = Integrator::new(Scheme::Dopri5, 1).with_max_step(0.25);
    let mut y = [1.0];
    let mut last = 0.0;
    let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
    ig.integrate(
        &mut sys,
        0.0,
        3.0,
        &mut y,
        Tolerances::new(1e-3, 1e-6),
        |t, _| {
            assert!(t - last <= 0.25 + 1e-15);
            last = t;
            ControlFlow::Continue(())
        },
    )
    .unwrap();
    assert_eq!(last, 3.0);
}

#[test]
fn zero_dimension_is_harmless() {
    let mut ig = Integrator::new(Scheme::Dop853, 0);
    let mut y: [f64; 0] = [];
    let r = ig.integrate(
        &mut |_t: f64, _y: &[f64], _dy: &mut [f64]| {},
        0.0,
        1.0,
        &mut y,
        Tolerances::DEFAULT,
        |_, _| ControlFlow::Continue(()),
    );
    assert!(r.is_ok());
}

#[test]
#[should_panic(expected = "state length")]
fn wrong_length_panics() {
    let mut y = [1.0, 2.0];
    let _ = Integrator::new(Scheme::Dop853, 3).integrate(
        &mut |_t: f64, _y: &[f64], _dy: &mut [f64]| {},
        0.0,
        1.0,
        &mut y,
        Tolerances::DEFAULT,
        |_, _| ControlFlow::Continue(()),
    );
}
