//! The continuous-discrete extended Kalman filter of the paper's section 5 (after Crassidis &
//! Junkins): the mean and covariance are propagated exactly through the linear `ẋ = Ax + Bu`
//! between samples (the same zero-order hold as the plant, [`crate::plant::Discrete`]), and
//! updated with the nonlinear `y = h(x)` linearised at the prediction.
//!
//! The covariance update is in Joseph form, `P = (I − KH)P⁻(I − KH)ᵀ + KRKᵀ`, symmetrised and
//! checked positive definite, so rounding can never make `P` indefinite. A measurement the model
//! cannot use (flagged invalid by the sensor, non-finite, `h` undefined at the prediction, or a
//! singular innovation covariance) is skipped and counted; the estimate is then the prediction,
//! never a NaN.

use nalgebra::{SMatrix, SVector};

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
    /// of the state is pinned down (0: unobserved).
    pub lambda_min: f64,
    pub lambda_max: f64,
    /// `λ_max / λ_min` (infinite when `λ_min ≤ 0`).
    pub cond: f64,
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
    /// The posterior was not finite or not positive definite; the prediction was kept.
    BadPosterior,
}

/// EKF stage input: the reading at sample `k` and the control applied over `[k−1, k]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfInput<const NU: usize, const M: usize> {
    /// The sample's tick `k`. Ticks between the previous input's and this one never reached the
    /// filter (a dropped measurement, a sensor outage): it predicts through them with `u`. A
    /// repeated or older tick means no gap.
    pub seq: u64,
    pub y: SVector<f64, M>,
    /// `false`: the sensor could not measure (the update is skipped).
    pub valid: bool,
    /// `u_{k−1}`; ignored on the first step (nothing has been applied yet).
    pub u: SVector<f64, NU>,
}

impl<const NU: usize, const M: usize> Default for EkfInput<NU, M> {
    fn default() -> Self {
        Self {
            seq: 0,
            y: SVector::zeros(),
            valid: false,
            u: SVector::zeros(),
        }
    }
}

/// EKF stage output at sample `k`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate<const N: usize, const M: usize> {
    /// The posterior mean `x̂_k` (the prediction if the update was skipped).
    pub x_hat: SVector<f64, N>,
    /// `σ_i = √P_ii`: the ±3σ bounds are `x̂ ± 3σ`.
    pub sigma: SVector<f64, N>,
    /// `ν = y ⊖ h(x̂⁻)` (angle-wrapped by `Measurement::difference`); zero if skipped.
    pub innovation: SVector<f64, M>,
    /// Normalised innovation squared `νᵀS⁻¹ν` (χ²_M if the filter is consistent); 0 if skipped.
    pub nis: f64,
    pub skipped: bool,
}

impl<const N: usize, const M: usize> Default for Estimate<N, M> {
    fn default() -> Self {
        Self {
            x_hat: SVector::zeros(),
            sigma: SVector::zeros(),
            innovation: SVector::zeros(),
            nis: 0.0,
            skipped: false,
        }
    }
}

/// The filter. `H` is the measurement model (the scenario's [`Model`] by default).
#[derive(Debug, Clone)]
pub struct Ekf<const N: usize, const NU: usize, const M: usize, H = Model<N, M>> {
    model: H,
    disc: Discrete<N, NU>,
    r: SMatrix<f64, M, M>,
    x: SVector<f64, N>,
    p: SMatrix<f64, N, N>,
    /// The newest sample's tick; `None` before the first.
    previous_seq: Option<u64>,
    gap_predictions: u64,
    innovation: SVector<f64, M>,
    nis: f64,
    last_skip: Option<Skip>,
    skipped: u64,
    updates: u64,
    /// `R⁻¹`, the measurements' information per sample.
    r_inv: SMatrix<f64, M, M>,
    /// `Ad⁻¹` (`e^{−AT}`, always invertible): moves information about `x_{k−1}` to `x_k`.
    ad_inv: SMatrix<f64, N, N>,
    /// Weight kept per period, `e^{−T/τ}` with `τ = OBSERVABILITY_WINDOW_S`.
    forget: f64,
    /// The windowed information about the current state (see [`Ekf::information`]).
    info: SMatrix<f64, N, N>,
}

/// The eigenvalues of a symmetric matrix by cyclic Jacobi rotations, in place on a static matrix
/// (nalgebra's `SymmetricEigen` needs type-level sizes a const-generic `N` does not provide).
fn symmetric_eigenvalues<const N: usize>(mut a: SMatrix<f64, N, N>) -> SVector<f64, N> {
    let scale = a.norm_squared();
    for _sweep in 0..64 {
        let off: f64 = (0..N)
            .flat_map(|p| (0..N).filter(move |&q| q != p).map(move |q| (p, q)))
            .map(|(p, q)| a[(p, q)] * a[(p, q)])
            .sum();
        if off <= 1e-30 * scale || !off.is_finite() {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                let apq = a[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                // The rotation that zeroes a_pq (Numerical Recipes §11.1).
                let theta = (a[(q, q)] - a[(p, p)]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..N {
                    let (akp, akq) = (a[(k, p)], a[(k, q)]);
                    a[(k, p)] = c * akp - s * akq;
                    a[(k, q)] = s * akp + c * akq;
                }
                for k in 0..N {
                    let (apk, aqk) = (a[(p, k)], a[(q, k)]);
                    a[(p, k)] = c * apk - s * aqk;
                    a[(q, k)] = s * apk + c * aqk;
                }
            }
        }
    }
    a.diagonal()
}

#[inline]
fn symmetrise<const N: usize>(m: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    (m + m.transpose()) * 0.5
}

impl<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>> Ekf<N, NU, M, H> {
    /// `disc` is the loop period's discretisation (its `qd` is the filter's process noise),
    /// `noise_std` the measurement noise (`R = diag(noise_std²)`), `x_hat0, p0` the prior at
    /// the first sample (paper: `1.25·x0`, `I`). `p0` must be symmetric positive definite (the
    /// scenario validates it).
    pub fn new(
        model: H,
        disc: Discrete<N, NU>,
        noise_std: &SVector<f64, M>,
        x_hat0: SVector<f64, N>,
        p0: SMatrix<f64, N, N>,
    ) -> Self {
        let var = noise_std.component_mul(noise_std);
        Self {
            r_inv: SMatrix::from_diagonal(&var.map(|v| if v > 0.0 { 1.0 / v } else { 0.0 })),
            ad_inv: disc.ad.try_inverse().unwrap_or_else(SMatrix::identity),
            forget: (-disc.period / OBSERVABILITY_WINDOW_S).exp(),
            info: SMatrix::zeros(),
            model,
            disc,
            r: SMatrix::from_diagonal(&var),
            x: x_hat0,
            p: symmetrise(&p0),
            previous_seq: None,
            gap_predictions: 0,
            innovation: SVector::zeros(),
            nis: 0.0,
            last_skip: None,
            skipped: 0,
            updates: 0,
        }
    }

    pub fn x_hat(&self) -> &SVector<f64, N> {
        &self.x
    }
    pub fn covariance(&self) -> &SMatrix<f64, N, N> {
        &self.p
    }
    /// `√diag P`.
    pub fn sigma(&self) -> SVector<f64, N> {
        self.p.diagonal().map(|v| v.max(0.0).sqrt())
    }
    /// `(x̂ − 3σ, x̂ + 3σ)` per state.
    pub fn three_sigma_bounds(&self) -> (SVector<f64, N>, SVector<f64, N>) {
        let s = self.sigma() * 3.0;
        (self.x - s, self.x + s)
    }
    /// The last innovation (zero if the last update was skipped).
    pub fn innovation(&self) -> &SVector<f64, M> {
        &self.innovation
    }
    /// The last normalised innovation squared (0 if skipped).
    pub fn nis(&self) -> f64 {
        self.nis
    }
    pub fn last_skip(&self) -> Option<Skip> {
        self.last_skip
    }
    /// Updates skipped so far.
    pub fn skipped_count(&self) -> u64 {
        self.skipped
    }
    /// Predict-only steps taken for ticks that never arrived.
    pub fn gap_predictions(&self) -> u64 {
        self.gap_predictions
    }
    /// Updates applied so far.
    pub fn update_count(&self) -> u64 {
        self.updates
    }
    pub fn model(&self) -> &H {
        &self.model
    }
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
    pub fn information(&self) -> &SMatrix<f64, N, N> {
        &self.info
    }

    /// λ_min, λ_max and the condition number of [`Ekf::information`] (Jacobi sweeps on an `N×N`
    /// static matrix: no allocation, but not free; call it at a low rate).
    pub fn observability_index(&self) -> ObservabilityIndex {
        let eig = symmetric_eigenvalues(symmetrise(&self.info));
        let lambda_min = eig.min();
        let lambda_max = eig.max();
        ObservabilityIndex {
            lambda_min,
            lambda_max,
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
    pub fn predict(&mut self, u: &SVector<f64, NU>) {
        let u = if u.iter().all(|v| v.is_finite()) {
            *u
        } else {
            SVector::zeros()
        };
        let x = self.disc.propagate(&self.x, &u);
        let p = symmetrise(&(self.disc.ad * self.p * self.disc.ad.transpose() + self.disc.qd));
        // Only reachable with absurd inputs (overflow); keeping the old values beats a NaN.
        if x.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite()) {
            self.x = x;
            self.p = p;
        }
        let info = self.ad_inv.transpose() * self.info * self.ad_inv * self.forget;
        if info.iter().all(|v| v.is_finite()) {
            self.info = info;
        }
    }

    /// Predicts through `missed` ticks that never arrived (at most `MAX_GAP_PREDICTIONS`). Out of
    /// line: the common tick has no gap, and its path stays as short as before.
    #[cold]
    #[inline(never)]
    fn predict_gap(&mut self, u: &SVector<f64, NU>, missed: u64) {
        let missed = missed.min(MAX_GAP_PREDICTIONS);
        for _ in 0..missed {
            self.predict(u);
        }
        self.gap_predictions += missed;
    }

    /// Measurement update with `y` (`valid` as flagged by the sensor). Returns why it was
    /// skipped, if it was.
    #[inline]
    pub fn update(&mut self, y: &SVector<f64, M>, valid: bool) -> Option<Skip> {
        let skip = self.try_update(y, valid);
        if skip.is_some() {
            self.innovation.fill(0.0);
            self.nis = 0.0;
            self.skipped += 1;
        } else {
            self.updates += 1;
        }
        self.last_skip = skip;
        skip
    }

    #[inline]
    fn try_update(&mut self, y: &SVector<f64, M>, valid: bool) -> Option<Skip> {
        if !valid || !y.iter().all(|v| v.is_finite()) {
            return Some(Skip::BadReading);
        }
        if !self.model.is_valid(&self.x) {
            return Some(Skip::ModelInvalid);
        }
        let hj = self.model.jacobian(&self.x);
        let nu = self.model.difference(y, &self.model.h(&self.x));
        let pht = self.p * hj.transpose();
        let s = symmetrise(&(hj * pht + self.r));
        let Some(chol) = s.cholesky() else {
            return Some(Skip::SingularInnovation);
        };
        // K = P Hᵀ S⁻¹, from S Kᵀ = H P (S and P symmetric).
        let k = chol.solve(&pht.transpose()).transpose();
        let nis = nu.dot(&chol.solve(&nu));
        let x = self.x + k * nu;
        let ikh = SMatrix::<f64, N, N>::identity() - k * hj;
        let p = symmetrise(&(ikh * self.p * ikh.transpose() + k * self.r * k.transpose()));
        let finite = x.iter().chain(p.iter()).all(|v| v.is_finite()) && nis.is_finite();
        if !finite || p.cholesky().is_none() {
            return Some(Skip::BadPosterior);
        }
        self.x = x;
        self.p = p;
        self.innovation = nu;
        self.nis = nis;
        self.info += hj.transpose() * self.r_inv * hj;
        None
    }
}

impl<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>> Stage
    for Ekf<N, NU, M, H>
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
        out.x_hat = self.x;
        out.sigma = self.sigma();
        out.innovation = self.innovation;
        out.nis = self.nis;
        out.skipped = skip.is_some();
    }
}
