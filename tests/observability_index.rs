//! The EKF's live observability index (`Ekf::observability_index`) separates the gain sets on
//! holonomic: pure LQR keeps the state on its bearing ray, where the ratio sensor sees one
//! direction only, so λ_min of the windowed information stays at the noise floor; the optimised
//! and hand-tuned gains bend the path off the ray and λ_min rises far above it.

use nalgebra::Const;
use obsloop::gains::Gains;
use obsloop::optimiser::{SynthesisOptions, optimise_scenario};
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sim::{HOLONOMIC_HAND_TUNED, Loop, Stages};

fn holonomic() -> SizedScenario<Const<2>, Const<2>, Const<1>> {
    SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap()
}

/// `(λ_min, 1/cond)` of the index at t = 0.5 s and 1 s (one window), controller on the estimate.
fn index_over_first_window(
    s: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    gains: Gains<Const<2>>,
    seed: u64,
) -> Vec<(f64, f64)> {
    let mut lp = Loop::new(Stages::new(s, gains, s.x0, seed), true);
    let half_s = (0.5 / s.ekf.sample_period).round() as usize;
    let mut out = Vec::new();
    for k in 1..=2 * half_s {
        lp.tick();
        if k % half_s == 0 {
            let i = lp.stages.ekf.observability_index();
            out.push((i.lambda_min, 1.0 / i.cond));
        }
    }
    out
}

/// Over the first second (the index's window; later the state nears the origin, where the
/// ratio sensor's gain `1/x1` grows without bound and every gain set's index climbs): LQR's
/// `λ_min/λ_max` stays below 1e-5, what leaks in through the estimate's noise off the ray; the
/// optimised and hand-tuned gains' stay above 5e-5, and `λ_min` orders LQR < optimised <
/// hand-tuned by at least 10× at each instant, for every seed.
#[test]
fn the_index_separates_lqr_from_the_augmented_gains_on_holonomic() {
    let s = holonomic();
    let opt = optimise_scenario(&s, &SynthesisOptions::default(), &mut |_| {})
        .unwrap()
        .gains;
    let hand = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    for seed in 1..=5 {
        let lqr = index_over_first_window(&s, Gains::LQR, seed);
        let opt = index_over_first_window(&s, opt, seed);
        let hand = index_over_first_window(&s, hand, seed);
        for (t, ((l, o), h)) in lqr.iter().zip(&opt).zip(&hand).enumerate() {
            let at = format!("seed {seed}, t = {} s", 0.5 * (t + 1) as f64);
            assert!(l.1 < 1e-5, "{at}: LQR λ_min/λ_max {}", l.1);
            assert!(o.1 > 5e-5 && h.1 > 5e-5, "{at}: {o:?} {h:?}");
            assert!(
                10.0 * l.0 < o.0,
                "{at}: λ_min LQR {} vs optimised {}",
                l.0,
                o.0
            );
            assert!(
                10.0 * o.0 < h.0,
                "{at}: λ_min optimised {} vs hand-tuned {}",
                o.0,
                h.0
            );
        }
    }
}

#[test]
fn the_index_is_the_eigenvalues_of_the_information() {
    let s = holonomic();
    let mut lp = Loop::new(
        Stages::new(&s, Gains::new(HOLONOMIC_HAND_TUNED).unwrap(), s.x0, 3),
        true,
    );
    for _ in 0..60 {
        lp.tick();
    }
    let info = lp.stages.ekf.information();
    let eig = nalgebra::DMatrix::from_column_slice(2, 2, info.as_slice()).symmetric_eigenvalues();
    let idx = lp.stages.ekf.observability_index();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * b.abs().max(1e-300);
    assert!(close(idx.lambda_min, eig.min()), "{idx:?} vs {eig}");
    assert!(close(idx.lambda_max, eig.max()), "{idx:?} vs {eig}");
    assert!(close(idx.cond, eig.max() / eig.min()), "{idx:?}");
}
