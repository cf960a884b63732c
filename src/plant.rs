//! The plant stage: `ẋ = Ax + Bu` advanced exactly over one loop period with the control held
//! constant (zero-order hold), plus the discretisation the EKF shares with it.
//!
//! The discretisation lives here once ([`zoh`], [`van_loan`]); the EKF propagates with exactly
//! the matrices the plant integrates with, so on a noise-free run the prediction is exact.

use nalgebra::{DMatrix, SMatrix, SVector};

use crate::sensor::Gaussian;
use crate::stage::Stage;

/// The exact discretisation of `ẋ = Ax + Bu` over `T` with `u` held: `x⁺ = Ad x + Bd u`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Discrete<const N: usize, const NU: usize> {
    /// `Ad = e^{AT}`.
    pub ad: SMatrix<f64, N, N>,
    /// `Bd = ∫₀ᵀ e^{As} ds · B`.
    pub bd: SMatrix<f64, N, NU>,
    /// Covariance of the noise accumulated over one period (`∫₀ᵀ e^{As} Qc e^{Aᵀs} ds`).
    pub qd: SMatrix<f64, N, N>,
    pub period: f64,
}

/// Zero-order hold: `exp([[A, B], [0, 0]]·T) = [[Ad, Bd], [0, I]]`.
///
/// Computed once at construction (it allocates), never on the hot path.
pub fn zoh<const N: usize, const NU: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, NU>,
    period: f64,
) -> (SMatrix<f64, N, N>, SMatrix<f64, N, NU>) {
    let mut m = DMatrix::<f64>::zeros(N + NU, N + NU);
    m.view_mut((0, 0), (N, N)).copy_from(&(a * period));
    m.view_mut((0, N), (N, NU)).copy_from(&(b * period));
    let e = m.exp();
    (
        e.fixed_view::<N, N>(0, 0).into_owned(),
        e.fixed_view::<N, NU>(0, N).into_owned(),
    )
}

/// Van Loan's method for the discrete process-noise covariance of white noise with spectral
/// density `Qc`: `exp([[−A, Qc], [0, Aᵀ]]·T) = [[·, F12], [0, F22]]`, `Qd = F22ᵀ F12`.
///
/// Symmetrised, since `F22ᵀ F12` is symmetric only up to rounding.
pub fn van_loan<const N: usize>(
    a: &SMatrix<f64, N, N>,
    qc: &SMatrix<f64, N, N>,
    period: f64,
) -> SMatrix<f64, N, N> {
    let mut m = DMatrix::<f64>::zeros(2 * N, 2 * N);
    m.view_mut((0, 0), (N, N)).copy_from(&(-a * period));
    m.view_mut((0, N), (N, N)).copy_from(&(qc * period));
    m.view_mut((N, N), (N, N))
        .copy_from(&(a.transpose() * period));
    let e = m.exp();
    let f12 = e.fixed_view::<N, N>(0, N).into_owned();
    let f22 = e.fixed_view::<N, N>(N, N).into_owned();
    let qd = f22.transpose() * f12;
    (qd + qd.transpose()) * 0.5
}

impl<const N: usize, const NU: usize> Discrete<N, NU> {
    /// `Qc = q·I` (`q` = `ekf.process_noise`, 0 for none). `period` must be finite and > 0.
    pub fn new(
        a: &SMatrix<f64, N, N>,
        b: &SMatrix<f64, N, NU>,
        process_noise: f64,
        period: f64,
    ) -> Self {
        let (ad, bd) = zoh(a, b, period);
        let qd = if process_noise > 0.0 {
            van_loan(
                a,
                &(SMatrix::<f64, N, N>::identity() * process_noise),
                period,
            )
        } else {
            SMatrix::zeros()
        };
        Self { ad, bd, qd, period }
    }

    /// `Ad x + Bd u`.
    #[inline]
    pub fn propagate(&self, x: &SVector<f64, N>, u: &SVector<f64, NU>) -> SVector<f64, N> {
        self.ad * x + self.bd * u
    }
}

/// The plant stage. Input: the control applied over the coming period; output: the state.
///
/// The first `step` publishes the initial state without propagating (tick 0 is `t = 0`); every
/// later `step(u_{k−1})` advances one period and publishes `x_k`. With process noise, `x_k`
/// gets a draw from `N(0, Qd)`.
#[derive(Debug, Clone)]
pub struct Plant<const N: usize, const NU: usize> {
    disc: Discrete<N, NU>,
    x: SVector<f64, N>,
    started: bool,
    /// Lower Cholesky factor of `Qd`, when there is process noise.
    noise: Option<(SMatrix<f64, N, N>, Gaussian)>,
}

impl<const N: usize, const NU: usize> Plant<N, NU> {
    /// A noise-free plant (`Qd` of `disc` ignored).
    pub fn new(disc: Discrete<N, NU>, x0: SVector<f64, N>) -> Self {
        Self {
            disc,
            x: x0,
            started: false,
            noise: None,
        }
    }

    /// A plant with process noise `N(0, disc.qd)` per period, drawn from a stream seeded by
    /// `seed`. A zero or non-positive-definite `Qd` gives a noise-free plant.
    pub fn with_noise(disc: Discrete<N, NU>, x0: SVector<f64, N>, seed: u64) -> Self {
        let noise = disc.qd.cholesky().map(|c| (c.l(), Gaussian::new(seed)));
        Self {
            noise,
            ..Self::new(disc, x0)
        }
    }

    pub fn state(&self) -> &SVector<f64, N> {
        &self.x
    }

    pub fn discrete(&self) -> &Discrete<N, NU> {
        &self.disc
    }
}

impl<const N: usize, const NU: usize> Stage for Plant<N, NU> {
    type Input = SVector<f64, NU>;
    type Output = SVector<f64, N>;

    /// A non-finite control is applied as zero: the plant never absorbs a NaN.
    #[inline]
    fn step(&mut self, u: &SVector<f64, NU>, x_next: &mut SVector<f64, N>) {
        if self.started {
            let u = if u.iter().all(|v| v.is_finite()) {
                *u
            } else {
                SVector::zeros()
            };
            self.x = self.disc.propagate(&self.x, &u);
            if let Some((l, rng)) = &mut self.noise {
                let w = SVector::<f64, N>::from_fn(|_, _| rng.next_normal());
                self.x += *l * w;
            }
        }
        self.started = true;
        *x_next = self.x;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zoh_of_zero_a_is_euler_exact() {
        let a = SMatrix::<f64, 2, 2>::zeros();
        let b = SMatrix::<f64, 2, 2>::new(1.0, 2.0, -1.0, 0.5);
        let (ad, bd) = zoh(&a, &b, 0.3);
        assert!((ad - SMatrix::<f64, 2, 2>::identity()).abs().max() < 1e-15);
        assert!((bd - b * 0.3).abs().max() < 1e-15);
    }

    #[test]
    fn zoh_of_scalar_matches_closed_form() {
        for (a, b, t) in [(-2.0, 3.0, 0.05), (0.7, -1.0, 1.3), (-10.0, 0.5, 0.2)] {
            let (ad, bd) = zoh(
                &SMatrix::<f64, 1, 1>::new(a),
                &SMatrix::<f64, 1, 1>::new(b),
                t,
            );
            let e: f64 = (a * t).exp();
            assert!((ad[0] - e).abs() < 1e-13 * e.max(1.0), "{a} {t}");
            let bd_exact = (e - 1.0) / a * b;
            assert!((bd[0] - bd_exact).abs() < 1e-13 * bd_exact.abs().max(1.0));
        }
    }

    #[test]
    fn van_loan_of_scalar_matches_closed_form() {
        // Qd = q (e^{2aT} − 1) / (2a); for a = 0 it is q·T.
        for (a, q, t) in [(-1.5, 0.2, 0.1), (0.4, 2.0, 0.7)] {
            let qd = van_loan(
                &SMatrix::<f64, 1, 1>::new(a),
                &SMatrix::<f64, 1, 1>::new(q),
                t,
            );
            let exact = q * ((2.0 * a * t).exp() - 1.0) / (2.0 * a);
            assert!((qd[0] - exact).abs() < 1e-13, "{} vs {exact}", qd[0]);
        }
        let qd = van_loan(
            &SMatrix::<f64, 2, 2>::zeros(),
            &(SMatrix::<f64, 2, 2>::identity() * 0.3),
            0.5,
        );
        assert!((qd - SMatrix::<f64, 2, 2>::identity() * 0.15).abs().max() < 1e-15);
    }

    #[test]
    fn plant_publishes_x0_first_then_advances() {
        let a = SMatrix::<f64, 1, 1>::new(-1.0);
        let b = SMatrix::<f64, 1, 1>::new(1.0);
        let disc = Discrete::new(&a, &b, 0.0, 0.1);
        let mut plant = Plant::new(disc, SVector::<f64, 1>::new(2.0));
        let mut x = SVector::<f64, 1>::zeros();
        plant.step(&SVector::<f64, 1>::new(5.0), &mut x);
        assert_eq!(x[0], 2.0);
        plant.step(&SVector::<f64, 1>::new(1.0), &mut x);
        let e = (-0.1f64).exp();
        assert!((x[0] - (2.0 * e + (1.0 - e))).abs() < 1e-14);
        plant.step(&SVector::<f64, 1>::new(f64::NAN), &mut x);
        assert!(x[0].is_finite());
    }
}
