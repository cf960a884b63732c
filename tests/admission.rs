//! The sampled-data bound against brute force: the real `Plant` and `Controller` stages stepped
//! in the loop's order (`sim.rs`: `u_k = u(x_k)` held over `[t_k, t_{k+1}]`) with
//! `k2 = k3 = 0`, `k4 = π/2`, so that `S ≡ diag(k1)` exactly, at 0.95× and 1.05× each input's
//! bound, and at random joint `k1`: the loop converges exactly when `Admission::check` admits
//! the set. Holonomic, auv-range and a random (5, 2, 2) linear system, at 1 kHz and 10 kHz.

use std::f64::consts::FRAC_PI_2;

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use obsloop::admission::{Admission, AdmissionError};
use obsloop::controller::Controller;
use obsloop::dims::{Alloc, InputDim};
use obsloop::gains::Gains;
use obsloop::plant::{Discrete, Plant};
use obsloop::rng::SplitMix64;
use obsloop::scenario::{Scenario, SizedScenario, WithDims};
use obsloop::stage::Stage;

const RATES: [f64; 2] = [1000.0, 10_000.0];

/// Does the noise-free loop from `x0` with `S ≡ diag(k1)` converge (`‖x‖` below 1e-3 of its
/// start) or diverge (above 1e3, or non-finite) within `ticks`? `None`: neither.
fn brute_force<N: Dim, NU: InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    k1: &[f64],
    rate_hz: f64,
    ticks: usize,
) -> Option<bool>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let p = s.lqr.p();
    let row = |v: f64| OVector::from_element_generic(p, U1, v);
    let gains = Gains::from_rows([
        OVector::from_column_slice_generic(p, U1, k1),
        row(0.0),
        row(0.0),
        row(FRAC_PI_2),
    ])
    .unwrap();
    let period = 1.0 / rate_hz;
    let mut plant = Plant::new(Discrete::new(&s.lqr.a, &s.lqr.b, 0.0, period), s.x0.clone());
    let mut ctrl = Controller::new(s.lqr.clone(), gains);
    let (mut x, mut u) = (s.x0.clone(), OVector::zeros_generic(p, U1));
    let start = s.x0.norm();
    for _ in 0..=ticks {
        plant.step(&u, &mut x);
        let r = x.norm();
        if !r.is_finite() || r > 1e3 * start {
            return Some(false);
        }
        if r < 1e-3 * start {
            return Some(true);
        }
        ctrl.step(&x, &mut u);
    }
    None
}

/// Most ticks a brute-force run may take; a set whose loop needs more to decide is left out.
const MAX_TICKS: f64 = 3e6;

/// How long the brute force runs for `k1`: long enough for the slowest (or fastest-growing)
/// mode to change by `e^15`, from the spectral radius by eigenvalues. The eigenvalues only
/// pick the length; the simulation alone says whether the loop converged. `None` if that is
/// more than [`MAX_TICKS`].
fn ticks_for<N: Dim, NU: InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    k1: &[f64],
    rate: f64,
) -> Option<usize>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let t = 15.0 / rho(s, k1, rate).ln().abs();
    (t <= MAX_TICKS).then_some(t as usize)
}

struct Check {
    /// Random joint `k1` tried per rate.
    joint: usize,
    seed: u64,
}

impl WithDims for Check {
    type Output = Vec<String>;
    fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>) -> Vec<String>
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let p = s.lqr.p().value();
        let mut rng = SplitMix64(self.seed);
        let mut report = Vec::new();
        for rate in RATES {
            let mut adm = Admission::new(&s.lqr, 1.0 / rate);
            let bound = adm.bound().clone();
            report.push(format!(
                "{} at {rate} Hz: k1_max {:?}",
                s.name,
                bound.as_slice()
            ));
            for i in 0..p {
                assert!(
                    bound[i] > 0.0 && bound[i] < 1e12,
                    "{}: bound {}",
                    s.name,
                    bound[i]
                );
                for (factor, stable) in [(0.95, true), (1.05, false)] {
                    let mut k1 = vec![0.0; p];
                    k1[i] = factor * bound[i];
                    let ticks = ticks_for(s, &k1, rate).expect("undecidable at ±5 %");
                    let sim = brute_force(s, &k1, rate, ticks);
                    assert_eq!(
                        sim,
                        Some(stable),
                        "{} at {rate} Hz, k1 = {k1:?}: brute force {sim:?}",
                        s.name
                    );
                    let verdict = adm.check(&k1);
                    assert_eq!(verdict.is_ok(), stable, "{} {k1:?}: {verdict:?}", s.name);
                    if let Err(e) = verdict {
                        assert_eq!(
                            e,
                            AdmissionError::Exceeds {
                                index: i,
                                value: k1[i],
                                bound: bound[i],
                                rate_hz: rate
                            }
                        );
                    }
                }
            }
            // Joint sets: each input at a random fraction of up to 1.1× its own bound. Those too
            // close to the edge for a finite brute force are left out.
            let mut decided = 0;
            for _ in 0..self.joint {
                let k1: Vec<f64> = (0..p).map(|i| 1.1 * rng.next_f64() * bound[i]).collect();
                let Some(ticks) = ticks_for(s, &k1, rate) else {
                    continue;
                };
                decided += 1;
                let admitted = adm.check(&k1).is_ok();
                let sim = brute_force(s, &k1, rate, ticks);
                assert_eq!(
                    sim,
                    Some(admitted),
                    "{} at {rate} Hz, k1 = {k1:?}: admitted {admitted}, brute force {sim:?}",
                    s.name
                );
            }
            assert!(decided * 2 >= self.joint, "{}: {decided} decided", s.name);
        }
        report
    }
}

/// `ρ(Φ(k1))` by eigenvalues, independently of the admission's squaring test.
fn rho<N: Dim, NU: InputDim, M: Dim>(s: &SizedScenario<N, NU, M>, k1: &[f64], rate: f64) -> f64
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let disc = Discrete::new(&s.lqr.a, &s.lqr.b, 0.0, 1.0 / rate);
    let p = s.lqr.p();
    let s_diag = nalgebra::OMatrix::from_diagonal(&OVector::from_column_slice_generic(p, U1, k1));
    let phi = &disc.ad - &disc.bd * (&s.lqr.k + s_diag * &s.lqr.bt_p);
    let d = nalgebra::DMatrix::from_column_slice(phi.nrows(), phi.ncols(), phi.as_slice());
    d.complex_eigenvalues()
        .iter()
        .map(|z| z.norm())
        .fold(0.0, f64::max)
}

/// A random (5, 2, 2) linear system, `Q = R = I`, as scenario text.
fn random_linear(seed: u64) -> Scenario {
    let mut rng = SplitMix64(seed);
    let mut mat = |r: usize, c: usize| -> String {
        let rows: Vec<String> = (0..r)
            .map(|_| {
                let v: Vec<String> = (0..c)
                    .map(|_| format!("{:.4}", 2.0 * rng.next_f64() - 1.0))
                    .collect();
                format!("[{}]", v.join(", "))
            })
            .collect();
        format!("[{}]", rows.join(", "))
    };
    let eye = |n: usize| {
        let rows: Vec<String> = (0..n)
            .map(|i| {
                let v: Vec<&str> = (0..n).map(|j| if i == j { "1.0" } else { "0.0" }).collect();
                format!("[{}]", v.join(", "))
            })
            .collect();
        format!("[{}]", rows.join(", "))
    };
    let text = format!(
        "name = \"random-5-2-2\"\n[system]\na = {}\nb = {}\nq = {}\nr = {}\n\
         [measurement]\nkind = \"linear\"\nc = {}\nnoise_std = [0.01, 0.01]\n\
         [gains]\nk1 = [0.0, 0.0]\nk2 = [0.0, 0.0]\nk3 = [0.0, 0.0]\nk4 = [0.0, 0.0]\n\
         [cost]\nx0 = [1.0, -0.5, 0.7, 0.3, -1.1]\neps = 0.01\ntf = 5.0\nalpha = 1.0\nw = 1.0\n",
        mat(5, 5),
        mat(5, 2),
        eye(5),
        eye(2),
        mat(2, 5),
    );
    Scenario::from_toml(&text, "random-5-2-2").unwrap()
}

/// [`Check`] on `sc` with 20 random joint sets per rate; prints the bounds.
fn agrees(sc: &Scenario, seed: u64) {
    let r = sc.with_dims(Check { joint: 20, seed }).unwrap();
    println!("{}", r.join("\n"));
}

#[test]
fn holonomic_bound_agrees_with_brute_force() {
    agrees(&Scenario::load("holonomic").unwrap(), 1);
}

#[test]
fn auv_range_bound_agrees_with_brute_force() {
    agrees(&Scenario::load("auv-range").unwrap(), 2);
}

#[test]
fn random_linear_bound_agrees_with_brute_force() {
    for seed in [1, 2] {
        agrees(&random_linear(seed), seed);
    }
}

#[test]
fn the_loop_has_no_delay_beyond_the_hold() {
    // One tick of the real stages equals Φ(s) x = (Ad − Bd(K + diag(s)BᵀP)) x: the control
    // computed from x_k is the one held over [t_k, t_{k+1}].
    let sc = Scenario::load("auv-range").unwrap();
    sc.with_dims(OneTick).unwrap();
}

struct OneTick;

impl WithDims for OneTick {
    type Output = ();
    fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>)
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let (t, k1) = (1e-3, [700.0, 30.0]);
        let disc = Discrete::new(&s.lqr.a, &s.lqr.b, 0.0, t);
        let phi = {
            let mut out = disc.ad.clone();
            obsloop::admission::sampled_closed_loop_into(
                &(&disc.ad - &disc.bd * &s.lqr.k),
                &disc.bd,
                &s.lqr.bt_p.transpose(),
                k1.iter().copied().enumerate(),
                &mut out,
            );
            out
        };
        let p = s.lqr.p();
        let gains = Gains::from_rows([
            OVector::from_column_slice_generic(p, U1, &k1),
            OVector::from_element_generic(p, U1, 0.0),
            OVector::from_element_generic(p, U1, 0.0),
            OVector::from_element_generic(p, U1, FRAC_PI_2),
        ])
        .unwrap();
        let mut plant = Plant::new(disc.clone(), s.x0.clone());
        let mut ctrl = Controller::new(s.lqr.clone(), gains);
        let (mut x, mut u) = (s.x0.clone(), OVector::zeros_generic(p, U1));
        plant.step(&u, &mut x);
        let mut expected = x.clone();
        for _ in 0..5 {
            ctrl.step(&x, &mut u);
            expected = &phi * &expected;
            plant.step(&u, &mut x);
            let err = (&x - &expected).norm();
            assert!(err < 1e-9 * expected.norm().max(1.0), "{err}");
        }
    }
}
