//! The paper's cost and observability index, integrated along the closed loop: eqs.
//! `l1_l2_costs`, `Gamma`, `EmpObsGram`, `ModCost` and the augmented state of `AugStateEq`.
//!
//! One ODE carries the nominal trajectory `x`, the `2n` perturbed trajectories `x^{±i}` (each
//! under the feedback evaluated at its own state, as eq. `ModCost` constrains them), the running
//! cost `x_{n+1}` and, when asked, the `n×n` Gramian integrand. Everything is generic over
//! [`Real`] so `crate::sensitivity` differentiates exactly these functions.

use std::ops::ControlFlow;

use nalgebra::{DMatrix, SMatrix, SVector};

use crate::controller::{closed_loop, tv_opt_ctrl};
use crate::gains::Gains;
use crate::measurement::Measurement;
use crate::ode::{Integrator, OdeError, OdeSystem, Scheme, Stats, Tolerances};
use crate::real::Real;
use crate::system::Lqr;

/// The scalars of the cost (the `[cost]` table without `x0`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostWeights {
    /// Perturbation ε of eq. `EmpObsGram`.
    pub eps: f64,
    pub tf: f64,
    /// Discount α of `l2`.
    pub alpha: f64,
    /// Weight `w` of `l2`.
    pub w: f64,
}

impl From<&crate::scenario::CostSettings> for CostWeights {
    fn from(c: &crate::scenario::CostSettings) -> Self {
        Self {
            eps: c.eps,
            tf: c.tf,
            alpha: c.alpha,
            w: c.w,
        }
    }
}

/// Eq. `l1_l2_costs`, first line: `l1 = xᵀQx + uᵀRu`.
#[inline]
pub fn l1<T: Real, const N: usize, const NU: usize>(
    lqr: &Lqr<N, NU>,
    x: &SVector<T, N>,
    u: &SVector<T, NU>,
) -> T {
    quad(&lqr.q, x) + quad(&lqr.r, u)
}

/// `vᵀ M v` for a constant matrix and a generic vector.
#[inline]
fn quad<T: Real, const D: usize>(m: &SMatrix<f64, D, D>, v: &SVector<T, D>) -> T {
    let mut s = T::zero();
    for i in 0..D {
        let mut row = T::zero();
        for j in 0..D {
            row += v[j] * m[(i, j)];
        }
        s += v[i] * row;
    }
    s
}

/// `(h(x^{+i}) − h(x^{−i}))` for every `i`: the output differences both `l2` and the Gramian use.
#[inline]
pub fn output_differences<T: Real, const N: usize, const M: usize>(
    model: &impl Measurement<N, M>,
    pert: &[[SVector<T, N>; 2]; N],
) -> [SVector<T, M>; N] {
    std::array::from_fn(|i| model.difference(&model.h(&pert[i][0]), &model.h(&pert[i][1])))
}

/// Eq. `l1_l2_costs`, second line: `l2 = e^{−αt}/(4ε²) Σ_i ‖h(x^{+i}) − h(x^{−i})‖²`, the
/// discounted integrand of eq. `TraceGram`.
#[inline]
pub fn l2<T: Real, const N: usize, const M: usize>(
    model: &impl Measurement<N, M>,
    w: &CostWeights,
    t: f64,
    pert: &[[SVector<T, N>; 2]; N],
) -> T {
    let mut s = T::zero();
    for d in output_differences(model, pert) {
        for v in d.iter() {
            s += *v * *v;
        }
    }
    s * ((-w.alpha * t).exp() / (4.0 * w.eps * w.eps))
}

/// Eq. `Gamma`: `Γ = xᵀ(PB(R⁻¹ + 2S + SRS)BᵀP + Q)x − w·l2`.
///
/// Evaluated as `l1(x, u(x)) − w·l2`: with `u = −(R⁻¹ + S)BᵀPx`, `uᵀRu = xᵀPB(R⁻¹ + 2S +
/// SRS)BᵀPx`, so this is the paper's expression without forming the matrix (a test checks the
/// identity).
#[inline]
pub fn gamma<T: Real, const N: usize, const NU: usize, const M: usize>(
    lqr: &Lqr<N, NU>,
    model: &impl Measurement<N, M>,
    k: &[[T; NU]; 4],
    w: &CostWeights,
    t: f64,
    x: &SVector<T, N>,
    pert: &[[SVector<T, N>; 2]; N],
) -> T {
    let u = tv_opt_ctrl(lqr, k, x);
    l1(lqr, x, &u) - l2(model, w, t, pert) * w.w
}

/// The trajectories of eq. `AugStateEq` without the running cost: `x` and `x^{±i}`
/// (`pert[i][0]` = `x^{+i}`, `pert[i][1]` = `x^{−i}`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectories<T, const N: usize> {
    pub x: SVector<T, N>,
    pub pert: [[SVector<T, N>; 2]; N],
}

impl<T: Real, const N: usize> Trajectories<T, N> {
    /// Number of reals: `n + 2n·n`.
    pub const LEN: usize = N + 2 * N * N;

    /// `x̄(0)` of eq. `AugStateEq`: `x0` and `x0 ± εe_i`.
    pub fn initial(x0: &SVector<T, N>, eps: f64) -> Self {
        let pert = std::array::from_fn(|i| {
            let mut plus = *x0;
            let mut minus = *x0;
            plus[i] += T::from_f64(eps);
            minus[i] -= T::from_f64(eps);
            [plus, minus]
        });
        Self { x: *x0, pert }
    }

    /// The `2n + 1` state vectors in storage order.
    fn vectors(&self) -> impl Iterator<Item = &SVector<T, N>> {
        std::iter::once(&self.x).chain(self.pert.iter().flatten())
    }

    fn vectors_mut(&mut self) -> impl Iterator<Item = &mut SVector<T, N>> {
        std::iter::once(&mut self.x).chain(self.pert.iter_mut().flatten())
    }

    /// Applies `f` to each of the `2n + 1` states.
    pub fn map(&self, mut f: impl FnMut(&SVector<T, N>) -> SVector<T, N>) -> Self {
        let mut out = *self;
        for (o, v) in out.vectors_mut().zip(self.vectors()) {
            *o = f(v);
        }
        out
    }

    /// Reads the state from `y[0..LEN]` with `conv` turning each stored real into a `T`
    /// (`conv(index, value)`, so dual numbers can attach their sensitivities).
    pub fn read(y: &[f64], mut conv: impl FnMut(usize, f64) -> T) -> Self {
        let mut out = Self {
            x: SVector::zeros(),
            pert: [[SVector::zeros(); 2]; N],
        };
        for (v, vec) in out.vectors_mut().enumerate() {
            for d in 0..N {
                let idx = v * N + d;
                vec[d] = conv(idx, y[idx]);
            }
        }
        out
    }

    /// Writes each real through `put(index, value)`.
    pub fn write(&self, mut put: impl FnMut(usize, T)) {
        for (v, vec) in self.vectors().enumerate() {
            for d in 0..N {
                put(v * N + d, vec[d]);
            }
        }
    }
}

/// Eq. `AugStateEq`: `dx̄/dt = H(t, x̄, k)` — every trajectory under its own closed loop
/// `ẋ = (A − B(R⁻¹ + S(x))BᵀP)x`, and `ẋ_{n+1} = Γ` (eq. `NewVar`). Returns `(d/dt of the
/// trajectories, Γ)`.
#[inline]
pub fn aug_state_eq<T: Real, const N: usize, const NU: usize, const M: usize>(
    lqr: &Lqr<N, NU>,
    model: &impl Measurement<N, M>,
    k: &[[T; NU]; 4],
    w: &CostWeights,
    t: f64,
    s: &Trajectories<T, N>,
) -> (Trajectories<T, N>, T) {
    let ds = s.map(|x| closed_loop(lqr, k, x));
    (ds, gamma(lqr, model, k, w, t, &s.x, &s.pert))
}

/// The empirical observability Gramian (eq. `EmpObsGram`) and the measures the literature uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gramian<const N: usize> {
    pub matrix: SMatrix<f64, N, N>,
    pub trace: f64,
    pub min_eig: f64,
    pub max_eig: f64,
    pub det: f64,
    /// `max_eig / min_eig`; infinite when the Gramian is singular.
    pub cond: f64,
}

impl<const N: usize> Gramian<N> {
    pub fn from_matrix(m: SMatrix<f64, N, N>) -> Self {
        let sym = (m + m.transpose()) * 0.5;
        // Generic `Const<N>` lacks nalgebra's decompositions; the measures are not on a hot path.
        let dynamic = DMatrix::from_column_slice(N, N, sym.as_slice());
        let eig = dynamic.clone().symmetric_eigenvalues();
        let min_eig = eig.min();
        let max_eig = eig.max();
        Self {
            matrix: sym,
            trace: sym.trace(),
            min_eig,
            max_eig,
            det: dynamic.determinant(),
            cond: if min_eig > 0.0 {
                max_eig / min_eig
            } else {
                f64::INFINITY
            },
        }
    }
}

/// Integrand of eq. `EmpObsGram`: `(1/4ε²)(y^{+i} − y^{−i})ᵀ(y^{+j} − y^{−j})`.
#[inline]
pub fn emp_obs_gram_integrand<const N: usize, const M: usize>(
    model: &impl Measurement<N, M>,
    eps: f64,
    pert: &[[SVector<f64, N>; 2]; N],
) -> SMatrix<f64, N, N> {
    let d = output_differences(model, pert);
    let scale = 1.0 / (4.0 * eps * eps);
    SMatrix::from_fn(|i, j| d[i].dot(&d[j]) * scale)
}

/// Everything one closed-loop cost evaluation yields.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation<const N: usize> {
    /// `J = x_{n+1}(t_f)` (eq. `ModCost`).
    pub j: f64,
    pub gramian: Gramian<N>,
    /// Theorem 1 monitor: `min_t (l1 − w·l2)` over the accepted integration steps.
    pub theorem1_margin: f64,
    /// Time of that minimum.
    pub theorem1_margin_t: f64,
    pub x_final: SVector<f64, N>,
    pub stats: Stats,
}

impl<const N: usize> Evaluation<N> {
    /// Theorem 1's condition `l1 − w·l2 > 0` failed somewhere on the horizon.
    pub fn theorem1_violated(&self) -> bool {
        self.theorem1_margin <= 0.0
    }

    /// Reads the result off the integrated state `y`: the trajectories first, `J` at `j_at`,
    /// the Gramian in `y[gramian]`.
    pub(crate) fn from_state(
        y: &[f64],
        j_at: usize,
        gramian: core::ops::Range<usize>,
        margin: MarginMonitor,
        stats: Stats,
    ) -> Self {
        Self {
            j: y[j_at],
            gramian: Gramian::from_matrix(SMatrix::from_column_slice(&y[gramian])),
            theorem1_margin: margin.min,
            theorem1_margin_t: margin.at,
            x_final: SVector::from_column_slice(&y[..N]),
            stats,
        }
    }
}

/// Theorem 1 monitor: the smallest `l1 − w·l2` over the accepted integration steps, and when.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MarginMonitor {
    min: f64,
    at: f64,
}

impl MarginMonitor {
    pub(crate) fn new() -> Self {
        Self {
            min: f64::INFINITY,
            at: 0.0,
        }
    }

    /// Observes the state `y` (led by its [`Trajectories`]) at time `t` under gains `k`.
    #[inline]
    pub(crate) fn observe<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>>(
        &mut self,
        lqr: &Lqr<N, NU>,
        model: &H,
        k: &[[f64; NU]; 4],
        w: &CostWeights,
        t: f64,
        y: &[f64],
    ) {
        let s = Trajectories::<f64, N>::read(y, |_, v| v);
        let u = tv_opt_ctrl(lqr, k, &s.x);
        let m = l1(lqr, &s.x, &u) - w.w * l2(model, w, t, &s.pert);
        if m < self.min {
            self.min = m;
            self.at = t;
        }
    }
}

/// Integrates eqs. `AugStateEq` and `EmpObsGram` for one gain set; reusable across evaluations
/// (the integrator's workspace is allocated once).
pub struct CostEvaluator<'a, const N: usize, const NU: usize, const M: usize, H> {
    pub lqr: &'a Lqr<N, NU>,
    pub model: &'a H,
    pub weights: CostWeights,
    pub x0: SVector<f64, N>,
    pub tol: Tolerances,
    integrator: Integrator,
    y: Vec<f64>,
}

/// Layout of the f64 state: trajectories, then `x_{n+1}`, then the `n×n` Gramian integral.
const fn layout(n: usize) -> (usize, usize, usize) {
    let traj = n + 2 * n * n;
    (traj, traj + 1, traj + 1 + n * n)
}

struct AugOde<'a, const N: usize, const NU: usize, const M: usize, H> {
    lqr: &'a Lqr<N, NU>,
    model: &'a H,
    k: [[f64; NU]; 4],
    w: CostWeights,
}

impl<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>> OdeSystem
    for AugOde<'_, N, NU, M, H>
{
    #[inline]
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        let (traj, cost, _) = layout(N);
        let s = Trajectories::<f64, N>::read(y, |_, v| v);
        let (ds, g) = aug_state_eq(self.lqr, self.model, &self.k, &self.w, t, &s);
        ds.write(|i, v| dy[i] = v);
        dy[traj] = g;
        let gram = emp_obs_gram_integrand(self.model, self.w.eps, &s.pert);
        dy[cost..].copy_from_slice(gram.as_slice());
    }
}

impl<'a, const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>>
    CostEvaluator<'a, N, NU, M, H>
{
    pub fn new(
        lqr: &'a Lqr<N, NU>,
        model: &'a H,
        weights: CostWeights,
        x0: SVector<f64, N>,
    ) -> Self {
        Self {
            lqr,
            model,
            weights,
            x0,
            tol: Tolerances::DEFAULT,
            integrator: Integrator::new(Scheme::Dop853, layout(N).2),
            y: vec![0.0; layout(N).2],
        }
    }

    /// `J`, the Gramian and the Theorem 1 margin for gain set `gains`.
    pub fn evaluate(&mut self, gains: &Gains<NU>) -> Result<Evaluation<N>, OdeError> {
        let (traj, cost, total) = layout(N);
        let y = &mut self.y[..];
        y.fill(0.0);
        Trajectories::initial(&self.x0, self.weights.eps).write(|i, v| y[i] = v);
        let mut sys = AugOde {
            lqr: self.lqr,
            model: self.model,
            k: *gains.as_array(),
            w: self.weights,
        };
        let (lqr, model, weights) = (self.lqr, self.model, self.weights);
        let k = *gains.as_array();
        let mut margin = MarginMonitor::new();
        let stats = self
            .integrator
            .integrate(&mut sys, 0.0, weights.tf, y, self.tol, |t, y| {
                margin.observe(lqr, model, &k, &weights, t, y);
                ControlFlow::Continue(())
            })?;
        Ok(Evaluation::from_state(y, traj, cost..total, margin, stats))
    }
}

/// The evaluator for a scenario's system, measurement and `[cost]` settings.
pub fn scenario_evaluator<const N: usize, const NU: usize, const M: usize>(
    s: &crate::scenario::SizedScenario<N, NU, M>,
) -> CostEvaluator<'_, N, NU, M, crate::measurement::Model<N, M>> {
    CostEvaluator::new(&s.lqr, &s.model, CostWeights::from(&s.cost), s.x0)
}
