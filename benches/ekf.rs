//! One EKF step (predict with `u`, update with one bearing ratio) on the holonomic example.

use nalgebra::Const;
use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};

mod common;
use nalgebra::SVector;
use obsloop::ekf::{Ekf, EkfInput, Estimate};
use obsloop::gains::Gains;
use obsloop::measurement::Model;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sim::Stages;
use obsloop::stage::Stage;

fn ekf_step(c: &mut Criterion) {
    let s: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap();
    let mut ekf: Ekf<Const<2>, Const<2>, Const<1>, Model<Const<2>, Const<1>>> =
        Stages::new(&s, Gains::LQR, s.x0, 1).ekf;
    // Alternating controls keep the state oscillating in a well-conditioned region however many
    // iterations criterion runs.
    let inputs = [0.3, -0.3].map(|d| EkfInput {
        seq: 0,
        y: SVector::<f64, 1>::new(1.01),
        valid: true,
        u: SVector::<f64, 2>::new(d, -d),
    });
    let mut out = Estimate::default();
    let mut k = 0usize;
    c.bench_function("ekf_step_holonomic", |b| {
        b.iter(|| {
            k += 1;
            ekf.step(black_box(&inputs[k & 1]), &mut out);
            black_box(&out);
        })
    });
    assert_eq!(
        ekf.skipped_count(),
        0,
        "the benchmark must time real updates"
    );
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = ekf_step
}
criterion_main!(benches);
