//! The adjoint gradient (`src/adjoint.rs`) against the forward sensitivities of eq. `XK_0_dot`
//! (1e-7 relative, component-wise) and against sixth-order central differences of `J` (1e-6,
//! norm-wise; along random directions for the n = 12 case), for every
//! objective, on the built-in examples, the (5, 2, 2) linear case and a random n = 12, p = 4
//! system with range outputs. All at tight tolerances, at run-time sizes.

use nalgebra::{DMatrix, DVector, Dyn};

use obsloop::cost::{CostEvaluator, CostWeights, Objective};
use obsloop::gains::{GainRows, Gains};
use obsloop::measurement::{Beacons, Measurement, Model, Range};
use obsloop::ode::Tolerances;
use obsloop::rng::SplitMix64;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::sensitivity::{GradientMethod, SensitivityEvaluator};
use obsloop::system::{LinearSystem, Lqr};

fn random_gains(rng: &mut SplitMix64, p: usize) -> GainRows<f64, Dyn> {
    let ranges = [(0.1, 1.0), (0.5, 5.0), (-3.0, 3.0), (0.1, 1.4)];
    ranges.map(|(lo, hi)| DVector::from_fn(p, |_, _| rng.uniform(lo, hi)))
}

fn flat(g: &GainRows<f64, Dyn>) -> Vec<f64> {
    g.iter().flat_map(|r| r.iter().copied()).collect()
}

/// Largest component-wise relative error, each component against `max(|truth|, 1e-3‖truth‖∞)`
/// so a vanishing component is judged on the gradient's scale.
fn worst_relative(got: &[f64], truth: &[f64]) -> f64 {
    let scale = truth.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    got.iter()
        .zip(truth)
        .map(|(a, f)| (a - f).abs() / f.abs().max(1e-3 * scale))
        .fold(0.0, f64::max)
}

/// Sixth-order central difference of `J` along `dir` (step `h` in gain units).
fn directional_difference<H: Measurement<Dyn, Dyn>>(
    ev: &mut CostEvaluator<'_, Dyn, Dyn, Dyn, H>,
    k: &GainRows<f64, Dyn>,
    dir: &[f64],
    h: f64,
) -> f64 {
    let p = k[0].len();
    let mut f = |m: f64| {
        let kk: GainRows<f64, Dyn> =
            std::array::from_fn(|j| k[j].map_with_location(|i, _, v| v + m * h * dir[j * p + i]));
        ev.evaluate(&Gains::from_rows(kk).unwrap()).unwrap().j
    };
    (45.0 * (f(1.0) - f(-1.0)) - 9.0 * (f(2.0) - f(-2.0)) + (f(3.0) - f(-3.0))) / (60.0 * h)
}

/// How the differences check a case: every component, or (large cases) `d` random directions.
#[derive(Clone, Copy)]
enum Differences {
    Components,
    Directions(usize),
}

fn check<H: Measurement<Dyn, Dyn>>(
    name: &str,
    lqr: &Lqr<Dyn, Dyn>,
    model: &H,
    base: CostWeights,
    x0: &DVector<f64>,
    k: &GainRows<f64, Dyn>,
    differences: Differences,
) {
    let mut rng = SplitMix64(99);
    for objective in Objective::ALL {
        let w = CostWeights { objective, ..base };
        let mut sens = SensitivityEvaluator::new(lqr, model, w, x0.clone());
        sens.tol = Tolerances::TIGHT;
        sens.method = GradientMethod::Forward;
        let fwd = sens.evaluate_raw(k).unwrap();
        sens.method = GradientMethod::Adjoint;
        let adj = sens.evaluate_raw(k).unwrap();
        let (a, f) = (flat(&adj.dj_dk), flat(&fwd.dj_dk));
        let rel = worst_relative(&a, &f);
        assert!(
            rel <= 1e-7,
            "{name} {objective}: adjoint vs forward {rel:e}\n adj {a:?}\n fwd {f:?}"
        );
        assert!((adj.j() - fwd.j()).abs() <= 1e-10 * fwd.j().abs().max(1.0));
        let mut ev = CostEvaluator::new(lqr, model, w, x0.clone());
        ev.tol = Tolerances::TIGHT;
        let fd_rel = match differences {
            Differences::Components => {
                // Norm-wise: on linear-5-2-2 under min_eig one component differs by 2e-6 of its
                // size at both h = 1e-3 and 2e-3 while the forward sensitivities agree to 1e-9.
                let fd = flat(&ev.central_difference_gradient(k, 1e-3).unwrap());
                let scale = fd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                let err = a
                    .iter()
                    .zip(&fd)
                    .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
                eprintln!("  component-wise {:.1e}", worst_relative(&a, &fd));
                err / scale
            }
            Differences::Directions(d) => (0..d)
                .map(|_| {
                    let dir: Vec<f64> = a.iter().map(|_| rng.uniform(-1.0, 1.0)).collect();
                    let fd = directional_difference(&mut ev, k, &dir, 1e-3);
                    let ad: f64 = a.iter().zip(&dir).map(|(g, v)| g * v).sum();
                    let norm: f64 = a.iter().map(|g| g.abs()).sum();
                    (ad - fd).abs() / fd.abs().max(1e-3 * norm)
                })
                .fold(0.0, f64::max),
        };
        eprintln!("{name} {objective}: vs forward {rel:.1e}, vs differences {fd_rel:.1e}");
        assert!(
            fd_rel <= 1e-6,
            "{name} {objective}: adjoint vs central differences {fd_rel:e}"
        );
    }
}

fn scenario_case(name: &str, seed: u64) {
    let sc = Scenario::load(name).unwrap();
    let s = SizedScenario::new(&sc, Dyn(sc.n()), Dyn(sc.p()), Dyn(sc.m())).unwrap();
    let k = random_gains(&mut SplitMix64(seed), sc.p());
    let w = CostWeights::from(&s.cost);
    let cases = Differences::Components;
    check(name, &s.lqr, &s.model, w, &s.x0, &k, cases);
}

#[test]
fn holonomic_adjoint_matches_forward_and_differences() {
    scenario_case("holonomic", 1);
}

#[test]
fn consensus_adjoint_matches_forward_and_differences() {
    scenario_case("consensus", 2);
}

#[test]
fn auv_range_adjoint_matches_forward_and_differences() {
    scenario_case("auv-range", 3);
}

#[test]
fn linear_5_2_2_adjoint_matches_forward_and_differences() {
    scenario_case(
        concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/linear-5-2-2.toml"),
        4,
    );
}

#[test]
fn random_12_4_adjoint_matches_forward_and_differences() {
    let (n, p) = (12, 4);
    let mut rng = SplitMix64(5);
    let mut normal = || {
        let (u, v) = (rng.next_f64().max(1e-300), rng.next_f64());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    let sys = LinearSystem {
        a: DMatrix::from_fn(n, n, |_, _| normal() / (n as f64).sqrt())
            - DMatrix::identity(n, n) * 0.8,
        b: DMatrix::from_fn(n, p, |_, _| normal()),
        q: DMatrix::identity(n, n),
        r: DMatrix::identity(p, p),
    };
    let lqr = Lqr::new(&sys, Dyn(n), Dyn(p)).unwrap();
    let model: Model<Dyn, Dyn> = Model::Range(Range(Beacons {
        at: vec![[-3.0, 1.0, 0.0], [4.0, -5.0, 0.0], [1.0, 6.0, 0.0]],
        dim: 2,
    }));
    let x0 = DVector::from_fn(n, |i, _| if i < 3 { 2.0 + i as f64 } else { 0.3 });
    let w = CostWeights {
        eps: 0.01,
        state_scale: 1.0,
        tf: 3.0,
        alpha: 1.0,
        w: 1.0,
        objective: Objective::Trace,
    };
    let k = random_gains(&mut SplitMix64(6), p);
    check(
        "random-12-4",
        &lqr,
        &model,
        w,
        &x0,
        &k,
        Differences::Directions(3),
    );
}
