//! The augmented state feedback of eq. `TV_opt_ctrl`, `u(x) = −(R⁻¹ + S(x)) BᵀP x`, and the
//! controller stage that runs it in the loop.

use nalgebra::SVector;

use crate::gains::Gains;
use crate::real::Real;
use crate::stage::Stage;
use crate::system::Lqr;

/// `S_ii(x) = k1_i · exp(−k2_i/‖x‖) · sin²(k3_i‖x‖ + k4_i)` (the diagonal of `S` in eq.
/// `TV_opt_ctrl`), given `‖x‖ > 0`.
#[inline]
pub fn s_diag<T: Real, const NU: usize>(k: &[[T; NU]; 4], norm: T) -> [T; NU] {
    let mut s = [T::zero(); NU];
    for (i, si) in s.iter_mut().enumerate() {
        let sn = (k[2][i] * norm + k[3][i]).sin();
        *si = k[0][i] * (-k[1][i] / norm).exp() * sn * sn;
    }
    s
}

/// Euclidean norm, written out so dual numbers need no `ComplexField`.
#[inline]
pub fn norm<T: Real, const N: usize>(x: &SVector<T, N>) -> T {
    let mut s = T::zero();
    for v in x.iter() {
        s += *v * *v;
    }
    s.sqrt()
}

/// Eq. `TV_opt_ctrl`: `u(x) = −(R⁻¹ + S(x)) BᵀP x`, with `u(0) = 0` for every gain set.
///
/// At `x = 0` the formula is `0·S(0)` with `S(0)` undefined (`k2/0`); the limit is 0 because
/// `BᵀPx → 0` while `S` stays bounded by `k1`, so the origin returns 0 rather than NaN.
#[inline]
pub fn tv_opt_ctrl<T: Real, const N: usize, const NU: usize>(
    lqr: &Lqr<N, NU>,
    k: &[[T; NU]; 4],
    x: &SVector<T, N>,
) -> SVector<T, NU> {
    let mut u = SVector::<T, NU>::zeros();
    let r = norm(x);
    if r.re() == 0.0 {
        return u;
    }
    let mut v = [T::zero(); NU];
    for (i, vi) in v.iter_mut().enumerate() {
        for j in 0..N {
            *vi += x[j] * lqr.bt_p[(i, j)];
        }
    }
    let s = s_diag(k, r);
    for i in 0..NU {
        let mut ui = v[i] * s[i];
        for (j, vj) in v.iter().enumerate() {
            ui += *vj * lqr.r_inv[(i, j)];
        }
        u[i] = -ui;
    }
    u
}

/// The closed-loop vector field `ẋ = (A − B(R⁻¹ + S(x))BᵀP) x` (constraint of eq. `ModCost`).
#[inline]
pub fn closed_loop<T: Real, const N: usize, const NU: usize>(
    lqr: &Lqr<N, NU>,
    k: &[[T; NU]; 4],
    x: &SVector<T, N>,
) -> SVector<T, N> {
    let u = tv_opt_ctrl(lqr, k, x);
    let mut dx = SVector::<T, N>::zeros();
    for i in 0..N {
        let mut d = T::zero();
        for j in 0..N {
            d += x[j] * lqr.a[(i, j)];
        }
        for j in 0..NU {
            d += u[j] * lqr.b[(i, j)];
        }
        dx[i] = d;
    }
    dx
}

/// The controller stage: estimate in, control out, with gains that can be swapped between ticks.
#[derive(Debug, Clone)]
pub struct Controller<const N: usize, const NU: usize> {
    lqr: Lqr<N, NU>,
    gains: Gains<NU>,
}

impl<const N: usize, const NU: usize> Controller<N, NU> {
    pub fn new(lqr: Lqr<N, NU>, gains: Gains<NU>) -> Self {
        Self { lqr, gains }
    }

    /// O(1), allocation-free: a `Gains` is already validated, so a swap can never install a bad set.
    #[inline]
    pub fn set_gains(&mut self, gains: Gains<NU>) {
        self.gains = gains;
    }

    pub fn gains(&self) -> &Gains<NU> {
        &self.gains
    }

    pub fn lqr(&self) -> &Lqr<N, NU> {
        &self.lqr
    }

    /// `u(x)` with the current gains.
    #[inline]
    pub fn control(&self, x: &SVector<f64, N>) -> SVector<f64, NU> {
        tv_opt_ctrl(&self.lqr, self.gains.as_array(), x)
    }
}

impl<const N: usize, const NU: usize> Stage for Controller<N, NU> {
    type Input = SVector<f64, N>;
    type Output = SVector<f64, NU>;

    /// A non-finite estimate yields zero control, and a valid gain set whose `S(x)` overflows
    /// (`k3·‖x‖` beyond `f64`, so `sin²` of infinity) the LQR law `u = −Kx̂` (`S = 0`, stable
    /// by eq. `CARE`): the loop never actuates a NaN.
    #[inline]
    fn step(&mut self, x_hat: &SVector<f64, N>, u: &mut SVector<f64, NU>) {
        if !x_hat.iter().all(|v| v.is_finite()) {
            u.fill(0.0);
            return;
        }
        *u = self.control(x_hat);
        if !u.iter().all(|v| v.is_finite()) {
            *u = -(self.lqr.k * x_hat);
        }
    }
}

/// `V̇(x) = 2xᵀP ẋ` for the closed loop, the quantity Proposition 1 proves negative.
pub fn lyapunov_rate<const N: usize, const NU: usize>(
    lqr: &Lqr<N, NU>,
    gains: &Gains<NU>,
    x: &SVector<f64, N>,
) -> f64 {
    let dx = closed_loop(lqr, gains.as_array(), x);
    2.0 * (x.transpose() * lqr.p * dx)[0]
}
