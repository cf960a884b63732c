//! The sensitivity integration (eq. `XK_0_dot`) allocates nothing per step: the workspace is
//! allocated once in the evaluator. The only allocations of an evaluation are the fixed few of
//! the final Gramian eigen-decomposition, so their count does not grow with the number of steps.

#[path = "common/alloc_count.rs"]
mod alloc_count;

use nalgebra::Const;
use obsloop::gains::rows;
use obsloop::ode::Tolerances;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensitivity::scenario_sensitivity;

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

#[test]
fn allocations_do_not_grow_with_the_number_of_steps() {
    let s: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap();
    let k = [[0.5, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]];
    let mut sens = scenario_sensitivity(&s);
    let mut count = |tol: Tolerances| {
        sens.tol = tol;
        sens.evaluate_raw(&rows(k)).unwrap();
        let mut r = None;
        let allocs = alloc_count::allocations_during(|| r = Some(sens.evaluate_raw(&rows(k))));
        (allocs, r.unwrap().unwrap().evaluation.stats.rhs_evals)
    };
    let (loose, loose_evals) = count(Tolerances::new(1e-6, 1e-8));
    let (tight, tight_evals) = count(Tolerances::TIGHT);
    assert!(
        tight_evals > 3 * loose_evals,
        "{loose_evals} vs {tight_evals} right-hand sides"
    );
    assert_eq!(
        loose, tight,
        "allocations grow with the steps: {loose} vs {tight}"
    );
    eprintln!(
        "{tight} allocations per evaluation ({loose_evals} and {tight_evals} right-hand sides)"
    );
    assert!(tight <= 8, "{tight} allocations per evaluation");
}

#[test]
fn adjoint_allocations_do_not_grow_with_the_number_of_steps() {
    let s: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap();
    let k = [[0.5, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]];
    let mut sens = scenario_sensitivity(&s);
    sens.method = obsloop::sensitivity::GradientMethod::Adjoint;
    // The checkpoints keep their capacity: once warm at the most steps, no step allocates.
    sens.tol = Tolerances::TIGHT;
    sens.evaluate_raw(&rows(k)).unwrap();
    let mut count = |tol: Tolerances| {
        sens.tol = tol;
        let mut r = None;
        let allocs = alloc_count::allocations_during(|| r = Some(sens.evaluate_raw(&rows(k))));
        (allocs, r.unwrap().unwrap().evaluation.stats.steps)
    };
    let (loose, loose_steps) = count(Tolerances::new(1e-6, 1e-8));
    let (tight, tight_steps) = count(Tolerances::TIGHT);
    assert!(
        tight_steps > 2 * loose_steps,
        "{loose_steps} vs {tight_steps} steps"
    );
    assert_eq!(
        loose, tight,
        "allocations grow with the steps: {loose} vs {tight}"
    );
    assert!(tight <= 8, "{tight} allocations per evaluation");
}
