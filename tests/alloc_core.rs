//! `u(x)` (eq. `TV_opt_ctrl`) allocates nothing: proved with a counting global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::SVector;

use obsloop::controller::Controller;
use obsloop::gains::Gains;
use obsloop::scenario::{Fixed, Scenario};
use obsloop::stage::Stage;

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only the test's own thread is counted: the harness allocates on its other threads.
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
fn controller_step_allocates_nothing() {
    let s: Fixed<2, 2, 1> = Fixed::new(&Scenario::load("holonomic").unwrap()).unwrap();
    let g = Gains::new([[1.0, 0.2], [0.5, 0.5], [1.5, 0.3], [1.5, 0.0]]).unwrap();
    let mut c = Controller::new(s.lqr, g);
    let mut u = SVector::<f64, 2>::zeros();
    let mut acc = 0.0;
    COUNTED.with(|c| c.set(true));
    let before = ALLOCS.load(Ordering::SeqCst);
    for i in 0..10_000 {
        let x = SVector::<f64, 2>::new(4.0 - i as f64 * 1e-3, 4.0 + i as f64 * 1e-4);
        c.step(&x, &mut u);
        if i == 5_000 {
            c.set_gains(Gains::LQR);
        }
        acc += u[0];
    }
    let after = ALLOCS.load(Ordering::SeqCst);
    COUNTED.with(|c| c.set(false));
    assert!(acc.is_finite());
    assert_eq!(after - before, 0, "allocations in 10,000 controller steps");
}
