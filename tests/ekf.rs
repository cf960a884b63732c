//! The EKF against independent truth: a plain linear Kalman filter written here with dynamic
//! matrices and its own (Taylor-series) discretisation, plus the skip rules and the covariance
//! invariants.

use nalgebra::Const;
use nalgebra::{DMatrix, DVector, SMatrix, SVector};
use obsloop::ekf::{Ekf, EkfInput, Estimate, Skip};
use obsloop::measurement::{Linear, Measurement, Ratio};
use obsloop::plant::Discrete;
use obsloop::sensor::Gaussian;
use obsloop::stage::Stage;

/// `e^M` by its Taylor series (fine for the small `‖M‖` used here).
fn expm_taylor(m: &DMatrix<f64>) -> DMatrix<f64> {
    let n = m.nrows();
    let mut sum = DMatrix::identity(n, n);
    let mut term = DMatrix::identity(n, n);
    for k in 1..60 {
        term = &term * m / k as f64;
        sum += &term;
    }
    sum
}

/// `(Ad, Bd, Qd)` for `Qc = q·I`: Ad and Bd from the series of `[[A,B],[0,0]]T`, Qd by composite
/// Simpson on `∫ e^{As} Qc e^{Aᵀs} ds` (each node by the series).
fn discretise_dyn(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: f64,
    t: f64,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let (n, p) = (a.nrows(), b.ncols());
    let mut m = DMatrix::zeros(n + p, n + p);
    m.view_mut((0, 0), (n, n)).copy_from(&(a * t));
    m.view_mut((0, n), (n, p)).copy_from(&(b * t));
    let e = expm_taylor(&m);
    let ad = e.view((0, 0), (n, n)).into_owned();
    let bd = e.view((0, n), (n, p)).into_owned();
    let nodes = 400;
    let h = t / nodes as f64;
    let mut qd = DMatrix::zeros(n, n);
    for i in 0..=nodes {
        let w = if i == 0 || i == nodes {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let f = expm_taylor(&(a * (i as f64 * h)));
        qd += (&f * f.transpose()) * (q * w * h / 3.0);
    }
    (ad, bd, qd)
}

/// The textbook linear Kalman filter, `P = (I − KH)P⁻`, with an explicit `S⁻¹`.
struct PlainKf {
    ad: DMatrix<f64>,
    bd: DMatrix<f64>,
    qd: DMatrix<f64>,
    c: DMatrix<f64>,
    r: DMatrix<f64>,
    x: DVector<f64>,
    p: DMatrix<f64>,
}

impl PlainKf {
    fn predict(&mut self, u: &DVector<f64>) {
        self.x = &self.ad * &self.x + &self.bd * u;
        self.p = &self.ad * &self.p * self.ad.transpose() + &self.qd;
    }
    fn update(&mut self, y: &DVector<f64>) {
        let s = &self.c * &self.p * self.c.transpose() + &self.r;
        let k = &self.p * self.c.transpose() * s.try_inverse().unwrap();
        self.x = &self.x + &k * (y - &self.c * &self.x);
        let n = self.x.len();
        self.p = (DMatrix::identity(n, n) - &k * &self.c) * &self.p;
    }
}

#[test]
fn linear_measurement_matches_plain_kalman_filter() {
    let a = SMatrix::<f64, 3, 3>::new(0.0, 1.0, 0.0, -2.0, -0.5, 0.3, 0.1, 0.0, -1.0);
    let b = SMatrix::<f64, 3, 2>::new(0.0, 0.0, 1.0, 0.0, 0.2, 1.0);
    let c = SMatrix::<f64, 2, 3>::new(1.0, 0.0, 0.5, 0.0, 1.0, -1.0);
    let noise_std = SVector::<f64, 2>::new(0.1, 0.3);
    let (q, t) = (0.05, 0.1);
    let x0 = SVector::<f64, 3>::new(1.0, -2.0, 0.5);
    let p0 = SMatrix::<f64, 3, 3>::new(2.0, 0.3, 0.0, 0.3, 1.0, 0.1, 0.0, 0.1, 0.5);

    let disc = Discrete::new(&a, &b, q, t);
    let mut ekf: Ekf<Const<3>, Const<2>, Const<2>, _> =
        Ekf::new(Linear { c }, disc, &noise_std, x0, p0);

    let (ad, bd, qd) = discretise_dyn(
        &DMatrix::from_column_slice(3, 3, a.as_slice()),
        &DMatrix::from_column_slice(3, 2, b.as_slice()),
        q,
        t,
    );
    // The discretisations themselves must agree first.
    assert!(
        (&ad - DMatrix::from_column_slice(3, 3, disc.ad.as_slice()))
            .abs()
            .max()
            < 1e-12
    );
    assert!(
        (&bd - DMatrix::from_column_slice(3, 2, disc.bd.as_slice()))
            .abs()
            .max()
            < 1e-12
    );
    assert!(
        (&qd - DMatrix::from_column_slice(3, 3, disc.qd.as_slice()))
            .abs()
            .max()
            < 1e-12
    );
    let mut kf = PlainKf {
        ad,
        bd,
        qd,
        c: DMatrix::from_column_slice(2, 3, c.as_slice()),
        r: DMatrix::from_diagonal(&DVector::from_vec(vec![0.01, 0.09])),
        x: DVector::from_column_slice(x0.as_slice()),
        p: DMatrix::from_column_slice(3, 3, p0.as_slice()),
    };

    let mut est = Estimate::default();
    let mut worst: f64 = 0.0;
    let control = |k: usize| {
        let tk = k as f64 * t;
        SVector::<f64, 2>::new((0.7 * tk).sin(), (1.3 * tk).cos() - 0.2)
    };
    for k in 0..300 {
        let tk = k as f64 * t;
        let y = SVector::<f64, 2>::new((0.4 * tk).cos() * 2.0, 0.3 * tk.sin() - 1.0);
        let u_prev = if k == 0 {
            SVector::zeros()
        } else {
            control(k - 1)
        };
        if k > 0 {
            kf.predict(&DVector::from_column_slice(u_prev.as_slice()));
        }
        kf.update(&DVector::from_column_slice(y.as_slice()));
        ekf.step(
            &EkfInput {
                seq: 0,
                y,
                valid: true,
                u: u_prev,
            },
            &mut est,
        );
        assert!(!est.skipped);
        let dx = (DVector::from_column_slice(est.x_hat.as_slice()) - &kf.x)
            .abs()
            .max();
        let dp = (DMatrix::from_column_slice(3, 3, ekf.covariance().as_slice()) - &kf.p)
            .abs()
            .max();
        worst = worst.max(dx).max(dp);
        for i in 0..3 {
            assert!((est.sigma[i] - kf.p[(i, i)].sqrt()).abs() < 1e-9);
        }
    }
    assert!(worst < 1e-9, "EKF vs plain KF: max difference {worst:e}");
}

#[test]
fn nis_is_chi_square_on_a_consistent_linear_problem() {
    // Truth simulated with the same model the filter assumes: mean NIS ≈ m = 2.
    let a = SMatrix::<f64, 2, 2>::new(0.0, 1.0, -1.0, -0.2);
    let b = SMatrix::<f64, 2, 1>::new(0.0, 1.0);
    let c = SMatrix::<f64, 2, 2>::new(1.0, 0.0, 0.3, 1.0);
    let noise_std = SVector::<f64, 2>::new(0.2, 0.1);
    let disc = Discrete::new(&a, &b, 0.1, 0.05);
    let qd_l = disc.qd.cholesky().unwrap().l();
    let mut ekf: Ekf<Const<2>, Const<1>, Const<2>, _> = Ekf::new(
        Linear { c },
        disc,
        &noise_std,
        SVector::zeros(),
        SMatrix::identity(),
    );
    let mut g = Gaussian::new(11);
    let mut x = SVector::<f64, 2>::new(0.5, -0.5);
    let mut est = Estimate::default();
    let (mut sum, mut count) = (0.0, 0);
    let u = SVector::<f64, 1>::new(0.1);
    for k in 0..20_000 {
        if k > 0 {
            x = disc.propagate(&x, &u) + qd_l * SVector::<f64, 2>::from_fn(|_, _| g.next_normal());
        }
        let y =
            c * x + noise_std.component_mul(&SVector::<f64, 2>::from_fn(|_, _| g.next_normal()));
        ekf.step(
            &EkfInput {
                seq: 0,
                y,
                valid: true,
                u,
            },
            &mut est,
        );
        if k >= 100 {
            sum += est.nis;
            count += 1;
        }
    }
    let mean = sum / count as f64;
    assert!((mean - 2.0).abs() < 0.1, "mean NIS {mean}");
}

fn holonomic_ekf(x_hat0: SVector<f64, 2>) -> Ekf<Const<2>, Const<2>, Const<1>, Ratio> {
    let disc = Discrete::new(&SMatrix::zeros(), &SMatrix::identity(), 0.0, 0.05);
    Ekf::new(
        Ratio {
            num: vec![1],
            den: vec![0],
        },
        disc,
        &SVector::<f64, 1>::new(0.005),
        x_hat0,
        SMatrix::identity(),
    )
}

#[test]
fn unusable_measurements_are_skipped_and_counted_never_nan() {
    let mut ekf = holonomic_ekf(SVector::<f64, 2>::new(0.0, 5.0));
    let mut est = Estimate::default();
    // Prediction sits on x1 = 0: h = x2/x1 undefined there.
    ekf.step(
        &EkfInput {
            seq: 0,
            y: SVector::<f64, 1>::new(1.0),
            valid: true,
            u: SVector::zeros(),
        },
        &mut est,
    );
    assert!(est.skipped);
    assert_eq!(ekf.last_skip(), Some(Skip::ModelInvalid));
    assert_eq!(est.x_hat, SVector::<f64, 2>::new(0.0, 5.0));
    // Move off the singularity; then a NaN reading, an invalid-flagged one, an infinite one.
    let u = SVector::<f64, 2>::new(20.0, 0.0);
    for (y, valid) in [(f64::NAN, true), (1.0, false), (f64::INFINITY, true)] {
        ekf.step(
            &EkfInput {
                seq: 0,
                y: SVector::<f64, 1>::new(y),
                valid,
                u,
            },
            &mut est,
        );
        assert!(est.skipped);
        assert_eq!(ekf.last_skip(), Some(Skip::BadReading));
        assert!(
            est.x_hat
                .iter()
                .chain(est.sigma.iter())
                .all(|v| v.is_finite())
        );
        assert_eq!(est.nis, 0.0);
    }
    assert_eq!(ekf.skipped_count(), 4);
    assert_eq!(ekf.update_count(), 0);
    // A usable reading is applied.
    ekf.step(
        &EkfInput {
            seq: 0,
            y: SVector::<f64, 1>::new(1.5),
            valid: true,
            u: SVector::zeros(),
        },
        &mut est,
    );
    assert!(!est.skipped);
    assert_eq!(ekf.update_count(), 1);
    assert!(est.x_hat.iter().all(|v| v.is_finite()));
}

/// Runs 2000 precise bearing updates along a circle; returns (skipped, reasons seen).
fn stress(noise_std: f64, p0: f64) -> (u64, Vec<Skip>) {
    let disc = Discrete::new(&SMatrix::zeros(), &SMatrix::identity(), 1e-6, 0.05);
    let mut ekf: Ekf<Const<2>, Const<2>, Const<1>, _> = Ekf::new(
        Ratio {
            num: vec![1],
            den: vec![0],
        },
        disc,
        &SVector::<f64, 1>::new(noise_std),
        SVector::<f64, 2>::new(3.0, 1.0),
        SMatrix::identity() * p0,
    );
    let mut est = Estimate::default();
    let mut reasons = Vec::new();
    for k in 0..2000 {
        let tk = k as f64 * 0.05;
        let u = SVector::<f64, 2>::new(tk.cos(), tk.sin());
        let x = ekf.x_hat();
        let y = SVector::<f64, 1>::new(x[1] / x[0] + noise_std * (k as f64).sin());
        ekf.step(
            &EkfInput {
                seq: 0,
                y,
                valid: true,
                u,
            },
            &mut est,
        );
        let p = ekf.covariance();
        assert_eq!(*p, p.transpose(), "step {k}: P not symmetric");
        // Positive semidefinite up to rounding (a posterior may be singular: a direction the
        // measurement pins beyond double precision).
        let eig = p.symmetric_eigenvalues();
        assert!(
            eig.min() >= -1e-12 * eig.max() && eig.max() > 0.0,
            "step {k}: P not positive semidefinite: {p}"
        );
        assert!(est.x_hat.iter().all(|v| v.is_finite()));
        if let Some(r) = ekf.last_skip() {
            reasons.push(r);
        }
    }
    (ekf.skipped_count(), reasons)
}

#[test]
fn covariance_stays_symmetric_positive_definite() {
    // Precise bearings against a vague prior (σ_y = 1e-6, P0 = 100 I): every update is applied
    // and P stays SPD because of the Joseph form, not because updates are refused.
    assert_eq!(stress(1e-6, 1e2).0, 0);
    // Beyond double precision (σ_y = 1e-9, P0 = 1e4 I) a posterior can come out indefinite
    // beyond rounding: it is refused and the prediction kept, so P is still positive
    // semidefinite at every step.
    let (_, reasons) = stress(1e-9, 1e4);
    assert!(
        reasons.iter().all(|r| *r == Skip::BadPosterior),
        "{reasons:?}"
    );
}

#[test]
fn bearing_innovation_is_wrapped() {
    use obsloop::measurement::{Beacons, Bearing};
    let disc = Discrete::new(&SMatrix::zeros(), &SMatrix::identity(), 0.0, 0.05);
    let model = Bearing(Beacons {
        at: vec![[0.0; 3]],
        dim: 2,
    });
    // Estimate just above the negative x axis, reading just below it: the innovation is small.
    let mut ekf: Ekf<Const<2>, Const<2>, Const<1>, _> = Ekf::new(
        model.clone(),
        disc,
        &SVector::<f64, 1>::new(0.01),
        SVector::<f64, 2>::new(-1.0, 0.01),
        SMatrix::identity(),
    );
    let y: SVector<f64, 1> = model.h(&SVector::<f64, 2>::new(-1.0, -0.01));
    let mut est = Estimate::default();
    ekf.step(
        &EkfInput {
            seq: 0,
            y,
            valid: true,
            u: SVector::zeros(),
        },
        &mut est,
    );
    assert!(!est.skipped);
    assert!(
        (est.innovation[0] - 0.02).abs() < 1e-4,
        "{}",
        est.innovation[0]
    );
}

/// A stiff linear system at a fast period (issue 24): `tests/data/linear-5-2-2.toml` with its
/// undriven z mode at −1000 s⁻¹, sampled at 1 kHz, without process noise. `P_zz` decays by
/// `e^{−2}` a tick, so after a few dozen ticks the covariance spans a hundred orders of
/// magnitude. The filter must still apply every update, and agree with the textbook filter.
#[test]
fn a_stiff_mode_at_a_fast_period_skips_no_update() {
    let mut a = SMatrix::<f64, 5, 5>::zeros();
    a[(0, 1)] = 1.0;
    a[(2, 3)] = 1.0;
    a[(4, 4)] = -1000.0;
    let mut b = SMatrix::<f64, 5, 2>::zeros();
    b[(1, 0)] = 1.0;
    b[(3, 1)] = 1.0;
    let c = SMatrix::<f64, 2, 5>::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0);
    let noise_std = SVector::<f64, 2>::new(0.01, 0.01);
    let t = 1e-3;
    let x0 = SVector::<f64, 5>::new(2.0, 0.0, -1.0, 0.5, 1.0);
    let disc = Discrete::new(&a, &b, 0.0, t);
    let mut ekf: Ekf<Const<5>, Const<2>, Const<2>, _> = Ekf::new(
        Linear { c },
        disc,
        &noise_std,
        x0 * 1.25,
        SMatrix::identity(),
    );
    let (ad, bd, qd) = discretise_dyn(
        &DMatrix::from_column_slice(5, 5, a.as_slice()),
        &DMatrix::from_column_slice(5, 2, b.as_slice()),
        0.0,
        t,
    );
    let mut kf = PlainKf {
        ad: ad.clone(),
        bd: bd.clone(),
        qd,
        c: DMatrix::from_column_slice(2, 5, c.as_slice()),
        r: DMatrix::from_diagonal(&DVector::from_vec(vec![1e-4, 1e-4])),
        x: DVector::from_column_slice((x0 * 1.25).as_slice()),
        p: DMatrix::identity(5, 5),
    };
    let mut noise = Gaussian::new(11);
    let mut x = DVector::from_column_slice(x0.as_slice());
    let mut est = Estimate::default();
    let mut worst: f64 = 0.0;
    let control = |k: u64| SVector::<f64, 2>::new((3.0 * k as f64 * t).sin(), -0.5);
    for k in 0..400 {
        // `u` is the control applied over the interval before sample k.
        let u = if k == 0 {
            SVector::zeros()
        } else {
            control(k - 1)
        };
        let ud = DVector::from_column_slice(u.as_slice());
        let y =
            SVector::<f64, 2>::from_fn(|i, _| (&kf.c * &x)[i] + noise_std[i] * noise.next_normal());
        if k > 0 {
            kf.predict(&ud);
        }
        kf.update(&DVector::from_column_slice(y.as_slice()));
        ekf.step(
            &EkfInput {
                seq: k,
                y,
                valid: true,
                u,
            },
            &mut est,
        );
        assert!(!est.skipped, "tick {k}: {:?}", ekf.last_skip());
        let dx = (DVector::from_column_slice(est.x_hat.as_slice()) - &kf.x)
            .abs()
            .max();
        worst = worst.max(dx);
        x = &ad * &x + &bd * DVector::from_column_slice(control(k).as_slice());
    }
    assert_eq!(ekf.skipped_count(), 0);
    assert!(
        worst < 1e-9,
        "EKF vs plain KF: max estimate difference {worst:e}"
    );
}
