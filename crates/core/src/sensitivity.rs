//! The exact gradient `∂J/∂k` of the cost (eq. `ModCost`) by forward sensitivity equations
//! (eq. `XK_0_dot`), integrated alongside the augmented state of eq. `AugStateEq`.
//!
//! `X_k = ∂x̄/∂k` obeys `Ẋ_k = ∂H/∂x̄·X_k + ∂H/∂k`, `X_k(0) = 0`. Rather than writing those
//! Jacobians by hand, the right-hand side evaluates [`crate::cost::aug_state_eq`] — the very
//! formulas [`crate::cost::CostEvaluator`] integrates, built on the loop's own
//! [`crate::controller::tv_opt_ctrl`] — in dual numbers `Dual<4, P>` (one infinitesimal per
//! gain `k_{j,i}`; at run-time sizes the narrowest width with room for `p`, see
//! [`crate::dims::InputDim`]). Each stored real of `x̄` is seeded with its sensitivity row and each gain is
//! an independent variable, so the value part of the result is `H` and the infinitesimal part
//! is exactly `∂H/∂x̄·X_k + ∂H/∂k`. The last row of `X_k` at `t_f` is `∂J/∂k`.
//!
//! The sensitivities share the integrator (DOP853) and its error control with the state, so the
//! gradient is as accurate as `J`. The workspace is allocated once per evaluator and the dual
//! trajectories once per evaluation (at compile-time sizes not at all); a step allocates nothing.

use std::ops::ControlFlow;

use std::marker::PhantomData;

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OMatrix, OVector};

use crate::adjoint::AdjointEvaluator;
use crate::cost::{
    CostWeights, Evaluation, MarginMonitor, Objective, Trajectories, aug_state_eq,
    discounted_gram_integrand, emp_obs_gram_integrand, objective_phi,
};
use crate::dims::{Alloc, GainDual, InputDim, WithGainDual};
use crate::gains::{GainRows, Gains};
use crate::measurement::Measurement;
use crate::ode::{Integrator, OdeError, OdeSystem, Scheme, Stats, Tolerances};
use crate::scenario::SizedScenario;
use crate::system::Lqr;

/// `J`, its gradient with respect to every gain, and the rest of the evaluation (Gramian,
/// Theorem 1 margin) from the same integration.
#[derive(Debug, Clone, PartialEq)]
pub struct Gradient<N: Dim, NU: Dim>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N> + Allocator<NU>,
{
    /// `J`, the Gramian and the Theorem 1 margin of the same integration.
    pub evaluation: Evaluation<N>,
    /// `dj_dk[j][i] = ∂J/∂k_{j+1,i}`, the layout of [`Gains::as_array`].
    pub dj_dk: GainRows<f64, NU>,
}

impl<N: Dim, NU: Dim> Copy for Gradient<N, NU>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N> + Allocator<NU>,
    Evaluation<N>: Copy,
    OVector<f64, NU>: Copy,
{
}

impl<N: Dim, NU: Dim> Gradient<N, NU>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N> + Allocator<NU>,
{
    /// `J` (eq. `ModCost`).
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

/// A stored real `v` with its sensitivity row `y[at..at + 4p]` as a dual number.
#[inline]
fn dual_at<D: GainDual>(v: f64, y: &[f64], at: usize, p: usize) -> D {
    D::from_rows(v, &y[at..at + 4 * p], p)
}

/// Stores the sensitivity row of `d` at `dy[at..at + 4p]`.
#[inline]
fn put_eps<D: GainDual>(dy: &mut [f64], at: usize, d: &D, p: usize) {
    d.write_rows(&mut dy[at..at + 4 * p], p);
}

/// Eq. `XK_0_dot` together with eqs. `AugStateEq` and `EmpObsGram`.
struct SensOde<'a, N: Dim, NU: InputDim, M: Dim, H, D: GainDual>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    lqr: &'a Lqr<N, NU>,
    model: &'a H,
    k: GainRows<D, NU>,
    w: CostWeights,
    /// The dual trajectories, refilled from the state at each right-hand side (one buffer for
    /// the whole integration).
    s: Trajectories<D, N>,
    outputs: PhantomData<fn() -> M>,
}

impl<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>, D: GainDual> OdeSystem
    for SensOde<'_, N, NU, M, H, D>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    #[inline]
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        let (n, p) = (self.lqr.n(), self.lqr.p().value());
        let (traj, sens, wa) = layout(n.value(), p);
        let width = 4 * p;
        let s = &mut self.s;
        s.read_into(y, |idx, v| dual_at(v, y, sens + idx * width, p));
        let g = aug_state_eq(self.lqr, self.model, &self.k, &self.w, t, s, |idx, d| {
            dy[idx] = d.re();
            put_eps(dy, sens + idx * width, &d, p);
        });
        dy[traj] = g.re();
        put_eps(dy, sens + traj * width, &g, p);
        let pert = Trajectories::<f64, N>::read(n, y, |_, v| v).pert;
        let gram = emp_obs_gram_integrand(self.model, self.w.eps, &pert);
        dy[traj + 1..sens].copy_from_slice(gram.as_slice());
        if dy.len() > wa {
            // ∂W_α/∂k from the same dual trajectories: the integrand in dual numbers.
            let w_sens = wa + n.value() * n.value();
            let g = discounted_gram_integrand(self.model, &self.w, t, &s.pert);
            for (idx, d) in g.iter().enumerate() {
                dy[wa + idx] = d.re();
                put_eps(dy, w_sens + idx * width, d, p);
            }
        }
    }
}

pub use crate::choices::{ADJOINT_FROM_STATES, GradientMethod};

/// What [`SensitivityEvaluator::cost_raw`] computed for its gains.
enum Pending<N: Dim, NU: Dim>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N> + Allocator<NU>,
{
    /// The adjoint's forward half: the sweep back is still to run.
    Forward(Evaluation<N>),
    /// The forward sensitivities: everything.
    Whole(Gradient<N, NU>),
}

/// Integrates `J`, `∂J/∂k`, the Gramian and the Theorem 1 margin for one gain set; reusable
/// across evaluations (the integrator's workspace and the state are allocated once).
pub struct SensitivityEvaluator<'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The plant and its LQR solution.
    pub lqr: &'a Lqr<N, NU>,
    /// The measurement `h`.
    pub model: &'a H,
    /// ε, `t_f`, α, `w` and the objective.
    pub weights: CostWeights,
    /// Initial state `x0` of eq. `AugStateEq`.
    pub x0: OVector<f64, N>,
    /// Integrator tolerances ([`Tolerances::DEFAULT`] unless set).
    pub tol: Tolerances,
    /// Forward sensitivities (the default, the paper's) or the adjoint sweep.
    pub method: GradientMethod,
    integrator: Integrator,
    y: Vec<f64>,
    /// The adjoint's workspace, made at its first use.
    adjoint: Option<AdjointEvaluator<'a, N, NU, M, H>>,
    /// The gains of the last [`SensitivityEvaluator::cost_raw`] and what it computed.
    pending: Option<(GainRows<f64, NU>, Pending<N, NU>)>,
    outputs: PhantomData<fn() -> M>,
}

impl<'a, N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>> SensitivityEvaluator<'a, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// An evaluator of `weights` from `x0`, forward sensitivities (eq. `XK_0_dot`) by default.
    pub fn new(
        lqr: &'a Lqr<N, NU>,
        model: &'a H,
        weights: CostWeights,
        x0: OVector<f64, N>,
    ) -> Self {
        let total = state_len(lqr.a.nrows(), lqr.b.ncols(), weights.objective);
        Self {
            lqr,
            model,
            weights,
            x0,
            tol: Tolerances::DEFAULT,
            method: GradientMethod::Forward,
            integrator: Integrator::new(Scheme::Dop853, total),
            y: vec![0.0; total],
            adjoint: None,
            pending: None,
            outputs: PhantomData,
        }
    }

    /// `J` and `∂J/∂k` for a validated gain set.
    pub fn evaluate(&mut self, gains: &Gains<NU>) -> Result<Gradient<N, NU>, OdeError> {
        self.evaluate_raw(gains.as_array())
    }

    /// `J` and `∂J/∂k` for any real gains, valid or not: the formulas are smooth across the
    /// validity bounds, and a finite-difference Hessian at `k1 = 0` or `k4 = π/2` needs points
    /// just beyond them. Never hand such gains to the loop.
    pub fn evaluate_raw(&mut self, k: &GainRows<f64, NU>) -> Result<Gradient<N, NU>, OdeError> {
        self.pending = None;
        match self.method.resolve(self.lqr.a.nrows()) {
            GradientMethod::Adjoint => self.adjoint_raw(k),
            _ => self.forward_raw(k),
        }
    }

    /// `J` alone, for a trial point a search may reject; [`SensitivityEvaluator::gradient_raw`]
    /// at the same gains completes it. The adjoint runs only its forward half here (the sweep
    /// back is most of its cost). The forward sensitivities integrate `J` and `∂J/∂k` as one
    /// system, so they run whole and keep the result.
    pub fn cost_raw(&mut self, k: &GainRows<f64, NU>) -> Result<f64, OdeError> {
        let pending = match self.method.resolve(self.lqr.a.nrows()) {
            GradientMethod::Adjoint => Pending::Forward(self.adjoint_evaluator().forward(k)?),
            _ => Pending::Whole(self.forward_raw(k)?),
        };
        let j = match &pending {
            Pending::Forward(e) => e.j,
            Pending::Whole(g) => g.j(),
        };
        self.pending = Some((k.clone(), pending));
        Ok(j)
    }

    /// `J` and `∂J/∂k` at `k`: the rest of the last [`SensitivityEvaluator::cost_raw`] if it was
    /// at `k` and nothing was evaluated since, else a whole
    /// [`SensitivityEvaluator::evaluate_raw`]. Call it before changing the public fields (the
    /// weights, start or tolerances): the rest is computed under those of `cost_raw`.
    pub fn gradient_raw(&mut self, k: &GainRows<f64, NU>) -> Result<Gradient<N, NU>, OdeError> {
        match self.pending.take() {
            Some((at, Pending::Whole(g))) if at == *k => Ok(g),
            Some((at, Pending::Forward(evaluation))) if at == *k => {
                let dj_dk = self.adjoint_evaluator().backward(k, &evaluation);
                Ok(Gradient { evaluation, dj_dk })
            }
            _ => self.evaluate_raw(k),
        }
    }

    /// The adjoint's workspace (made at its first use), at this evaluator's weights, start and
    /// tolerances.
    fn adjoint_evaluator(&mut self) -> &mut AdjointEvaluator<'a, N, NU, M, H> {
        let (lqr, model, w, x0) = (self.lqr, self.model, self.weights, &self.x0);
        let ev = self
            .adjoint
            .get_or_insert_with(|| AdjointEvaluator::new(lqr, model, w, x0.clone()));
        ev.cost.weights = self.weights;
        ev.cost.x0.copy_from(&self.x0);
        ev.cost.tol = self.tol;
        ev
    }

    /// [`SensitivityEvaluator::evaluate_raw`] by the adjoint sweep.
    fn adjoint_raw(&mut self, k: &GainRows<f64, NU>) -> Result<Gradient<N, NU>, OdeError> {
        let (evaluation, dj_dk) = self.adjoint_evaluator().evaluate_raw(k)?;
        Ok(Gradient { evaluation, dj_dk })
    }

    /// [`SensitivityEvaluator::evaluate_raw`] by the forward sensitivities of eq. `XK_0_dot`.
    fn forward_raw(&mut self, k: &GainRows<f64, NU>) -> Result<Gradient<N, NU>, OdeError> {
        let (n, p) = (self.lqr.n(), self.lqr.p().value());
        let nn = n.value();
        let (traj, sens, base) = layout(nn, p);
        let len = state_len(nn, p, self.weights.objective);
        if self.y.len() != len {
            self.integrator = Integrator::new(Scheme::Dop853, len);
            self.y = vec![0.0; len];
        }
        let mut margin = MarginMonitor::new();
        let stats = NU::with_gain_dual(
            p,
            Integrate {
                ev: self,
                k,
                margin: &mut margin,
            },
        )?;
        let (weights, y) = (self.weights, &self.y[..]);
        let discounted = (len > base).then_some(base..base + nn * nn);
        let eps_at = |at: usize| -> GainRows<f64, NU> {
            std::array::from_fn(|j| k[j].map_with_location(|i, _, _| y[at + j * p + i]))
        };
        let mut dj_dk = eps_at(sens + traj * 4 * p);
        if let Some(r) = &discounted {
            // J = x_{n+1} + w·(tr W_α − φ(W_α)): dJ = dx_{n+1} + w·Σ_ij (δ_ij − Φ_ij) dW_ij.
            let wa = OMatrix::from_column_slice_generic(n, n, &y[r.clone()]);
            let (_, phi_grad) = objective_phi(weights.objective, &wa);
            let w_sens = base + nn * nn;
            for idx in 0..nn * nn {
                let (i, j) = (idx % nn, idx / nn);
                let c = weights.w * (f64::from(u8::from(i == j)) - phi_grad[(i, j)]);
                let d = eps_at(w_sens + idx * 4 * p);
                for (row, drow) in dj_dk.iter_mut().zip(d) {
                    for (v, dv) in row.iter_mut().zip(drow.iter()) {
                        *v += c * dv;
                    }
                }
            }
        }
        Ok(Gradient {
            evaluation: Evaluation::from_state(
                n,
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

/// One integration of eqs. `AugStateEq`, `EmpObsGram` and `XK_0_dot` from `x̄(0)`, with the
/// gains as the independent variables of the dual number `D`.
struct Integrate<'e, 'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    ev: &'e mut SensitivityEvaluator<'a, N, NU, M, H>,
    k: &'e GainRows<f64, NU>,
    margin: &'e mut MarginMonitor,
}

impl<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>> WithGainDual
    for Integrate<'_, '_, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    type Output = Result<Stats, OdeError>;

    fn run<D: GainDual>(self) -> Self::Output {
        let ev = self.ev;
        let (p, k) = (ev.lqr.p().value(), self.k);
        assert!(
            p <= D::INPUTS,
            "sensitivity: a dual number too narrow for p = {p}"
        );
        let y = &mut ev.y[..];
        y.fill(0.0);
        Trajectories::initial(&ev.x0, ev.weights.perturbation()).write(|i, v| y[i] = v);
        let mut sys = SensOde {
            lqr: ev.lqr,
            model: ev.model,
            k: std::array::from_fn(|j| {
                k[j].map_with_location(|i, _, v| {
                    D::from_parts(v, |a, b| f64::from(u8::from((a, b) == (j, i))), p)
                })
            }),
            w: ev.weights,
            // Only the shape matters: the first right-hand side overwrites every entry.
            s: Trajectories::initial(&ev.x0.map(D::from_f64), 0.0),
            outputs: PhantomData,
        };
        let (lqr, model, weights, margin) = (ev.lqr, ev.model, ev.weights, self.margin);
        ev.integrator
            .integrate(&mut sys, 0.0, weights.tf, y, ev.tol, |t, y| {
                margin.observe(lqr, model, k, &weights, t, y);
                ControlFlow::Continue(())
            })
    }
}

/// The sensitivity evaluator for a scenario's system, measurement and `[cost]` settings.
pub fn scenario_sensitivity<N: Dim, NU: InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
) -> SensitivityEvaluator<'_, N, NU, M, crate::measurement::Model<N, M>>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    SensitivityEvaluator::new(&s.lqr, &s.model, CostWeights::from(&s.cost), s.x0.clone())
}

/// `J` and `∂J/∂k` of `gains` in scenario `s`, at default tolerances (one-off use; loops should
/// keep a [`SensitivityEvaluator`]).
pub fn gradient<N: Dim, NU: InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    gains: &Gains<NU>,
) -> Result<Gradient<N, NU>, OdeError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    scenario_sensitivity(s).evaluate(gains)
}
