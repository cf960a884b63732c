//! `Ekf::step`, `Plant::step` and `Sensor::step` allocate nothing once constructed.

#[path = "common/alloc_count.rs"]
mod alloc_count;

use nalgebra::{Const, DefaultAllocator, Dim, Dyn, OVector, SVector, U1};
use obsloop::dims::Alloc;
use obsloop::ekf::{EkfInput, Estimate};
use obsloop::gains::Gains;
use obsloop::scenario::{COMPILED_DIMS, Scenario, SizedScenario};
use obsloop::sensor::Reading;
use obsloop::sim::{HOLONOMIC_HAND_TUNED, Stages};
use obsloop::stage::Stage;

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

use alloc_count::allocations;

/// Runs `ticks` ticks of plant, sensor and EKF and returns the allocations they made.
fn count_steps<N: Dim, NU: Dim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    gains: Gains<NU>,
    x0: OVector<f64, N>,
    ticks: usize,
) -> u64
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let (n, p, m) = s.dims();
    let mut st = Stages::new(s, gains, x0, 9);
    let mut x = OVector::zeros_generic(n, U1);
    let mut reading = Reading::zeros(m);
    let mut est = Estimate::zeros(n, m);
    let mut input = EkfInput::zeros(p, m);
    let mut u = OVector::zeros_generic(p, U1);
    let before = allocations();
    for _ in 0..ticks {
        st.plant.step(&u, &mut x);
        st.sensor.step(&x, &mut reading);
        input.y.copy_from(&reading.y);
        input.valid = reading.valid;
        input.u.copy_from(&u);
        st.ekf.step(&input, &mut est);
        st.controller.step(&est.x_hat, &mut u);
    }
    let n = allocations() - before;
    assert!(est.x_hat.iter().all(|v| v.is_finite()));
    n
}

#[test]
fn plant_sensor_and_ekf_steps_do_not_allocate() {
    // The counter must see allocations at all, or a zero below proves nothing.
    let before = allocations();
    let v = std::hint::black_box(vec![1u8; 16]);
    assert!(allocations() > before);
    drop(v);

    let holonomic: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap();
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    assert_eq!(count_steps(&holonomic, g, holonomic.x0, 400), 0);
    // Through the singular ratio (every update skipped) as well.
    assert_eq!(
        count_steps(&holonomic, Gains::LQR, SVector::<f64, 2>::new(0.0, 4.0), 50),
        0
    );

    let mut sc = Scenario::load("consensus").unwrap();
    sc.ekf.process_noise = 0.01; // exercises the plant's process-noise draw too
    let consensus: SizedScenario<Const<3>, Const<1>, Const<2>> = SizedScenario::fixed(&sc).unwrap();
    assert_eq!(count_steps(&consensus, Gains::LQR, consensus.x0, 400), 0);
}

#[test]
fn the_steps_do_not_allocate_at_a_size_that_is_not_compiled_in() {
    let mut sc = Scenario::load("tests/data/linear-5-2-3.toml").unwrap();
    assert!(!COMPILED_DIMS.contains(&(sc.n(), sc.p(), sc.m())));
    sc.ekf.process_noise = 0.01;
    let s = SizedScenario::new(&sc, Dyn(5), Dyn(2), Dyn(3)).unwrap();
    let g = s.gains.clone();
    let before = allocations();
    let v = std::hint::black_box(vec![1u8; 16]);
    assert!(allocations() > before);
    drop(v);
    assert_eq!(count_steps(&s, g, s.x0.clone(), 400), 0);
}
