//! The closed loop on the paper's holonomic example: the augmented control makes the EKF
//! converge, LQR leaves the range along the bearing ray unobserved.

use nalgebra::Const;
use nalgebra::SVector;
use obsloop::gains::Gains;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sim::{HOLONOMIC_HAND_TUNED, Loop, SimOptions, SimRun, Stages, simulate};

fn holonomic() -> SizedScenario<Const<2>, Const<2>, Const<1>> {
    SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap()
}

fn run(gains: Gains<Const<2>>, seed: u64, use_estimate: bool) -> SimRun {
    let opts = SimOptions {
        seed,
        use_estimate,
        ..SimOptions::default()
    };
    simulate(&holonomic(), gains, &opts).unwrap()
}

const SEEDS: [u64; 4] = [1, 2, 3, 42];

#[test]
fn augmented_control_makes_the_estimate_converge() {
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    for use_estimate in [false, true] {
        for seed in SEEDS {
            let s = run(g, seed, use_estimate).summary;
            let ratio = s.estimate_error_initial / s.estimate_error_rms_last20;
            assert!(
                ratio >= 10.0,
                "seed {seed}, estimate feedback {use_estimate}: error ratio {ratio}"
            );
            assert!(
                s.inside_3sigma_fraction >= 0.9,
                "seed {seed}: inside 3σ {}",
                s.inside_3sigma_fraction
            );
            let xf = SVector::<f64, 2>::from_column_slice(&s.state_final);
            assert!(xf.norm() < 0.01, "seed {seed}: final state {xf}");
            // Near the origin x1 may cross 0, where a bearing is undefined: those updates are
            // skipped, a handful at most.
            assert!(
                s.skipped_updates <= 3,
                "seed {seed}: {} skipped",
                s.skipped_updates
            );
        }
    }
}

#[test]
fn lqr_leaves_the_range_unobserved() {
    for use_estimate in [false, true] {
        for seed in SEEDS {
            let r = run(Gains::LQR, seed, use_estimate);
            let s = &r.summary;
            let ratio = s.estimate_error_initial / s.estimate_error_rms_last20;
            assert!(
                ratio < 10.0,
                "seed {seed}, estimate feedback {use_estimate}: ratio {ratio}"
            );
            assert!(
                s.estimate_error_final > 0.3 * s.estimate_error_initial,
                "seed {seed}: final error {}",
                s.estimate_error_final
            );
            if !use_estimate {
                // The filter knows it does not know: σ stays of the order of its prior (the
                // augmented runs end with σ ≈ 1e-4).
                let last = r.sigma.last().unwrap();
                assert!(last.iter().all(|&v| v > 0.3), "seed {seed}: σ {last:?}");
            }
        }
    }
}

#[test]
fn lqr_cost_matches_the_riccati_value() {
    // ∫₀^∞ l1 dt = x0ᵀ P x0 = 32 for P = I, x0 = [4, 4]; the zero-order hold over 0.05 s and the
    // horizon of 10 s change it by well under 0.1.
    let s = run(Gains::LQR, 1, false).summary;
    assert!((s.j - 32.0).abs() < 0.1, "J = {}", s.j);
}

#[test]
fn same_seed_is_bit_identical_and_different_seed_differs() {
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    let a = run(g, 7, true);
    let b = run(g, 7, true);
    let c = run(g, 8, true);
    let bits = |r: &SimRun| -> Vec<u64> {
        r.x.iter()
            .chain(&r.x_hat)
            .chain(&r.sigma)
            .chain(&r.u)
            .chain(&r.y)
            .flatten()
            .chain(&r.nis)
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a.summary, b.summary);
    assert_ne!(bits(&a), bits(&c));
}

#[test]
fn singular_ratio_never_produces_nan() {
    // x1 = 0 exactly: x2/x1 is undefined at x0 and LQR keeps x1 = 0 for ever.
    let f = holonomic();
    for (gains, use_estimate) in [
        (Gains::LQR, true),
        (Gains::new(HOLONOMIC_HAND_TUNED).unwrap(), true),
        (Gains::LQR, false),
    ] {
        let opts = SimOptions {
            seed: 3,
            use_estimate,
            x0: Some(vec![0.0, 4.0]),
            tf: None,
            ..SimOptions::default()
        };
        let r = simulate(&f, gains, &opts).unwrap();
        for series in [&r.x_hat, &r.sigma, &r.u, &r.y] {
            assert!(series.iter().flatten().all(|v| v.is_finite()));
        }
        assert!(r.nis.iter().all(|v| v.is_finite()));
        // x1 stays 0, so every reading is invalid and every update skipped.
        assert_eq!(r.summary.invalid_readings as usize, r.t.len());
        assert_eq!(r.summary.skipped_updates as usize, r.t.len());
        assert!(r.skipped.iter().all(|&s| s));
    }
}

#[test]
fn loop_tick_order_feeds_the_filter_the_previous_control() {
    let f = holonomic();
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    let mut lp = Loop::new(Stages::new(&f, g, f.x0, 5), true);
    lp.tick();
    assert_eq!(lp.x, f.x0, "tick 0 publishes x0");
    assert_eq!(lp.ekf_input.u, SVector::<f64, 2>::zeros());
    let u0 = lp.u;
    lp.tick();
    assert_eq!(lp.ekf_input.u, u0, "tick 1 predicts with u0");
    let expected = f.x0 + u0 * f.ekf.sample_period;
    assert!((lp.x - expected).norm() < 1e-14, "A = 0: x1 = x0 + T·u0");
}

#[test]
fn bad_options_are_refused_with_the_field() {
    let f = holonomic();
    let mut opts = SimOptions {
        x0: Some(vec![1.0]),
        ..SimOptions::default()
    };
    let e = simulate(&f, Gains::LQR, &opts).unwrap_err().to_string();
    assert!(e.contains("x0"), "{e}");
    opts.x0 = Some(vec![1.0, f64::NAN]);
    let e = simulate(&f, Gains::LQR, &opts).unwrap_err().to_string();
    assert!(e.contains("x0[1]"), "{e}");
    opts.x0 = None;
    opts.tf = Some(-1.0);
    assert!(simulate(&f, Gains::LQR, &opts).is_err());
}

#[test]
fn csv_has_one_row_per_sample() {
    let r = run(Gains::LQR, 1, false);
    let mut buf = Vec::new();
    r.write_csv(&mut buf).unwrap();
    let text = String::from_utf8(buf).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t,x1,x2,x_hat1,x_hat2,sigma1,sigma2,u1,u2,y1,y_valid,nis,skipped"
    );
    assert_eq!(lines.count(), r.t.len());
    assert_eq!(r.t.len(), 201);
}

/// A measurement lost before the EKF (as a lost sample in the runtime): the filter and the
/// controller skip that tick, the plant holds the previous control, and at the next sample the
/// EKF predicts twice (through the gap, then to the sample) before its update. Checked against
/// a filter stepped by hand with `predict` and `update`, bit for bit.
#[test]
fn a_dropped_measurement_is_predicted_through() {
    let f = holonomic();
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    let k = 40;
    let opts = SimOptions {
        seed: 5,
        use_estimate: true,
        dropped: vec![k],
        ..SimOptions::default()
    };
    let run = simulate(&f, g, &opts).unwrap();
    assert_eq!(run.summary.gap_predictions, 1);
    assert_eq!(
        run.x_hat[k as usize],
        run.x_hat[k as usize - 1],
        "no estimate at the lost tick"
    );
    assert_eq!(
        run.u[k as usize],
        run.u[k as usize - 1],
        "the control is held"
    );

    // By hand: the same stages, the EKF stepped directly.
    let mut lp = Loop::new(Stages::new(&f, g, f.x0, opts.seed), true);
    for _ in 0..k {
        lp.tick();
    }
    let mut ekf = lp.stages.ekf.clone();
    let u = lp.u;
    lp.tick_dropping();
    lp.tick();
    ekf.predict(&u);
    ekf.predict(&u);
    ekf.update(&lp.reading.y, lp.reading.valid);
    assert_eq!(ekf.x_hat(), &lp.estimate.x_hat);
    assert_eq!(
        lp.estimate.x_hat.as_slice(),
        run.x_hat[k as usize + 1].as_slice()
    );
    assert_eq!(lp.stages.ekf.gap_predictions(), 1);
}
