//! `Ekf::step`, `Plant::step` and `Sensor::step` allocate nothing once constructed.

use nalgebra::SVector;
use obsloop::ekf::{EkfInput, Estimate};
use obsloop::gains::Gains;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensor::Reading;
use obsloop::sim::{HOLONOMIC_HAND_TUNED, Stages};
use obsloop::stage::Stage;

#[global_allocator]
static A: obsloop::alloc_count::Counting = obsloop::alloc_count::Counting;

use obsloop::alloc_count::allocations;

/// Runs `ticks` ticks of plant, sensor and EKF and returns the allocations they made.
fn count_steps<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<N, NU, M>,
    gains: Gains<NU>,
    x0: SVector<f64, N>,
    ticks: usize,
) -> u64 {
    let mut st = Stages::new(s, gains, x0, 9);
    let mut x = SVector::<f64, N>::zeros();
    let mut reading = Reading::<M>::default();
    let mut est = Estimate::<N, M>::default();
    let mut u = SVector::<f64, NU>::zeros();
    let before = allocations();
    for _ in 0..ticks {
        st.plant.step(&u, &mut x);
        st.sensor.step(&x, &mut reading);
        let input = EkfInput {
            seq: 0,
            y: reading.y,
            valid: reading.valid,
            u,
        };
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

    let holonomic: SizedScenario<2, 2, 1> =
        SizedScenario::new(&Scenario::load("holonomic").unwrap()).unwrap();
    let g = Gains::new(HOLONOMIC_HAND_TUNED).unwrap();
    assert_eq!(count_steps(&holonomic, g, holonomic.x0, 400), 0);
    // Through the singular ratio (every update skipped) as well.
    assert_eq!(
        count_steps(&holonomic, Gains::LQR, SVector::<f64, 2>::new(0.0, 4.0), 50),
        0
    );

    let mut sc = Scenario::load("consensus").unwrap();
    sc.ekf.process_noise = 0.01; // exercises the plant's process-noise draw too
    let consensus: SizedScenario<3, 1, 2> = SizedScenario::new(&sc).unwrap();
    assert_eq!(count_steps(&consensus, Gains::LQR, consensus.x0, 400), 0);
}
