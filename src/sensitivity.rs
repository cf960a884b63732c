//! The exact gradient `∂J/∂k` of the cost (eq. `ModCost`) by forward sensitivity equations
//! (eq. `XK_0_dot`), integrated alongside the augmented state of eq. `AugStateEq`.
//!
//! `X_k = ∂x̄/∂k` obeys `Ẋ_k = ∂H/∂x̄·X_k + ∂H/∂k`, `X_k(0) = 0`. Rather than writing those
//! Jacobians by hand, the right-hand side evaluates [`crate::cost::aug_state_eq`] — the very
//! formulas [`crate::cost::CostEvaluator`] integrates, built on the loop's own
//! [`crate::controller::tv_opt_ctrl`] — in dual numbers `Dual<4, P>` (one infinitesimal per
//! gain `k_{j,i}`). Each stored real of `x̄` is seeded with its sensitivity row and each gain is
//! an independent variable, so the value part of the result is `H` and the infinitesimal part
//! is exactly `∂H/∂x̄·X_k + ∂H/∂k`. The last row of `X_k` at `t_f` is `∂J/∂k`.
//!
//! The sensitivities share the integrator (DOP853) and its error control with the state, so the
//! gradient is as accurate as `J`. The workspace is allocated once per evaluator; an evaluation
//! allocates nothing.

use std::ops::ControlFlow;

use nalgebra::SVector;

use crate::cost::{
    CostWeights, Evaluation, MarginMonitor, Objective, Trajectories, aug_state_eq,
    discounted_gram_integrand, emp_obs_gram_integrand, objective_phi,
};
use crate::gains::Gains;
use crate::measurement::Measurement;
use crate::ode::{Integrator, OdeError, OdeSystem, Scheme, Tolerances};
use crate::real::Dual;
use crate::scenario::SizedScenario;
use crate::system::Lqr;

/// `J`, its gradient with respect to every gain, and the rest of the evaluation (Gramian,
/// Theorem 1 margin) from the same integration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gradient<const N: usize, const NU: usize> {
    pub evaluation: Evaluation<N>,
    /// `dj_dk[j][i] = ∂J/∂k_{j+1,i}`, the layout of [`Gains::as_array`].
    pub dj_dk: [[f64; NU]; 4],
}

impl<const N: usize, const NU: usize> Gradient<N, NU> {
    pub fn j(&self) -> f64 {
        self.evaluation.j
    }
}

/// Offsets in the f64 state: trajectories `[0, traj)`, `x_{n+1}` at `traj`, the Gramian
/// integral `[traj + 1, sens)`, then one sensitivity row of `4P` reals per stored real of `x̄`
/// (trajectories and `x_{n+1}`), from `sens` to `total`.
const fn layout(n: usize, p: usize) -> (usize, usize, usize) {
    let traj = n + 2 * n * n;
    let sens = traj + 1 + n * n;
    (traj, sens, sens + (traj + 1) * 4 * p)
}

/// Length of the state for `objective`: for objectives other than `trace`, the discounted
/// Gramian `W_α` (`n·n` reals from `layout(n, p).2`) and its sensitivities (`4P` reals per
/// entry) follow.
const fn state_len(n: usize, p: usize, objective: Objective) -> usize {
    match objective {
        Objective::Trace => layout(n, p).2,
        _ => layout(n, p).2 + n * n * (1 + 4 * p),
    }
}

#[inline]
fn eps_at<const NU: usize>(y: &[f64], at: usize) -> [[f64; NU]; 4] {
    std::array::from_fn(|j| std::array::from_fn(|i| y[at + j * NU + i]))
}

#[inline]
fn put_eps<const NU: usize>(dy: &mut [f64], at: usize, eps: &[[f64; NU]; 4]) {
    for (j, row) in eps.iter().enumerate() {
        dy[at + j * NU..at + (j + 1) * NU].copy_from_slice(row);
    }
}

/// Eq. `XK_0_dot` together with eqs. `AugStateEq` and `EmpObsGram`.
struct SensOde<'a, const N: usize, const NU: usize, const M: usize, H> {
    lqr: &'a Lqr<N, NU>,
    model: &'a H,
    k: [[Dual<4, NU>; NU]; 4],
    w: CostWeights,
}

impl<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>> OdeSystem
    for SensOde<'_, N, NU, M, H>
{
    #[inline]
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        let (traj, sens, _) = layout(N, NU);
        let width = 4 * NU;
        let s = Trajectories::<Dual<4, NU>, N>::read(y, |idx, v| Dual {
            re: v,
            eps: eps_at(y, sens + idx * width),
        });
        let (ds, g) = aug_state_eq(self.lqr, self.model, &self.k, &self.w, t, &s);
        ds.write(|idx, d| {
            dy[idx] = d.re;
            put_eps(dy, sens + idx * width, &d.eps);
        });
        dy[traj] = g.re;
        put_eps(dy, sens + traj * width, &g.eps);
        let pert = Trajectories::<f64, N>::read(y, |_, v| v).pert;
        let gram = emp_obs_gram_integrand(self.model, self.w.eps, &pert);
        dy[traj + 1..sens].copy_from_slice(gram.as_slice());
        let wa = layout(N, NU).2;
        if dy.len() > wa {
            // ∂W_α/∂k from the same dual trajectories: the integrand in dual numbers.
            let w_sens = wa + N * N;
            let g = discounted_gram_integrand(self.model, &self.w, t, &s.pert);
            for (idx, d) in g.as_flattened().iter().enumerate() {
                dy[wa + idx] = d.re;
                put_eps(dy, w_sens + idx * width, &d.eps);
            }
        }
    }
}

/// Integrates `J`, `∂J/∂k`, the Gramian and the Theorem 1 margin for one gain set; reusable
/// across evaluations (the integrator's workspace and the state are allocated once).
pub struct SensitivityEvaluator<'a, const N: usize, const NU: usize, const M: usize, H> {
    pub lqr: &'a Lqr<N, NU>,
    pub model: &'a H,
    pub weights: CostWeights,
    pub x0: SVector<f64, N>,
    pub tol: Tolerances,
    integrator: Integrator,
    y: Vec<f64>,
}

impl<'a, const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>>
    SensitivityEvaluator<'a, N, NU, M, H>
{
    pub fn new(
        lqr: &'a Lqr<N, NU>,
        model: &'a H,
        weights: CostWeights,
        x0: SVector<f64, N>,
    ) -> Self {
        let total = state_len(N, NU, weights.objective);
        Self {
            lqr,
            model,
            weights,
            x0,
            tol: Tolerances::DEFAULT,
            integrator: Integrator::new(Scheme::Dop853, total),
            y: vec![0.0; total],
        }
    }

    /// `J` and `∂J/∂k` for a validated gain set.
    pub fn evaluate(&mut self, gains: &Gains<NU>) -> Result<Gradient<N, NU>, OdeError> {
        self.evaluate_raw(gains.as_array())
    }

    /// `J` and `∂J/∂k` for any real gains, valid or not: the formulas are smooth across the
    /// validity bounds, and a finite-difference Hessian at `k1 = 0` or `k4 = π/2` needs points
    /// just beyond them. Never hand such gains to the loop.
    pub fn evaluate_raw(&mut self, k: &[[f64; NU]; 4]) -> Result<Gradient<N, NU>, OdeError> {
        let (traj, sens, base) = layout(N, NU);
        let len = state_len(N, NU, self.weights.objective);
        if self.y.len() != len {
            self.integrator = Integrator::new(Scheme::Dop853, len);
            self.y = vec![0.0; len];
        }
        let y = &mut self.y[..];
        y.fill(0.0);
        Trajectories::initial(&self.x0, self.weights.eps).write(|i, v| y[i] = v);
        let mut sys = SensOde {
            lqr: self.lqr,
            model: self.model,
            k: std::array::from_fn(|j| std::array::from_fn(|i| Dual::variable(k[j][i], j, i))),
            w: self.weights,
        };
        let (lqr, model, weights) = (self.lqr, self.model, self.weights);
        let mut margin = MarginMonitor::new();
        let stats = self
            .integrator
            .integrate(&mut sys, 0.0, weights.tf, y, self.tol, |t, y| {
                margin.observe(lqr, model, k, &weights, t, y);
                ControlFlow::Continue(())
            })?;
        let discounted = (len > base).then_some(base..base + N * N);
        let mut dj_dk: [[f64; NU]; 4] = eps_at(y, sens + traj * 4 * NU);
        if let Some(r) = &discounted {
            // J = x_{n+1} + w·(tr W_α − φ(W_α)): dJ = dx_{n+1} + w·Σ_ij (δ_ij − Φ_ij) dW_ij.
            let wa = nalgebra::SMatrix::<f64, N, N>::from_column_slice(&y[r.clone()]);
            let (_, phi_grad) = objective_phi(weights.objective, &wa);
            let w_sens = base + N * N;
            for idx in 0..N * N {
                let (i, j) = (idx % N, idx / N);
                let c = weights.w * (f64::from(u8::from(i == j)) - phi_grad[(i, j)]);
                let d: [[f64; NU]; 4] = eps_at(y, w_sens + idx * 4 * NU);
                for (row, drow) in dj_dk.iter_mut().zip(d) {
                    for (v, dv) in row.iter_mut().zip(drow) {
                        *v += c * dv;
                    }
                }
            }
        }
        Ok(Gradient {
            evaluation: Evaluation::from_state(
                y,
                traj,
                traj + 1..sens,
                discounted,
                &weights,
                margin,
                stats,
            ),
            dj_dk,
        })
    }
}

/// The sensitivity evaluator for a scenario's system, measurement and `[cost]` settings.
pub fn scenario_sensitivity<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<N, NU, M>,
) -> SensitivityEvaluator<'_, N, NU, M, crate::measurement::Model<N, M>> {
    SensitivityEvaluator::new(&s.lqr, &s.model, CostWeights::from(&s.cost), s.x0)
}

/// `J` and `∂J/∂k` of `gains` in scenario `s`, at default tolerances (one-off use; loops should
/// keep a [`SensitivityEvaluator`]).
pub fn gradient<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<N, NU, M>,
    gains: &Gains<NU>,
) -> Result<Gradient<N, NU>, OdeError> {
    scenario_sensitivity(s).evaluate(gains)
}
