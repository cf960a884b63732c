//! The paper's cost and observability index, integrated along the closed loop: eqs.
//! `l1_l2_costs`, `Gamma`, `EmpObsGram`, `ModCost` and the augmented state of `AugStateEq`.
//!
//! One ODE carries the nominal trajectory `x`, the `2n` perturbed trajectories `x^{±i}` (each
//! under the feedback evaluated at its own state, as eq. `ModCost` constrains them), the running
//! cost `x_{n+1}` and, when asked, the `n×n` Gramian integrand. Everything is generic over
//! [`Real`] so `crate::sensitivity` differentiates exactly these functions.

use std::marker::PhantomData;
use std::ops::ControlFlow;

use nalgebra::allocator::Allocator;
use nalgebra::{DMatrix, DefaultAllocator, Dim, OMatrix, OVector, U1};

use crate::controller::{plant_field, tv_opt_ctrl};
use crate::dims::Alloc;
use crate::gains::{GainRows, Gains};
use crate::measurement::Measurement;
use crate::ode::{Integrator, OdeError, OdeSystem, Scheme, Stats, Tolerances};
use crate::real::Real;
use crate::system::Lqr;

/// The scalars of the cost (the `[cost]` table without `x0`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostWeights {
    /// Perturbation ε of eq. `EmpObsGram`, in units of [`CostWeights::state_scale`].
    pub eps: f64,
    /// The state's unit `s` (1: the paper's problem from `cost.x0`). The Gramian is that of the
    /// normalised state `x/s`: perturbations `±ε·s` of `x`, output differences divided by
    /// `2ε` (not `2εs`), so `W = s²·W_{εs}(x)`. A replan from a small estimate uses
    /// `s = ‖x̂‖/‖x0‖` (docs/receding.md, "Observability near the origin").
    pub state_scale: f64,
    /// Horizon `t_f` of eq. `ModCost`, in seconds.
    pub tf: f64,
    /// Discount α of `l2`.
    pub alpha: f64,
    /// Weight `w` of `l2`.
    pub w: f64,
    /// Which measure of the Gramian `J` rewards (`[cost] objective`).
    pub objective: Objective,
}

impl CostWeights {
    /// The perturbation of `x` each side, `ε·s` (eq. `AugStateEq`'s `x0 ± εe_i`).
    pub fn perturbation(&self) -> f64 {
        self.eps * self.state_scale
    }
}

impl From<&crate::scenario::CostSettings> for CostWeights {
    fn from(c: &crate::scenario::CostSettings) -> Self {
        Self {
            eps: c.eps,
            state_scale: 1.0,
            tf: c.tf,
            alpha: c.alpha,
            w: c.w,
            objective: c.objective,
        }
    }
}

/// Eq. `l1_l2_costs`, first line: `l1 = xᵀQx + uᵀRu`.
#[inline]
pub fn l1<T: Real, N: Dim, NU: Dim>(lqr: &Lqr<N, NU>, x: &OVector<T, N>, u: &OVector<T, NU>) -> T
where
    DefaultAllocator: Alloc<N, NU, U1>,
{
    quad(&lqr.q, x) + quad(&lqr.r, u)
}

/// `vᵀ M v` for a constant matrix and a generic vector.
#[inline]
fn quad<T: Real, D: Dim>(m: &OMatrix<f64, D, D>, v: &OVector<T, D>) -> T
where
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    let mut s = T::zero();
    let d = v.len();
    for i in 0..d {
        let mut row = T::zero();
        for j in 0..d {
            row += v[j] * m[(i, j)];
        }
        s += v[i] * row;
    }
    s
}

/// `(h(x^{+i}) − h(x^{−i}))` for every `i`: the output differences both `l2` and the Gramian use.
#[inline]
pub fn output_differences<T: Real, N: Dim, M: Dim>(
    model: &impl Measurement<N, M>,
    pert: &Perturbed<T, N>,
) -> OVector<OVector<T, M>, N>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    // By reference: copying each pair of (dual) trajectories costs as much as evaluating `h`.
    OVector::from_fn_generic(pert.shape_generic().0, U1, |i, _| {
        let [plus, minus] = &pert[i];
        let mut d = model.h(plus);
        model.difference_in_place(&mut d, &model.h(minus));
        d
    })
}

/// Eq. `l1_l2_costs`, second line: `l2 = e^{−αt}/(4ε²) Σ_i ‖h(x^{+i}) − h(x^{−i})‖²`, the
/// discounted integrand of eq. `TraceGram`.
#[inline]
pub fn l2<T: Real, N: Dim, M: Dim>(
    model: &impl Measurement<N, M>,
    w: &CostWeights,
    t: f64,
    pert: &Perturbed<T, N>,
) -> T
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    let mut s = T::zero();
    for d in output_differences(model, pert).iter() {
        for v in d.iter() {
            s += *v * *v;
        }
    }
    s * ((-w.alpha * t).exp() / (4.0 * w.eps * w.eps))
}

/// Eq. `Gamma`: `Γ = xᵀ(PB(R⁻¹ + 2S + SRS)BᵀP + Q)x − w·l2`.
///
/// Evaluated as `l1(x, u) − w·l2` at `u = u(x)` (eq. `TV_opt_ctrl`, computed once by the caller,
/// which also needs it for `ẋ`): with `u = −(R⁻¹ + S)BᵀPx`, `uᵀRu = xᵀPB(R⁻¹ + 2S + SRS)BᵀPx`,
/// so this is the paper's expression without forming the matrix (a test checks the identity).
#[inline]
pub fn gamma<T: Real, N: Dim, NU: Dim, M: Dim>(
    lqr: &Lqr<N, NU>,
    model: &impl Measurement<N, M>,
    w: &CostWeights,
    t: f64,
    x: &OVector<T, N>,
    u: &OVector<T, NU>,
    pert: &Perturbed<T, N>,
) -> T
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    l1(lqr, x, u) - l2(model, w, t, pert) * w.w
}

/// The perturbed trajectories `x^{±i}`: `pert[i][0]` = `x^{+i}`, `pert[i][1]` = `x^{−i}`.
pub type Perturbed<T, N> = OVector<[OVector<T, N>; 2], N>;

/// The trajectories of eq. `AugStateEq` without the running cost: `x` and `x^{±i}`
/// (`pert[i][0]` = `x^{+i}`, `pert[i][1]` = `x^{−i}`).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectories<T: Real, N: Dim>
where
    DefaultAllocator: Allocator<N>,
{
    /// The nominal trajectory `x`.
    pub x: OVector<T, N>,
    /// The perturbed trajectories `x^{±i}`.
    pub pert: Perturbed<T, N>,
}

impl<T: Real, N: Dim> Copy for Trajectories<T, N>
where
    DefaultAllocator: Allocator<N>,
    OVector<T, N>: Copy,
    Perturbed<T, N>: Copy,
{
}

impl<T: Real, N: Dim> Trajectories<T, N>
where
    DefaultAllocator: Allocator<N>,
{
    /// Number of reals: `n + 2n·n`.
    pub const fn len(n: usize) -> usize {
        n + 2 * n * n
    }

    /// `x̄(0)` of eq. `AugStateEq`: `x0` and `x0 ± εe_i`.
    pub fn initial(x0: &OVector<T, N>, eps: f64) -> Self {
        let pert = OVector::from_fn_generic(x0.shape_generic().0, U1, |i, _| {
            let mut plus = x0.clone();
            let mut minus = x0.clone();
            plus[i] += T::from_f64(eps);
            minus[i] -= T::from_f64(eps);
            [plus, minus]
        });
        Self {
            x: x0.clone(),
            pert,
        }
    }

    /// The `2n + 1` state vectors in storage order.
    fn vectors(&self) -> impl Iterator<Item = &OVector<T, N>> {
        std::iter::once(&self.x).chain(self.pert.iter().flatten())
    }

    fn vectors_mut(&mut self) -> impl Iterator<Item = &mut OVector<T, N>> {
        std::iter::once(&mut self.x).chain(self.pert.iter_mut().flatten())
    }

    /// Reads the `n` states' trajectories from `y[0..len(n)]` with `conv` turning each stored
    /// real into a `T` (`conv(index, value)`, so dual numbers can attach their sensitivities).
    pub fn read(n: N, y: &[f64], mut conv: impl FnMut(usize, f64) -> T) -> Self {
        let nn = n.value();
        // Vector `v` in storage order: `x`, then `x^{+i}`, `x^{−i}` for each `i`.
        let mut vector = |v: usize| {
            OVector::from_fn_generic(n, U1, |d, _| {
                let idx = v * nn + d;
                conv(idx, y[idx])
            })
        };
        let x = vector(0);
        let pert = OVector::from_fn_generic(n, U1, |i, _| [vector(1 + 2 * i), vector(2 + 2 * i)]);
        Self { x, pert }
    }

    /// [`Trajectories::read`] into `self`, overwriting every entry in storage order: a buffer
    /// reused across calls. (For dual numbers, building new trajectories and copying them out
    /// cost more than the arithmetic on them; for `f64`, `read` is the faster.)
    #[inline]
    pub fn read_into(&mut self, y: &[f64], mut conv: impl FnMut(usize, f64) -> T) {
        let n = self.x.len();
        for (v, vec) in self.vectors_mut().enumerate() {
            for (d, e) in vec.iter_mut().enumerate() {
                let idx = v * n + d;
                *e = conv(idx, y[idx]);
            }
        }
    }

    /// Writes each real through `put(index, value)`.
    pub fn write(&self, mut put: impl FnMut(usize, T)) {
        let n = self.x.len();
        for (v, vec) in self.vectors().enumerate() {
            for d in 0..n {
                put(v * n + d, vec[d]);
            }
        }
    }
}

/// Eq. `AugStateEq`: `dx̄/dt = H(t, x̄, k)` — every trajectory under its own closed loop
/// `ẋ = (A − B(R⁻¹ + S(x))BᵀP)x`, and `ẋ_{n+1} = Γ` (eq. `NewVar`). Writes d/dt of the
/// trajectories through `put(index, value)`, in the storage order of [`Trajectories::write`],
/// and returns `Γ`. (Written out rather than returned as a new `Trajectories`: at compile-time
/// sizes, building that struct and then copying it out was a visible part of the sensitivity
/// right-hand side.)
#[inline]
pub fn aug_state_eq<T: Real, N: Dim, NU: Dim, M: Dim>(
    lqr: &Lqr<N, NU>,
    model: &impl Measurement<N, M>,
    k: &GainRows<T, NU>,
    w: &CostWeights,
    t: f64,
    s: &Trajectories<T, N>,
    mut put: impl FnMut(usize, T),
) -> T
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let n = s.x.len();
    // `x`'s control is also Γ's, so it is computed once. One call of `plant_field`, not one per
    // case: a second call site left its vector construction outlined.
    let u_x = tv_opt_ctrl(lqr, k, &s.x);
    for (v, x) in s.vectors().enumerate() {
        let u_v = (v > 0).then(|| tv_opt_ctrl(lqr, k, x));
        for (d, e) in plant_field(lqr, x, u_v.as_ref().unwrap_or(&u_x))
            .iter()
            .enumerate()
        {
            put(v * n + d, *e);
        }
    }
    gamma(lqr, model, w, t, &s.x, &u_x, &s.pert)
}

/// The empirical observability Gramian (eq. `EmpObsGram`) and the measures the literature uses.
#[derive(Debug, Clone, PartialEq)]
pub struct Gramian<N: Dim>
where
    DefaultAllocator: Allocator<N, N>,
{
    /// `W_o` itself, symmetrised.
    pub matrix: OMatrix<f64, N, N>,
    /// `tr W_o` (eq. `TraceGram`).
    pub trace: f64,
    /// Smallest eigenvalue `λ_min(W_o)`.
    pub min_eig: f64,
    /// Largest eigenvalue `λ_max(W_o)`.
    pub max_eig: f64,
    /// `det W_o`.
    pub det: f64,
    /// `max_eig / min_eig`; infinite when the Gramian is singular.
    pub cond: f64,
}

impl<N: Dim> Copy for Gramian<N>
where
    DefaultAllocator: Allocator<N, N>,
    OMatrix<f64, N, N>: Copy,
{
}

impl<N: Dim> Gramian<N>
where
    DefaultAllocator: Allocator<N, N>,
{
    /// The measures of `m`, symmetrised first as `(m + mᵀ)/2`.
    pub fn from_matrix(m: OMatrix<f64, N, N>) -> Self {
        let sym = (&m + m.transpose()) * 0.5;
        // The measures are not on a hot path: one dynamic decomposition serves every size.
        let n = sym.nrows();
        let dynamic = DMatrix::from_column_slice(n, n, sym.as_slice());
        let eig = dynamic.clone().symmetric_eigenvalues();
        let min_eig = eig.min();
        let max_eig = eig.max();
        Self {
            trace: sym.trace(),
            matrix: sym,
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
pub fn emp_obs_gram_integrand<N: Dim, M: Dim>(
    model: &impl Measurement<N, M>,
    eps: f64,
    pert: &Perturbed<f64, N>,
) -> OMatrix<f64, N, N>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    let d = output_differences(model, pert);
    let scale = 1.0 / (4.0 * eps * eps);
    let n = d.shape_generic().0;
    OMatrix::from_fn_generic(n, n, |i, j| d[i].dot(&d[j]) * scale)
}

/// Everything one closed-loop cost evaluation yields.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation<N: Dim>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N>,
{
    /// `J` under [`Evaluation::objective`]: `x_{n+1}(t_f)` (eq. `ModCost`) for `trace`, else
    /// `∫ l1 dt − w·φ(W_α(t_f))` (see [`Objective`]).
    pub j: f64,
    /// The (undiscounted) Gramian of eq. `EmpObsGram`, `∫₀^{t_f} G dt`.
    pub gramian: Gramian<N>,
    /// The objective `j` was computed under.
    pub objective: Objective,
    /// The discounted Gramian `W_α(t_f) = ∫ e^{−αt} G dt` that `φ` measures; integrated only
    /// for objectives other than `trace` (whose `J` needs only its trace, `∫ l2 dt`).
    pub discounted: Option<Gramian<N>>,
    /// Theorem 1 monitor: `min_t (l1 − w·l2)` over the accepted integration steps.
    pub theorem1_margin: f64,
    /// Time of that minimum.
    pub theorem1_margin_t: f64,
    /// The nominal state `x(t_f)` at the end of the horizon.
    pub x_final: OVector<f64, N>,
    /// The integrator's step counts for this evaluation.
    pub stats: Stats,
}

impl<N: Dim> Copy for Evaluation<N>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N>,
    OMatrix<f64, N, N>: Copy,
    OVector<f64, N>: Copy,
{
}

impl<N: Dim> Evaluation<N>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N>,
{
    /// Theorem 1's condition `l1 − w·l2 > 0` failed somewhere on the horizon.
    pub fn theorem1_violated(&self) -> bool {
        self.theorem1_margin <= 0.0
    }

    /// Reads the result off the integrated state `y`: the trajectories first, `J` at `j_at`,
    /// the Gramian in `y[gramian]`.
    /// `discounted` is where `W_α` is stored (`None` for `trace`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_state(
        n: N,
        y: &[f64],
        j_at: usize,
        gramian: core::ops::Range<usize>,
        discounted: Option<core::ops::Range<usize>>,
        weights: &CostWeights,
        margin: MarginMonitor,
        stats: Stats,
    ) -> Self {
        let (j, discounted) = match discounted {
            Some(r) if weights.objective != Objective::Trace => {
                let wa = OMatrix::from_column_slice_generic(n, n, &y[r]);
                let (phi, _) = objective_phi(weights.objective, &wa);
                // x_{n+1} = ∫ l1 − w·tr W_α, so ∫ l1 = x_{n+1} + w·tr W_α.
                let j = y[j_at] + weights.w * (wa.trace() - phi);
                (j, Some(Gramian::from_matrix(wa)))
            }
            _ => (y[j_at], None),
        };
        Self {
            j,
            gramian: Gramian::from_matrix(OMatrix::from_column_slice_generic(n, n, &y[gramian])),
            objective: weights.objective,
            discounted,
            theorem1_margin: margin.min,
            theorem1_margin_t: margin.at,
            x_final: OVector::from_column_slice_generic(n, U1, &y[..n.value()]),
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
    pub(crate) fn observe<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>>(
        &mut self,
        lqr: &Lqr<N, NU>,
        model: &H,
        k: &GainRows<f64, NU>,
        w: &CostWeights,
        t: f64,
        y: &[f64],
    ) where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let s = Trajectories::<f64, N>::read(lqr.n(), y, |_, v| v);
        let u = tv_opt_ctrl(lqr, k, &s.x);
        let m = gamma(lqr, model, w, t, &s.x, &u, &s.pert);
        if m < self.min {
            self.min = m;
            self.at = t;
        }
    }
}

/// Integrates eqs. `AugStateEq` and `EmpObsGram` for one gain set; reusable across evaluations
/// (the integrator's workspace is allocated once).
pub struct CostEvaluator<'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The plant and its LQR solution (`A`, `B`, `Q`, `R`, `P`).
    pub lqr: &'a Lqr<N, NU>,
    /// The measurement `h` of eq. `LTI_NL_h`.
    pub model: &'a H,
    /// ε, `t_f`, α, `w` and the objective.
    pub weights: CostWeights,
    /// Initial state `x0` of eq. `AugStateEq`.
    pub x0: OVector<f64, N>,
    /// Integrator tolerances ([`Tolerances::DEFAULT`] unless set).
    pub tol: Tolerances,
    integrator: Integrator,
    y: Vec<f64>,
    outputs: PhantomData<fn() -> M>,
}

/// Layout of the f64 state: trajectories, then `x_{n+1}`, then the `n×n` Gramian integral,
/// then (objectives other than `trace` only) the `n×n` discounted Gramian `W_α`.
const fn layout(n: usize) -> (usize, usize, usize) {
    let traj = n + 2 * n * n;
    (traj, traj + 1, traj + 1 + n * n)
}

/// Length of the f64 state for `objective`.
const fn state_len(n: usize, objective: Objective) -> usize {
    match objective {
        Objective::Trace => layout(n).2,
        _ => layout(n).2 + n * n,
    }
}

struct AugOde<'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    lqr: &'a Lqr<N, NU>,
    model: &'a H,
    k: &'a GainRows<f64, NU>,
    w: CostWeights,
    outputs: PhantomData<fn() -> M>,
}

impl<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> OdeSystem for AugOde<'_, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    #[inline]
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        let n = self.lqr.n();
        let (traj, cost, end) = layout(n.value());
        let s = Trajectories::<f64, N>::read(n, y, |_, v| v);
        let g = aug_state_eq(self.lqr, self.model, self.k, &self.w, t, &s, |i, v| {
            dy[i] = v
        });
        dy[traj] = g;
        let gram = emp_obs_gram_integrand(self.model, self.w.eps, &s.pert);
        dy[cost..end].copy_from_slice(gram.as_slice());
        if dy.len() > end {
            let wa = discounted_gram_integrand(self.model, &self.w, t, &s.pert);
            dy[end..].copy_from_slice(wa.as_slice());
        }
    }
}

impl<'a, N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>> CostEvaluator<'a, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// An evaluator of `weights` from `x0`, with its integrator workspace sized for the objective.
    pub fn new(
        lqr: &'a Lqr<N, NU>,
        model: &'a H,
        weights: CostWeights,
        x0: OVector<f64, N>,
    ) -> Self {
        let len = state_len(lqr.a.nrows(), weights.objective);
        Self {
            lqr,
            model,
            weights,
            x0,
            tol: Tolerances::DEFAULT,
            integrator: Integrator::new(Scheme::Dop853, len),
            y: vec![0.0; len],
            outputs: PhantomData,
        }
    }

    /// Sixth-order central differences of `J` in every gain, step `h`: the independent check of
    /// the forward-sensitivity gradient (`crates/core/src/sensitivity.rs`). Panics if a stepped
    /// gain leaves the valid range: keep every gain at least `3h` inside it.
    pub fn central_difference_gradient(
        &mut self,
        k: &GainRows<f64, NU>,
        h: f64,
    ) -> Result<GainRows<f64, NU>, OdeError> {
        let mut out = k.clone().map(|r| r * 0.0);
        for j in 0..4 {
            for i in 0..k[0].len() {
                let mut f = |m: f64| -> Result<f64, OdeError> {
                    let mut kk = k.clone();
                    kk[j][i] += m * h;
                    let g =
                        Gains::from_rows(kk).expect("central differences stay inside the gain box");
                    Ok(self.evaluate(&g)?.j)
                };
                let d =
                    45.0 * (f(1.0)? - f(-1.0)?) - 9.0 * (f(2.0)? - f(-2.0)?) + (f(3.0)? - f(-3.0)?);
                out[j][i] = d / (60.0 * h);
            }
        }
        Ok(out)
    }

    /// `J`, the Gramian and the Theorem 1 margin for gain set `gains`.
    pub fn evaluate(&mut self, gains: &Gains<NU>) -> Result<Evaluation<N>, OdeError> {
        self.evaluate_observed(gains.as_array(), |_, _| {})
    }

    /// [`CostEvaluator::evaluate`] for any real gains (see
    /// [`crate::sensitivity::SensitivityEvaluator::evaluate_raw`]), showing `observe` the state
    /// at the start and after every accepted step (the adjoint's checkpoints).
    pub fn evaluate_observed(
        &mut self,
        k: &GainRows<f64, NU>,
        mut observe: impl FnMut(f64, &[f64]),
    ) -> Result<Evaluation<N>, OdeError> {
        let n = self.lqr.n();
        let (traj, cost, total) = layout(n.value());
        let len = state_len(n.value(), self.weights.objective);
        if self.y.len() != len {
            self.integrator = Integrator::new(Scheme::Dop853, len);
            self.y = vec![0.0; len];
        }
        let y = &mut self.y[..];
        y.fill(0.0);
        Trajectories::initial(&self.x0, self.weights.perturbation()).write(|i, v| y[i] = v);
        let mut sys = AugOde {
            lqr: self.lqr,
            model: self.model,
            k,
            w: self.weights,
            outputs: PhantomData,
        };
        let (lqr, model, weights) = (self.lqr, self.model, self.weights);
        let mut margin = MarginMonitor::new();
        let stats = self
            .integrator
            .integrate(&mut sys, 0.0, weights.tf, y, self.tol, |t, y| {
                margin.observe(lqr, model, k, &weights, t, y);
                observe(t, y);
                ControlFlow::Continue(())
            })?;
        let discounted = (len > total).then_some(total..len);
        Ok(Evaluation::from_state(
            n,
            y,
            traj,
            cost..total,
            discounted,
            &weights,
            margin,
            stats,
        ))
    }
}

/// The evaluator for a scenario's system, measurement and `[cost]` settings.
pub fn scenario_evaluator<N: Dim, NU: Dim, M: Dim>(
    s: &crate::scenario::SizedScenario<N, NU, M>,
) -> CostEvaluator<'_, N, NU, M, crate::measurement::Model<N, M>>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    CostEvaluator::new(&s.lqr, &s.model, CostWeights::from(&s.cost), s.x0.clone())
}

// ---------------------------------------------------------------------------------------------
// Observability objectives other than the paper's trace.

pub use crate::choices::Objective;

/// Regularisation `δ = 1e-12·max(1, tr W)` of the non-trace objectives: the eigenvalues enter as
/// `μ_i = max(λ_i + δ, δ)`, so a singular `W` gives a finite `φ` (and gradient) instead of
/// `−∞`/NaN.
pub const REGULARISATION: f64 = 1e-12;

/// Exponent `q` of `min_eig`'s smooth minimum `m_q(μ) = (Σ μ_i^{−q})^{−1/q}`: it equals `λ_min` for
/// a distinct smallest eigenvalue, is never above it nor below `n^{−1/q}·λ_min` (18 % at n = 50),
/// and is smooth where the smallest eigenvalues cross or repeat.
pub const MIN_EIG_POWER: f64 = 20.0;

/// `φ(W)` and its matrix gradient `Φ = ∂φ/∂W` (so `dφ = Σ_ij Φ_ij dW_ij`), for a symmetric `W`.
pub fn objective_phi<N: Dim>(
    objective: Objective,
    w: &OMatrix<f64, N, N>,
) -> (f64, OMatrix<f64, N, N>)
where
    DefaultAllocator: Allocator<N, N> + Allocator<N>,
{
    let sym = (w + w.transpose()) * 0.5;
    let (dn, nn) = (w.shape_generic().0, w.nrows());
    let tr = sym.trace();
    if objective == Objective::Trace {
        return (tr, OMatrix::identity_generic(dn, dn));
    }
    let eig = DMatrix::from_column_slice(nn, nn, sym.as_slice()).symmetric_eigen();
    let delta = REGULARISATION * tr.max(1.0);
    let mu: Vec<f64> = eig
        .eigenvalues
        .iter()
        .map(|l| (l + delta).max(delta))
        .collect();
    let (phi, dfdmu) = log_power_mean(objective, &mu);
    // Φ = Σ_i ∂φ/∂μ_i v_i v_iᵀ, plus ∂φ/∂δ·∂δ/∂tr W·I since δ follows tr W.
    let ddelta = if tr > 1.0 { REGULARISATION } else { 0.0 };
    let mut g = OMatrix::identity_generic(dn, dn) * (ddelta * dfdmu.iter().sum::<f64>());
    for (i, d) in dfdmu.iter().enumerate() {
        let vi = OVector::<f64, N>::from_fn_generic(dn, U1, |r, _| eig.eigenvectors[(r, i)]);
        g.ger(*d, &vi, &vi, 1.0);
    }
    (phi, g)
}

/// `ln M(μ)` for the non-trace objectives, `M` the mean of the (shifted) eigenvalues `μ` that the
/// objective names, and `∂ ln M/∂μ_i`: geometric (`log_det`, `ln M = log det/n`), harmonic
/// (`inv_trace`, `ln M = ln n − ln tr W⁻¹`), and the smooth minimum `m_q` (`min_eig`).
fn log_power_mean(objective: Objective, mu: &[f64]) -> (f64, Vec<f64>) {
    let n = mu.len() as f64;
    match objective {
        Objective::Trace => unreachable!("trace is the paper's, not a log mean"),
        Objective::LogDet => {
            let d = mu.iter().map(|m| 1.0 / (n * m)).collect();
            (mu.iter().map(|m| m.ln()).sum::<f64>() / n, d)
        }
        Objective::InvTrace => {
            let s: f64 = mu.iter().map(|m| 1.0 / m).sum();
            let d = mu.iter().map(|m| 1.0 / (m * m * s)).collect();
            ((n / s).ln(), d)
        }
        Objective::MinEig => {
            // ln m_q = ln μ_min − ln(Σ (μ_min/μ_i)^q)/q, each term ≤ 1: no overflow.
            let lmin = mu.iter().map(|m| m.ln()).fold(f64::INFINITY, f64::min);
            let e: Vec<f64> = mu
                .iter()
                .map(|m| (-MIN_EIG_POWER * (m.ln() - lmin)).exp())
                .collect();
            let s: f64 = e.iter().sum();
            let d = e.iter().zip(mu).map(|(e, m)| e / (s * m)).collect();
            (lmin - s.ln() / MIN_EIG_POWER, d)
        }
    }
}

/// Every measure of a Gramian side by side: what each objective rewards, and the raw ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measures {
    /// `tr W`.
    pub trace: f64,
    /// `λ_min(W)`, unregularised.
    pub min_eig: f64,
    /// `log det(W + δI)`, δ as in [`REGULARISATION`] (finite for a singular `W`).
    pub log_det: f64,
    /// `tr((W + δI)⁻¹)`.
    pub inv_trace: f64,
    /// `λ_max/λ_min`; infinite when singular.
    pub cond: f64,
}

impl Measures {
    /// The measures of `g`.
    pub fn of<N: Dim>(g: &Gramian<N>) -> Self
    where
        DefaultAllocator: Allocator<N, N>,
    {
        let n = g.matrix.nrows();
        let eig = DMatrix::from_column_slice(n, n, g.matrix.as_slice()).symmetric_eigenvalues();
        let delta = REGULARISATION * g.trace.max(1.0);
        let mu = eig.iter().map(|l| (l + delta).max(delta));
        Self {
            trace: g.trace,
            min_eig: g.min_eig,
            log_det: mu.clone().map(f64::ln).sum(),
            inv_trace: mu.map(|m| 1.0 / m).sum(),
            cond: g.cond,
        }
    }
}

/// `e^{−αt}·G(t)`, the integrand of the discounted Gramian `W_α` (generic, so the sensitivity
/// evaluator differentiates it).
#[inline]
pub fn discounted_gram_integrand<T: Real, N: Dim, M: Dim>(
    model: &impl Measurement<N, M>,
    w: &CostWeights,
    t: f64,
    pert: &Perturbed<T, N>,
) -> OMatrix<T, N, N>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    let d = output_differences(model, pert);
    let scale = (-w.alpha * t).exp() / (4.0 * w.eps * w.eps);
    let n = d.shape_generic().0;
    OMatrix::from_fn_generic(n, n, |i, j| {
        let mut s = T::zero();
        for (a, b) in d[i].iter().zip(d[j].iter()) {
            s += *a * *b;
        }
        s * scale
    })
}

/// Every measure of one gain set, for comparing objectives side by side: `J` under each
/// objective, and [`Measures`] of the Gramian `W` and of the discounted `W_α`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectiveReport {
    /// `J` under [`Objective::ALL`], in that order.
    pub j: [f64; 4],
    /// Measures of the undiscounted Gramian `W` (eq. `EmpObsGram`).
    pub gramian: Measures,
    /// Measures of the discounted Gramian `W_α`.
    pub discounted: Measures,
}

impl ObjectiveReport {
    /// `J` under `o`.
    pub fn j_of(&self, o: Objective) -> f64 {
        self.j[Objective::ALL.iter().position(|&p| p == o).unwrap_or(0)]
    }
}

/// [`ObjectiveReport`] of `gains` (four evaluations, one per objective, at `tol`).
pub fn objective_report<N: Dim, NU: Dim, M: Dim, H: Measurement<N, M>>(
    lqr: &Lqr<N, NU>,
    model: &H,
    weights: CostWeights,
    x0: OVector<f64, N>,
    gains: &Gains<NU>,
    tol: Tolerances,
) -> Result<ObjectiveReport, OdeError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let mut j = [0.0; 4];
    let mut gramian = None;
    let mut discounted = None;
    for (slot, o) in j.iter_mut().zip(Objective::ALL) {
        let mut ev = CostEvaluator::new(
            lqr,
            model,
            CostWeights {
                objective: o,
                ..weights
            },
            x0.clone(),
        );
        ev.tol = tol;
        let e = ev.evaluate(gains)?;
        *slot = e.j;
        gramian.get_or_insert(Measures::of(&e.gramian));
        if let Some(d) = &e.discounted {
            discounted.get_or_insert(Measures::of(d));
        }
    }
    Ok(ObjectiveReport {
        j,
        gramian: gramian.expect("four evaluations"),
        discounted: discounted.expect("three non-trace evaluations"),
    })
}
