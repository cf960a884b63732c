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
//! problems a high order buys far more than it costs: at [`Tolerances::DEFAULT`] the test
//! problems over `t ∈ [0, 10]` take a few dozen to about a hundred steps, and the quadratures
//! then agree with [`Tolerances::TIGHT`] far below the 1e-8 target. Dormand–Prince 5(4) at the
//! same tolerances needs several times as many right-hand-side evaluations and is less
//! accurate, and fixed-step RK4 needs more evaluations still for less accuracy (the module
//! tests `quadratures_at_default_match_tight_to_1e_8` and
//! `rk4_is_fourth_order_and_needs_many_steps` print the counts and errors).
//!
//! Hairer's estimator `err5² / √(err5² + 0.01·err3²)` scales like `h⁸` for small steps,
//! matching the controller's exponent, so steps are sized for the 8th-order solution rather
//! than for the pessimistic embedded 5th-order estimate, while large steps fall back to the
//! 5th-order estimate.
//!
//! **Dormand–Prince 5(4)** ([`Scheme::Dopri5`]) is an independent method with its own
//! tableau and controller, there so tests (and doubtful users) can cross-check results.
//!
//! Both use Hairer's step-size controller with Lund stabilisation, Hairer's automatic
//! initial step, a step-count guard, and land exactly on `tf`. There is no dense output:
//! the observer sees accepted step end points only. [`adjoint`] differentiates the accepted
//! steps in reverse (the discrete adjoint), from checkpoints of them.
//!
//! All work buffers live in [`Integrator`] and are sized in [`Integrator::new`];
//! [`Integrator::integrate`] performs no heap allocation, so it can run inside loops that
//! must not allocate.
//!
//! ```
//! use obsloop_core::ode::{Integrator, Scheme, Tolerances};
//! use std::ops::ControlFlow;
//!
//! // y' = -y with the cost J = ∫ y² dt appended as a second component.
//! let mut sys = |_t: f64, y: &[f64], dy: &mut [f64]| {
//!     dy[0] = -y[0];
//!     dy[1] = y[0] * y[0];
//! };
//! let mut ig = Integrator::new(Scheme::Dop853, 2);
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

pub mod adjoint;
mod tableaux;

use tableaux::{Row, dop853, dopri5};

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
    /// Relative tolerance.
    pub rtol: f64,
    /// Absolute tolerance, in the state's units.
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

    /// Tolerances of `rtol` and `atol` (checked when an integration starts).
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

/// Integration scheme (a Runge–Kutta pair and its step-size controller).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scheme {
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

/// Why an integration stopped short of `tf`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OdeError {
    /// The state or the right-hand side became NaN or infinite.
    #[error("non-finite value in the ODE state or right-hand side at t = {t}")]
    NonFinite {
        /// Where it happened.
        t: f64,
    },
    /// The step controller shrank the step below what `t` can resolve.
    #[error("ODE step size {h:e} became too small at t = {t} (stiff or singular problem?)")]
    StepTooSmall {
        /// Where it happened.
        t: f64,
        /// The step size at that point.
        h: f64,
    },
    /// More step attempts than [`Integrator::with_max_steps`] allows.
    #[error("ODE integration exceeded {max_steps} step attempts at t = {t}")]
    TooManySteps {
        /// How far the integration got.
        t: f64,
        /// The bound on step attempts.
        max_steps: usize,
    },
}

/// Reusable workspace: allocate once with [`Integrator::new`], integrate many times with
/// zero allocations.
#[derive(Debug, Clone)]
pub struct Integrator {
    scheme: Scheme,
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

/// The adaptive step loop's state between attempts: where it is, the next step, and what the
/// step-size controller remembers.
#[derive(Debug, Clone, Copy)]
struct StepState {
    t: f64,
    /// The next step to attempt (signed).
    h: f64,
    tf: f64,
    /// `±1`, the direction of integration.
    dir: f64,
    /// Bound on `|h|`: the integrator's `max_step` and `|tf − t0|`.
    h_max: f64,
    /// The last accepted error (at least 1e-4), for Lund stabilisation.
    err_old: f64,
    after_reject: bool,
    nonfinite_streak: usize,
}

impl StepState {
    /// The step-attempt limit, and a step fallen to the round-off level of `t`.
    fn check_attempt(&self, stats: &Stats, max_steps: usize) -> Result<(), OdeError> {
        let t = self.t;
        if stats.steps + stats.rejected >= max_steps {
            return Err(OdeError::TooManySteps { t, max_steps });
        }
        if 0.1 * self.h.abs() <= t.abs() * f64::EPSILON {
            return Err(if self.nonfinite_streak > 0 {
                OdeError::NonFinite { t }
            } else {
                OdeError::StepTooSmall { t, h: self.h }
            });
        }
        Ok(())
    }

    /// Whether the next step is the last; if so it is set to end exactly at `tf`. Stretching
    /// a step that would end just short of `tf` avoids a sliver step.
    fn stretch_to_end(&mut self) -> bool {
        let last = (self.t + 1.01 * self.h - self.tf) * self.dir > 0.0;
        if last {
            self.h = self.tf - self.t;
        }
        last
    }

    /// A step with non-finite values: retry tenfold shorter, a bounded number of times.
    fn reject_nonfinite(&mut self) -> Result<(), OdeError> {
        self.nonfinite_streak += 1;
        if self.nonfinite_streak > MAX_NONFINITE_RETRIES {
            return Err(OdeError::NonFinite { t: self.t });
        }
        self.h *= 0.1;
        self.after_reject = true;
        Ok(())
    }

    /// A step whose error is too large: shrink by the controller's factor.
    fn reject(&mut self, err_fac: f64, ctl: &Control) {
        self.after_reject = true;
        self.h *= (SAFETY / err_fac).max(ctl.fac_min);
    }

    /// The step after an accepted one (Lund-stabilised factor, bounded by `h_max`, not
    /// growing right after a rejection); updates the controller's memory.
    fn accepted_next_step(&mut self, err: f64, err_fac: f64, ctl: &Control) -> f64 {
        let h = self.h;
        let fac = (SAFETY * self.err_old.powf(ctl.beta) / err_fac).clamp(ctl.fac_min, ctl.fac_max);
        let mut h_new = h * fac;
        self.err_old = err.max(1e-4);
        if h_new.abs() > self.h_max {
            h_new = self.dir * self.h_max;
        }
        // Growing right after a rejection tends to be rejected again.
        if self.after_reject {
            h_new = self.dir * h_new.abs().min(h.abs());
        }
        self.after_reject = false;
        h_new
    }
}

impl Scheme {
    fn control(self) -> Control {
        match self {
            Scheme::Dop853 => {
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
            Scheme::Dopri5 => {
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
    pub fn new(scheme: Scheme, dim: usize) -> Self {
        let stages = scheme.control().stages;
        Integrator {
            scheme,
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

    /// The dimension the workspace was allocated for.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The Runge–Kutta pair in use.
    pub fn scheme(&self) -> Scheme {
        self.scheme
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
        self.check_arguments(t0, tf, y, tol);
        let ctl = self.scheme.control();
        let mut stats = Stats::default();
        if !all_finite(y) {
            return Err(OdeError::NonFinite { t: t0 });
        }
        if observe(t0, y).is_break() || t0 == tf {
            return Ok(stats);
        }
        let mut st = self.start(sys, t0, tf, y, tol, ctl.order, &mut stats)?;
        loop {
            st.check_attempt(&stats, self.max_steps)?;
            let last = st.stretch_to_end();
            let err = self.attempt(sys, y, st.t, st.h, last, tol, &ctl, &mut stats);
            if !err.is_finite() {
                stats.rejected += 1;
                st.reject_nonfinite()?;
                continue;
            }
            st.nonfinite_streak = 0;
            // err = 0 gives an infinite factor, which the clamp turns into fac_max.
            let err_fac = err.powf(ctl.expo);
            if err > 1.0 {
                stats.rejected += 1;
                st.reject(err_fac, &ctl);
                continue;
            }
            let h_new = st.accepted_next_step(err, err_fac, &ctl);
            stats.steps += 1;
            st.t = if last { tf } else { st.t + st.h };
            y.copy_from_slice(&self.ynew);
            if observe(st.t, y).is_break() || last {
                return Ok(stats);
            }
            let n = self.dim;
            self.k
                .copy_within(ctl.fsal_slot * n..(ctl.fsal_slot + 1) * n, 0);
            st.h = h_new;
        }
    }

    /// The documented panics of [`Integrator::integrate`].
    fn check_arguments(&self, t0: f64, tf: f64, y: &[f64], tol: Tolerances) {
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
    }

    /// `k1 = f(t0, y)` into slot 0 and the initial step: the step loop's starting state.
    #[allow(clippy::too_many_arguments)]
    fn start<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t0: f64,
        tf: f64,
        y: &[f64],
        tol: Tolerances,
        order: i32,
        stats: &mut Stats,
    ) -> Result<StepState, OdeError> {
        let n = self.dim;
        let dir = if tf > t0 { 1.0 } else { -1.0 };
        let h_max = self.max_step.min((tf - t0).abs());
        sys.rhs(t0, y, &mut self.k[..n]);
        stats.rhs_evals += 1;
        if !all_finite(&self.k[..n]) {
            return Err(OdeError::NonFinite { t: t0 });
        }
        let h = self.initial_step(sys, t0, y, dir, h_max, tol, order);
        stats.rhs_evals += 1;
        Ok(StepState {
            t: t0,
            h,
            tf,
            dir,
            h_max,
            err_old: 1e-4,
            after_reject: false,
            nonfinite_streak: 0,
        })
    }

    /// One step attempt of size `h` from `(t, y)`, the new state in `ynew`. Returns the
    /// scaled error (≤ 1 accepts), NaN if anything was not finite.
    ///
    /// DOP853's FSAL derivative is not part of its error estimate, so it is evaluated only for
    /// steps that pass, and a non-finite value there rejects the step like a non-finite stage
    /// would. The last step needs none.
    #[allow(clippy::too_many_arguments)]
    fn attempt<S: OdeSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        y: &[f64],
        t: f64,
        h: f64,
        last: bool,
        tol: Tolerances,
        ctl: &Control,
        stats: &mut Stats,
    ) -> f64 {
        let (k, ytmp, ynew) = (&mut self.k, &mut self.ytmp, &mut self.ynew);
        let mut err = match self.scheme {
            Scheme::Dop853 => {
                stats.rhs_evals += 11;
                dop853_step(sys, k, ytmp, ynew, y, t, h, tol)
            }
            Scheme::Dopri5 => {
                stats.rhs_evals += 6;
                dopri5_step(sys, k, ytmp, ynew, y, t, h, tol)
            }
        };
        if self.scheme == Scheme::Dop853 && err <= 1.0 && !last {
            let n = self.dim;
            let slot = &mut self.k[ctl.fsal_slot * n..][..n];
            sys.rhs(t + h, &self.ynew, slot);
            stats.rhs_evals += 1;
            if !all_finite(slot) {
                err = f64::NAN;
            }
        }
        err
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
            match self.scheme {
                Scheme::Dop853 => dop853_step(
                    sys,
                    &mut self.k,
                    &mut self.ytmp,
                    &mut self.ynew,
                    y,
                    t,
                    h,
                    tol,
                ),
                Scheme::Dopri5 => dopri5_step(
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

/// `out = Σ_j c_j k_j` over a sparse row, in one pass over the elements.
#[inline(always)]
fn weighted_sum<const N: usize>(out: &mut [f64], k: &[f64], row: &Row<N>) {
    let n = out.len();
    // Filled by a loop rather than `array::map`, which is not inlined and would leave the
    // slices in memory (more instructions per step).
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

#[cfg(test)]
mod tests;
