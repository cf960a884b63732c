//! Allocation-free adaptive explicit Runge–Kutta integration.
//!
//! The loop design integrates closed-loop trajectories together with quadratures (the cost
//! integral `J` and an empirical observability Gramian) and, optionally, forward
//! sensitivities. With default settings those quadratures must agree with a reference
//! integration at much tighter tolerances to 1e-8 relative, and a `J` evaluation has to stay
//! cheap because optimisers call it many times.
//!
//! # Why DOP853
//!
//! The default method is Dormand & Prince's explicit 8th-order pair DOP853 with Hairer's
//! combined 5th/3rd-order error estimator (Hairer, Nørsett & Wanner, *Solving Ordinary
//! Differential Equations I*, 2nd ed., §II.10). At 1e-10-level accuracy on smooth non-stiff
//! problems a high order buys far more than it costs: over `t ∈ [0, 10]` the test problems
//! take 30–120 DOP853 steps (12 right-hand-side evaluations each, ≈400–1500 evaluations) at
//! [`Tolerances::DEFAULT`], and the quadratures then agree with [`Tolerances::TIGHT`] to
//! ~1e-12. Dormand–Prince 5(4) at the same tolerances needs 3.4–5× as many evaluations
//! (4–8× at `TIGHT`) and is 3–40× less accurate; on a Kepler orbit, 2000 fixed RK4 steps
//! (8000 evaluations) are still less accurate than DOP853's ~600 evaluations at `DEFAULT`.
//!
//! Hairer's estimator `err5² / √(err5² + 0.01·err3²)` scales like `h⁸` for small steps,
//! matching the controller's exponent, so steps are sized for the 8th-order solution rather
//! than for the pessimistic embedded 5th-order estimate, while large steps fall back to the
//! 5th-order estimate.
//!
//! **Dormand–Prince 5(4)** ([`Method::Dopri5`]) is an independent method with its own
//! tableau and controller, there so tests (and doubtful users) can cross-check results.
//!
//! Both use Hairer's step-size controller with Lund stabilisation, Hairer's automatic
//! initial step, a step-count guard, and land exactly on `tf`. There is no dense output:
//! the observer sees accepted step end points only.
//!
//! All work buffers live in [`Integrator`] and are sized in [`Integrator::new`];
//! [`Integrator::integrate`] performs no heap allocation, so it can run inside loops that
//! must not allocate.
//!
//! ```
//! use obsloop::ode::{Integrator, Method, Tolerances};
//! use std::ops::ControlFlow;
//!
//! // y' = -y with the cost J = ∫ y² dt appended as a second component.
//! let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
//!     dy[0] = -y[0];
//!     dy[1] = y[0] * y[0];
//! };
//! let mut ig = Integrator::new(Method::Dop853, 2);
//! let mut y = [1.0, 0.0];
//! let stats = ig
//!     .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |_t, _y| {
//!         ControlFlow::Continue(())
//!     })
//!     .unwrap();
//! assert!((y[1] - (1.0 - (-20.0f64).exp()) / 2.0).abs() < 1e-10);
//! assert!(stats.rhs_evals < 1000);
//! ```

use std::ops::ControlFlow;

/// A first-order ODE system `dy/dt = f(t, y)`.
pub trait OdeSystem {
    /// Writes `f(t, y)` into `dy` (`dy.len() == y.len()`). Must not allocate if the caller
    /// relies on allocation-free integration.
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]);
}

impl<F: FnMut(f64, &[f64], &mut [f64])> OdeSystem for F {
    #[inline]
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        self(t, y, dy)
    }
}

/// Mixed error tolerance: each component's local error is held below
/// `atol + rtol * |y_i|` (RMS over the components).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerances {
    pub rtol: f64,
    pub atol: f64,
}

impl Tolerances {
    /// Production setting. On smooth, exponentially decaying problems over `[0, 10]`, DOP853
    /// quadratures agree with [`Tolerances::TIGHT`] to ~1e-12 relative and the solution is
    /// within ~3e-10 relative of the exact one (see the module tests), with a few dozen
    /// steps. `atol` matters once a decaying state is below `atol / rtol = 0.01`.
    pub const DEFAULT: Tolerances = Tolerances {
        rtol: 1e-10,
        atol: 1e-12,
    };
    /// Reference setting, for checking [`Tolerances::DEFAULT`] results (about 2.3× the
    /// DOP853 work). Much tighter gains little in `f64`, where round-off is then as large
    /// as the truncation error.
    pub const TIGHT: Tolerances = Tolerances {
        rtol: 1e-13,
        atol: 1e-15,
    };

    pub const fn new(rtol: f64, atol: f64) -> Self {
        Tolerances { rtol, atol }
    }

    fn is_valid(&self) -> bool {
        self.rtol.is_finite()
            && self.atol.is_finite()
            && self.rtol >= 0.0
            && self.atol >= 0.0
            && (self.rtol > 0.0 || self.atol > 0.0)
    }
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances::DEFAULT
    }
}

/// Integration method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Dormand–Prince 8(5,3): 12 evaluations per step (FSAL), order 8.
    #[default]
    Dop853,
    /// Dormand–Prince 5(4): 6 evaluations per step (FSAL), order 5.
    Dopri5,
}

/// Work counters of one [`Integrator::integrate`] call.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stats {
    /// Accepted steps.
    pub steps: usize,
    /// Rejected step attempts (error too large, or non-finite values).
    pub rejected: usize,
    /// Calls of [`OdeSystem::rhs`], including the initial-step estimate.
    pub rhs_evals: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OdeError {
    #[error("non-finite value in the ODE state or right-hand side at t = {t}")]
    NonFinite { t: f64 },
    #[error("ODE step size {h:e} became too small at t = {t} (stiff or singular problem?)")]
    StepTooSmall { t: f64, h: f64 },
    #[error("ODE integration exceeded {max_steps} step attempts at t = {t}")]
    TooManySteps { t: f64, max_steps: usize },
}

/// Reusable workspace: allocate once with [`Integrator::new`], integrate many times with
/// zero allocations.
#[derive(Debug, Clone)]
pub struct Integrator {
    method: Method,
    dim: usize,
    max_steps: usize,
    max_step: f64,
    /// Stage derivatives, `stages × dim`, stage-major.
    k: Vec<f64>,
    ytmp: Vec<f64>,
    ynew: Vec<f64>,
}

/// Step-size controller constants (Hairer's defaults for each code).
struct Control {
    order: i32,
    /// Exponent of the error in the step-size factor.
    expo: f64,
    /// Lund stabilisation exponent on the previous error.
    beta: f64,
    /// Bounds on `h_new / h_old`.
    fac_min: f64,
    fac_max: f64,
    /// Stage slot holding `f(t + h, y_new)` after a step, reused as the next step's `k1`.
    fsal_slot: usize,
    stages: usize,
}

const SAFETY: f64 = 0.9;
/// Consecutive step attempts with non-finite values tolerated before giving up. Each one
/// shrinks the step tenfold, so this covers overflow from an over-long step while bounding
/// the work when the right-hand side itself returns NaN.
const MAX_NONFINITE_RETRIES: usize = 8;

impl Method {
    fn control(self) -> Control {
        match self {
            Method::Dop853 => {
                // Hairer's code defaults to β = 0 here; his recommended upper value 0.04
                // removes most of the grow/reject sawtooth on nonlinear problems (VdP,
                // Lotka–Volterra, Kepler: ~40% fewer rejections, slightly fewer evaluations)
                // for ~5% more steps on linear ones, and is a little more accurate.
                let beta = 0.04;
                Control {
                    order: 8,
                    expo: 1.0 / 8.0 - beta * 0.2,
                    beta,
                    fac_min: 0.333,
                    fac_max: 6.0,
                    fsal_slot: 12,
                    stages: 13,
                }
            }
            Method::Dopri5 => {
                let beta = 0.04;
                Control {
                    order: 5,
                    expo: 0.2 - beta * 0.75,
                    beta,
                    fac_min: 0.2,
                    fac_max: 10.0,
                    fsal_slot: 6,
                    stages: 7,
                }
            }
        }
    }
}

impl Integrator {
    /// Default bound on step attempts (accepted + rejected) per `integrate` call.
    pub const DEFAULT_MAX_STEPS: usize = 100_000;

    /// Allocates the workspace for systems of dimension `dim`.
    pub fn new(method: Method, dim: usize) -> Self {
        let stages = method.control().stages;
        Integrator {
            method,
            dim,
            max_steps: Self::DEFAULT_MAX_STEPS,
            max_step: f64::INFINITY,
            k: vec![0.0; stages * dim],
            ytmp: vec![0.0; dim],
            ynew: vec![0.0; dim],
        }
    }

    /// Bound on step attempts (accepted + rejected) before [`OdeError::TooManySteps`].
    pub fn with_max_steps(mut self, max_steps: usize) -> Self {
        self.max_steps = max_steps;
        self
    }

    /// Upper bound on `|h|`, e.g. to avoid stepping over a short input pulse. Non-positive
    /// or NaN values mean no bound.
    pub fn with_max_step(mut self, max_step: f64) -> Self {
        self.max_step = if max_step > 0.0 {
            max_step
        } else {
            f64::INFINITY
        };
        self
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn method(&self) -> Method {
        self.method
    }

    /// Integrates `y` from `t0` to `tf` in place (`tf < t0` integrates backwards).
    ///
    /// `observe(t, y)` is called once at `t0` before the first step and after every
    /// accepted step; the last call is at exactly `tf`. Returning `ControlFlow::Break(())`
    /// stops the integration with `Ok` and the statistics so far, `y` holding the state
    /// just observed.
    ///
    /// On error, `y` holds the last accepted state.
    ///
    /// # Errors
    /// [`OdeError::NonFinite`] if the initial state, or the right-hand side at an accepted
    /// state, is not finite, or if shrinking the step cannot avoid non-finite values;
    /// [`OdeError::StepTooSmall`] if the step size falls to the round-off level of `t`;
    /// [`OdeError::TooManySteps`] after the step-attempt limit (see
    /// [`Integrator::with_max_steps`]).
    ///
    /// # Panics
    /// If `y.len() != self.dim()`, `t0` or `tf` is not finite, or `tol` has a negative or
    /// non-finite component or both components zero.
    pub fn integrate<S, F>(
        &mut self,
        sys: &mut S,
        t0: f64,
        tf: f64,
        y: &mut [f64],
        tol: Tolerances,
        mut observe: F,
    ) -> Result<Stats, OdeError>
    where
        S: OdeSystem + ?Sized,
        F: FnMut(f64, &[f64]) -> ControlFlow<()>,
    {
        assert_eq!(
            y.len(),
            self.dim,
            "state length does not match the integrator's dimension"
        );
        assert!(
            t0.is_finite() && tf.is_finite(),
            "integration bounds must be finite"
        );
        assert!(tol.is_valid(), "invalid tolerances {tol:?}");

        let ctl = self.method.control();
        let n = self.dim;
        let mut stats = Stats::default();

        if !all_finite(y) {
            return Err(OdeError::NonFinite { t: t0 });
        }
        if observe(t0, y).is_break() || t0 == tf {
            return Ok(stats);
        }

        let dir = if tf > t0 { 1.0 } else { -1.0 };
        let h_max = self.max_step.min((tf - t0).abs());

        sys.rhs(t0, y, &mut self.k[..n]);
        stats.rhs_evals += 1;
        if !all_finite(&self.k[..n]) {
            return Err(OdeError::NonFinite { t: t0 });
        }
        let mut h = self.initial_step(sys, t0, y, dir, h_max, tol, ctl.order);
        stats.rhs_evals += 1;

        let mut t = t0;
        let mut err_old: f64 = 1e-4;
        let mut after_reject = false;
        let mut nonfinite_streak = 0;
        loop {
            if stats.steps + stats.rejected >= self.max_steps {
                return Err(OdeError::TooManySteps {
                    t,
                    max_steps: self.max_steps,
                });
            }
            if 0.1 * h.abs() <= t.abs() * f64::EPSILON {
                return Err(if nonfinite_streak > 0 {
                    OdeError::NonFinite { t }
                } else {
                    OdeError::StepTooSmall { t, h }
                });
            }
            // Stretching a step that would end just short of tf avoids a sliver step.
            let last = (t + 1.01 * h - tf) * dir > 0.0;
            if last {
                h = tf - t;
            }

            let mut err = match self.method {
                Method::Dop853 => {
                    stats.rhs_evals += 11;
                    dop853_step(
                        sys,
                        &mut self.k,
                        &mut self.ytmp,
                        &mut self.ynew,
                        y,
                        t,
                        h,
                        tol,
                    )
                }
                Method::Dopri5 => {
                    stats.rhs_evals += 6;
                    dopri5_step(
                        sys,
                        &mut self.k,
                        &mut self.ytmp,
                        &mut self.ynew,
                        y,
                        t,
                        h,
                        tol,
                    )
                }
            };
            // DOP853's FSAL derivative is not part of its error estimate, so it is evaluated
            // only for steps that pass, and a non-finite value there rejects the step like a
            // non-finite stage would. The last step needs none.
            if self.method == Method::Dop853 && err <= 1.0 && !last {
                let slot = &mut self.k[ctl.fsal_slot * n..][..n];
                sys.rhs(t + h, &self.ynew, slot);
                stats.rhs_evals += 1;
                if !all_finite(slot) {
                    err = f64::NAN;
                }
            }

            if !err.is_finite() {
                stats.rejected += 1;
                nonfinite_streak += 1;
                if nonfinite_streak > MAX_NONFINITE_RETRIES {
                    return Err(OdeError::NonFinite { t });
                }
                h *= 0.1;
                after_reject = true;
                continue;
            }
            nonfinite_streak = 0;

            // err = 0 gives an infinite factor, which the clamp turns into fac_max.
            let err_fac = err.powf(ctl.expo);
            if err <= 1.0 {
                let fac =
                    (SAFETY * err_old.powf(ctl.beta) / err_fac).clamp(ctl.fac_min, ctl.fac_max);
                let mut h_new = h * fac;
                err_old = err.max(1e-4);
                if h_new.abs() > h_max {
                    h_new = dir * h_max;
                }
                // Growing right after a rejection tends to be rejected again.
                if after_reject {
                    h_new = dir * h_new.abs().min(h.abs());
                }
                after_reject = false;

                stats.steps += 1;
                t = if last { tf } else { t + h };
                y.copy_from_slice(&self.ynew);
                if observe(t, y).is_break() || last {
                    return Ok(stats);
                }
                self.k
                    .copy_within(ctl.fsal_slot * n..(ctl.fsal_slot + 1) * n, 0);
                h = h_new;
            } else {
                stats.rejected += 1;
                after_reject = true;
                h *= (SAFETY / err_fac).max(ctl.fac_min);
            }
        }
    }

    /// Hairer's `hinit`: a step whose Euler increment is small against `y`, bounded by
    /// `0.01 = h^order · max(|f|, |f'|)` in the tolerance-weighted RMS norm. Uses `k1 =
    /// f(t0, y)` (already in slot 0) and one more evaluation.
    #[allow(clippy::too_many_arguments)]
    fn initial_step<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t0: f64,
        y: &[f64],
        dir: f64,
        h_max: f64,
        tol: Tolerances,
        order: i32,
    ) -> f64 {
        let n = self.dim;
        let inv_n = 1.0 / n.max(1) as f64;
        let (f0, rest) = self.k.split_at_mut(n);
        let f1 = &mut rest[..n];

        let (mut dnf, mut dny) = (0.0, 0.0);
        for (&yi, &fi) in y.iter().zip(f0.iter()) {
            let sk = hinit_weight(tol, yi);
            dnf += (fi / sk) * (fi / sk);
            dny += (yi / sk) * (yi / sk);
        }
        dnf *= inv_n;
        dny *= inv_n;
        let mut h = if dnf <= 1e-10 || dny <= 1e-10 {
            1e-6
        } else {
            (dny / dnf).sqrt() * 0.01
        };
        h = h.min(h_max);

        for ((yt, &yi), &fi) in self.ytmp.iter_mut().zip(y).zip(f0.iter()) {
            *yt = yi + dir * h * fi;
        }
        sys.rhs(t0 + dir * h, &self.ytmp, f1);

        let mut der2 = 0.0;
        for ((&yi, &a), &b) in y.iter().zip(f0.iter()).zip(f1.iter()) {
            let d = (b - a) / hinit_weight(tol, yi);
            der2 += d * d;
        }
        // A non-finite trial derivative makes der2 NaN; `max` then falls back to |f0| and
        // the step loop's non-finite handling deals with the region.
        let der2 = (der2 * inv_n).sqrt() / h;
        let der12 = der2.max(dnf.sqrt());
        let h1 = if der12 <= 1e-15 {
            (h * 1e-3).max(1e-6)
        } else {
            (0.01 / der12).powf(1.0 / f64::from(order))
        };
        dir * (100.0 * h).min(h1).min(h_max)
    }

    /// Plain fixed steps with no error control, to measure the order of the tableaus.
    #[cfg(test)]
    fn fixed_steps<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t0: f64,
        tf: f64,
        y: &mut [f64],
        steps: usize,
    ) {
        let n = self.dim;
        let h = (tf - t0) / steps as f64;
        // Only scales the discarded error estimate.
        let tol = Tolerances::DEFAULT;
        for i in 0..steps {
            let t = t0 + i as f64 * h;
            sys.rhs(t, y, &mut self.k[..n]);
            match self.method {
                Method::Dop853 => dop853_step(
                    sys,
                    &mut self.k,
                    &mut self.ytmp,
                    &mut self.ynew,
                    y,
                    t,
                    h,
                    tol,
                ),
                Method::Dopri5 => dopri5_step(
                    sys,
                    &mut self.k,
                    &mut self.ytmp,
                    &mut self.ynew,
                    y,
                    t,
                    h,
                    tol,
                ),
            };
            y.copy_from_slice(&self.ynew);
        }
    }
}

/// Classical fixed-step RK4 with `steps` equal steps, for comparisons with the adaptive
/// methods. `scratch` must hold at least `5 * y.len()` values; nothing is allocated and no
/// error is detected (non-finite values simply propagate).
///
/// # Panics
/// If `scratch.len() < 5 * y.len()` or `steps == 0`.
pub fn rk4_fixed<S: OdeSystem + ?Sized>(
    sys: &mut S,
    t0: f64,
    tf: f64,
    y: &mut [f64],
    steps: usize,
    scratch: &mut [f64],
) {
    let n = y.len();
    assert!(
        scratch.len() >= 5 * n,
        "rk4_fixed needs 5 * y.len() scratch"
    );
    assert!(steps > 0, "rk4_fixed needs at least one step");
    let (k1, rest) = scratch.split_at_mut(n);
    let (k2, rest) = rest.split_at_mut(n);
    let (k3, rest) = rest.split_at_mut(n);
    let (k4, rest) = rest.split_at_mut(n);
    let yt = &mut rest[..n];
    let h = (tf - t0) / steps as f64;
    for i in 0..steps {
        let t = t0 + i as f64 * h;
        sys.rhs(t, y, k1);
        axpy_into(yt, y, 0.5 * h, k1);
        sys.rhs(t + 0.5 * h, yt, k2);
        axpy_into(yt, y, 0.5 * h, k2);
        sys.rhs(t + 0.5 * h, yt, k3);
        axpy_into(yt, y, h, k3);
        sys.rhs(t + h, yt, k4);
        for ((((yi, a), b), c), d) in y.iter_mut().zip(&*k1).zip(&*k2).zip(&*k3).zip(&*k4) {
            *yi += h / 6.0 * (a + 2.0 * (b + c) + d);
        }
    }
}

fn axpy_into(out: &mut [f64], y: &[f64], a: f64, x: &[f64]) {
    for ((o, &yi), &xi) in out.iter_mut().zip(y).zip(x) {
        *o = yi + a * xi;
    }
}

/// Error weight `atol + rtol·|y|`. The floor matters only for `atol = 0` with a component
/// that is exactly zero (a quadrature at its start): its zero error then counts as zero
/// instead of 0/0.
#[inline(always)]
fn weight(tol: Tolerances, y_abs: f64) -> f64 {
    (tol.atol + tol.rtol * y_abs).max(f64::MIN_POSITIVE)
}

/// Weight for the initial-step norms. A component with zero weight (`atol = 0`, `y = 0`)
/// says nothing about the solution's scale, so it is left out rather than making the
/// norms infinite and the initial step zero.
#[inline(always)]
fn hinit_weight(tol: Tolerances, y: f64) -> f64 {
    let sk = tol.atol + tol.rtol * y.abs();
    if sk > 0.0 { sk } else { f64::INFINITY }
}

fn all_finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// A sparse tableau row: `(stage index, coefficient)`.
type Row<const N: usize> = [(usize, f64); N];

/// `out = Σ_j c_j k_j` over a sparse row, in one pass over the elements.
#[inline(always)]
fn weighted_sum<const N: usize>(out: &mut [f64], k: &[f64], row: &Row<N>) {
    let n = out.len();
    // Filled by a loop rather than `array::map`, which is not inlined and would leave the
    // slices in memory (measured ~20% more instructions per step).
    let mut ks: [&[f64]; N] = [&[]; N];
    for (kk, &(j, _)) in ks.iter_mut().zip(row) {
        *kk = &k[j * n..][..n];
    }
    for (i, o) in out.iter_mut().enumerate() {
        let mut acc = 0.0;
        for (&(_, c), kj) in row.iter().zip(&ks) {
            acc += c * kj[i];
        }
        *o = acc;
    }
}

/// Evaluates stage `s`: `k_s = f(t + c h, y + h Σ_j a_sj k_j)`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn stage<S: OdeSystem + ?Sized, const N: usize>(
    sys: &mut S,
    k: &mut [f64],
    ytmp: &mut [f64],
    y: &[f64],
    t: f64,
    h: f64,
    s: usize,
    c: f64,
    row: &Row<N>,
) {
    let n = y.len();
    let ytmp = &mut ytmp[..n];
    weighted_sum(ytmp, k, row);
    for (o, &yi) in ytmp.iter_mut().zip(y) {
        *o = yi + h * *o;
    }
    sys.rhs(t + c * h, ytmp, &mut k[s * n..][..n]);
}

/// One DOP853 step from `(t, y)` with `k1 = f(t, y)` in slot 0. Writes the 8th-order
/// solution to `ynew` and returns Hairer's scaled error (≤ 1 accepts), or NaN if anything
/// was not finite.
#[allow(clippy::too_many_arguments)]
fn dop853_step<S: OdeSystem + ?Sized>(
    sys: &mut S,
    k: &mut [f64],
    ytmp: &mut [f64],
    ynew: &mut [f64],
    y: &[f64],
    t: f64,
    h: f64,
    tol: Tolerances,
) -> f64 {
    use dop853 as c;
    let n = y.len();
    stage(sys, k, ytmp, y, t, h, 1, c::C[1], &c::A2);
    stage(sys, k, ytmp, y, t, h, 2, c::C[2], &c::A3);
    stage(sys, k, ytmp, y, t, h, 3, c::C[3], &c::A4);
    stage(sys, k, ytmp, y, t, h, 4, c::C[4], &c::A5);
    stage(sys, k, ytmp, y, t, h, 5, c::C[5], &c::A6);
    stage(sys, k, ytmp, y, t, h, 6, c::C[6], &c::A7);
    stage(sys, k, ytmp, y, t, h, 7, c::C[7], &c::A8);
    stage(sys, k, ytmp, y, t, h, 8, c::C[8], &c::A9);
    stage(sys, k, ytmp, y, t, h, 9, c::C[9], &c::A10);
    stage(sys, k, ytmp, y, t, h, 10, c::C[10], &c::A11);
    stage(sys, k, ytmp, y, t, h, 11, c::C[11], &c::A12);

    // ynew first holds the increment Σ b_j k_j, ytmp the 5th-order error Σ er_j k_j.
    let ynew = &mut ynew[..n];
    let ytmp = &mut ytmp[..n];
    weighted_sum(ynew, k, &c::B);
    weighted_sum(ytmp, k, &c::ER);
    let [(j1, bh1), (j9, bh9), (j12, bh12)] = c::BHH;
    let (k1, k9, k12) = (&k[j1 * n..][..n], &k[j9 * n..][..n], &k[j12 * n..][..n]);
    let (mut err5, mut err3) = (0.0, 0.0);
    let mut finite = true;
    for (i, (yn, &yi)) in ynew.iter_mut().zip(y).enumerate() {
        let incr = *yn;
        *yn = yi + h * incr;
        finite &= yn.is_finite();
        let sk = weight(tol, yi.abs().max(yn.abs()));
        let e3 = (incr - (bh1 * k1[i] + bh9 * k9[i] + bh12 * k12[i])) / sk;
        let e5 = ytmp[i] / sk;
        err3 += e3 * e3;
        err5 += e5 * e5;
    }
    if !finite {
        return f64::NAN;
    }
    // Hairer's combination (see the module docs): ~h⁸ for small steps, the 5th-order
    // estimate when that dominates.
    let mut deno = err5 + 0.01 * err3;
    if deno <= 0.0 {
        deno = 1.0;
    }
    h.abs() * err5 * (1.0 / (n.max(1) as f64 * deno)).sqrt()
}

/// One Dormand–Prince 5(4) step; like [`dop853_step`], and also leaves `f(t + h, ynew)`
/// in slot 6 (it is part of the error estimate).
#[allow(clippy::too_many_arguments)]
fn dopri5_step<S: OdeSystem + ?Sized>(
    sys: &mut S,
    k: &mut [f64],
    ytmp: &mut [f64],
    ynew: &mut [f64],
    y: &[f64],
    t: f64,
    h: f64,
    tol: Tolerances,
) -> f64 {
    use dopri5 as c;
    let n = y.len();
    stage(sys, k, ytmp, y, t, h, 1, c::C[1], &c::A2);
    stage(sys, k, ytmp, y, t, h, 2, c::C[2], &c::A3);
    stage(sys, k, ytmp, y, t, h, 3, c::C[3], &c::A4);
    stage(sys, k, ytmp, y, t, h, 4, c::C[4], &c::A5);
    stage(sys, k, ytmp, y, t, h, 5, c::C[5], &c::A6);
    // The 7th stage's argument is the 5th-order solution itself (a7j = bj).
    stage(sys, k, ynew, y, t, h, 6, c::C[6], &c::B);

    let ytmp = &mut ytmp[..n];
    weighted_sum(ytmp, k, &c::E);
    let mut err = 0.0;
    let mut finite = true;
    for ((&yn, &yi), &e) in ynew[..n].iter().zip(y).zip(&*ytmp) {
        finite &= yn.is_finite();
        let sk = weight(tol, yi.abs().max(yn.abs()));
        let e = h * e / sk;
        err += e * e;
    }
    if !finite {
        return f64::NAN;
    }
    (err / n.max(1) as f64).sqrt()
}

/// DOP853 tableau (Hairer, Nørsett & Wanner; constants of Hairer's `dop853.f`). Stage
/// indices are 0-based: stage 0 is `k1`.
// The digits are kept as published so they can be checked against the source; Rust rounds
// each literal correctly to f64.
#[allow(clippy::excessive_precision)]
mod dop853 {
    use super::Row;

    pub const C: [f64; 12] = [
        0.0,
        0.526001519587677318785587544488e-01,
        0.789002279381515978178381316732e-01,
        0.118350341907227396726757197510e+00,
        0.281649658092772603273242802490e+00,
        0.333333333333333333333333333333e+00,
        0.25e+00,
        0.307692307692307692307692307692e+00,
        0.651282051282051282051282051282e+00,
        0.6e+00,
        0.857142857142857142857142857142e+00,
        1.0,
    ];

    pub const A2: Row<1> = [(0, 5.26001519587677318785587544488e-2)];
    pub const A3: Row<2> = [
        (0, 1.97250569845378994544595329183e-2),
        (1, 5.91751709536136983633785987549e-2),
    ];
    pub const A4: Row<2> = [
        (0, 2.95875854768068491816892993775e-2),
        (2, 8.87627564304205475450678981324e-2),
    ];
    pub const A5: Row<3> = [
        (0, 2.41365134159266685502369798665e-1),
        (2, -8.84549479328286085344864962717e-1),
        (3, 9.24834003261792003115737966543e-1),
    ];
    pub const A6: Row<3> = [
        (0, 3.7037037037037037037037037037e-2),
        (3, 1.70828608729473871279604482173e-1),
        (4, 1.25467687566822425016691814123e-1),
    ];
    pub const A7: Row<4> = [
        (0, 3.7109375e-2),
        (3, 1.70252211019544039314978060272e-1),
        (4, 6.02165389804559606850219397283e-2),
        (5, -1.7578125e-2),
    ];
    pub const A8: Row<5> = [
        (0, 3.70920001185047927108779319836e-2),
        (3, 1.70383925712239993810214054705e-1),
        (4, 1.07262030446373284651809199168e-1),
        (5, -1.53194377486244017527936158236e-2),
        (6, 8.27378916381402288758473766002e-3),
    ];
    pub const A9: Row<6> = [
        (0, 6.24110958716075717114429577812e-1),
        (3, -3.36089262944694129406857109825e0),
        (4, -8.68219346841726006818189891453e-1),
        (5, 2.75920996994467083049415600797e1),
        (6, 2.01540675504778934086186788979e1),
        (7, -4.34898841810699588477366255144e1),
    ];
    pub const A10: Row<7> = [
        (0, 4.77662536438264365890433908527e-1),
        (3, -2.48811461997166764192642586468e0),
        (4, -5.90290826836842996371446475743e-1),
        (5, 2.12300514481811942347288949897e1),
        (6, 1.52792336328824235832596922938e1),
        (7, -3.32882109689848629194453265587e1),
        (8, -2.03312017085086261358222928593e-2),
    ];
    pub const A11: Row<8> = [
        (0, -9.3714243008598732571704021658e-1),
        (3, 5.18637242884406370830023853209e0),
        (4, 1.09143734899672957818500254654e0),
        (5, -8.14978701074692612513997267357e0),
        (6, -1.85200656599969598641566180701e1),
        (7, 2.27394870993505042818970056734e1),
        (8, 2.49360555267965238987089396762e0),
        (9, -3.0467644718982195003823669022e0),
    ];
    pub const A12: Row<9> = [
        (0, 2.27331014751653820792359768449e0),
        (3, -1.05344954667372501984066689879e1),
        (4, -2.00087205822486249909675718444e0),
        (5, -1.79589318631187989172765950534e1),
        (6, 2.79488845294199600508499808837e1),
        (7, -2.85899827713502369474065508674e0),
        (8, -8.87285693353062954433549289258e0),
        (9, 1.23605671757943030647266201528e1),
        (10, 6.43392746015763530355970484046e-1),
    ];
    /// 8th-order weights.
    pub const B: Row<8> = [
        (0, 5.42937341165687622380535766363e-2),
        (5, 4.45031289275240888144113950566e0),
        (6, 1.89151789931450038304281599044e0),
        (7, -5.8012039600105847814672114227e0),
        (8, 3.1116436695781989440891606237e-1),
        (9, -1.52160949662516078556178806805e-1),
        (10, 2.01365400804030348374776537501e-1),
        (11, 4.47106157277725905176885569043e-2),
    ];
    /// 3rd-order weights; `B − BHH` is the 3rd-order error estimate.
    pub const BHH: Row<3> = [
        (0, 0.244094488188976377952755905512e+00),
        (8, 0.733846688281611857341361741547e+00),
        (11, 0.220588235294117647058823529412e-01),
    ];
    /// `B` minus the embedded 5th-order weights.
    pub const ER: Row<8> = [
        (0, 0.1312004499419488073250102996e-01),
        (5, -0.1225156446376204440720569753e+01),
        (6, -0.4957589496572501915214079952e+00),
        (7, 0.1664377182454986536961530415e+01),
        (8, -0.3503288487499736816886487290e+00),
        (9, 0.3341791187130174790297318841e+00),
        (10, 0.8192320648511571246570742613e-01),
        (11, -0.2235530786388629525884427845e-01),
    ];
}

/// Dormand–Prince 5(4) tableau (Dormand & Prince 1980; HNW I, Table II.5.2).
mod dopri5 {
    use super::Row;

    pub const C: [f64; 7] = [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
    pub const A2: Row<1> = [(0, 0.2)];
    pub const A3: Row<2> = [(0, 3.0 / 40.0), (1, 9.0 / 40.0)];
    pub const A4: Row<3> = [(0, 44.0 / 45.0), (1, -56.0 / 15.0), (2, 32.0 / 9.0)];
    pub const A5: Row<4> = [
        (0, 19372.0 / 6561.0),
        (1, -25360.0 / 2187.0),
        (2, 64448.0 / 6561.0),
        (3, -212.0 / 729.0),
    ];
    pub const A6: Row<5> = [
        (0, 9017.0 / 3168.0),
        (1, -355.0 / 33.0),
        (2, 46732.0 / 5247.0),
        (3, 49.0 / 176.0),
        (4, -5103.0 / 18656.0),
    ];
    /// 5th-order weights, also the 7th stage's row.
    pub const B: Row<5> = [
        (0, 35.0 / 384.0),
        (2, 500.0 / 1113.0),
        (3, 125.0 / 192.0),
        (4, -2187.0 / 6784.0),
        (5, 11.0 / 84.0),
    ];
    /// `B` minus the embedded 4th-order weights (over all 7 stages).
    pub const E: Row<6> = [
        (0, 71.0 / 57600.0),
        (2, -71.0 / 16695.0),
        (3, 71.0 / 1920.0),
        (4, -17253.0 / 339200.0),
        (5, 22.0 / 525.0),
        (6, -1.0 / 40.0),
    ];
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(v: &[f64]) -> f64 {
        v.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    fn rel_err(got: &[f64], want: &[f64]) -> f64 {
        let d: Vec<f64> = got.iter().zip(want).map(|(a, b)| a - b).collect();
        norm(&d) / norm(want)
    }

    fn run<S: OdeSystem + ?Sized>(
        method: Method,
        tol: Tolerances,
        sys: &mut S,
        t0: f64,
        tf: f64,
        y0: &[f64],
    ) -> (Vec<f64>, Stats) {
        let mut y = y0.to_vec();
        let stats = Integrator::new(method, y.len())
            .integrate(sys, t0, tf, &mut y, tol, |_, _| ControlFlow::Continue(()))
            .expect("integration failed");
        (y, stats)
    }

    // ---- Tableau checks -------------------------------------------------------------

    fn dense(rows: &[&[(usize, f64)]], s: usize) -> Vec<Vec<f64>> {
        rows.iter()
            .map(|row| {
                let mut r = vec![0.0; s];
                for &(j, a) in *row {
                    r[j] = a;
                }
                r
            })
            .collect()
    }

    fn weights(row: &[(usize, f64)], s: usize) -> Vec<f64> {
        dense(&[row], s).pop().unwrap()
    }

    struct Tree {
        order: usize,
        /// Elementwise product over the children of `A Φ(child)`.
        phi: Vec<f64>,
        gamma: f64,
    }

    /// All rooted trees up to `max_order`, each once, with the stage vectors of their
    /// elementary weights (Butcher): the order conditions are `b·Φ(τ) = 1/γ(τ)`.
    fn rooted_trees(a: &[Vec<f64>], max_order: usize) -> Vec<Tree> {
        let s = a.len();
        let mut trees = vec![Tree {
            order: 1,
            phi: vec![1.0; s],
            gamma: 1.0,
        }];
        let mut a_phi: Vec<Vec<f64>> = Vec::new();
        for n in 2..=max_order {
            while a_phi.len() < trees.len() {
                let p = &trees[a_phi.len()].phi;
                a_phi.push(
                    a.iter()
                        .map(|r| r.iter().zip(p).map(|(x, y)| x * y).sum())
                        .collect(),
                );
            }
            let existing = trees.len();
            let mut new = Vec::new();
            // Children as a non-increasing sequence of tree indices makes each multiset,
            // hence each tree, appear once.
            #[allow(clippy::too_many_arguments)]
            fn children(
                trees: &[Tree],
                a_phi: &[Vec<f64>],
                max_idx: usize,
                remaining: usize,
                phi: Vec<f64>,
                gamma: f64,
                n: usize,
                out: &mut Vec<Tree>,
            ) {
                if remaining == 0 {
                    out.push(Tree {
                        order: n,
                        phi,
                        gamma: gamma * n as f64,
                    });
                    return;
                }
                for i in 0..=max_idx {
                    if trees[i].order > remaining {
                        continue;
                    }
                    let p: Vec<f64> = phi.iter().zip(&a_phi[i]).map(|(x, y)| x * y).collect();
                    let g = gamma * trees[i].gamma;
                    children(trees, a_phi, i, remaining - trees[i].order, p, g, n, out);
                }
            }
            children(
                &trees,
                &a_phi,
                existing - 1,
                n - 1,
                vec![1.0; s],
                1.0,
                n,
                &mut new,
            );
            trees.extend(new);
        }
        trees
    }

    /// Largest order up to which `b` satisfies every order condition with `A`
    /// (`target` = 0 for error-estimator weights, which must annihilate every tree).
    fn check_conditions(a: &[Vec<f64>], b: &[f64], max_order: usize, error_weights: bool) -> f64 {
        let mut worst: f64 = 0.0;
        for t in rooted_trees(a, max_order) {
            let lhs: f64 = b.iter().zip(&t.phi).map(|(x, y)| x * y).sum();
            let rhs = if error_weights { 0.0 } else { 1.0 / t.gamma };
            worst = worst.max((lhs - rhs).abs());
        }
        worst
    }

    fn dop853_a() -> Vec<Vec<f64>> {
        use dop853 as c;
        dense(
            &[
                &[],
                &c::A2,
                &c::A3,
                &c::A4,
                &c::A5,
                &c::A6,
                &c::A7,
                &c::A8,
                &c::A9,
                &c::A10,
                &c::A11,
                &c::A12,
            ],
            12,
        )
    }

    fn dopri5_a() -> Vec<Vec<f64>> {
        use dopri5 as c;
        dense(&[&[], &c::A2, &c::A3, &c::A4, &c::A5, &c::A6, &c::B], 7)
    }

    #[test]
    fn tree_enumeration_counts_match_oeis_a000081() {
        let a = dop853_a();
        let trees = rooted_trees(&a, 8);
        let counts: Vec<usize> = (1..=8)
            .map(|n| trees.iter().filter(|t| t.order == n).count())
            .collect();
        assert_eq!(counts, [1, 1, 2, 4, 9, 20, 48, 115]);
    }

    #[test]
    fn row_sums_equal_nodes() {
        for (a, c) in [
            (dop853_a(), dop853::C.to_vec()),
            (dopri5_a(), dopri5::C.to_vec()),
        ] {
            for (row, &ci) in a.iter().zip(&c) {
                let sum: f64 = row.iter().sum();
                assert!((sum - ci).abs() < 1e-14, "row sum {sum} vs c = {ci}");
            }
        }
    }

    #[test]
    fn dop853_satisfies_all_order_conditions() {
        let a = dop853_a();
        let worst = check_conditions(&a, &weights(&dop853::B, 12), 8, false);
        assert!(worst < 1e-13, "8th-order conditions violated by {worst:e}");
        // The embedded estimates: the 5th-order one annihilates all trees up to order 5,
        // the 3rd-order weights are a 3rd-order method.
        let worst = check_conditions(&a, &weights(&dop853::ER, 12), 5, true);
        assert!(worst < 1e-13, "5th-order estimator violated by {worst:e}");
        let worst = check_conditions(&a, &weights(&dop853::BHH, 12), 3, false);
        assert!(worst < 1e-14, "3rd-order weights violated by {worst:e}");
        // And the method is not accidentally of order 9 (the conditions do bite).
        assert!(check_conditions(&a, &weights(&dop853::B, 12), 9, false) > 1e-8);
        assert!(check_conditions(&a, &weights(&dop853::ER, 12), 6, true) > 1e-8);
    }

    #[test]
    fn dopri5_satisfies_all_order_conditions() {
        let a = dopri5_a();
        let worst = check_conditions(&a, &weights(&dopri5::B, 7), 5, false);
        assert!(worst < 1e-14, "5th-order conditions violated by {worst:e}");
        let worst = check_conditions(&a, &weights(&dopri5::E, 7), 4, true);
        assert!(worst < 1e-14, "4th-order estimator violated by {worst:e}");
        assert!(check_conditions(&a, &weights(&dopri5::B, 7), 6, false) > 1e-8);
    }

    // ---- Observed order -------------------------------------------------------------

    const KEPLER_E: f64 = 0.5;

    fn kepler(_t: f64, y: &[f64], dy: &mut [f64]) {
        let r2 = y[0] * y[0] + y[1] * y[1];
        let r3 = r2 * r2.sqrt();
        dy[0] = y[2];
        dy[1] = y[3];
        dy[2] = -y[0] / r3;
        dy[3] = -y[1] / r3;
    }

    fn kepler_y0() -> [f64; 4] {
        let e = KEPLER_E;
        [1.0 - e, 0.0, 0.0, ((1.0 + e) / (1.0 - e)).sqrt()]
    }

    /// Spiral onto the unit circle, `r' = r(1 − r²)`, `θ' = 1`: a coupled nonlinear system
    /// with a closed form and no periodicity that could let errors cancel.
    fn spiral(_t: f64, y: &[f64], dy: &mut [f64]) {
        let g = 1.0 - y[0] * y[0] - y[1] * y[1];
        dy[0] = -y[1] + y[0] * g;
        dy[1] = y[0] + y[1] * g;
    }

    fn spiral_exact(t: f64, r0: f64) -> [f64; 2] {
        let r = 1.0 / (1.0 + (1.0 / (r0 * r0) - 1.0) * (-2.0 * t).exp()).sqrt();
        [r * t.cos(), r * t.sin()]
    }

    /// Least-squares slope of log(error) against log(h) over fixed-step runs.
    fn observed_order(
        method: Method,
        sys: fn(f64, &[f64], &mut [f64]),
        y0: &[f64],
        tf: f64,
        exact: &[f64],
        step_counts: &[usize],
    ) -> f64 {
        let mut ig = Integrator::new(method, y0.len());
        let pts: Vec<(f64, f64)> = step_counts
            .iter()
            .map(|&n| {
                let mut y = y0.to_vec();
                ig.fixed_steps(&mut { sys }, 0.0, tf, &mut y, n);
                let err = rel_err(&y, exact);
                println!("{method:?} fixed N={n}: error {err:.3e}");
                ((tf / n as f64).ln(), err.ln())
            })
            .collect();
        let m = pts.len() as f64;
        let (sx, sy) = pts.iter().fold((0.0, 0.0), |(a, b), p| (a + p.0, b + p.1));
        let (mx, my) = (sx / m, sy / m);
        let num: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        let den: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
        num / den
    }

    #[test]
    fn dop853_is_eighth_order() {
        // Step counts keep the error between ~1e-8 and ~1e-12, above round-off.
        let exact = spiral_exact(5.0, 0.5);
        let p = observed_order(
            Method::Dop853,
            spiral,
            &[0.5, 0.0],
            5.0,
            &exact,
            &[10, 14, 20, 28, 40],
        );
        println!("DOP853 observed order {p:.2}");
        assert!(p > 7.5 && p < 8.5, "observed order {p}");
    }

    #[test]
    fn dopri5_is_fifth_order() {
        // Kepler orbit, e = 0.5, over one period: the exact end state is the initial one.
        let y0 = kepler_y0();
        let period = 2.0 * std::f64::consts::PI;
        let p = observed_order(
            Method::Dopri5,
            kepler,
            &y0,
            period,
            &y0,
            &[200, 283, 400, 566, 800],
        );
        println!("Dopri5 observed order {p:.2}");
        assert!(p > 4.6 && p < 5.6, "observed order {p}");
    }

    #[test]
    fn rk4_is_fourth_order_and_needs_many_steps() {
        let y0 = kepler_y0();
        let period = 2.0 * std::f64::consts::PI;
        let mut scratch = [0.0; 20];
        let errs: Vec<f64> = [1000, 2000]
            .iter()
            .map(|&n| {
                let mut y = y0;
                rk4_fixed(&mut kepler, 0.0, period, &mut y, n, &mut scratch);
                rel_err(&y, &y0)
            })
            .collect();
        let p = (errs[0] / errs[1]).log2();
        println!("RK4 Kepler errors {errs:?}, order {p:.2}");
        assert!(p > 3.7 && p < 4.3, "RK4 order {p}");
        let (y, stats) = run(
            Method::Dop853,
            Tolerances::DEFAULT,
            &mut kepler,
            0.0,
            period,
            &y0,
        );
        println!(
            "DOP853 Kepler DEFAULT: error {:.3e}, {stats:?}",
            rel_err(&y, &y0)
        );
        // RK4 with 8000 evaluations is still less accurate than DOP853 at DEFAULT.
        assert!(errs[1] > rel_err(&y, &y0));
        assert!(stats.rhs_evals < 8000);
    }

    // ---- Accuracy against closed forms ------------------------------------------------

    /// Runs both tolerances and checks the DEFAULT ≤ 1e-9 / TIGHT-is-better contract.
    fn check_closed_form<S: OdeSystem + ?Sized>(
        name: &str,
        sys: &mut S,
        y0: &[f64],
        exact: &[f64],
    ) {
        let mut errs = Vec::new();
        for tol in [Tolerances::DEFAULT, Tolerances::TIGHT] {
            let (y, stats) = run(Method::Dop853, tol, sys, 0.0, 10.0, y0);
            let e = rel_err(&y, exact);
            println!(
                "{name} DOP853 rtol={:e}: rel err {e:.3e}, {stats:?}",
                tol.rtol
            );
            errs.push(e);
            let (y, stats) = run(Method::Dopri5, tol, sys, 0.0, 10.0, y0);
            println!(
                "{name} Dopri5 rtol={:e}: rel err {:.3e}, {stats:?}",
                tol.rtol,
                rel_err(&y, exact)
            );
        }
        assert!(errs[0] <= 1e-9, "{name}: DEFAULT error {:e}", errs[0]);
        assert!(errs[1] < errs[0], "{name}: TIGHT not better ({errs:?})");
        assert!(errs[1] <= 1e-11, "{name}: TIGHT error {:e}", errs[1]);
    }

    #[test]
    fn exponential_decay() {
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
        check_closed_form("decay", &mut sys, &[1.0], &[(-10.0f64).exp()]);
    }

    #[test]
    fn harmonic_oscillator() {
        let w = 2.0;
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
            dy[0] = y[1];
            dy[1] = -w * w * y[0];
        };
        let exact = [(w * 10.0).cos(), -w * (w * 10.0).sin()];
        check_closed_form("oscillator", &mut sys, &[1.0, 0.0], &exact);
    }

    #[test]
    fn non_normal_linear_system() {
        // y' = [[-1, 10], [0, -2]] y: transient growth before decay.
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
            dy[0] = -y[0] + 10.0 * y[1];
            dy[1] = -2.0 * y[1];
        };
        let (e1, e2) = ((-10.0f64).exp(), (-20.0f64).exp());
        let exact = [e1 + 10.0 * (e1 - e2), e2];
        check_closed_form("non-normal", &mut sys, &[1.0, 1.0], &exact);
    }

    /// The use the module is for: a decaying closed-loop state with its cost integral and
    /// Gramian-like quadratures appended.
    struct ClosedLoop {
        a: [[f64; 6]; 6],
    }

    impl ClosedLoop {
        const NX: usize = 6;
        const DIM: usize = 6 + 1 + 21;

        fn new() -> Self {
            // Skew part plus a negative diagonal: stable (A + Aᵀ < 0) and non-normal.
            let entry = |i: usize, j: usize| {
                if i == j {
                    return -(0.3 + 0.25 * i as f64);
                }
                let (lo, hi) = (i.min(j), i.max(j));
                let s = 2.0 * (((lo * 31 + hi * 17) % 23) as f64 / 11.0 - 1.0);
                if i > j { s } else { -s }
            };
            let a = std::array::from_fn(|i| std::array::from_fn(|j| entry(i, j)));
            ClosedLoop { a }
        }

        fn y0() -> Vec<f64> {
            let mut y = vec![0.0; Self::DIM];
            y[..Self::NX].copy_from_slice(&[1.0, -0.5, 0.25, 0.8, -1.2, 0.3]);
            y
        }
    }

    impl OdeSystem for ClosedLoop {
        fn rhs(&mut self, _t: f64, y: &[f64], dy: &mut [f64]) {
            let x = &y[..Self::NX];
            for (d, row) in dy.iter_mut().zip(&self.a) {
                *d = row.iter().zip(x).map(|(a, b)| a * b).sum();
            }
            dy[Self::NX] = x.iter().map(|v| v * v).sum::<f64>() + (x[0] - x[3]).powi(2);
            let mut k = Self::NX + 1;
            for i in 0..Self::NX {
                for j in i..Self::NX {
                    dy[k] = x[i] * x[j];
                    k += 1;
                }
            }
        }
    }

    #[test]
    fn quadratures_at_default_match_tight_to_1e_8() {
        let y0 = ClosedLoop::y0();
        let nx = ClosedLoop::NX;
        let (yd, sd) = run(
            Method::Dop853,
            Tolerances::DEFAULT,
            &mut ClosedLoop::new(),
            0.0,
            10.0,
            &y0,
        );
        let (yt, st) = run(
            Method::Dop853,
            Tolerances::TIGHT,
            &mut ClosedLoop::new(),
            0.0,
            10.0,
            &y0,
        );
        let (y5, s5) = run(
            Method::Dopri5,
            Tolerances::TIGHT,
            &mut ClosedLoop::new(),
            0.0,
            10.0,
            &y0,
        );
        let (y5d, s5d) = run(
            Method::Dopri5,
            Tolerances::DEFAULT,
            &mut ClosedLoop::new(),
            0.0,
            10.0,
            &y0,
        );
        let j_err = ((yd[nx] - yt[nx]) / yt[nx]).abs();
        let w_err = rel_err(&yd[nx + 1..], &yt[nx + 1..]);
        println!(
            "closed loop J = {:.6}, |x(10)| = {:.2e}",
            yt[nx],
            norm(&yt[..nx])
        );
        println!("closed loop DOP853 DEFAULT: J rel {j_err:.2e}, W rel {w_err:.2e}, {sd:?}");
        println!("closed loop DOP853 TIGHT: {st:?}");
        println!(
            "closed loop Dopri5 DEFAULT: J rel {:.2e}, W rel {:.2e}, {s5d:?}",
            ((y5d[nx] - yt[nx]) / yt[nx]).abs(),
            rel_err(&y5d[nx + 1..], &yt[nx + 1..])
        );
        let j5 = ((y5[nx] - yt[nx]) / yt[nx]).abs();
        let w5 = rel_err(&y5[nx + 1..], &yt[nx + 1..]);
        println!("closed loop Dopri5 TIGHT vs DOP853 TIGHT: J {j5:.2e}, W {w5:.2e}, {s5:?}");
        assert!(j_err <= 1e-8 && w_err <= 1e-8, "J {j_err:e}, W {w_err:e}");
        // Independent method at TIGHT: confirms the reference itself.
        assert!(j5 <= 1e-11 && w5 <= 1e-11, "J {j5:e}, W {w5:e}");
    }

    // ---- Cross-check of the two methods -----------------------------------------------

    #[test]
    fn methods_agree_on_nonlinear_problems_at_tight() {
        fn vdp(_t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = y[1];
            dy[1] = (1.0 - y[0] * y[0]) * y[1] - y[0];
        }
        fn lotka_volterra(_t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = 1.5 * y[0] - y[0] * y[1];
            dy[1] = -3.0 * y[1] + y[0] * y[1];
        }
        type Rhs = fn(f64, &[f64], &mut [f64]);
        let cases: [(&str, Rhs, [f64; 2]); 2] = [
            ("Van der Pol", vdp, [2.0, 0.0]),
            ("Lotka-Volterra", lotka_volterra, [1.0, 1.0]),
        ];
        for (name, mut sys, y0) in cases {
            let (a, sa) = run(Method::Dop853, Tolerances::TIGHT, &mut sys, 0.0, 10.0, &y0);
            let (b, sb) = run(Method::Dopri5, Tolerances::TIGHT, &mut sys, 0.0, 10.0, &y0);
            let (d, sd) = run(
                Method::Dop853,
                Tolerances::DEFAULT,
                &mut sys,
                0.0,
                10.0,
                &y0,
            );
            let diff = rel_err(&a, &b);
            println!(
                "{name}: DOP853/Dopri5 TIGHT differ by {diff:.2e}; DEFAULT vs TIGHT {:.2e}; \
                 DOP853 TIGHT {sa:?}, Dopri5 TIGHT {sb:?}, DOP853 DEFAULT {sd:?}",
                rel_err(&d, &a)
            );
            assert!(diff <= 1e-10, "{name}: methods differ by {diff:e}");
            assert!(rel_err(&d, &a) <= 1e-8);
        }
    }

    // ---- Driver behaviour -----------------------------------------------------------

    #[test]
    fn observer_sees_t0_monotone_times_and_exactly_tf() {
        for method in [Method::Dop853, Method::Dopri5] {
            for (t0, tf) in [(0.0, 10.0), (0.3, 0.7), (5.0, -2.0)] {
                let mut ig = Integrator::new(method, 2);
                let mut y = [1.0, 0.0];
                let mut times = Vec::new();
                let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
                    dy[0] = y[1];
                    dy[1] = -y[0];
                };
                let stats = ig
                    .integrate(&mut sys, t0, tf, &mut y, Tolerances::DEFAULT, |t, _| {
                        times.push(t);
                        ControlFlow::Continue(())
                    })
                    .unwrap();
                assert_eq!(times[0], t0);
                assert_eq!(*times.last().unwrap(), tf, "must land exactly on tf");
                let dir = (tf - t0).signum();
                assert!(times.windows(2).all(|w| (w[1] - w[0]) * dir > 0.0));
                assert_eq!(times.len(), stats.steps + 1);
                // k1 and the initial-step probe, then per attempt: DOP853 11 stages plus
                // the FSAL derivative for accepted steps except the last; Dopri5 6 stages.
                let expected = match method {
                    Method::Dop853 => 2 + 11 * (stats.steps + stats.rejected) + stats.steps - 1,
                    Method::Dopri5 => 2 + 6 * (stats.steps + stats.rejected),
                };
                assert_eq!(stats.rhs_evals, expected, "{method:?} {stats:?}");
                assert!(rel_err(&y, &[(tf - t0).cos(), -(tf - t0).sin()]) < 1e-9);
            }
        }
    }

    #[test]
    fn break_stops_early_with_observed_state() {
        let mut ig = Integrator::new(Method::Dop853, 1);
        let mut y = [1.0];
        let mut calls = 0;
        let mut seen = (0.0, 0.0);
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
        let stats = ig
            .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |t, y| {
                calls += 1;
                seen = (t, y[0]);
                if calls == 3 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })
            .unwrap();
        assert_eq!(calls, 3);
        assert_eq!(stats.steps, 2);
        assert!(seen.0 > 0.0 && seen.0 < 10.0);
        assert_eq!(y[0], seen.1);
        assert!((y[0] - (-seen.0).exp()).abs() < 1e-10);

        // Break at t0 takes no step at all.
        let mut y = [1.0];
        let stats = ig
            .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |_, _| {
                ControlFlow::Break(())
            })
            .unwrap();
        assert_eq!(stats, Stats::default());
        assert_eq!(y, [1.0]);
    }

    #[test]
    fn empty_interval_observes_once() {
        let mut ig = Integrator::new(Method::Dop853, 1);
        let mut y = [2.0];
        let mut calls = 0;
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
        let stats = ig
            .integrate(&mut sys, 1.0, 1.0, &mut y, Tolerances::DEFAULT, |_, _| {
                calls += 1;
                ControlFlow::Continue(())
            })
            .unwrap();
        assert_eq!((calls, stats, y), (1, Stats::default(), [2.0]));
    }

    #[test]
    fn workspace_reuse_is_deterministic() {
        let mut ig = Integrator::new(Method::Dop853, ClosedLoop::DIM);
        let mut sys = ClosedLoop::new();
        let mut results = Vec::new();
        for _ in 0..3 {
            let mut y = ClosedLoop::y0();
            let stats = ig
                .integrate(&mut sys, 0.0, 10.0, &mut y, Tolerances::DEFAULT, |_, _| {
                    ControlFlow::Continue(())
                })
                .unwrap();
            results.push((y, stats));
        }
        assert!(results.windows(2).all(|w| w[0] == w[1]));
    }

    #[test]
    fn nan_from_rhs_is_reported_not_looped_on() {
        for method in [Method::Dop853, Method::Dopri5] {
            // NaN everywhere: caught at t0.
            let mut evals = 0;
            let mut sys = |_t: f64, _y: &[f64], dy: &mut [f64]| {
                evals += 1;
                dy[0] = f64::NAN;
            };
            let mut y = [1.0];
            let r = Integrator::new(method, 1).integrate(
                &mut sys,
                0.0,
                10.0,
                &mut y,
                Tolerances::DEFAULT,
                |_, _| ControlFlow::Continue(()),
            );
            assert_eq!(r, Err(OdeError::NonFinite { t: 0.0 }));
            assert_eq!(evals, 1);

            // NaN beyond t = 5: reported there, with bounded work.
            let mut evals = 0;
            let mut sys = |t: f64, y: &[f64], dy: &mut [f64]| {
                evals += 1;
                dy[0] = if t > 5.0 { f64::NAN } else { -y[0] };
            };
            let mut y = [1.0];
            let r = Integrator::new(method, 1).integrate(
                &mut sys,
                0.0,
                10.0,
                &mut y,
                Tolerances::DEFAULT,
                |_, _| ControlFlow::Continue(()),
            );
            match r {
                Err(OdeError::NonFinite { t }) => assert!(t <= 5.0 && t > 4.9, "t = {t}"),
                other => panic!("{method:?}: expected NonFinite, got {other:?}"),
            }
            println!("{method:?}: NaN for t > 5 reported after {evals} evaluations");
            assert!(evals < 20_000);
            assert!(y[0].is_finite());

            // NaN in the state itself.
            let mut y = [f64::NAN];
            let r = Integrator::new(method, 1).integrate(
                &mut |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0],
                0.0,
                10.0,
                &mut y,
                Tolerances::DEFAULT,
                |_, _| ControlFlow::Continue(()),
            );
            assert_eq!(r, Err(OdeError::NonFinite { t: 0.0 }));
        }
    }

    #[test]
    fn finite_time_blow_up_fails_cleanly() {
        // y' = y², y(0) = 1 blows up at t = 1.
        for method in [Method::Dop853, Method::Dopri5] {
            let mut y = [1.0];
            let r = Integrator::new(method, 1).integrate(
                &mut |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = y[0] * y[0],
                0.0,
                2.0,
                &mut y,
                Tolerances::DEFAULT,
                |_, _| ControlFlow::Continue(()),
            );
            println!("{method:?} blow-up: {r:?}");
            match r {
                Err(OdeError::StepTooSmall { t, .. } | OdeError::NonFinite { t }) => {
                    assert!((t - 1.0).abs() < 1e-3, "t = {t}")
                }
                other => panic!("expected failure near t = 1, got {other:?}"),
            }
        }
    }

    #[test]
    fn pure_relative_tolerance_with_zero_start() {
        // atol = 0 and a quadrature starting at exactly 0 must not divide 0 by 0.
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
            dy[0] = -y[0];
            dy[1] = y[0] * y[0];
        };
        for method in [Method::Dop853, Method::Dopri5] {
            let (y, stats) = run(
                method,
                Tolerances::new(1e-10, 0.0),
                &mut sys,
                0.0,
                10.0,
                &[1.0, 0.0],
            );
            let exact = [(-10.0f64).exp(), (1.0 - (-20.0f64).exp()) / 2.0];
            assert!(
                (y[0] - exact[0]).abs() / exact[0] < 1e-9,
                "{method:?}: {y:?}"
            );
            assert!(
                (y[1] - exact[1]).abs() / exact[1] < 1e-9,
                "{method:?}: {y:?}"
            );
            assert!(stats.steps > 5);
        }
    }

    #[test]
    fn max_steps_guard() {
        let mut ig = Integrator::new(Method::Dop853, 2).with_max_steps(5);
        let mut y = [1.0, 0.0];
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
            dy[0] = y[1];
            dy[1] = -y[0];
        };
        let r = ig.integrate(&mut sys, 0.0, 100.0, &mut y, Tolerances::TIGHT, |_, _| {
            ControlFlow::Continue(())
        });
        assert!(matches!(r, Err(OdeError::TooManySteps { max_steps: 5, t }) if t > 0.0));
    }

    #[test]
    fn max_step_is_respected() {
        let mut ig = Integrator::new(Method::Dopri5, 1).with_max_step(0.25);
        let mut y = [1.0];
        let mut last = 0.0;
        let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| dy[0] = -y[0];
        ig.integrate(
            &mut sys,
            0.0,
            3.0,
            &mut y,
            Tolerances::new(1e-3, 1e-6),
            |t, _| {
                assert!(t - last <= 0.25 + 1e-15);
                last = t;
                ControlFlow::Continue(())
            },
        )
        .unwrap();
        assert_eq!(last, 3.0);
    }

    #[test]
    fn zero_dimension_is_harmless() {
        let mut ig = Integrator::new(Method::Dop853, 0);
        let mut y: [f64; 0] = [];
        let r = ig.integrate(
            &mut |_t: f64, _y: &[f64], _dy: &mut [f64]| {},
            0.0,
            1.0,
            &mut y,
            Tolerances::DEFAULT,
            |_, _| ControlFlow::Continue(()),
        );
        assert!(r.is_ok());
    }

    #[test]
    #[should_panic(expected = "state length")]
    fn wrong_length_panics() {
        let mut y = [1.0, 2.0];
        let _ = Integrator::new(Method::Dop853, 3).integrate(
            &mut |_t: f64, _y: &[f64], _dy: &mut [f64]| {},
            0.0,
            1.0,
            &mut y,
            Tolerances::DEFAULT,
            |_, _| ControlFlow::Continue(()),
        );
    }
}
