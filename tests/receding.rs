//! One receding-horizon replan (`optimiser::receding::replan`) as a library function: warm
//! started from the gains in force, its result valid and, under the same `J` evaluated
//! independently, not worse than that start; a second replan from its own result finds nothing
//! better by the margin.

use nalgebra::Const;
use nalgebra::SVector;

use obsloop::cost::CostEvaluator;
use obsloop::gains::Gains;
use obsloop::optimiser::SynthesisError;
use obsloop::optimiser::SynthesisOptions;
use obsloop::optimiser::receding::{ReplanCost, improves, replan};
use obsloop::scenario::{Receding, Scenario, SizedScenario};

fn holonomic() -> SizedScenario<Const<2>, Const<2>, Const<1>> {
    SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap()
}

const RECEDING: Receding = Receding {
    replan_period: 1.0,
    horizon: 3.0,
    margin: 0.01,
    ..Receding::DEFAULT
};

/// `J` of `g` from `x_hat` over the replan's horizon, by a fresh evaluator.
fn j(
    s: &SizedScenario<Const<2>, Const<2>, Const<1>>,
    x_hat: SVector<f64, 2>,
    g: &Gains<Const<2>>,
) -> f64 {
    let c = ReplanCost::new(s, &RECEDING, &x_hat);
    let mut e = CostEvaluator::new(&c.lqr, &s.model, c.weights, x_hat);
    e.evaluate(g).unwrap().j
}

fn flat(g: &Gains<Const<2>>) -> Vec<f64> {
    g.as_array().iter().flatten().copied().collect()
}

#[test]
fn a_replan_is_warm_started_and_never_worse_than_its_start() {
    let s = holonomic();
    let x_hat = SVector::from([2.5, 1.5]);
    let in_force = Gains::new([[0.4, 0.2], [1.0, 2.0], [1.5, 0.5], [0.5, 1.0]]).unwrap();
    // A replan's J is that of the normalised state x/s (issue 29): at s = ‖x̂‖/‖x0‖ ≈ 0.5, l1
    // counts 1/s² ≈ 4 times and the Gramian is that of a state of ‖x0‖'s size, so these gains
    // leave under 1 % to gain (31.17 -> 30.95), and the margin here is 0.1 %.
    let rec = Receding {
        margin: 0.001,
        ..RECEDING
    };
    let p = replan(&s, x_hat, &in_force, &rec, &SynthesisOptions::default()).unwrap();

    // Warm start: the first search starts from the gains in force (inside the box here).
    assert_eq!(p.starts[0].start, flat(&in_force));
    // The result is a valid gain set inside the [optimiser] box.
    let g = Gains::from_rows(*p.gains.as_array()).unwrap();
    for (row, [lo, hi]) in g.as_array().iter().zip(s.optimiser.bounds) {
        assert!(row.iter().all(|v| (lo..=hi).contains(v)), "{row:?}");
    }
    // Under the same J, checked by an independent evaluator: not worse than the start.
    let (before, after) = (j(&s, x_hat, &in_force), j(&s, x_hat, &p.gains));
    assert_eq!((p.j_before, p.j_after), (before, after));
    assert!(after <= before, "J {before} -> {after}");
    assert_eq!(p.better, improves(before, after, rec.margin));
    assert!(
        p.better,
        "from these gains J should fall: {before} -> {after}"
    );

    // Warm-started from its own result, the next replan finds nothing better by the margin.
    let q = replan(&s, x_hat, &p.gains, &rec, &SynthesisOptions::default()).unwrap();
    assert_eq!(q.starts[0].start, flat(&p.gains));
    assert!(!q.better, "J {} -> {}", q.j_before, q.j_after);
    assert!(q.j_after <= q.j_before);
}

#[test]
fn gains_in_force_outside_the_box_are_beaten_only_under_their_own_j() {
    // LQR (k1 = 0, k2 = 0 < the box's 0.5): the warm start is projected into the box, but the
    // verdict is against J of the gains really in force.
    let s = holonomic();
    let x_hat = SVector::from([3.0, 2.0]);
    let p = replan(
        &s,
        x_hat,
        &Gains::LQR,
        &RECEDING,
        &SynthesisOptions::default(),
    )
    .unwrap();
    assert_eq!(p.j_before, j(&s, x_hat, &Gains::LQR));
    assert_eq!(p.j_after, j(&s, x_hat, &p.gains));
    assert_eq!(p.better, improves(p.j_before, p.j_after, RECEDING.margin));
    assert!(p.j_after.is_finite());
}

#[test]
fn a_non_finite_estimate_is_refused() {
    let s = holonomic();
    for x in [[f64::NAN, 1.0], [1.0, f64::INFINITY]] {
        let r = replan(
            &s,
            SVector::from(x),
            &s.gains,
            &RECEDING,
            &SynthesisOptions::default(),
        );
        assert!(matches!(r, Err(SynthesisError::NonFiniteEstimate)), "{r:?}");
    }
}

#[test]
fn the_margin_is_relative_to_the_gains_in_force() {
    assert!(improves(10.0, 9.8, 0.01));
    assert!(!improves(10.0, 9.95, 0.01));
    assert!(!improves(10.0, 10.0, 0.0));
    // Negative J (the observability term dominates): the margin is of |J|.
    assert!(improves(-10.0, -10.2, 0.01));
    assert!(!improves(-10.0, -10.05, 0.01));
    assert!(!improves(10.0, f64::NAN, 0.01));
    assert!(!improves(f64::NAN, 1.0, 0.01));
}

/// A replan whose deadline has passed stops each search after its first accepted step, at its
/// best point so far, and says so: the result is still valid and no worse than the gains in
/// force under the replan's own `J`. The same replan without a deadline runs on.
#[test]
fn a_replan_past_its_deadline_is_cut_short_at_its_best_point() {
    let s = holonomic();
    let x_hat = SVector::from([2.5, 1.5]);
    let in_force = Gains::new([[0.4, 0.2], [1.0, 2.0], [1.5, 0.5], [0.5, 1.0]]).unwrap();
    let cut = SynthesisOptions {
        deadline: Some(std::time::Instant::now()),
        ..SynthesisOptions::default()
    };
    let p = replan(&s, x_hat, &in_force, &RECEDING, &cut).unwrap();
    assert!(p.cut_short, "{p:?}");
    for o in &p.starts {
        assert_eq!(o.termination.as_str(), "cut short at its deadline", "{o:?}");
        assert!(o.iterations <= 1, "{o:?}");
    }
    assert!(p.j_after <= p.j_before, "{} > {}", p.j_after, p.j_before);
    assert_eq!(p.j_after, j(&s, x_hat, &p.gains));

    let full = replan(
        &s,
        x_hat,
        &in_force,
        &RECEDING,
        &SynthesisOptions::default(),
    )
    .unwrap();
    assert!(!full.cut_short, "{full:?}");
    assert!(
        full.iterations > p.iterations,
        "{} vs {}",
        full.iterations,
        p.iterations
    );
}
