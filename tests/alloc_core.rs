//! `u(x)` (eq. `TV_opt_ctrl`) allocates nothing: proved with a counting global allocator.

#[path = "common/alloc_count.rs"]
mod alloc_count;

use nalgebra::Const;
use nalgebra::SVector;

use obsloop::controller::Controller;
use obsloop::gains::Gains;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::stage::Stage;

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

#[test]
fn controller_step_allocates_nothing() {
    let s: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap();
    let g = Gains::new([[1.0, 0.2], [0.5, 0.5], [1.5, 0.3], [1.5, 0.0]]).unwrap();
    let mut c = Controller::new(s.lqr, g);
    let mut u = SVector::<f64, 2>::zeros();
    let mut acc = 0.0;
    let allocs = alloc_count::allocations_during(|| {
        for i in 0..10_000 {
            let x = SVector::<f64, 2>::new(4.0 - i as f64 * 1e-3, 4.0 + i as f64 * 1e-4);
            c.step(&x, &mut u);
            if i == 5_000 {
                c.set_gains(Gains::LQR);
            }
            acc += u[0];
        }
    });
    assert!(acc.is_finite());
    assert_eq!(allocs, 0, "allocations in 10,000 controller steps");
}
