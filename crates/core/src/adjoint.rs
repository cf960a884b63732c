//! The gradient `∂J/∂k` of the cost (eq. `ModCost`) by the adjoint method: one forward
//! integration of eqs. `AugStateEq` and `EmpObsGram` that keeps a checkpoint of the
//! trajectories at every accepted step, then one sweep back through those steps
//! ([`crate::ode::adjoint`], the discrete adjoint of DOP853) with hand-written vector-Jacobian
//! products of the closed loop and of the running cost.
//!
//! Its cost does not grow with the number of gains: the forward sensitivities of eq.
//! `XK_0_dot` carry `4p` directions of every trajectory state, the sweep carries one adjoint of
//! each. Memory: one checkpoint of the `n + 2n²` trajectory reals per accepted step, and two
//! stage sets (`2·12·(n + 2n²)` reals) for the step being swept.
//!
//! Every objective reduces to one running cost for the sweep. With `Φ = ∂φ/∂W_α` at `t_f`
//! (`objective_phi`; `I` for `trace`), `J = x_{n+1}(t_f) + w·(tr W_α − φ(W_α))` linearises to
//! `∫ L dt` with `L = l1 − w·e^{−αt}/(4ε²)·Σ_ij Φ_ij d_i·d_j`, `d_i = h(x^{+i}) − h(x^{−i})`.

use std::marker::PhantomData;

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OMatrix, OVector, U1};

use crate::controller::{s_ii, tv_opt_ctrl_into};
use crate::cost::objective_phi;
use crate::cost::{CostEvaluator, CostWeights, Evaluation, Objective, Trajectories, aug_state_eq};
use crate::dims::Alloc;
use crate::gains::GainRows;
use crate::measurement::Measurement;
use crate::ode::adjoint::{AdjointSystem, Dop853Adjoint};
use crate::ode::{OdeError, OdeSystem};
use crate::real::Dual;
use crate::system::Lqr;

/// `S_ii` and its partial derivatives in `k1…k4` and in `‖x‖` (eq. `TV_opt_ctrl`), from the
/// loop's own formula in dual numbers.
#[inline]
fn s_ii_partials<NU: Dim>(k: &GainRows<f64, NU>, i: usize, r: f64) -> (f64, [f64; 4], f64)
where
    DefaultAllocator: Allocator<NU>,
{
    let ki: GainRows<Dual<1, 5>, U1> =
        std::array::from_fn(|j| nalgebra::Vector1::new(Dual::variable(k[j][i], 0, j)));
    let s = s_ii::<_, U1>(&ki, 0, Dual::variable(r, 0, 4));
    let e = s.eps[0];
    (s.re, [e[0], e[1], e[2], e[3]], e[4])
}

/// Reverse of eq. `TV_opt_ctrl`: with `ū = ∂J/∂u` at `x`, adds `(∂u/∂x)ᵀ ū` to `xbar` and
/// `(∂u/∂k)ᵀ ū` to `kbar` (index `j·p + i` for `k_{j+1,i}`).
pub fn tv_opt_ctrl_vjp<N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    k: &GainRows<f64, NU>,
    x: &[f64],
    ubar: &[f64],
    xbar: &mut [f64],
    kbar: &mut [f64],
) where
    DefaultAllocator: crate::system::LqrAlloc<N, NU> + Allocator<NU>,
{
    let r = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    if r == 0.0 {
        // u ≡ 0 at the origin (see `tv_opt_ctrl_into`).
        return;
    }
    let p = ubar.len();
    let mut radial = 0.0;
    for (i, &ub) in ubar.iter().enumerate() {
        // u_i = −(v_i·S_ii(‖x‖) + (Kx)_i), v = BᵀPx.
        let v: f64 = x
            .iter()
            .enumerate()
            .map(|(j, xj)| lqr.bt_p[(i, j)] * xj)
            .sum();
        let (s, ds_dk, ds_dr) = s_ii_partials(k, i, r);
        for (j, xb) in xbar.iter_mut().enumerate() {
            *xb -= ub * (s * lqr.bt_p[(i, j)] + lqr.k[(i, j)]);
        }
        radial -= ub * v * ds_dr;
        for (g, d) in ds_dk.iter().enumerate() {
            kbar[g * p + i] -= ub * v * d;
        }
    }
    for (xb, xj) in xbar.iter_mut().zip(x) {
        *xb += radial * xj / r;
    }
}

/// Reverse of the plant `ẋ = Ax + Bu` (constraint of eq. `ModCost`): `xbar = Aᵀλ`, `ubar = Bᵀλ`.
pub fn plant_field_vjp<N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    lam: &[f64],
    xbar: &mut [f64],
    ubar: &mut [f64],
) where
    DefaultAllocator: crate::system::LqrAlloc<N, NU>,
{
    for (j, xb) in xbar.iter_mut().enumerate() {
        *xb = lqr.a.column(j).iter().zip(lam).map(|(a, l)| a * l).sum();
    }
    for (i, ub) in ubar.iter_mut().enumerate() {
        *ub = lqr.b.column(i).iter().zip(lam).map(|(b, l)| b * l).sum();
    }
}

/// Reverse of eq. `l1_l2_costs`, first line, weighted by `w`: adds `w·(Q + Qᵀ)x` to `xbar` and
/// `w·(R + Rᵀ)u` to `ubar`.
pub fn l1_vjp<N: Dim, NU: Dim>(
    lqr: &Lqr<N, NU>,
    w: f64,
    x: &[f64],
    u: &[f64],
    xbar: &mut [f64],
    ubar: &mut [f64],
) where
    DefaultAllocator: crate::system::LqrAlloc<N, NU>,
{
    let sym = |m: &dyn Fn(usize, usize) -> f64, v: &[f64], out: &mut [f64]| {
        for (i, o) in out.iter_mut().enumerate() {
            *o += w * v
                .iter()
                .enumerate()
                .map(|(j, vj)| (m(i, j) + m(j, i)) * vj)
                .sum::<f64>();
        }
    };
    sym(&|i, j| lqr.q[(i, j)], x, xbar);
    sym(&|i, j| lqr.r[(i, j)], u, ubar);
}

/// Scratch of the sweep's products, allocated once.
struct Scratch<N: Dim, NU: Dim, M: Dim>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    x: OVector<f64, N>,
    u: OVector<f64, NU>,
    ubar: Vec<f64>,
    /// `d_i`, the output differences.
    d: Vec<OVector<f64, M>>,
    hm: OVector<f64, M>,
    g: OVector<f64, M>,
    jac: OMatrix<f64, M, N>,
    /// The dual-free trajectories the replay reads into.
    traj: Trajectories<f64, N>,
}

/// Reverse of the observability part of `L` (eqs. `l1_l2_costs` and `EmpObsGram`), weighted by
/// `scale`: with `d_i = h(x^{+i}) − h(x^{−i})`, `L_obs = scale·Σ_ij Φ_ij d_i·d_j`; adds
/// `∂L_obs/∂x^{±i}` to the adjoints of `x^{±i}` in `xi` (storage order of [`Trajectories`]).
fn observability_vjp<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>>(
    model: &H,
    phi: &OMatrix<f64, N, N>,
    scale: f64,
    y: &[f64],
    xi: &mut [f64],
    sc: &mut Scratch<N, NU, M>,
) where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let n = phi.nrows();
    let at = |v: usize| v * n..(v + 1) * n;
    for (i, di) in sc.d.iter_mut().enumerate() {
        sc.x.copy_from_slice(&y[at(1 + 2 * i)]);
        model.h_into(&sc.x, di);
        sc.x.copy_from_slice(&y[at(2 + 2 * i)]);
        model.h_into(&sc.x, &mut sc.hm);
        model.difference_in_place(di, &sc.hm);
    }
    for i in 0..n {
        // ∂L_obs/∂d_i = 2·scale·Σ_j Φ_ij d_j (Φ symmetric).
        sc.g.fill(0.0);
        for (j, dj) in sc.d.iter().enumerate() {
            sc.g.axpy(2.0 * scale * phi[(i, j)], dj, 1.0);
        }
        for (v, sign) in [(1 + 2 * i, 1.0), (2 + 2 * i, -1.0)] {
            sc.x.copy_from_slice(&y[at(v)]);
            sc.jac.fill(0.0);
            model.jacobian_into(&sc.x, &mut sc.jac);
            for (c, xb) in xi[at(v)].iter_mut().enumerate() {
                *xb += sign * sc.jac.column(c).dot(&sc.g);
            }
        }
    }
}

/// The trajectories of eq. `AugStateEq` (for the replay) and the products of the sweep.
struct AdjointOde<'s, 'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    lqr: &'a Lqr<N, NU>,
    model: &'a H,
    k: &'s GainRows<f64, NU>,
    w: CostWeights,
    /// `Φ` of the objective at `t_f` (see the module docs).
    phi: &'s OMatrix<f64, N, N>,
    sc: &'s mut Scratch<N, NU, M>,
}

impl<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> OdeSystem for AdjointOde<'_, '_, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        self.sc.traj.read_into(y, |_, v| v);
        aug_state_eq(
            self.lqr,
            self.model,
            self.k,
            &self.w,
            t,
            &self.sc.traj,
            |i, v| dy[i] = v,
        );
    }
}

impl<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> AdjointSystem
    for AdjointOde<'_, '_, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    fn vjp(&mut self, t: f64, y: &[f64], lam: &[f64], w: f64, xi: &mut [f64], kbar: &mut [f64]) {
        let n = self.lqr.a.nrows();
        let sc = &mut *self.sc;
        for v in 0..=2 * n {
            let at = v * n..(v + 1) * n;
            let (x, xb) = (&y[at.clone()], &mut xi[at.clone()]);
            plant_field_vjp(self.lqr, &lam[at], xb, &mut sc.ubar);
            if v == 0 && w != 0.0 {
                // Only the nominal trajectory's control enters l1.
                sc.x.copy_from_slice(x);
                tv_opt_ctrl_into(self.lqr, self.k, &sc.x, &mut sc.u);
                l1_vjp(self.lqr, w, x, sc.u.as_slice(), xb, &mut sc.ubar);
            }
            tv_opt_ctrl_vjp(self.lqr, self.k, x, &sc.ubar, xb, kbar);
        }
        if w != 0.0 {
            let c = (-self.w.alpha * t).exp() / (4.0 * self.w.eps * self.w.eps);
            observability_vjp(self.model, self.phi, -self.w.w * c * w, y, xi, sc);
        }
    }
}

/// Integrates `J` forward with checkpoints and `∂J/∂k` back; reusable across evaluations (the
/// checkpoints keep their capacity).
pub struct AdjointEvaluator<'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The forward integration (its `weights`, `x0` and `tol` are the evaluation's).
    pub cost: CostEvaluator<'a, N, NU, M, H>,
    times: Vec<f64>,
    states: Vec<f64>,
    sweep: Dop853Adjoint,
    lam: Vec<f64>,
    kbar: Vec<f64>,
    sc: Scratch<N, NU, M>,
    outputs: PhantomData<fn() -> M>,
}

impl<'a, N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> AdjointEvaluator<'a, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// An evaluator of `weights` from `x0`; its workspace grows at the first evaluation.
    pub fn new(
        lqr: &'a Lqr<N, NU>,
        model: &'a H,
        weights: CostWeights,
        x0: OVector<f64, N>,
    ) -> Self {
        let (n, p, m) = (lqr.n(), lqr.p(), model.m());
        let len = Trajectories::<f64, N>::len(n.value());
        let zero_m = OVector::zeros_generic(m, U1);
        let sc = Scratch {
            x: OVector::zeros_generic(n, U1),
            u: OVector::zeros_generic(p, U1),
            ubar: vec![0.0; p.value()],
            d: vec![zero_m.clone(); n.value()],
            hm: zero_m.clone(),
            g: zero_m,
            jac: OMatrix::zeros_generic(m, n),
            traj: Trajectories::initial(&x0, 0.0),
        };
        Self {
            cost: CostEvaluator::new(lqr, model, weights, x0),
            times: Vec::new(),
            states: Vec::new(),
            sweep: Dop853Adjoint::new(len),
            lam: vec![0.0; len],
            kbar: vec![0.0; 4 * p.value()],
            sc,
            outputs: PhantomData,
        }
    }

    /// `J`, the rest of its evaluation, and `∂J/∂k` for any real gains (see
    /// [`crate::sensitivity::SensitivityEvaluator::evaluate_raw`]).
    pub fn evaluate_raw(
        &mut self,
        k: &GainRows<f64, NU>,
    ) -> Result<(Evaluation<N>, GainRows<f64, NU>), OdeError> {
        let evaluation = self.forward(k)?;
        let dj_dk = self.backward(k, &evaluation);
        Ok((evaluation, dj_dk))
    }

    /// The forward half: `J` and the rest of its evaluation, keeping the checkpoints that
    /// [`AdjointEvaluator::backward`] sweeps back through. A line search calls only this for a
    /// trial point it may reject.
    pub fn forward(&mut self, k: &GainRows<f64, NU>) -> Result<Evaluation<N>, OdeError> {
        let len = self.sweep.dim();
        let (times, states) = (&mut self.times, &mut self.states);
        times.clear();
        states.clear();
        self.cost.evaluate_observed(k, |t, y| {
            times.push(t);
            states.extend_from_slice(&y[..len]);
        })
    }

    /// The backward half: `∂J/∂k` at the gains `k` of the last [`AdjointEvaluator::forward`],
    /// whose evaluation is `evaluation`.
    pub fn backward(
        &mut self,
        k: &GainRows<f64, NU>,
        evaluation: &Evaluation<N>,
    ) -> GainRows<f64, NU> {
        let len = self.sweep.dim();
        let phi = sweep_weights(evaluation);
        let mut sys = AdjointOde {
            lqr: self.cost.lqr,
            model: self.cost.model,
            k,
            w: self.cost.weights,
            phi: &phi,
            sc: &mut self.sc,
        };
        self.lam.fill(0.0);
        self.kbar.fill(0.0);
        for s in (1..self.times.len()).rev() {
            let (t, h) = (self.times[s - 1], self.times[s] - self.times[s - 1]);
            let y = &self.states[(s - 1) * len..s * len];
            self.sweep
                .step_back(&mut sys, t, h, y, &mut self.lam, &mut self.kbar);
        }
        let p = self.kbar.len() / 4;
        std::array::from_fn(|j| k[j].map_with_location(|i, _, _| self.kbar[j * p + i]))
    }
}

/// `Φ = ∂φ/∂W_α` at the end of `e` (the identity for `trace`), symmetrised.
fn sweep_weights<N: Dim>(e: &Evaluation<N>) -> OMatrix<f64, N, N>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N>,
{
    let n = e.gramian.matrix.shape_generic().0;
    match (&e.discounted, e.objective) {
        (Some(wa), o) if o != Objective::Trace => {
            let (_, g) = objective_phi(o, &wa.matrix);
            (&g + g.transpose()) * 0.5
        }
        _ => OMatrix::identity_generic(n, n),
    }
}
