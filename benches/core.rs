//! One `u(x)` evaluation (eq. `TV_opt_ctrl`) and one `J` + Gramian evaluation (eq. `ModCost`)
//! for the built-in scenarios at default settings.

use nalgebra::Const;
use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};

mod common;
use nalgebra::SVector;

use obsloop::controller::tv_opt_ctrl;
use obsloop::cost::scenario_evaluator;
use obsloop::gains::Gains;
use obsloop::scenario::{Scenario, SizedScenario};

fn bench(c: &mut Criterion) {
    let h: SizedScenario<Const<2>, Const<2>, Const<1>> =
        SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap();
    let g = Gains::new([[1.0, 0.2], [0.5, 0.5], [1.5, 0.3], [1.5, 0.0]]).unwrap();
    let x = SVector::<f64, 2>::new(4.0, 3.5);
    c.bench_function("u(x) holonomic", |b| {
        b.iter(|| tv_opt_ctrl(&h.lqr, black_box(g.as_array()), black_box(&x)))
    });
    let mut ev = scenario_evaluator(&h);
    c.bench_function("J+Gramian holonomic (DOP853, default tol)", |b| {
        b.iter(|| ev.evaluate(black_box(&g)).unwrap().j)
    });
    let cs: SizedScenario<Const<3>, Const<1>, Const<2>> =
        SizedScenario::fixed(&Scenario::load("consensus").unwrap()).unwrap();
    let gc = Gains::new([[0.7], [1.0], [2.0], [0.3]]).unwrap();
    let mut evc = scenario_evaluator(&cs);
    c.bench_function("J+Gramian consensus (DOP853, default tol)", |b| {
        b.iter(|| evc.evaluate(black_box(&gc)).unwrap().j)
    });
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = bench
}
criterion_main!(benches);
