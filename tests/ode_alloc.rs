//! `Integrator::integrate` must not touch the heap once the workspace exists.

#[path = "common/alloc_count.rs"]
mod alloc_count;

use std::ops::ControlFlow;

use obsloop::ode::{Integrator, OdeSystem, Scheme, Tolerances};

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

use alloc_count::allocations_during;

/// A damped chain of oscillators plus a cost quadrature, like a closed loop with its `J`.
struct Chain;

impl OdeSystem for Chain {
    fn rhs(&mut self, _t: f64, y: &[f64], dy: &mut [f64]) {
        let n = y.len() - 1;
        for i in 0..n {
            let left = if i > 0 { y[i - 1] } else { 0.0 };
            let right = if i + 1 < n { y[i + 1] } else { 0.0 };
            dy[i] = -0.5 * y[i] + 0.8 * (right - left);
        }
        dy[n] = y[..n].iter().map(|v| v * v).sum();
    }
}

#[test]
fn integrate_does_not_allocate() {
    const DIM: usize = 15;
    for method in [Scheme::Dop853, Scheme::Dopri5] {
        let mut ig = Integrator::new(method, DIM);
        let mut y = [0.0; DIM];
        let mut observed = 0usize;

        // Struct system, full run, both tolerance presets.
        for tol in [Tolerances::DEFAULT, Tolerances::TIGHT] {
            y = [1.0; DIM];
            y[DIM - 1] = 0.0;
            let n = allocations_during(|| {
                let stats = ig
                    .integrate(&mut Chain, 0.0, 10.0, &mut y, tol, |_, _| {
                        observed += 1;
                        ControlFlow::Continue(())
                    })
                    .unwrap();
                assert!(stats.steps > 10);
            });
            assert_eq!(n, 0, "{method:?} {tol:?}: {n} allocations");
        }

        // Closure system, early break.
        let n = allocations_during(|| {
            let mut sys = |t: f64, y: &[f64], dy: &mut [f64]| {
                for (d, v) in dy.iter_mut().zip(y) {
                    *d = -v * (1.0 + t.sin());
                }
            };
            let _ = ig.integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |t, _| {
                if t > 3.0 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            });
        });
        assert_eq!(n, 0, "{method:?} closure: {n} allocations");

        // Error path (NaN from the right-hand side) allocates nothing either.
        let n = allocations_during(|| {
            let mut sys = |t: f64, y: &[f64], dy: &mut [f64]| {
                for (d, v) in dy.iter_mut().zip(y) {
                    *d = if t > 1.0 { f64::NAN } else { -v };
                }
            };
            let r = ig.integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |_, _| {
                ControlFlow::Continue(())
            });
            assert!(r.is_err());
        });
        assert_eq!(n, 0, "{method:?} error path: {n} allocations");
        assert!(observed > 0);
    }

    // The counter does see allocations (the test can fail).
    assert!(allocations_during(|| drop(std::hint::black_box(vec![1u8; 16]))) > 0);
}
