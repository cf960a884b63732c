//! The sensitivity integration (eq. `XK_0_dot`) allocates nothing per step: the workspace is
//! allocated once in the evaluator. The only allocations of an evaluation are the fixed few of
//! the final Gramian eigen-decomposition, so their count does not grow with the number of steps.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use obsloop::ode::Tolerances;
use obsloop::scenario::{Fixed, Scenario};
use obsloop::sensitivity::scenario_sensitivity;

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only the test's own thread is counted: the test harness allocates on other threads.
    static COUNTED: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTED.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn allocations_do_not_grow_with_the_number_of_steps() {
    let s: Fixed<2, 2, 1> = Fixed::new(&Scenario::load("holonomic").unwrap()).unwrap();
    let k = [[0.5, 0.1], [1.0, 1.0], [1.0, 1.0], [0.5, 0.5]];
    let mut sens = scenario_sensitivity(&s);
    let mut count = |tol: Tolerances| {
        sens.tol = tol;
        sens.evaluate_raw(&k).unwrap();
        let before = ALLOCS.load(Ordering::SeqCst);
        COUNTED.with(|c| c.set(true));
        let r = sens.evaluate_raw(&k);
        COUNTED.with(|c| c.set(false));
        let allocs = ALLOCS.load(Ordering::SeqCst) - before;
        (allocs, r.unwrap().evaluation.stats.rhs_evals)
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
