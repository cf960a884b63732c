//! The forward-sensitivity gradient (eq. `XK_0_dot`) against independent truth: high-order
//! central differences of `J` computed by `cost::CostEvaluator`, both at tight tolerances.

use nalgebra::Const;
use nalgebra::SVector;
use obsloop::gains::{arrays, rows};

use obsloop::cost::scenario_evaluator;
use obsloop::gains::Gains;
use obsloop::ode::Tolerances;
use obsloop::rng::SplitMix64;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensitivity::{gradient, scenario_sensitivity};

fn fixed<const N: usize, const NU: usize, const M: usize>(
    name: &str,
) -> SizedScenario<Const<N>, Const<NU>, Const<M>> {
    SizedScenario::fixed(&Scenario::load(name).unwrap()).unwrap()
}

/// Random gains strictly inside the valid set, far enough from its bounds for the stencil.
fn random_gains<const NU: usize>(rng: &mut SplitMix64) -> [[f64; NU]; 4] {
    let ranges = [(0.1, 1.0), (0.5, 5.0), (-3.0, 3.0), (0.1, 1.4)];
    let per_input: [[f64; 4]; NU] =
        std::array::from_fn(|_| ranges.map(|(lo, hi)| rng.uniform(lo, hi)));
    std::array::from_fn(|j| std::array::from_fn(|i| per_input[i][j]))
}

/// Sixth-order central difference of `J` in gain `(j, i)`.
fn fd_gradient<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<Const<N>, Const<NU>, Const<M>>,
    x0: SVector<f64, N>,
    k: &[[f64; NU]; 4],
) -> [[f64; NU]; 4] {
    let mut ev = scenario_evaluator(s);
    ev.x0 = x0;
    ev.tol = Tolerances::TIGHT;
    arrays(&ev.central_difference_gradient(&rows(*k), 2e-3).unwrap())
}

/// Largest component-wise relative error, each component relative to `max(|fd|, 1e-3‖fd‖∞)` so
/// a component that vanishes is judged against the gradient's scale; and the norm-wise error.
fn compare<const NU: usize>(ad: &[[f64; NU]; 4], fd: &[[f64; NU]; 4]) -> (f64, f64) {
    let scale = fd.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let mut worst = 0.0f64;
    let mut err_inf = 0.0f64;
    for (a, f) in ad.iter().flatten().zip(fd.iter().flatten()) {
        worst = worst.max((a - f).abs() / f.abs().max(1e-3 * scale));
        err_inf = err_inf.max((a - f).abs());
    }
    (worst, err_inf / scale)
}

fn check<const N: usize, const NU: usize, const M: usize>(
    name: &str,
    mut x0: impl FnMut(&mut SplitMix64) -> SVector<f64, N>,
    cases: usize,
    seed: u64,
) {
    let s = fixed::<N, NU, M>(name);
    let mut rng = SplitMix64(seed);
    let mut sens = scenario_sensitivity(&s);
    sens.tol = Tolerances::TIGHT;
    let mut worst = 0.0f64;
    for case in 0..cases {
        let k = random_gains::<NU>(&mut rng);
        let start = if case == 0 { s.x0 } else { x0(&mut rng) };
        sens.x0 = start;
        let g = sens.evaluate_raw(&rows(k)).unwrap();
        let fd = fd_gradient(&s, start, &k);
        let (rel, norm_rel) = compare(&arrays(&g.dj_dk), &fd);
        eprintln!(
            "{name} x0={:?} k={k:?}\n  ad={:?}\n  fd={fd:?}\n  rel={rel:.2e} norm={norm_rel:.2e}",
            start.as_slice(),
            g.dj_dk
        );
        assert!(
            rel <= 1e-6,
            "{name} case {case}: component relative error {rel:e}\n ad {:?}\n fd {fd:?}",
            g.dj_dk
        );
        // Its value part is J itself: the same as the plain cost integration.
        let mut ev = scenario_evaluator(&s);
        ev.x0 = start;
        ev.tol = Tolerances::TIGHT;
        let j = ev.evaluate(&Gains::new(k).unwrap()).unwrap().j;
        assert!(
            (g.j() - j).abs() <= 1e-10 * j.abs().max(1.0),
            "J {} vs {j}",
            g.j()
        );
        worst = worst.max(rel);
    }
    eprintln!("{name}: worst component relative error {worst:.2e} over {cases} cases");
}

#[test]
fn holonomic_gradient_matches_sixth_order_differences() {
    check::<2, 2, 1>(
        "holonomic",
        |r| {
            let sign = if r.next_f64() < 0.5 { -1.0 } else { 1.0 };
            SVector::from([sign * r.uniform(2.0, 5.0), r.uniform(-5.0, 5.0)])
        },
        4,
        7,
    );
}

#[test]
fn consensus_gradient_matches_sixth_order_differences() {
    // x1 largest keeps x1 away from 0 along the closed loop, where the ratios are defined.
    check::<3, 1, 2>(
        "consensus",
        |r| {
            SVector::from([
                r.uniform(2.0, 3.0),
                r.uniform(0.5, 2.0),
                r.uniform(0.5, 2.0),
            ])
        },
        4,
        11,
    );
}

#[test]
fn gradient_vanishes_in_k2_k3_k4_at_k1_zero() {
    // S = k1·(…), so at k1 = 0 nothing but k1 moves J: a structural check independent of FD.
    let s = fixed::<2, 2, 1>("holonomic");
    let g = gradient(
        &s,
        &Gains::new([[0.0, 0.0], [1.0, 2.0], [0.5, -0.5], [0.3, 1.0]]).unwrap(),
    )
    .unwrap();
    for row in &g.dj_dk[1..] {
        for v in row {
            assert_eq!(*v, 0.0);
        }
    }
    assert!(g.dj_dk[0].iter().all(|v| v.abs() > 1e-6), "{:?}", g.dj_dk);
}

#[test]
fn default_tolerances_agree_with_tight_ones() {
    let s = fixed::<2, 2, 1>("holonomic");
    let k = [[0.5, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]];
    let mut sens = scenario_sensitivity(&s);
    let d = sens.evaluate_raw(&rows(k)).unwrap();
    sens.tol = Tolerances::TIGHT;
    let t = sens.evaluate_raw(&rows(k)).unwrap();
    let (rel, _) = compare(&arrays(&d.dj_dk), &arrays(&t.dj_dk));
    assert!(rel < 1e-7, "default vs tight gradient: {rel:e}");
    assert!((d.j() - t.j()).abs() < 1e-8 * t.j().abs());
}
