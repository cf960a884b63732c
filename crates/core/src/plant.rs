//! The plant stage: `ẋ = Ax + Bu` advanced exactly over one loop period with the control held
//! constant (zero-order hold), plus the discretisation the EKF shares with it.
//!
//! The discretisation lives here once ([`zoh`], [`van_loan`]); the EKF propagates with exactly
//! the matrices the plant integrates with, so on a noise-free run the prediction is exact.

use nalgebra::allocator::Allocator;
use nalgebra::{DMatrix, DefaultAllocator, Dim, OMatrix, OVector};

use crate::system::LqrAlloc;

use crate::sensor::Gaussian;
use crate::stage::Stage;

/// The exact discretisation of `ẋ = Ax + Bu` over `T` with `u` held: `x⁺ = Ad x + Bd u`.
#[derive(Debug, Clone, PartialEq)]
pub struct Discrete<N: Dim, NU: Dim>
where
    DefaultAllocator: LqrAlloc<N, NU>,
{
    /// `Ad = e^{AT}`.
    pub ad: OMatrix<f64, N, N>,
    /// `Bd = ∫₀ᵀ e^{As} ds · B`.
    pub bd: OMatrix<f64, N, NU>,
    /// Covariance of the noise accumulated over one period (`∫₀ᵀ e^{As} Qc e^{Aᵀs} ds`).
    pub qd: OMatrix<f64, N, N>,
    /// The period `T`, in seconds.
    pub period: f64,
}

impl<N: Dim, NU: Dim> Copy for Discrete<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU>,
    OMatrix<f64, N, N>: Copy,
    OMatrix<f64, N, NU>: Copy,
{
}

/// The `(r, c)` block of size `(rd, cd)` of `e`.
fn block<R: Dim, C: Dim>(e: &DMatrix<f64>, at: (usize, usize), rd: R, cd: C) -> OMatrix<f64, R, C>
where
    DefaultAllocator: Allocator<R, C>,
{
    OMatrix::from_fn_generic(rd, cd, |i, j| e[(at.0 + i, at.1 + j)])
}

/// The matrix exponential, outside any generic context (so no size bound shadows nalgebra's
/// impls for `Dyn`).
fn expm(m: DMatrix<f64>) -> DMatrix<f64> {
    m.exp()
}

/// `m[at..] = scale · src`, one block of an exponential's argument.
fn put<R: Dim, C: Dim>(
    m: &mut DMatrix<f64>,
    at: (usize, usize),
    src: &OMatrix<f64, R, C>,
    scale: f64,
) where
    DefaultAllocator: Allocator<R, C>,
{
    for ((i, j), v) in (0..src.ncols())
        .flat_map(|j| (0..src.nrows()).map(move |i| (i, j)))
        .zip(src.iter())
    {
        m[(at.0 + i, at.1 + j)] = v * scale;
    }
}

/// Zero-order hold: `exp([[A, B], [0, 0]]·T) = [[Ad, Bd], [0, I]]`.
pub fn zoh<N: Dim, NU: Dim>(
    a: &OMatrix<f64, N, N>,
    b: &OMatrix<f64, N, NU>,
    period: f64,
) -> (OMatrix<f64, N, N>, OMatrix<f64, N, NU>)
where
    DefaultAllocator: LqrAlloc<N, NU>,
{
    let (dn, dp) = (a.shape_generic().0, b.shape_generic().1);
    let (n, p) = (dn.value(), dp.value());
    let mut m = DMatrix::<f64>::zeros(n + p, n + p);
    put(&mut m, (0, 0), a, period);
    put(&mut m, (0, n), b, period);
    let e = expm(m);
    (block(&e, (0, 0), dn, dn), block(&e, (0, n), dn, dp))
}

/// Van Loan's method for the discrete process-noise covariance of white noise with spectral
/// density `Qc`: `exp([[−A, Qc], [0, Aᵀ]]·T) = [[·, F12], [0, F22]]`, `Qd = F22ᵀ F12`.
///
/// Symmetrised, since `F22ᵀ F12` is symmetric only up to rounding.
pub fn van_loan<N: Dim>(
    a: &OMatrix<f64, N, N>,
    qc: &OMatrix<f64, N, N>,
    period: f64,
) -> OMatrix<f64, N, N>
where
    DefaultAllocator: Allocator<N, N>,
{
    let dn = a.shape_generic().0;
    let n = dn.value();
    let mut m = DMatrix::<f64>::zeros(2 * n, 2 * n);
    put(&mut m, (0, 0), a, -period);
    put(&mut m, (0, n), qc, period);
    put(&mut m, (n, n), &a.transpose(), period);
    let e = expm(m);
    let f12 = block(&e, (0, n), dn, dn);
    let f22 = block(&e, (n, n), dn, dn);
    let qd = f22.transpose() * f12;
    (&qd + qd.transpose()) * 0.5
}

impl<N: Dim, NU: Dim> Discrete<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    /// `Qc = q·I` (`q` = `ekf.process_noise`, 0 for none). `period` must be finite and > 0.
    pub fn new(
        a: &OMatrix<f64, N, N>,
        b: &OMatrix<f64, N, NU>,
        process_noise: f64,
        period: f64,
    ) -> Self {
        let (ad, bd) = zoh(a, b, period);
        let dn = a.shape_generic().0;
        let qd = if process_noise > 0.0 {
            van_loan(
                a,
                &(OMatrix::identity_generic(dn, dn) * process_noise),
                period,
            )
        } else {
            OMatrix::zeros_generic(dn, dn)
        };
        Self { ad, bd, qd, period }
    }

    /// `Ad x + Bd u`.
    #[inline]
    pub fn propagate(&self, x: &OVector<f64, N>, u: &OVector<f64, NU>) -> OVector<f64, N> {
        let mut out = x.clone();
        self.propagate_into(x, u, &mut out);
        out
    }

    /// `out = Ad x + Bd u` (no allocation at any size); a non-finite `u` is applied as zero.
    #[inline]
    pub fn propagate_into(
        &self,
        x: &OVector<f64, N>,
        u: &OVector<f64, NU>,
        out: &mut OVector<f64, N>,
    ) {
        self.ad.mul_to(x, out);
        if u.iter().all(|v| v.is_finite()) {
            out.gemv(1.0, &self.bd, u, 1.0);
        }
    }
}

/// The plant stage. Input: the control applied over the coming period; output: the state.
///
/// The first `step` publishes the initial state without propagating (tick 0 is `t = 0`); every
/// later `step(u_{k−1})` advances one period and publishes `x_k`. With process noise, `x_k`
/// gets a draw from `N(0, Qd)`.
#[derive(Debug, Clone)]
pub struct Plant<N: Dim, NU: Dim>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N>,
{
    disc: Discrete<N, NU>,
    x: OVector<f64, N>,
    started: bool,
    /// Lower Cholesky factor of `Qd`, when there is process noise.
    noise: Option<(OMatrix<f64, N, N>, Gaussian)>,
    /// Workspace for a noise draw.
    w: OVector<f64, N>,
}

impl<N: Dim, NU: Dim> Plant<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    /// A noise-free plant (`Qd` of `disc` ignored).
    pub fn new(disc: Discrete<N, NU>, x0: OVector<f64, N>) -> Self {
        Self {
            disc,
            w: x0.clone(),
            x: x0,
            started: false,
            noise: None,
        }
    }

    /// A plant with process noise `N(0, disc.qd)` per period, drawn from a stream seeded by
    /// `seed`. A zero or non-positive-definite `Qd` gives a noise-free plant.
    pub fn with_noise(disc: Discrete<N, NU>, x0: OVector<f64, N>, seed: u64) -> Self {
        let noise = disc
            .qd
            .clone()
            .cholesky()
            .map(|c| (c.l(), Gaussian::new(seed)));
        Self {
            noise,
            ..Self::new(disc, x0)
        }
    }

    /// The current state `x_k`.
    pub fn state(&self) -> &OVector<f64, N> {
        &self.x
    }

    /// The discretisation the plant steps with.
    pub fn discrete(&self) -> &Discrete<N, NU> {
        &self.disc
    }
}

impl<N: Dim, NU: Dim> Stage for Plant<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    type Input = OVector<f64, NU>;
    type Output = OVector<f64, N>;

    /// A non-finite control is applied as zero: the plant never absorbs a NaN. Allocation-free
    /// at every size.
    #[inline]
    fn step(&mut self, u: &OVector<f64, NU>, x_next: &mut OVector<f64, N>) {
        if self.started {
            self.disc.propagate_into(&self.x, u, x_next);
            if let Some((l, rng)) = &mut self.noise {
                self.w.iter_mut().for_each(|v| *v = rng.next_normal());
                x_next.gemv(1.0, l, &self.w, 1.0);
            }
            self.x.copy_from(x_next);
        } else {
            x_next.copy_from(&self.x);
        }
        self.started = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{SMatrix, SVector};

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
