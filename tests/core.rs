//! The paper's closed forms and Proposition 1, checked on the library's controller and cost.

use nalgebra::Const;
use std::f64::consts::FRAC_PI_2;

use nalgebra::{DMatrix, SMatrix, SVector};
use proptest::prelude::*;

use obsloop::controller::{lyapunov_rate, s_diag, tv_opt_ctrl};
use obsloop::cost::{CostEvaluator, CostWeights, l1, scenario_evaluator};
use obsloop::gains::Gains;
use obsloop::measurement::{Linear, Model};
use obsloop::ode::Tolerances;
use obsloop::scenario::{Scenario, SizedScenario};

fn holonomic() -> SizedScenario<Const<2>, Const<2>, Const<1>> {
    SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap()
}

fn consensus() -> SizedScenario<Const<3>, Const<1>, Const<2>> {
    SizedScenario::fixed(&Scenario::load("consensus").unwrap()).unwrap()
}

#[test]
fn holonomic_lqr_is_identity() {
    let s = holonomic();
    assert!((s.lqr.p - SMatrix::<f64, 2, 2>::identity()).abs().max() < 1e-9);
    let x = SVector::<f64, 2>::new(4.0, -3.0);
    let u = tv_opt_ctrl(&s.lqr, Gains::<Const<2>>::LQR.as_array(), &x);
    assert!((u + x).abs().max() < 1e-9, "u_LQR = -x, got {u}");
}

#[test]
fn consensus_gain_is_one_over_sqrt3() {
    let s = consensus();
    for v in s.lqr.k.iter() {
        assert!((v - 1.0 / 3f64.sqrt()).abs() < 1e-9, "{}", s.lqr.k);
    }
    assert!(s.lqr.care_residual <= 1e-10);
}

#[test]
fn control_at_origin_is_zero_for_any_gains() {
    let s = holonomic();
    for k2 in [0.0, 1.0, 20.0] {
        let g = Gains::new([[1.0, 3.0], [k2, k2], [5.0, -5.0], [FRAC_PI_2, 0.0]]).unwrap();
        let u = tv_opt_ctrl(&s.lqr, g.as_array(), &SVector::zeros());
        assert_eq!(u, SVector::<f64, 2>::zeros());
    }
}

#[test]
fn control_is_finite_arbitrarily_close_to_origin() {
    let s = holonomic();
    let g = Gains::new([[1.0, 3.0], [0.0, 20.0], [5.0, -5.0], [FRAC_PI_2, 0.0]]).unwrap();
    for e in [1e-300, 1e-200, 1e-20, 1e-8] {
        let u = tv_opt_ctrl(&s.lqr, g.as_array(), &SVector::<f64, 2>::new(e, -e));
        assert!(u.iter().all(|v| v.is_finite()), "{u}");
    }
}

#[test]
fn a_valid_gain_set_that_overflows_falls_back_to_lqr_not_nan() {
    use obsloop::controller::Controller;
    use obsloop::stage::Stage;
    let s = holonomic();
    // Valid (finite, k1 >= 0), but k3·‖x‖ overflows f64: sin²(∞) is NaN.
    let g = Gains::new([[1.0, 1.0], [0.0, 0.0], [1.3e308, 1.3e308], [0.0, 0.0]]).unwrap();
    let x = SVector::<f64, 2>::new(4.0, 4.0);
    assert!(
        tv_opt_ctrl(&s.lqr, g.as_array(), &x)
            .iter()
            .any(|v| !v.is_finite())
    );
    let mut c = Controller::new(s.lqr, g);
    let mut u = SVector::<f64, 2>::zeros();
    c.step(&x, &mut u);
    assert_eq!(u, -(s.lqr.k * x), "not the LQR law: {u}");
}

/// Eq. `Gamma`'s first term written as the paper writes it.
fn gamma_literal(
    s: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    g: &Gains<Const<2>>,
    x: &SVector<f64, 2>,
) -> f64 {
    let sd = s_diag(g.as_array(), x.norm());
    let sm = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::from(sd));
    let pb = s.lqr.p * s.lqr.b;
    let inner = s.lqr.r_inv + sm * 2.0 + sm * s.lqr.r * sm;
    (x.transpose() * (pb * inner * pb.transpose() + s.lqr.q) * x)[0]
}

fn gains_strategy() -> impl Strategy<Value = Gains<Const<2>>> {
    (
        prop::array::uniform2(0.0..5.0f64),
        prop::array::uniform2(0.0..20.0f64),
        prop::array::uniform2(-5.0..5.0f64),
        prop::array::uniform2(0.0..=FRAC_PI_2),
    )
        .prop_map(|(a, b, c, d)| Gains::new([a, b, c, d]).unwrap())
}

proptest! {
    /// Proposition 1: `V̇ = xᵀ(−Q − PBR⁻¹BᵀP − 2PBSBᵀP)x < 0` for every valid gain set.
    #[test]
    fn proposition1_lyapunov_rate_is_negative(g in gains_strategy(), x in prop::array::uniform2(-50.0..50.0f64)) {
        let s = holonomic();
        let x = SVector::from(x);
        prop_assume!(x.norm() > 1e-6);
        let v = lyapunov_rate(&s.lqr, &g, &x);
        let bound = -(x.transpose() * s.lqr.q * x)[0];
        prop_assert!(v <= bound * (1.0 - 1e-12), "V' = {v}, bound {bound}");
    }

    #[test]
    fn gamma_matches_the_papers_matrix_form(g in gains_strategy(), x in prop::array::uniform2(-10.0..10.0f64)) {
        let s = holonomic();
        let x = SVector::from(x);
        prop_assume!(x.norm() > 1e-6);
        let u = tv_opt_ctrl(&s.lqr, g.as_array(), &x);
        let lit = gamma_literal(&s, &g, &x);
        prop_assert!((l1(&s.lqr, &x, &u) - lit).abs() <= 1e-10 * lit.abs().max(1.0));
    }
}

#[test]
fn consensus_proposition1_holds_too() {
    let s = consensus();
    let g = Gains::new([[0.8], [1.0], [-2.0], [1.0]]).unwrap();
    for x in [[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0], [1e-3, -1e-3, 5.0]] {
        let x = SVector::from(x);
        assert!(lyapunov_rate(&s.lqr, &g, &x) < 0.0);
    }
}

fn relerr(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

/// Default tolerances agree with a tight reference integration to 1e-8 relative.
#[test]
fn default_integration_matches_tight_reference() {
    let h = holonomic();
    let c = consensus();
    let hg = [
        Gains::<Const<2>>::LQR,
        Gains::new([[0.5, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]]).unwrap(),
        Gains::new([[1.0, 0.0], [0.5, 0.5], [1.5, 0.0], [FRAC_PI_2, 0.0]]).unwrap(),
    ];
    for g in &hg {
        let a = scenario_evaluator(&h).evaluate(g).unwrap();
        let mut tight = scenario_evaluator(&h);
        tight.tol = Tolerances::TIGHT;
        let b = tight.evaluate(g).unwrap();
        assert!(relerr(a.j, b.j) < 1e-8, "J {} vs {}", a.j, b.j);
        assert!(relerr(a.gramian.trace, b.gramian.trace) < 1e-8);
        assert!((a.gramian.matrix - b.gramian.matrix).abs().max() < 1e-8 * b.gramian.trace);
    }
    let g = Gains::new([[0.7], [1.0], [2.0], [0.3]]).unwrap();
    let a = scenario_evaluator(&c).evaluate(&g).unwrap();
    let mut tight = scenario_evaluator(&c);
    tight.tol = Tolerances::TIGHT;
    let b = tight.evaluate(&g).unwrap();
    assert!(relerr(a.j, b.j) < 1e-8, "J {} vs {}", a.j, b.j);
    assert!(relerr(a.gramian.trace, b.gramian.trace) < 1e-8);
}

/// The finite-horizon linear Gramian `∫₀^tf e^{Āᵀt}CᵀCe^{Āt}dt`, by the Lyapunov identity
/// `ĀᵀW + WĀ = e^{Āᵀtf}CᵀCe^{Ātf} − CᵀC`, solved with a Kronecker system (fine for n = 2).
fn linear_gramian(abar: &DMatrix<f64>, c: &DMatrix<f64>, tf: f64) -> DMatrix<f64> {
    let n = abar.nrows();
    let e = (abar * tf).exp();
    let ctc = c.transpose() * c;
    let rhs = e.transpose() * &ctc * &e - ctc;
    let id = DMatrix::<f64>::identity(n, n);
    let kron = id.kronecker(&abar.transpose()) + abar.transpose().kronecker(&id);
    let w = kron
        .lu()
        .solve(&DMatrix::from_column_slice(n * n, 1, rhs.as_slice()))
        .unwrap();
    DMatrix::from_column_slice(n, n, w.as_slice())
}

#[test]
fn empirical_gramian_of_linear_output_is_the_linear_gramian() {
    let h = holonomic();
    let c = SMatrix::<f64, 1, 2>::new(1.0, 0.3);
    let model: Model<Const<2>, Const<1>> = Model::Linear(Linear { c });
    // A stable non-trivial closed loop: A = [[0,1],[-1,-0.5]] is not holonomic's, so build an LQR.
    let sys = obsloop::system::LinearSystem {
        a: DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -1.0, -0.5]),
        b: DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 1.0]),
        q: DMatrix::identity(2, 2),
        r: DMatrix::identity(2, 2),
    };
    let lqr = obsloop::system::Lqr::new(&sys, Const::<2>, Const::<2>).unwrap();
    for eps in [1e-1, 1e-2, 1e-4] {
        let w = CostWeights {
            eps,
            state_scale: 1.0,
            tf: 10.0,
            alpha: 3.0,
            w: 1.0,
            objective: Default::default(),
        };
        let mut ev = CostEvaluator::new(&lqr, &model, w, h.x0);
        ev.tol = Tolerances::TIGHT;
        let got = ev.evaluate(&Gains::LQR).unwrap().gramian.matrix;
        let abar = DMatrix::from_column_slice(2, 2, lqr.a_closed().as_slice());
        let want = linear_gramian(&abar, &DMatrix::from_column_slice(1, 2, c.as_slice()), 10.0);
        let err = (DMatrix::from_column_slice(2, 2, got.as_slice()) - &want)
            .abs()
            .max();
        assert!(err < 1e-9 * want.abs().max(), "eps {eps}: {got} vs {want}");
    }
}

/// The paper's central observation: under LQR the bearing `x2/x1` sees nothing of the range.
#[test]
fn bearing_under_lqr_is_rank_deficient_and_augmented_is_not() {
    let h = holonomic();
    let lqr = scenario_evaluator(&h).evaluate(&Gains::LQR).unwrap();
    assert!(
        lqr.gramian.min_eig.abs() < 1e-6 * lqr.gramian.trace,
        "{:?}",
        lqr.gramian
    );
    let g = Gains::new([[1.0, 0.0], [0.5, 0.5], [1.5, 0.0], [FRAC_PI_2, 0.0]]).unwrap();
    let aug = scenario_evaluator(&h).evaluate(&g).unwrap();
    assert!(aug.gramian.min_eig > 1e3 * lqr.gramian.min_eig.abs().max(1e-12));
    assert!(
        aug.x_final.norm() < 1e-2 * h.x0.norm(),
        "closed loop converges: {}",
        aug.x_final
    );
}

#[test]
fn theorem1_margin_positive_for_default_settings() {
    let h = holonomic();
    let ev = scenario_evaluator(&h).evaluate(&Gains::LQR).unwrap();
    assert!(!ev.theorem1_violated(), "margin {}", ev.theorem1_margin);
    // alpha < 2 breaks the condition for the non-Lipschitz bearing: l2 ~ e^{-alpha t}, l1 ~ e^{-2t}.
    let mut w = CostWeights::from(&h.cost);
    w.alpha = 1.0;
    let ev = CostEvaluator::new(&h.lqr, &h.model, w, h.x0)
        .evaluate(&Gains::LQR)
        .unwrap();
    assert!(ev.theorem1_violated(), "margin {}", ev.theorem1_margin);
}
