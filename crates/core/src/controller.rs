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

/// `V(x) = xᵀPx`, the Lyapunov function of Proposition `addTerm` (the LQR cost-to-go, with `P`
/// of eq. `CARE`). Allocation-free.
#[inline]
pub fn lqr_value<N: Dim, NU: Dim>(lqr: &Lqr<N, NU>, x: &OVector<f64, N>) -> f64
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N>,
{
    let n = x.len();
    let mut v = 0.0;
    for i in 0..n {
        let mut row = 0.0;
        for j in 0..n {
            row += lqr.p[(i, j)] * x[j];
        }
        v += x[i] * row;
    }
    v
}

/// The controller's safety envelope: `V(x̂) ≤ ENVELOPE_MARGIN · V_start`.
///
/// Why this set: by Proposition `addTerm`, `V` never grows along the closed loop, so the true
/// state stays in `V ≤ V(x0)`; an estimate well beyond it means the loop is no longer the one
/// the proof covers (a gain set that destabilises the sampled loop, a wrong model, a bad
/// estimate), and the LQR law of eq. `u_LQR` is the control with the least to go wrong.
pub const ENVELOPE_MARGIN: f64 = 100.0;

/// Where an estimate lies against the [`Envelope`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Region {
    /// Inside: eq. `TV_opt_ctrl` with the gains in force.
    #[default]
    Inside,
    /// Finite but outside: the LQR law of eq. `u_LQR`.
    Outside,
    /// Not finite (or an LQR control that is not): no control at all.
    Hold,
}

/// `V(x) ≤ v_max` (see [`ENVELOPE_MARGIN`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    /// The bound on the Lyapunov function `V(x̂) = x̂ᵀPx̂`.
    pub v_max: f64,
}

impl Envelope {
    /// No bound: every finite estimate is inside.
    pub const NONE: Self = Self {
        v_max: f64::INFINITY,
    };

    /// `margin · V_start` with `V_start` the largest of `V` over `starts` (the plant's `x0`
    /// and the filter's `x̂0`), and at least `trace P` (the mean of `V` over a unit normal
    /// state), so a run that starts at the origin still has room for its noise.
    pub fn around<N: Dim, NU: Dim>(
        lqr: &Lqr<N, NU>,
        starts: &[&OVector<f64, N>],
        margin: f64,
    ) -> Self
    where
        DefaultAllocator: LqrAlloc<N, NU> + Allocator<N>,
    {
        let v_start = starts
            .iter()
            .map(|x| lqr_value(lqr, x))
            .fold(lqr.p.trace(), f64::max);
        Self {
            v_max: margin * v_start,
        }
    }

    /// Where `x` lies (a non-finite `x` is [`Region::Hold`]).
    #[inline]
    pub fn region<N: Dim, NU: Dim>(&self, lqr: &Lqr<N, NU>, x: &OVector<f64, N>) -> Region
    where
        DefaultAllocator: LqrAlloc<N, NU> + Allocator<N>,
    {
        let v = lqr_value(lqr, x);
        if !v.is_finite() {
            Region::Hold
        } else if v > self.v_max {
            Region::Outside
        } else {
            Region::Inside
        }
    }
}

/// The controller stage: estimate in, control out, with gains that can be swapped between ticks.
#[derive(Debug, Clone)]
pub struct Controller<N: Dim, NU: Dim>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    lqr: Lqr<N, NU>,
    gains: Gains<NU>,
    envelope: Envelope,
    /// Where the last estimate lay.
    region: Region,
}

impl<N: Dim, NU: Dim> Controller<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<N> + Allocator<NU>,
{
    /// Without an envelope ([`Envelope::NONE`]).
    pub fn new(lqr: Lqr<N, NU>, gains: Gains<NU>) -> Self {
        Self {
            lqr,
            gains,
            envelope: Envelope::NONE,
            region: Region::Inside,
        }
    }

    /// The controller with `envelope` as its safety envelope.
    pub fn with_envelope(self, envelope: Envelope) -> Self {
        Self { envelope, ..self }
    }

    /// The safety envelope in force ([`Envelope::NONE`] unless set).
    pub fn envelope(&self) -> Envelope {
        self.envelope
    }

    /// Where the last estimate [`Stage::step`] took lay against the envelope.
    pub fn region(&self) -> Region {
        self.region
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

    /// The gains in force.
    pub fn gains(&self) -> &Gains<NU> {
        &self.gains
    }

    /// The system and its LQR solution.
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

    /// By the envelope ([`Controller::region`]): inside, eq. `TV_opt_ctrl`; outside, the LQR law
    /// `u = −Kx̂` of eq. `u_LQR` (`S = 0`, stable by eq. `CARE`), as also when a valid gain
    /// set's `S(x)` overflows (`k3·‖x‖` beyond `f64`, so `sin²` of infinity); a non-finite
    /// estimate, or an LQR control that is not finite, is a hold: zero here, and the runtime
    /// publishes nothing for it. The loop never actuates a NaN.
    #[inline]
    fn step(&mut self, x_hat: &OVector<f64, N>, u: &mut OVector<f64, NU>) {
        self.region = self.envelope.region(&self.lqr, x_hat);
        if self.region == Region::Inside {
            tv_opt_ctrl_into(&self.lqr, self.gains.as_array(), x_hat, u);
            if u.iter().all(|v| v.is_finite()) {
                return;
            }
        }
        if self.region != Region::Hold {
            self.lqr.k.mul_to(x_hat, u);
            u.neg_mut();
            if u.iter().all(|v| v.is_finite()) {
                return;
            }
            self.region = Region::Hold;
        }
        u.fill(0.0);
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
