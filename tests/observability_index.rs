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

/// `scenario` with its whole geometry scaled by `c`: `x0`, the estimate's prior offset and
/// spread (`P0·c²`), the process noise (`q·c²`), and for a range sensor its beacons and noise.
/// Gains with `k2 = k3 = 0` make `S` constant, so the loop is linear and the run from `c·x0` is
/// the run from `x0` scaled by `c` (sample for sample, same seeds).
fn scaled(name: &str, c: f64) -> Scenario {
    let mut s = Scenario::load(name).unwrap();
    s.cost.x0.iter_mut().for_each(|v| *v *= c);
    s.ekf.x_hat0_offset.iter_mut().for_each(|v| *v *= c);
    s.ekf.p0 *= c * c;
    s.ekf.process_noise *= c * c;
    if let obsloop::scenario::MeasurementSpec::Range { beacons, .. } = &mut s.measurement {
        beacons.iter_mut().flatten().for_each(|v| *v *= c);
        s.noise_std.iter_mut().for_each(|v| *v *= c);
    }
    s
}

/// The index after one window (1 s) of `name` at scale `c`, on different constant `S` per input.
fn index_after_one_window<const N: usize, const M: usize>(
    name: &str,
    c: f64,
) -> obsloop::ekf::ObservabilityIndex {
    let s = SizedScenario::<Const<N>, Const<2>, Const<M>>::fixed(&scaled(name, c)).unwrap();
    let half_pi = std::f64::consts::FRAC_PI_2;
    let g = Gains::new([[2.0, 0.0], [0.0; 2], [0.0; 2], [half_pi; 2]]).unwrap();
    let mut lp = Loop::new(Stages::new(&s, g, s.x0, 7), true);
    for _ in 0..(1.0 / s.ekf.sample_period).round() as usize {
        lp.tick();
    }
    lp.stages.ekf.observability_index()
}

/// The scale-free index is that of the geometry, not of `‖x̂‖`: the same run at `x0` and at
/// `1e-3·x0` agrees within 10 % on holonomic (bearing) and auv-range (range), and so does the
/// condition number; the raw `λ_min` of holonomic's bearing grows by `1/c² = 1e6`.
#[test]
fn the_scale_free_index_does_not_depend_on_the_state_scale() {
    let c = 1e-3;
    let rel = |a: f64, b: f64| (a / b - 1.0).abs();
    let cases = [
        (
            "holonomic",
            index_after_one_window::<2, 1>("holonomic", 1.0),
            index_after_one_window::<2, 1>("holonomic", c),
        ),
        (
            "auv-range",
            index_after_one_window::<4, 1>("auv-range", 1.0),
            index_after_one_window::<4, 1>("auv-range", c),
        ),
    ];
    for (name, big, small) in cases {
        eprintln!("{name}: at x0 {big:?}\n{name}: at 1e-3·x0 {small:?}");
        assert!(big.lambda_min_rel > 0.0, "{name}: {big:?}");
        assert!(
            rel(small.lambda_min_rel, big.lambda_min_rel) < 0.1,
            "{name}: scale-free λ_min {} at x0 vs {} at 1e-3·x0",
            big.lambda_min_rel,
            small.lambda_min_rel
        );
        assert!(
            rel(small.cond, big.cond) < 0.1,
            "{name}: {big:?} vs {small:?}"
        );
    }
    let (_, big, small) = cases[0];
    let raw = small.lambda_min / big.lambda_min;
    assert!(
        (0.5e6..2e6).contains(&raw),
        "holonomic raw λ_min grew by {raw:e}, expected about 1/c² = 1e6"
    );
}
