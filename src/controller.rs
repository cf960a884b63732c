//! The augmented state feedback of eq. `TV_opt_ctrl`, `u(x) = −(R⁻¹ + S(x)) BᵀP x`, and the
//! controller stage that runs it in the loop.

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use crate::gains::{GainRows, Gains};
use crate::real::Real;
use crate::stage::Stage;
use crate::system::{Lqr, LqrAlloc};

/// `S_ii(x) = k1_i · exp(−k2_i/‖x‖) · sin²(k3_i‖x‖ + k4_i)` for one input `i`, given `‖x‖ > 0`.
#[inline]
pub(crate) fn s_ii<T: Real, NU: Dim>(k: &GainRows<T, NU>, i: usize, norm: T) -> T
where
    DefaultAllocator: Allocator<NU>,
{
    let sn = (k[2][i] * norm + k[3][i]).sin();
    k[0][i] * (-k[1][i] / norm).exp() * sn * sn
}

/// `S_ii(x) = k1_i · exp(−k2_i/‖x‖) · sin²(k3_i‖x‖ + k4_i)` (the diagonal of `S` in eq.
/// `TV_opt_ctrl`), given `‖x‖ > 0`.
#[inline]
pub fn s_diag<T: Real, NU: Dim>(k: &GainRows<T, NU>, norm: T) -> OVector<T, NU>
where
    DefaultAllocator: Allocator<NU>,
{
    OVector::from_fn_generic(k[0].shape_generic().0, U1, |i, _| s_ii(k, i, norm))
}

/// Euclidean norm, written out so dual numbers need no `ComplexField`.
#[inline]
pub fn norm<T: Real, N: Dim>(x: &OVector<T, N>) -> T
where
    DefaultAllocator: Allocator<N>,
{
    let mut s = T::zero();
    for v in x.iter() {
        s += *v * *v;
    }
    s.sqrt()
}

/// Eq. `TV_opt_ctrl`: `u(x) = −(R⁻¹ + S(x)) BᵀP x`, with `u(0) = 0` for every gain set, written
/// into `u` (no allocation at any size).
///
/// At `x = 0` the formula is `0·S(0)` with `S(0)` undefined (`k2/0`); the limit is 0 because
/// `BᵀPx → 0` while `S` stays bounded by `k1`, so the origin returns 0 rather than NaN.
/// `R⁻¹BᵀPx` is computed as `Kx` (`K = R⁻¹BᵀP`), so each `u_i` needs no intermediate vector.
// `always`, here and in the three below: in dual numbers, inside the sensitivity right-hand side,
// plain `inline` left them outlined, every dual passed and returned through memory
// (`benches/optimiser.rs`: J+gradient holonomic).
#[inline(always)]
pub fn tv_opt_ctrl_into<T: Real, N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    k: &GainRows<T, NU>,
    x: &OVector<T, N>,
    u: &mut OVector<T, NU>,
) where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    u.fill(T::zero());
    let r = norm(x);
    if r.re() == 0.0 {
        return;
    }
    let n = x.len();
    for (i, ui) in u.iter_mut().enumerate() {
        let (mut v, mut kx) = (T::zero(), T::zero());
        for j in 0..n {
            v += x[j] * lqr.bt_p[(i, j)];
            kx += x[j] * lqr.k[(i, j)];
        }
        *ui = -(v * s_ii(k, i, r) + kx);
    }
}

/// Eq. `TV_opt_ctrl` as a new vector (see [`tv_opt_ctrl_into`]).
#[inline(always)]
pub fn tv_opt_ctrl<T: Real, N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    k: &GainRows<T, NU>,
    x: &OVector<T, N>,
) -> OVector<T, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    let mut u = OVector::from_element_generic(lqr.p(), U1, T::zero());
    tv_opt_ctrl_into(lqr, k, x, &mut u);
    u
}

/// The closed-loop vector field `ẋ = (A − B(R⁻¹ + S(x))BᵀP) x` (constraint of eq. `ModCost`).
#[inline(always)]
pub fn closed_loop<T: Real, N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    k: &GainRows<T, NU>,
    x: &OVector<T, N>,
) -> OVector<T, N>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    plant_field(lqr, x, &tv_opt_ctrl(lqr, k, x))
}

/// The plant `ẋ = Ax + Bu` at a given control (with `u = u(x)`, [`closed_loop`]).
#[inline(always)]
pub fn plant_field<T: Real, N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    x: &OVector<T, N>,
    u: &OVector<T, NU>,
) -> OVector<T, N>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    let (n, p) = (x.len(), u.len());
    OVector::from_fn_generic(lqr.n(), U1, |i, _| {
        let mut d = T::zero();
        for j in 0..n {
            d += x[j] * lqr.a[(i, j)];
        }
        for j in 0..p {
            d += u[j] * lqr.b[(i, j)];
        }
        d
    })
}

/// The controller stage: estimate in, control out, with gains that can be swapped between ticks.
#[derive(Debug, Clone)]
pub struct Controller<N: Dim, NU: Dim>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    lqr: Lqr<N, NU>,
    gains: Gains<NU>,
}

impl<N: Dim, NU: Dim> Controller<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    pub fn new(lqr: Lqr<N, NU>, gains: Gains<NU>) -> Self {
        Self { lqr, gains }
    }

    /// Allocation-free: a `Gains` is already validated, so a swap can never install a bad set.
    #[inline]
    pub fn set_gains(&mut self, gains: Gains<NU>) {
        self.gains = gains;
    }

    /// Copies `gains` in place (no allocation at run-time sizes either).
    #[inline]
    pub fn copy_gains(&mut self, gains: &Gains<NU>) {
        self.gains.copy_from(gains);
    }

    pub fn gains(&self) -> &Gains<NU> {
        &self.gains
    }

    pub fn lqr(&self) -> &Lqr<N, NU> {
        &self.lqr
    }

    /// `u(x)` with the current gains.
    #[inline]
    pub fn control(&self, x: &OVector<f64, N>) -> OVector<f64, NU> {
        tv_opt_ctrl(&self.lqr, self.gains.as_array(), x)
    }
}

impl<N: Dim, NU: Dim> Stage for Controller<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    type Input = OVector<f64, N>;
    type Output = OVector<f64, NU>;

    /// A non-finite estimate yields zero control, and a valid gain set whose `S(x)` overflows
    /// (`k3·‖x‖` beyond `f64`, so `sin²` of infinity) the LQR law `u = −Kx̂` (`S = 0`, stable
    /// by eq. `CARE`): the loop never actuates a NaN.
    #[inline]
    fn step(&mut self, x_hat: &OVector<f64, N>, u: &mut OVector<f64, NU>) {
        if !x_hat.iter().all(|v| v.is_finite()) {
            u.fill(0.0);
            return;
        }
        tv_opt_ctrl_into(&self.lqr, self.gains.as_array(), x_hat, u);
        if !u.iter().all(|v| v.is_finite()) {
            self.lqr.k.mul_to(x_hat, u);
            u.neg_mut();
        }
    }
}

/// `V̇(x) = 2xᵀP ẋ` for the closed loop, the quantity Proposition 1 proves negative.
pub fn lyapunov_rate<N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    gains: &Gains<NU>,
    x: &OVector<f64, N>,
) -> f64
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    let dx = closed_loop(lqr, gains.as_array(), x);
    2.0 * x.dot(&(&lqr.p * dx))
}
