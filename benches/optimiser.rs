//! Gain synthesis at default (DOP853, `Tolerances::DEFAULT`) settings: one `J` evaluation, one
//! `J` + exact gradient (eq. `XK_0_dot`), and one full single-start optimisation (projected
//! BFGS, including the finite-difference Hessian and the LQR comparison at the end).

use nalgebra::Const;
use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};

mod common;

use obsloop::cost::scenario_evaluator;
use obsloop::optimiser::{SynthesisOptions, optimise_scenario};
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensitivity::scenario_sensitivity;

fn scenario<const N: usize, const NU: usize, const M: usize>(
    name: &str,
) -> SizedScenario<Const<N>, Const<NU>, Const<M>> {
    let mut s: SizedScenario<Const<N>, Const<NU>, Const<M>> =
        SizedScenario::fixed(&Scenario::load(name).unwrap()).unwrap();
    s.optimiser.restarts = 0;
    s
}

fn bench_one<const N: usize, const NU: usize, const M: usize>(c: &mut Criterion, name: &str) {
    let s = scenario::<N, NU, M>(name);
    let g = s.start_gains();
    let mut ev = scenario_evaluator(&s);
    c.bench_function(&format!("J {name}"), |b| {
        b.iter(|| ev.evaluate(black_box(&g)).unwrap().j)
    });
    let mut sens = scenario_sensitivity(&s);
    c.bench_function(&format!("J+gradient {name}"), |b| {
        b.iter(|| sens.evaluate(black_box(&g)).unwrap().dj_dk)
    });
    let mut group = c.benchmark_group("optimise");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(8));
    group.bench_function(format!("single start {name}"), |b| {
        b.iter(|| {
            optimise_scenario(black_box(&s), &SynthesisOptions::default(), &mut |_| {})
                .unwrap()
                .optimum
                .j
        })
    });
    group.finish();
}

fn bench(c: &mut Criterion) {
    bench_one::<2, 2, 1>(c, "holonomic");
    bench_one::<3, 1, 2>(c, "consensus");
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = bench
}
criterion_main!(benches);
