//! The mathematics at sizes that are not compiled in (`Dyn`), each against an independent truth:
//! the CARE through `Lqr` on random systems n = 4…50, the empirical Gramian of a linear output
//! against the closed-form Lyapunov Gramian of the LQR closed loop, the forward-sensitivity
//! gradient against sixth-order central differences, and the EKF with a linear output against a
//! plain Kalman filter written here.

use nalgebra::{DMatrix, DVector, Dyn, Schur};

use obsloop::cost::{CostEvaluator, CostWeights, Objective};
use obsloop::ekf::{Ekf, EkfInput, Estimate};
use obsloop::gains::{GainRows, Gains};
use obsloop::lqr::care_residual;
use obsloop::measurement::{Beacons, Bearing, Linear, Model, Range};
use obsloop::ode::Tolerances;
use obsloop::plant::Discrete;
use obsloop::rng::SplitMix64;
use obsloop::sensitivity::SensitivityEvaluator;
use obsloop::stage::Stage;
use obsloop::system::{LinearSystem, Lqr};

/// A standard normal draw (Box–Muller on the test's own stream).
fn normal(rng: &mut SplitMix64) -> f64 {
    let (u, v) = (rng.uniform(1e-12, 1.0), rng.uniform(0.0, 1.0));
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

fn random(rng: &mut SplitMix64, r: usize, c: usize, scale: f64) -> DMatrix<f64> {
    DMatrix::from_fn(r, c, |_, _| scale * normal(rng))
}

/// A random system with `Q = R = I`: `A` with entries of variance `1/n` shifted by `−0.8·I` (a few
/// unstable modes),
/// a dense random `B` (stabilisable with probability one).
fn random_system(rng: &mut SplitMix64, n: usize, p: usize) -> LinearSystem {
    LinearSystem {
        a: random(rng, n, n, 1.0 / (n as f64).sqrt()) - DMatrix::identity(n, n) * 0.8,
        b: random(rng, n, p, 1.0),
        q: DMatrix::identity(n, n),
        r: DMatrix::identity(p, p),
    }
}

fn lqr(sys: &LinearSystem) -> Lqr<Dyn, Dyn> {
    Lqr::new(sys, Dyn(sys.n()), Dyn(sys.p())).unwrap()
}

fn max_real_part(a: &DMatrix<f64>) -> f64 {
    Schur::new(a.clone())
        .complex_eigenvalues()
        .iter()
        .map(|l| l.re)
        .fold(f64::NEG_INFINITY, f64::max)
}

#[test]
fn care_through_lqr_at_run_time_sizes_n_4_to_50() {
    let mut rng = SplitMix64(11);
    for n in (4..=50).step_by(2) {
        let p = 2 + n % 4;
        let sys = random_system(&mut rng, n, p);
        let l = lqr(&sys);
        let p_dyn = DMatrix::from_column_slice(n, n, l.p.as_slice());
        let residual = care_residual(&sys.a, &sys.b, &sys.q, &sys.r, &p_dyn);
        assert!(residual <= 1e-10, "n={n} p={p}: residual {residual:e}");
        assert!(
            l.care_residual <= 1e-10,
            "n={n}: reported {:e}",
            l.care_residual
        );
        let closed = max_real_part(&l.a_closed());
        assert!(closed < 0.0, "n={n} p={p}: A − BK not Hurwitz ({closed:e})");
    }
}

/// `W∞` with `AᵀW + WA + M = 0`, by the Kronecker form (an independent direct solve).
fn lyapunov(a: &DMatrix<f64>, m: &DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    let eye = DMatrix::<f64>::identity(n, n);
    let op = eye.kronecker(&a.transpose()) + a.transpose().kronecker(&eye);
    let rhs = DVector::from_column_slice((-m).as_slice());
    let w = op
        .lu()
        .solve(&rhs)
        .expect("Lyapunov operator is nonsingular");
    DMatrix::from_column_slice(n, n, w.as_slice())
}

/// For `h = Cx` under LQR (`k1 = 0`) the perturbed trajectories are exactly linear, so the
/// empirical Gramian of eq. `EmpObsGram` is `∫₀^{t_f} e^{Aᵀt}CᵀC e^{At} dt = W∞ − e^{Aᵀt_f} W∞
/// e^{At_f}` with `A = A − BK`.
#[test]
fn linear_output_gramian_equals_the_lyapunov_gramian() {
    let mut rng = SplitMix64(5);
    for (n, p, m) in [(5, 2, 3), (8, 3, 2), (20, 4, 5)] {
        let sys = random_system(&mut rng, n, p);
        let l = lqr(&sys);
        let c = random(&mut rng, m, n, 1.0);
        let model = Model::Linear(Linear::<Dyn, Dyn> { c: c.clone() });
        let tf = 3.0;
        // h is linear, so any ε is exact; a large one keeps the differences well above round-off.
        let weights = CostWeights {
            eps: 0.5,
            state_scale: 1.0,
            tf,
            alpha: 1.0,
            w: 1.0,
            objective: Objective::Trace,
        };
        let x0 = DVector::from_fn(n, |i, _| 1.0 + 0.1 * i as f64);
        let mut ev = CostEvaluator::new(&l, &model, weights, x0);
        ev.tol = Tolerances::TIGHT;
        let e = ev.evaluate(&Gains::lqr(Dyn(p))).unwrap();
        let acl = DMatrix::from_column_slice(n, n, l.a_closed().as_slice());
        let w_inf = lyapunov(&acl, &(c.transpose() * &c));
        let phi = (&acl * tf).exp();
        let exact = &w_inf - phi.transpose() * &w_inf * &phi;
        let got = DMatrix::from_column_slice(n, n, e.gramian.matrix.as_slice());
        let rel = (&got - &exact).norm() / exact.norm();
        eprintln!("n={n}: Gramian vs Lyapunov {rel:.2e}");
        assert!(
            rel <= 1e-8,
            "n={n} p={p} m={m}: relative difference {rel:e}"
        );
    }
}

fn random_gains(rng: &mut SplitMix64, p: usize) -> GainRows<f64, Dyn> {
    let ranges = [(0.1, 1.0), (0.5, 5.0), (-3.0, 3.0), (0.1, 1.4)];
    ranges.map(|(lo, hi)| DVector::from_fn(p, |_, _| rng.uniform(lo, hi)))
}

/// Largest component-wise relative error, each component relative to `max(|fd|, 1e-3‖fd‖∞)`.
fn worst_relative(ad: &GainRows<f64, Dyn>, fd: &GainRows<f64, Dyn>) -> f64 {
    let flat =
        |g: &GainRows<f64, Dyn>| -> Vec<f64> { g.iter().flat_map(|r| r.iter().copied()).collect() };
    let (a, f) = (flat(ad), flat(fd));
    let scale = f.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    a.iter()
        .zip(&f)
        .map(|(a, f)| (a - f).abs() / f.abs().max(1e-3 * scale))
        .fold(0.0, f64::max)
}

fn gradient_case(n: usize, p: usize, model: Model<Dyn, Dyn>, seed: u64) {
    let mut rng = SplitMix64(seed);
    let sys = random_system(&mut rng, n, p);
    let l = lqr(&sys);
    let weights = CostWeights {
        eps: 0.01,
        state_scale: 1.0,
        tf: 3.0,
        alpha: 1.0,
        w: 1.0,
        objective: Objective::Trace,
    };
    let x0 = DVector::from_fn(n, |i, _| if i < 3 { 2.0 + i as f64 } else { 0.3 });
    let k = random_gains(&mut rng, p);
    let mut sens = SensitivityEvaluator::new(&l, &model, weights, x0.clone());
    sens.tol = Tolerances::TIGHT;
    let g = sens.evaluate_raw(&k).unwrap();
    let mut ev = CostEvaluator::new(&l, &model, weights, x0);
    ev.tol = Tolerances::TIGHT;
    let j = ev
        .evaluate(&Gains::from_rows(k.clone()).unwrap())
        .unwrap()
        .j;
    assert!(
        (g.j() - j).abs() <= 1e-9 * j.abs().max(1.0),
        "J {} vs {j}",
        g.j()
    );
    let fd = ev.central_difference_gradient(&k, 2e-3).unwrap();
    let rel = worst_relative(&g.dj_dk, &fd);
    eprintln!("n={n} p={p}: gradient vs central differences {rel:.2e}");
    assert!(rel <= 1e-6, "n={n} p={p}: worst relative error {rel:e}");
}

#[test]
fn sensitivity_gradient_matches_central_differences_at_5_2() {
    let beacons = Beacons {
        at: vec![[-3.0, 1.0, 0.0], [4.0, -5.0, 0.0]],
        dim: 2,
    };
    gradient_case(5, 2, Model::Range(Range(beacons)), 21);
}

#[test]
fn sensitivity_gradient_matches_central_differences_at_8_3() {
    let beacons = Beacons {
        at: vec![[-3.0, 1.0, 0.0], [6.0, -2.0, 0.0]],
        dim: 2,
    };
    gradient_case(8, 3, Model::Bearing(Bearing(beacons)), 22);
}

/// The textbook filter, written out on dynamic matrices: predict `x = Ad x + Bd u`,
/// `P = Ad P Adᵀ + Qd`; update with `K = PHᵀ(HPHᵀ + R)⁻¹` and the Joseph form.
struct Kalman {
    x: DVector<f64>,
    p: DMatrix<f64>,
}

impl Kalman {
    fn predict(
        &mut self,
        ad: &DMatrix<f64>,
        bd: &DMatrix<f64>,
        qd: &DMatrix<f64>,
        u: &DVector<f64>,
    ) {
        self.x = ad * &self.x + bd * u;
        self.p = ad * &self.p * ad.transpose() + qd;
    }
    fn update(&mut self, h: &DMatrix<f64>, r: &DMatrix<f64>, y: &DVector<f64>) {
        let s = h * &self.p * h.transpose() + r;
        let k = &self.p * h.transpose() * s.try_inverse().unwrap();
        self.x += &k * (y - h * &self.x);
        let ikh = DMatrix::identity(self.x.len(), self.x.len()) - &k * h;
        self.p = &ikh * &self.p * ikh.transpose() + &k * r * k.transpose();
    }
}

#[test]
fn ekf_with_a_linear_output_is_the_kalman_filter_at_n_8() {
    let (n, p, m) = (8, 3, 4);
    let mut rng = SplitMix64(8);
    let sys = random_system(&mut rng, n, p);
    let c = random(&mut rng, m, n, 1.0);
    let noise = DVector::from_fn(m, |j, _| 0.05 + 0.01 * j as f64);
    let disc = Discrete::new(&sys.a, &sys.b, 0.3, 0.02);
    let x0 = DVector::from_fn(n, |i, _| (i as f64 - 3.0) * 0.5);
    let p0 = DMatrix::identity(n, n) * 0.7;
    let mut ekf: Ekf<Dyn, Dyn, Dyn> = Ekf::new(
        Model::Linear(Linear { c: c.clone() }),
        disc.clone(),
        &noise,
        x0.clone(),
        p0.clone(),
    );
    let mut kf = Kalman { x: x0, p: p0 };
    let r = DMatrix::from_diagonal(&noise.component_mul(&noise));
    let mut est = Estimate::zeros(Dyn(n), Dyn(m));
    let mut input = EkfInput::zeros(Dyn(p), Dyn(m));
    let mut worst = 0.0f64;
    for k in 0..300u64 {
        let u = DVector::from_fn(p, |_, _| normal(&mut rng));
        let y = DVector::from_fn(m, |_, _| 3.0 * normal(&mut rng));
        input.seq = k;
        input.valid = true;
        input.y.copy_from(&y);
        input.u.copy_from(&u);
        ekf.step(&input, &mut est);
        if k > 0 {
            kf.predict(&disc.ad, &disc.bd, &disc.qd, &u);
        }
        kf.update(&c, &r, &y);
        let dx = (&est.x_hat - &kf.x).norm() / kf.x.norm().max(1.0);
        let dp = (ekf.covariance() - &kf.p).norm() / kf.p.norm();
        worst = worst.max(dx).max(dp);
    }
    assert_eq!(ekf.update_count(), 300);
    eprintln!("EKF vs Kalman filter, worst relative difference {worst:.2e}");
    assert!(worst <= 1e-9, "EKF and Kalman filter differ by {worst:e}");
}
