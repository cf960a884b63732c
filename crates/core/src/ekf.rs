//! The continuous-discrete extended Kalman filter of the paper's section 5 (after Crassidis &
//! Junkins): the mean and covariance are propagated exactly through the linear `ẋ = Ax + Bu`
//! between samples (the same zero-order hold as the plant, [`crate::plant::Discrete`]), and
//! updated with the nonlinear `y = h(x)` linearised at the prediction.
//!
//! The covariance update is in Joseph form, `P = (I − KH)P⁻(I − KH)ᵀ + KRKᵀ`, symmetrised and
//! checked positive semidefinite (a direction may be known exactly: see [`is_psd_in`]), so
//! rounding can never make `P` indefinite. A measurement the model
//! cannot use (flagged invalid by the sensor, non-finite, `h` undefined at the prediction, or a
//! singular innovation covariance) is skipped and counted; the estimate is then the prediction,
//! never a NaN.

use nalgebra::allocator::Allocator;
use nalgebra::{Const, DefaultAllocator, Dim, OMatrix, OVector, U1};

use crate::dims::Alloc;

use crate::measurement::{Measurement, Model};
use crate::plant::Discrete;
use crate::stage::Stage;

/// A longer gap is predicted through this many ticks only (the covariance has long saturated).
pub const MAX_GAP_PREDICTIONS: u64 = 100_000;

/// The time constant of the observability index's window (s): information older than this has
/// lost `1/e` of its weight.
pub const OBSERVABILITY_WINDOW_S: f64 = 1.0;

/// How observable the state has been over the recent window, from the information the applied
/// measurements carried ([`Ekf::information`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservabilityIndex {
    /// Smallest eigenvalue of the windowed information matrix: how well the worst-seen direction
    /// of the state is pinned down (0: unobserved), in the state's units (`1/x²`). A bearing's
    /// information grows like `1/‖x‖²` towards the origin, so this says more about `‖x̂‖` than
    /// about the loop there; [`ObservabilityIndex::lambda_min_rel`] does not.
    pub lambda_min: f64,
    /// Largest eigenvalue of the windowed information matrix (`1/x²`).
    pub lambda_max: f64,
    /// `λ_min` of the information about the normalised state `x/‖x̂‖`, `‖x̂‖²·λ_min`: scale-free.
    /// `1/√λ_min_rel` is the Cramér–Rao bound on the worst direction's error relative to
    /// `‖x̂‖` (1e4: the window pins the state to 1 % of its size).
    pub lambda_min_rel: f64,
    /// `λ_max / λ_min` (infinite when `λ_min ≤ 0`): scale-free already.
    pub cond: f64,
}

/// Eq. `EmpObsGram`'s local Gramian for the normalised state `x/‖x̂‖`: the information about
/// `x/s` is `s²` times that about `x` (`∂h/∂(x/s) = s·∂h/∂x`), so its eigenvalues are `s²λ`.
#[inline]
pub fn normalised_eigenvalue(lambda: f64, state_norm: f64) -> f64 {
    state_norm * state_norm * lambda
}

/// Why the last update was skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// The sensor flagged the reading invalid, or it is not finite.
    BadReading,
    /// `Measurement::is_valid` is false at the predicted state (e.g. `x̂1 ≈ 0` for `x2/x1`).
    ModelInvalid,
    /// The innovation covariance `HPHᵀ + R` is not positive definite.
    SingularInnovation,
    /// The posterior was not finite or not positive semidefinite; the prediction was kept.
    BadPosterior,
}

/// EKF stage input: the reading at sample `k` and the control applied over `[k−1, k]`.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfInput<NU: Dim, M: Dim>
where
    DefaultAllocator: Allocator<NU> + Allocator<M>,
{
    /// The sample's tick `k`. Ticks between the previous input's and this one never reached the
    /// filter (a dropped measurement, a sensor outage): it predicts through them with `u`. A
    /// repeated or older tick means no gap.
    pub seq: u64,
    /// The reading `y_k`.
    pub y: OVector<f64, M>,
    /// `false`: the sensor could not measure (the update is skipped).
    pub valid: bool,
    /// `u_{k−1}`; ignored on the first step (nothing has been applied yet).
    pub u: OVector<f64, NU>,
}

impl<NU: Dim, M: Dim> Copy for EkfInput<NU, M>
where
    DefaultAllocator: Allocator<NU> + Allocator<M>,
    OVector<f64, NU>: Copy,
    OVector<f64, M>: Copy,
{
}

impl<NU: Dim, M: Dim> EkfInput<NU, M>
where
    DefaultAllocator: Allocator<NU> + Allocator<M>,
{
    /// Zeros at `p` inputs and `m` outputs: the input buffer an EKF stage reads from.
    pub fn zeros(p: NU, m: M) -> Self {
        Self {
            seq: 0,
            y: OVector::zeros_generic(m, U1),
            valid: false,
            u: OVector::zeros_generic(p, U1),
        }
    }
}

impl<const NU: usize, const M: usize> Default for EkfInput<Const<NU>, Const<M>> {
    fn default() -> Self {
        Self::zeros(Const, Const)
    }
}

/// EKF stage output at sample `k`.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate<N: Dim, M: Dim>
where
    DefaultAllocator: Allocator<N> + Allocator<M>,
{
    /// The posterior mean `x̂_k` (the prediction if the update was skipped).
    pub x_hat: OVector<f64, N>,
    /// `σ_i = √P_ii`: the ±3σ bounds are `x̂ ± 3σ`.
    pub sigma: OVector<f64, N>,
    /// `ν = y ⊖ h(x̂⁻)` (angle-wrapped by `Measurement::difference`); zero if skipped.
    pub innovation: OVector<f64, M>,
    /// Normalised innovation squared `νᵀS⁻¹ν` (χ²_M if the filter is consistent); 0 if skipped.
    pub nis: f64,
    /// The update was skipped ([`Ekf::last_skip`] says why).
    pub skipped: bool,
}

impl<N: Dim, M: Dim> Copy for Estimate<N, M>
where
    DefaultAllocator: Allocator<N> + Allocator<M>,
    OVector<f64, N>: Copy,
    OVector<f64, M>: Copy,
{
}

impl<N: Dim, M: Dim> Estimate<N, M>
where
    DefaultAllocator: Allocator<N> + Allocator<M>,
{
    /// Zeros at `n` states and `m` outputs: the output buffer an EKF stage writes into.
    pub fn zeros(n: N, m: M) -> Self {
        Self {
            x_hat: OVector::zeros_generic(n, U1),
            sigma: OVector::zeros_generic(n, U1),
            innovation: OVector::zeros_generic(m, U1),
            nis: 0.0,
            skipped: false,
        }
    }
}

impl<const N: usize, const M: usize> Default for Estimate<Const<N>, Const<M>> {
    fn default() -> Self {
        Self::zeros(Const, Const)
    }
}

/// The filter. `H` is the measurement model (the scenario's [`Model`] by default).
#[derive(Debug, Clone)]
pub struct Ekf<N: Dim, NU: Dim, M: Dim, H = Model<N, M>>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    model: H,
    disc: Discrete<N, NU>,
    r: OMatrix<f64, M, M>,
    x: OVector<f64, N>,
    p: OMatrix<f64, N, N>,
    /// The newest sample's tick; `None` before the first.
    previous_seq: Option<u64>,
    gap_predictions: u64,
    innovation: OVector<f64, M>,
    nis: f64,
    last_skip: Option<Skip>,
    skipped: u64,
    /// Of `skipped`, those at the measurement's singular point ([`Skip::ModelInvalid`]).
    skipped_singular: u64,
    updates: u64,
    /// `R⁻¹`, the measurements' information per sample.
    r_inv: OMatrix<f64, M, M>,
    /// `Ad⁻¹` (`e^{−AT}`, always invertible): moves information about `x_{k−1}` to `x_k`.
    ad_inv: OMatrix<f64, N, N>,
    /// Weight kept per period, `e^{−T/τ}` with `τ = OBSERVABILITY_WINDOW_S`.
    forget: f64,
    /// The windowed information about the current state (see [`Ekf::information`]).
    info: OMatrix<f64, N, N>,
    /// `Adᵀ` and `Ad⁻ᵀ`, so products need no transposed temporaries.
    ad_t: OMatrix<f64, N, N>,
    ad_inv_t: OMatrix<f64, N, N>,
    /// Buffers of one step, allocated here once: a step allocates nothing at any size.
    w: Work<N, M>,
}

/// The preallocated buffers of [`Ekf::predict`] and [`Ekf::update`].
#[derive(Debug, Clone)]
struct Work<N: Dim, M: Dim>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    x: OVector<f64, N>,
    nn: OMatrix<f64, N, N>,
    nn2: OMatrix<f64, N, N>,
    nn3: OMatrix<f64, N, N>,
    h: OMatrix<f64, M, N>,
    ht: OMatrix<f64, N, M>,
    k: OMatrix<f64, N, M>,
    kt: OMatrix<f64, M, N>,
    s: OMatrix<f64, M, M>,
    hx: OVector<f64, M>,
    nu: OVector<f64, M>,
    z: OVector<f64, M>,
}

impl<N: Dim, M: Dim> Work<N, M>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    fn new(n: N, m: M) -> Self {
        Self {
            x: OVector::zeros_generic(n, U1),
            nn: OMatrix::zeros_generic(n, n),
            nn2: OMatrix::zeros_generic(n, n),
            nn3: OMatrix::zeros_generic(n, n),
            h: OMatrix::zeros_generic(m, n),
            ht: OMatrix::zeros_generic(n, m),
            k: OMatrix::zeros_generic(n, m),
            kt: OMatrix::zeros_generic(m, n),
            s: OMatrix::zeros_generic(m, m),
            hx: OVector::zeros_generic(m, U1),
            nu: OVector::zeros_generic(m, U1),
            z: OVector::zeros_generic(m, U1),
        }
    }
}

/// `m ← (m + mᵀ)/2`, in place.
fn symmetrise_in_place<N: Dim>(m: &mut OMatrix<f64, N, N>)
where
    DefaultAllocator: Allocator<N, N>,
{
    let n = m.nrows();
    for i in 0..n {
        for j in i + 1..n {
            let v = (m[(i, j)] + m[(j, i)]) * 0.5;
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

/// The lower Cholesky factor of the symmetric `a`, in place (its lower triangle); `false` if
/// `a` is not positive definite. A small written-out factorisation, so a workspace can be
/// factored without moving it.
fn cholesky_in_place<D: Dim>(a: &mut OMatrix<f64, D, D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = a.nrows();
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        // Also false for a NaN pivot.
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let l = d.sqrt();
        a[(j, j)] = l;
        for i in j + 1..n {
            let mut v = a[(i, j)];
            for k in 0..j {
                v -= a[(i, k)] * a[(j, k)];
            }
            a[(i, j)] = v / l;
        }
    }
    true
}

/// Whether the symmetric `a` is positive semidefinite up to rounding, using `w` as the
/// workspace. A posterior may legitimately be singular: an undriven stable mode without process
/// noise is known ever better (`P_zz` shrinks by `e^{−2λT}` a tick, to below the smallest
/// double), so positive *definiteness* would refuse exact updates. The test is a Cholesky
/// factorisation of the correlation matrix `D^{-1/2} a D^{-1/2}` (`D = diag a`), which is
/// scale-free, with pivots down to `−PSD_TOL` taken as zero; a diagonal entry at rounding
/// level of the largest is a known direction (its row must then be rounding too).
fn is_psd_in<D: Dim>(a: &OMatrix<f64, D, D>, w: &mut OMatrix<f64, D, D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = a.nrows();
    let big = (0..n).map(|i| a[(i, i)]).fold(0.0, f64::max);
    if !(big.is_finite() && big > 0.0) {
        return false;
    }
    let known = |i: usize| a[(i, i)] <= PSD_TOL * big;
    for i in 0..n {
        if a[(i, i)] < -PSD_TOL * big {
            return false;
        }
    }
    for i in 0..n {
        for j in 0..n {
            w[(i, j)] = match (known(i), known(j)) {
                (false, false) => a[(i, j)] / (a[(i, i)] * a[(j, j)]).sqrt(),
                // A known direction is uncorrelated with everything, up to rounding.
                (true, _) | (_, true) if a[(i, j)].abs() > PSD_TOL.sqrt() * big => return false,
                _ => f64::from(u8::from(i == j && !known(i))),
            };
        }
    }
    semidefinite_cholesky_in_place(w)
}

/// A pivot of a correlation matrix's Cholesky factorisation this close to zero is rounding (a
/// few thousand `ε`: the Joseph form's products over `N ≤ 32`); a diagonal entry this small
/// relative to the largest is a direction known exactly.
const PSD_TOL: f64 = 1e-12;

/// [`cholesky_in_place`] for a matrix with unit (or zero) diagonal that may be singular: a
/// pivot in `[−PSD_TOL, PSD_TOL]` is a dependent direction (its column below must vanish to
/// `√PSD_TOL`); `false` below that, or if a dependent column does not vanish.
fn semidefinite_cholesky_in_place<D: Dim>(a: &mut OMatrix<f64, D, D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = a.nrows();
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        if d.is_nan() || d < -PSD_TOL {
            return false;
        }
        let l = if d > PSD_TOL { d.sqrt() } else { 0.0 };
        a[(j, j)] = l;
        for i in j + 1..n {
            let mut v = a[(i, j)];
            for k in 0..j {
                v -= a[(i, k)] * a[(j, k)];
            }
            if l > 0.0 {
                a[(i, j)] = v / l;
            } else if v.abs() > PSD_TOL.sqrt() {
                return false;
            } else {
                a[(i, j)] = 0.0;
            }
        }
    }
    true
}

/// Solves `L Lᵀ z = b` in place (`b` becomes `z`), `L` the lower triangle of `l`.
fn cholesky_solve<D: Dim>(l: &OMatrix<f64, D, D>, b: &mut [f64])
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = b.len();
    for i in 0..n {
        let mut v = b[i];
        for k in 0..i {
            v -= l[(i, k)] * b[k];
        }
        b[i] = v / l[(i, i)];
    }
    for i in (0..n).rev() {
        let mut v = b[i];
        for k in i + 1..n {
            v -= l[(k, i)] * b[k];
        }
        b[i] = v / l[(i, i)];
    }
}

/// The eigenvalues of a symmetric matrix by cyclic Jacobi rotations, in place: they end on the
/// diagonal of `a` (no allocation at any size, unlike nalgebra's `SymmetricEigen`).
fn symmetric_eigenvalues_in_place<N: Dim>(a: &mut OMatrix<f64, N, N>)
where
    DefaultAllocator: Allocator<N, N>,
{
    let scale = a.norm_squared();
    let n = a.nrows();
    for _sweep in 0..64 {
        let off: f64 = (0..n)
            .flat_map(|p| (0..n).filter(move |&q| q != p).map(move |q| (p, q)))
            .map(|(p, q)| a[(p, q)] * a[(p, q)])
            .sum();
        if off <= 1e-30 * scale || !off.is_finite() {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                // The rotation that zeroes a_pq (Numerical Recipes §11.1).
                let theta = (a[(q, q)] - a[(p, p)]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[(k, p)], a[(k, q)]);
                    a[(k, p)] = c * akp - s * akq;
                    a[(k, q)] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[(p, k)], a[(q, k)]);
                    a[(p, k)] = c * apk - s * aqk;
                    a[(q, k)] = s * apk + c * aqk;
                }
            }
        }
    }
}

#[inline]
fn symmetrise<N: Dim>(m: &OMatrix<f64, N, N>) -> OMatrix<f64, N, N>
where
    DefaultAllocator: Allocator<N, N>,
{
    (m + m.transpose()) * 0.5
}

impl<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> Ekf<N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// `disc` is the loop period's discretisation (its `qd` is the filter's process noise),
    /// `noise_std` the measurement noise (`R = diag(noise_std²)`), `x_hat0, p0` the prior at
    /// the first sample (paper: `1.25·x0`, `I`). `p0` must be symmetric positive definite (the
    /// scenario validates it).
    pub fn new(
        model: H,
        disc: Discrete<N, NU>,
        noise_std: &OVector<f64, M>,
        x_hat0: OVector<f64, N>,
        p0: OMatrix<f64, N, N>,
    ) -> Self {
        let var = noise_std.component_mul(noise_std);
        let (dn, dm) = (x_hat0.shape_generic().0, noise_std.shape_generic().0);
        let ad_inv = disc
            .ad
            .clone()
            .try_inverse()
            .unwrap_or_else(|| OMatrix::identity_generic(dn, dn));
        Self {
            r_inv: OMatrix::from_diagonal(&var.map(|v| if v > 0.0 { 1.0 / v } else { 0.0 })),
            ad_t: disc.ad.transpose(),
            ad_inv_t: ad_inv.transpose(),
            ad_inv,
            w: Work::new(dn, dm),
            forget: (-disc.period / OBSERVABILITY_WINDOW_S).exp(),
            info: OMatrix::zeros_generic(dn, dn),
            model,
            disc,
            r: OMatrix::from_diagonal(&var),
            x: x_hat0,
            p: symmetrise(&p0),
            previous_seq: None,
            gap_predictions: 0,
            innovation: OVector::zeros_generic(noise_std.shape_generic().0, U1),
            nis: 0.0,
            last_skip: None,
            skipped: 0,
            skipped_singular: 0,
            updates: 0,
        }
    }

    /// The current estimate `x̂`.
    pub fn x_hat(&self) -> &OVector<f64, N> {
        &self.x
    }
    /// The current error covariance `P`.
    pub fn covariance(&self) -> &OMatrix<f64, N, N> {
        &self.p
    }
    /// `√diag P`.
    pub fn sigma(&self) -> OVector<f64, N> {
        self.p.diagonal().map(|v| v.max(0.0).sqrt())
    }
    /// The last innovation (zero if the last update was skipped).
    pub fn innovation(&self) -> &OVector<f64, M> {
        &self.innovation
    }
    /// The last normalised innovation squared (0 if skipped).
    pub fn nis(&self) -> f64 {
        self.nis
    }
    /// Why the last update was skipped (`None`: it was applied).
    pub fn last_skip(&self) -> Option<Skip> {
        self.last_skip
    }
    /// Updates skipped so far.
    pub fn skipped_count(&self) -> u64 {
        self.skipped
    }
    /// Of [`Ekf::skipped_count`], the updates skipped because the measurement is undefined at
    /// the predicted state ([`Skip::ModelInvalid`]: `x̂1 ≈ 0` for a bearing `x2/x1`, a state at a
    /// beacon for a range), where there is nothing to measure.
    pub fn skipped_singular_count(&self) -> u64 {
        self.skipped_singular
    }
    /// Predict-only steps taken for ticks that never arrived.
    pub fn gap_predictions(&self) -> u64 {
        self.gap_predictions
    }
    /// Updates applied so far.
    pub fn update_count(&self) -> u64 {
        self.updates
    }
    /// The measurement model `h` the filter linearises.
    pub fn model(&self) -> &H {
        &self.model
    }
    /// The discretised plant the filter predicts with.
    pub fn discrete(&self) -> &Discrete<N, NU> {
        &self.disc
    }

    /// The information the applied measurements gave about the current state over the recent
    /// window: `O_k = Σ_j w_{k−j} Φ_{j,k}ᵀ H_jᵀ R⁻¹ H_j Φ_{j,k}`, `Φ_{j,k} = Ad^{j−k}` (the state
    /// at `k` mapped back to sample `j`), `H_j` the Jacobian each update used (at the
    /// prediction) and weights `w_i = e^{−iT/τ}` (an exponential window, `τ =`
    /// [`OBSERVABILITY_WINDOW_S`], so it needs no history). It is the discrete local
    /// observability Gramian of the linearisation along the estimated trajectory, weighted by
    /// the noise: singular when some direction of the state has not been seen lately.
    pub fn information(&self) -> &OMatrix<f64, N, N> {
        &self.info
    }

    /// λ_min, λ_max and the condition number of [`Ekf::information`] (Jacobi sweeps on an `N×N`
    /// static matrix: no allocation, but not free; call it at a low rate).
    pub fn observability_index(&mut self) -> ObservabilityIndex {
        // On the workspace: the EKF process takes the index every 0.1 s, without allocating.
        self.w.nn.copy_from(&self.info);
        symmetrise_in_place(&mut self.w.nn);
        symmetric_eigenvalues_in_place(&mut self.w.nn);
        let eig = (0..self.w.nn.nrows()).map(|i| self.w.nn[(i, i)]);
        let lambda_min = eig.clone().fold(f64::INFINITY, f64::min);
        let lambda_max = eig.fold(f64::NEG_INFINITY, f64::max);
        ObservabilityIndex {
            lambda_min,
            lambda_max,
            lambda_min_rel: normalised_eigenvalue(lambda_min, self.x.norm()),
            cond: if lambda_min > 0.0 {
                lambda_max / lambda_min
            } else {
                f64::INFINITY
            },
        }
    }

    /// Time update over one period with `u` held: `x̂⁻ = Ad x̂ + Bd u`, `P⁻ = Ad P Adᵀ + Qd`.
    /// A non-finite `u` is taken as 0, which is what the plant applies in that case.
    #[inline]
    pub fn predict(&mut self, u: &OVector<f64, NU>) {
        let w = &mut self.w;
        // `propagate_into` applies a non-finite `u` as zero.
        self.disc.propagate_into(&self.x, u, &mut w.x);
        self.disc.ad.mul_to(&self.p, &mut w.nn);
        w.nn.mul_to(&self.ad_t, &mut w.nn2);
        w.nn2 += &self.disc.qd;
        symmetrise_in_place(&mut w.nn2);
        // Only reachable with absurd inputs (overflow); keeping the old values beats a NaN.
        if w.x.iter().all(|v| v.is_finite()) && w.nn2.iter().all(|v| v.is_finite()) {
            self.x.copy_from(&w.x);
            self.p.copy_from(&w.nn2);
        }
        self.ad_inv_t.mul_to(&self.info, &mut w.nn);
        w.nn.mul_to(&self.ad_inv, &mut w.nn2);
        w.nn2 *= self.forget;
        if w.nn2.iter().all(|v| v.is_finite()) {
            self.info.copy_from(&w.nn2);
        }
    }

    /// Predicts through `missed` ticks that never arrived (at most `MAX_GAP_PREDICTIONS`). Out of
    /// line: the common tick has no gap, and its path stays as short as before.
    #[cold]
    #[inline(never)]
    fn predict_gap(&mut self, u: &OVector<f64, NU>, missed: u64) {
        let missed = missed.min(MAX_GAP_PREDICTIONS);
        for _ in 0..missed {
            self.predict(u);
        }
        self.gap_predictions += missed;
    }

    /// Measurement update with `y` (`valid` as flagged by the sensor). Returns why it was
    /// skipped, if it was.
    #[inline]
    pub fn update(&mut self, y: &OVector<f64, M>, valid: bool) -> Option<Skip> {
        let skip = self.try_update(y, valid);
        if skip.is_some() {
            self.innovation.fill(0.0);
            self.nis = 0.0;
            self.skipped += 1;
            self.skipped_singular += u64::from(skip == Some(Skip::ModelInvalid));
        } else {
            self.updates += 1;
        }
        self.last_skip = skip;
        skip
    }

    #[inline]
    fn try_update(&mut self, y: &OVector<f64, M>, valid: bool) -> Option<Skip> {
        if !valid || !y.iter().all(|v| v.is_finite()) {
            return Some(Skip::BadReading);
        }
        if !self.model.is_valid(&self.x) {
            return Some(Skip::ModelInvalid);
        }
        let w = &mut self.w;
        w.h.fill(0.0);
        self.model.jacobian_into(&self.x, &mut w.h);
        self.model.h_into(&self.x, &mut w.hx);
        w.nu.copy_from(y);
        self.model.difference_in_place(&mut w.nu, &w.hx);
        // S = H P Hᵀ + R, with H P kept: it becomes Kᵀ below.
        w.h.mul_to(&self.p, &mut w.kt);
        w.h.transpose_to(&mut w.ht);
        w.kt.mul_to(&w.ht, &mut w.s);
        w.s += &self.r;
        symmetrise_in_place(&mut w.s);
        if !cholesky_in_place(&mut w.s) {
            return Some(Skip::SingularInnovation);
        }
        // K = P Hᵀ S⁻¹, from S Kᵀ = H P (S and P symmetric): one solve per column of H P.
        let m = w.s.nrows();
        for col in w.kt.as_mut_slice().chunks_exact_mut(m) {
            cholesky_solve(&w.s, col);
        }
        w.kt.transpose_to(&mut w.k);
        w.z.copy_from(&w.nu);
        cholesky_solve(&w.s, w.z.as_mut_slice());
        let nis = w.nu.dot(&w.z);
        w.x.copy_from(&self.x);
        w.x.gemv(1.0, &w.k, &w.nu, 1.0);
        // P = (I − KH) P (I − KH)ᵀ + K R Kᵀ (Joseph form).
        w.nn.gemm(-1.0, &w.k, &w.h, 0.0);
        for i in 0..w.nn.nrows() {
            w.nn[(i, i)] += 1.0;
        }
        w.nn.mul_to(&self.p, &mut w.nn2);
        w.nn.transpose_to(&mut w.nn3);
        w.nn2.mul_to(&w.nn3, &mut w.nn);
        w.k.mul_to(&self.r, &mut w.ht);
        w.nn.gemm(1.0, &w.ht, &w.kt, 1.0);
        symmetrise_in_place(&mut w.nn);
        let finite = w.x.iter().chain(w.nn.iter()).all(|v| v.is_finite()) && nis.is_finite();
        if !finite || !is_psd_in(&w.nn, &mut w.nn3) {
            return Some(Skip::BadPosterior);
        }
        self.x.copy_from(&w.x);
        self.p.copy_from(&w.nn);
        self.innovation.copy_from(&w.nu);
        self.nis = nis;
        // Information Hᵀ R⁻¹ H of this sample.
        w.h.transpose_to(&mut w.ht);
        w.ht.mul_to(&self.r_inv, &mut w.k);
        self.info.gemm(1.0, &w.k, &w.h, 1.0);
        None
    }
}

impl<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> Stage for Ekf<N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    type Input = EkfInput<NU, M>;
    type Output = Estimate<N, M>;

    /// Predicts with `u_{k−1}` (except on the first step, whose prior is already at `t_0`), then
    /// updates with `y_k`. Ticks that never reached the filter since the previous sample are
    /// predicted through first, with the same `u`: the input the plant reports for the newest
    /// interval, which during an outage longer than `stale_after` ticks is its safe zero input.
    #[inline]
    fn step(&mut self, input: &EkfInput<NU, M>, out: &mut Estimate<N, M>) {
        if let Some(p) = self.previous_seq {
            let missed = input.seq.saturating_sub(p + 1);
            if missed > 0 {
                self.predict_gap(&input.u, missed);
            }
            self.predict(&input.u);
            self.previous_seq = Some(p.max(input.seq));
        } else {
            self.previous_seq = Some(input.seq);
        }
        let skip = self.update(&input.y, input.valid);
        out.x_hat.copy_from(&self.x);
        for (i, s) in out.sigma.iter_mut().enumerate() {
            *s = self.p[(i, i)].max(0.0).sqrt();
        }
        out.innovation.copy_from(&self.innovation);
        out.nis = self.nis;
        out.skipped = skip.is_some();
    }
}
