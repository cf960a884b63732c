//! Gain synthesis (eq. `ModCost` minimised over the `[optimiser]` box): the solvers on problems
//! with known minima, then the paper's two examples, the eigenvector starts no gain set can
//! help, and the Theorem 1 rule for `w`.

use nalgebra::Const;
use std::f64::consts::FRAC_PI_2;

use nalgebra::SVector;

use obsloop::cost::scenario_evaluator;
use obsloop::gains::Gains;
use obsloop::optimiser::solver::{
    Bounds, Iterate, Options, Problem, ProjectedBfgs, ProjectedGradient, Solver,
};
use obsloop::optimiser::{
    Curvature, SolverKind, SynthesisError, SynthesisOptions, optimise_scenario,
};
use obsloop::scenario::{Scenario, SizedScenario};

fn fixed<const N: usize, const NU: usize, const M: usize>(
    name: &str,
) -> SizedScenario<Const<N>, Const<NU>, Const<M>> {
    SizedScenario::fixed(&Scenario::load(name).unwrap()).unwrap()
}

/// A single start keeps these tests fast; the CLI default uses restarts.
fn single_start<const N: usize, const NU: usize, const M: usize>(
    mut s: SizedScenario<Const<N>, Const<NU>, Const<M>>,
) -> SizedScenario<Const<N>, Const<NU>, Const<M>> {
    s.optimiser.restarts = 0;
    s
}

struct Quadratic {
    a: Vec<f64>,
    c: Vec<f64>,
}

impl Problem for Quadratic {
    type Error = String;
    fn dim(&self) -> usize {
        self.a.len()
    }
    fn cost_gradient(&mut self, x: &[f64], g: &mut [f64]) -> Result<f64, String> {
        let mut f = 0.0;
        for i in 0..x.len() {
            f += self.a[i] * (x[i] - self.c[i]).powi(2);
            g[i] = 2.0 * self.a[i] * (x[i] - self.c[i]);
        }
        Ok(f)
    }
}

struct Rosenbrock;

impl Problem for Rosenbrock {
    type Error = String;
    fn dim(&self) -> usize {
        2
    }
    fn cost_gradient(&mut self, x: &[f64], g: &mut [f64]) -> Result<f64, String> {
        let (a, b) = (x[0], x[1]);
        g[0] = -2.0 * (1.0 - a) - 400.0 * a * (b - a * a);
        g[1] = 200.0 * (b - a * a);
        Ok((1.0 - a).powi(2) + 100.0 * (b - a * a).powi(2))
    }
}

fn solve<S: Solver, Pb: Problem>(
    s: &S,
    p: &mut Pb,
    b: &Bounds,
    x0: &[f64],
    iters: usize,
) -> Vec<f64> {
    let opts = Options {
        max_iterations: iters,
        gtol: 1e-10,
        ..Options::default()
    };
    let mut seen = 0;
    let m = s
        .minimise(p, b, x0, &opts, &mut |_: &Iterate| seen += 1)
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(seen > 0, "{}: no progress reported", s.name());
    m.x
}

#[test]
fn solvers_find_known_box_constrained_minima() {
    // Separable, badly scaled quadratic whose unconstrained minimum lies outside the box in two
    // coordinates: the answer is the clamped centre.
    let b = Bounds {
        lo: vec![0.0, 0.0, -1.0, 2.0],
        hi: vec![1.0, 1.0, 1.0, 2.0],
    };
    let want = [1.0, 0.3, -1.0, 2.0];
    let mut q = Quadratic {
        a: vec![1.0, 100.0, 0.01, 1.0],
        c: vec![3.0, 0.3, -4.0, 0.0],
    };
    let x = solve(&ProjectedBfgs, &mut q, &b, &[0.5, 0.5, 0.5, 2.0], 100);
    let y = solve(&ProjectedGradient, &mut q, &b, &[0.5, 0.5, 0.5, 2.0], 2000);
    for i in 0..4 {
        assert!((x[i] - want[i]).abs() < 1e-7, "bfgs {x:?}");
        assert!((y[i] - want[i]).abs() < 1e-6, "pg {y:?}");
    }
    // Rosenbrock, interior minimum (1, 1), and with x ≤ 0.5 the boundary minimum (0.5, 0.25).
    let inner = Bounds {
        lo: vec![-2.0, -1.0],
        hi: vec![2.0, 3.0],
    };
    let x = solve(&ProjectedBfgs, &mut Rosenbrock, &inner, &[-1.2, 1.0], 200);
    assert!(
        (x[0] - 1.0).abs() < 1e-6 && (x[1] - 1.0).abs() < 1e-6,
        "{x:?}"
    );
    let cut = Bounds {
        lo: vec![-2.0, -1.0],
        hi: vec![0.5, 3.0],
    };
    let x = solve(&ProjectedBfgs, &mut Rosenbrock, &cut, &[-1.2, 1.0], 200);
    assert!(
        (x[0] - 0.5).abs() < 1e-7 && (x[1] - 0.25).abs() < 1e-6,
        "{x:?}"
    );
    let y = solve(
        &ProjectedGradient,
        &mut Rosenbrock,
        &cut,
        &[-1.2, 1.0],
        20000,
    );
    assert!(
        (y[0] - 0.5).abs() < 1e-5 && (y[1] - 0.25).abs() < 1e-4,
        "{y:?}"
    );
}

#[test]
fn holonomic_optimum_beats_lqr_and_makes_the_range_observable() {
    let s = single_start(fixed::<2, 2, 1>("holonomic"));
    let r = optimise_scenario(&s, &SynthesisOptions::default(), &mut |_| {}).unwrap();
    let (opt, lqr) = (&r.optimum, &r.lqr);
    assert!(opt.j < lqr.j, "J {} vs J_lqr {}", opt.j, lqr.j);
    // LQR drives x straight along its bearing ray: the Gramian is singular to round-off.
    assert!(
        lqr.gramian.min_eig.abs() < 1e-12 * lqr.gramian.trace,
        "{:?}",
        lqr.gramian
    );
    assert!(
        opt.gramian.min_eig > 1e-5 * opt.gramian.trace,
        "{:?}",
        opt.gramian
    );
    assert!(opt.gramian.min_eig > 1e6 * lqr.gramian.min_eig.abs().max(1e-300));
    // Still converges (Proposition 1): from ‖x0‖ = 5.7 to below 1e-3 at t_f = 10.
    assert!(opt.x_final.norm() < 1e-3, "{:?}", opt.x_final);
    assert!(r.theorem1_ok && opt.theorem1_margin > 0.0);
    for j in 0..4 {
        for &v in r.gains.as_array()[j].iter() {
            let [lo, hi] = s.optimiser.bounds[j];
            assert!(
                (lo..=hi).contains(&v),
                "k{} = {v} outside [{lo}, {hi}]",
                j + 1
            );
        }
    }
    // A first-order point, and the Hessian on the free gains says which kind.
    assert!(r.projected_gradient < 1e-5 * opt.j.abs());
    assert!(
        matches!(r.hessian.curvature, Curvature::Minimum | Curvature::Vertex),
        "{:?}",
        r.hessian
    );
}

#[test]
fn consensus_optimum_beats_lqr_with_a_better_gramian_and_is_deterministic() {
    let s = single_start(fixed::<3, 1, 2>("consensus"));
    let mut calls = 0;
    let r = optimise_scenario(&s, &SynthesisOptions::default(), &mut |_| calls += 1).unwrap();
    assert!(calls > 0);
    assert!(
        r.optimum.j < r.lqr.j,
        "J {} vs J_lqr {}",
        r.optimum.j,
        r.lqr.j
    );
    let (g, gl) = (&r.optimum.gramian, &r.lqr.gramian);
    assert!(g.min_eig > 100.0 * gl.min_eig, "{g:?} vs {gl:?}");
    assert!(g.trace > gl.trace);
    assert!(r.optimum.x_final.norm() < 1e-6);
    let again = optimise_scenario(&s, &SynthesisOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(again.gains, r.gains);
}

#[test]
fn projected_gradient_synthesis_also_beats_lqr() {
    // The two solvers may stop in different local minima of this non-convex J (and so end at
    // different w); each must still beat LQR at its own final weights.
    let mut s = single_start(fixed::<3, 1, 2>("consensus"));
    s.optimiser.max_iterations = 300;
    let opts = SynthesisOptions {
        method: SolverKind::ProjectedGradient,
        ..SynthesisOptions::default()
    };
    let pg = optimise_scenario(&s, &opts, &mut |_| {}).unwrap();
    assert!(pg.optimum.j < pg.lqr.j, "{} vs {}", pg.optimum.j, pg.lqr.j);
    assert!(pg.theorem1_ok);
    assert!(pg.optimum.gramian.min_eig > 100.0 * pg.lqr.gramian.min_eig);
}

/// splitmix64 in [0, 1), advancing `state`.
fn uniform(state: &mut u64) -> f64 {
    let mut r = obsloop::rng::SplitMix64(*state);
    let v = r.next_f64();
    *state = r.0;
    v
}

fn random_box_gains<const NU: usize>(state: &mut u64, bounds: &[[f64; 2]; 4]) -> Gains<Const<NU>> {
    let k = std::array::from_fn(|j| {
        std::array::from_fn(|_| bounds[j][0] + (bounds[j][1] - bounds[j][0]) * uniform(state))
    });
    Gains::new(k).unwrap()
}

#[test]
fn consensus_eigenvector_starts_stay_unobservable_whatever_the_gains() {
    // From an eigenvector of A − BK the state stays on its ray for every gain set (B = 1: for
    // x ⟂ 1, Kx = 0 so u = 0; for x ∥ 1, ẋ ∥ 1), and the ratios cannot see the scale along it.
    // x ⟂ 1 uses t_f = 3: beyond t ≈ 4.5 a perturbed trajectory crosses x1 = 0, where the
    // ratio output is undefined.
    let s = fixed::<3, 1, 2>("consensus");
    let mut ev = scenario_evaluator(&s);
    let mut rng = 5u64;
    let starts: [([f64; 3], f64); 4] = [
        ([1.0, 1.0, 1.0], 10.0),
        ([2.0, 2.0, 2.0], 10.0),
        ([1.0, -1.0, 0.0], 3.0),
        ([1.0, 0.0, -1.0], 3.0),
    ];
    for (x0, tf) in starts {
        ev.x0 = SVector::from(x0);
        ev.weights.tf = tf;
        let lqr = ev.evaluate(&Gains::LQR).unwrap();
        for _ in 0..6 {
            let g = random_box_gains::<1>(&mut rng, &s.optimiser.bounds);
            let e = ev.evaluate(&g).unwrap();
            let ratio = e.gramian.min_eig / e.gramian.trace;
            assert!(
                ratio.abs() < 1e-6,
                "x0 {x0:?} gains {g:?}: min_eig/trace = {ratio:e}"
            );
            // The nominal trajectory ignores S: identical to LQR's for x ⟂ 1, on the ray for x ∥ 1.
            let xf = e.x_final;
            if x0.iter().sum::<f64>() == 0.0 {
                assert!(
                    (xf - lqr.x_final).norm() <= 1e-9 * lqr.x_final.norm(),
                    "{xf:?} vs {:?}",
                    lqr.x_final
                );
                let expect = SVector::from(x0) * (-3.0 * tf).exp();
                assert!((xf - expect).norm() <= 1e-8 * expect.norm());
            } else {
                assert!(
                    (xf[1] - xf[0]).abs() <= 1e-9 * xf[0].abs()
                        && (xf[2] - xf[0]).abs() <= 1e-9 * xf[0].abs(),
                    "{xf:?}"
                );
            }
        }
    }
    // The same gains help from x0 = [1, 2, 3], off the eigenvectors.
    ev.x0 = SVector::from([1.0, 2.0, 3.0]);
    ev.weights.tf = 10.0;
    let off = ev
        .evaluate(&Gains::new([[1.0], [0.5], [1.0], [FRAC_PI_2]]).unwrap())
        .unwrap();
    assert!(
        off.gramian.min_eig / off.gramian.trace > 1e-3,
        "{:?}",
        off.gramian
    );
}

#[test]
fn holonomic_identical_gains_on_both_inputs_keep_the_ray_unobservable() {
    let s = fixed::<2, 2, 1>("holonomic");
    let mut ev = scenario_evaluator(&s);
    let mut rng = 9u64;
    for _ in 0..4 {
        let g = (*random_box_gains::<1>(&mut rng, &s.optimiser.bounds).as_array())
            .map(|r| [r[0], r[0]]);
        let e = ev.evaluate(&Gains::new(g).unwrap()).unwrap();
        assert!(
            e.gramian.min_eig.abs() < 1e-12 * e.gramian.trace,
            "{g:?}: {:?}",
            e.gramian
        );
    }
}

#[test]
fn theorem1_rule_lowers_w_until_the_margin_is_positive() {
    let mut s = single_start(fixed::<3, 1, 2>("consensus"));
    s.cost.w = 5.0;
    let r = optimise_scenario(&s, &SynthesisOptions::default(), &mut |_| {}).unwrap();
    assert!(
        r.weight_halvings >= 1,
        "w = 5 should violate l1 - w·l2 > 0 at the optimum"
    );
    assert_eq!(r.weights.w, 5.0 / f64::from(1u32 << r.weight_halvings));
    assert_eq!(r.weights.alpha, s.cost.alpha);
    assert!(r.theorem1_ok && r.optimum.theorem1_margin > 0.0);
    // The reported J and J_lqr are both at the final w.
    let mut ev = scenario_evaluator(&s);
    ev.weights = r.weights;
    assert!((ev.evaluate(&Gains::LQR).unwrap().j - r.lqr.j).abs() < 1e-9 * r.lqr.j.abs());
    assert!(r.optimum.j < r.lqr.j);
}

#[test]
fn j_is_unbounded_below_once_k1_may_grow() {
    // With k1 large, S drives x1 (the ratio's denominator) to 0 far faster than x2: y = x2/x1
    // and its sensitivity to x0 grow without bound, and so does w·l2. The k1 cap is what keeps
    // the problem well posed.
    let s = fixed::<2, 2, 1>("holonomic");
    let mut ev = scenario_evaluator(&s);
    let j = |ev: &mut obsloop::cost::CostEvaluator<'_, Const<2>, Const<2>, Const<1>, _>,
             k1: f64| {
        ev.evaluate(&Gains::new([[k1, 0.0], [0.5, 0.5], [0.0, 0.0], [FRAC_PI_2, 0.0]]).unwrap())
            .unwrap()
            .j
    };
    let (j1, j5, j10) = (j(&mut ev, 1.0), j(&mut ev, 5.0), j(&mut ev, 10.0));
    assert!(j1 > 0.0 && j5 < -1e4 && j10 < 1e3 * j5, "{j1} {j5} {j10}");
}

#[test]
fn a_start_outside_the_box_is_refused_by_name() {
    let mut s = fixed::<2, 2, 1>("holonomic");
    s.optimiser.bounds[0] = [0.0, 0.2];
    let e = optimise_scenario(&s, &SynthesisOptions::default(), &mut |_| {}).unwrap_err();
    assert!(
        matches!(e, SynthesisError::StartOutside { name: "k1", .. }),
        "{e}"
    );
    assert!(e.to_string().contains("optimiser.k1_bounds"), "{e}");
}

#[test]
fn perturbed_starts_break_the_input_symmetry_deterministically() {
    // Normalised start with identical gains on both inputs and k1 = 0 (pure LQR).
    let z = [0.0, 0.0, 0.1, 0.1, 0.5, 0.5, 0.0, 0.0];
    let a = obsloop::optimiser::starts(&z, 4, 2, 42);
    assert_eq!(a, obsloop::optimiser::starts(&z, 4, 2, 42));
    assert_eq!(a.len(), 5);
    assert_eq!(a[0], z);
    for s in &a[1..] {
        assert!(s[0] >= 0.1 && s[1] >= 0.1, "k1 must leave 0: {s:?}");
        for j in 0..4 {
            assert_ne!(s[2 * j], s[2 * j + 1], "inputs share k{}: {s:?}", j + 1);
        }
        assert!(s.iter().all(|v| (0.0..=1.0).contains(v)));
    }
    assert_ne!(a[1..], obsloop::optimiser::starts(&z, 4, 2, 43)[1..]);
}
