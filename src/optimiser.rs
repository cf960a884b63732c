//! Gain synthesis: minimise `J(k1…k4)` (eq. `ModCost`) over the `[optimiser]` box with the
//! exact forward-sensitivity gradient of [`crate::sensitivity`] (the paper's "recursive
//! gradient-based algorithm", §4 Optimization Algorithm).
//!
//! Problem and solver are separate, in the spirit of the argmin crate: a [`Problem`] is a
//! smooth function with its gradient; a [`Solver`] minimises any problem over a box. Two
//! solvers are provided:
//! - [`ProjectedGradient`]: steepest descent projected onto the box, with an Armijo
//!   backtracking search along the projection arc `x(s) = Π(x − s∇f)` and Barzilai–Borwein
//!   trial steps;
//! - [`ProjectedBfgs`]: a projected quasi-Newton method (Bertsekas' projected Newton with an
//!   ε-active set): variables at a bound whose gradient pushes outward are held, the rest take
//!   a damped-BFGS Newton step, and the same arc search keeps every iterate in the box.
//!   (L-BFGS-B proper is not in argmin; with at most a dozen variables a dense BFGS matrix is
//!   cheaper than the limited-memory machinery.)
//!
//! [`optimise_gains`] wraps them for the gains: box-normalised coordinates, multi-start with
//! symmetry-breaking perturbed starts, the paper's rule after Theorem 1 (halve `w` while
//! `l1 − w·l2` goes negative at the result) and a finite-difference Hessian of the exact
//! gradient to tell a minimum from a saddle (the paper's closing remark of §4).

use std::fmt;

use nalgebra::{DMatrix, DVector};

use crate::cost::{CostEvaluator, CostWeights, Evaluation};
use crate::gains::{GAIN_NAMES, Gains};
use crate::measurement::Measurement;
use crate::ode::{OdeError, Tolerances};
use crate::scenario::{OptimiserSettings, SizedScenario};
use crate::sensitivity::SensitivityEvaluator;
use crate::system::Lqr;

// ---------------------------------------------------------------------------------------------
// Problem / solver interface.

/// A smooth objective `f: Rᵈ → R` with its gradient.
pub trait Problem {
    type Error: fmt::Display;
    fn dim(&self) -> usize;
    /// `f(x)`, writing `∇f(x)` into `grad` (`grad.len() == dim()`).
    fn cost_gradient(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, Self::Error>;
}

/// The box `lo ≤ x ≤ hi` (`lo_i == hi_i` fixes variable `i`).
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
}

impl Bounds {
    pub fn unit(dim: usize) -> Self {
        Self {
            lo: vec![0.0; dim],
            hi: vec![1.0; dim],
        }
    }

    pub fn project(&self, x: &mut [f64]) {
        for ((v, lo), hi) in x.iter_mut().zip(&self.lo).zip(&self.hi) {
            *v = v.clamp(*lo, *hi);
        }
    }

    /// `‖Π(x − g) − x‖∞`, zero exactly at a first-order (KKT) point of the box problem.
    pub fn projected_gradient_norm(&self, x: &[f64], g: &[f64]) -> f64 {
        let mut m = 0.0f64;
        for i in 0..x.len() {
            let step = (x[i] - g[i]).clamp(self.lo[i], self.hi[i]) - x[i];
            m = m.max(step.abs());
        }
        m
    }
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    pub max_iterations: usize,
    /// Stop when `‖Π(x − ∇f) − x‖∞ ≤ gtol·max(1, |f|)`.
    pub gtol: f64,
    /// Stop when `f` decreased by less than `ftol·max(1, |f|)` in three consecutive iterations.
    pub ftol: f64,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
    /// Backtracking halvings before the line search gives up.
    pub max_backtracks: usize,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            gtol: 1e-7,
            ftol: 1e-11,
            armijo: 1e-4,
            max_backtracks: 30,
        }
    }
}

/// Why a solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// The projected gradient met `gtol`.
    Gradient,
    /// `f` stopped decreasing (`ftol`).
    NoProgress,
    /// No step along the arc gave sufficient decrease (`f` is flat at the noise level).
    LineSearch,
    MaxIterations,
}

impl Termination {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Gradient => "projected gradient below tolerance",
            Self::NoProgress => "no further decrease",
            Self::LineSearch => "line search found no decrease",
            Self::MaxIterations => "iteration limit",
        }
    }
}

/// One solver iteration, for progress display.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Iterate {
    pub iteration: usize,
    pub f: f64,
    pub projected_gradient: f64,
}

/// A solver's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum {
    pub x: Vec<f64>,
    pub f: f64,
    pub grad: Vec<f64>,
    pub iterations: usize,
    /// Objective-and-gradient evaluations, including rejected line-search trials.
    pub evaluations: usize,
    pub projected_gradient: f64,
    pub termination: Termination,
}

/// A bound-constrained minimiser.
pub trait Solver {
    fn name(&self) -> &'static str;
    /// Minimises `p` over `bounds` from `x0` (projected into the box first). An evaluation error
    /// at a trial point counts as an infinite cost (the step is shortened); only an error at
    /// the start is returned.
    fn minimise<Pb: Problem>(
        &self,
        p: &mut Pb,
        bounds: &Bounds,
        x0: &[f64],
        opts: &Options,
        progress: &mut dyn FnMut(&Iterate),
    ) -> Result<Minimum, Pb::Error>;
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// Shared state of both solvers: the iterate, the arc search and the stopping tests.
struct Search<'a, Pb: Problem> {
    p: &'a mut Pb,
    bounds: &'a Bounds,
    opts: &'a Options,
    x: Vec<f64>,
    f: f64,
    g: Vec<f64>,
    evaluations: usize,
    stalls: usize,
    trial_x: Vec<f64>,
    trial_g: Vec<f64>,
}

/// An accepted arc step: `s = x_new − x_old`, `y = g_new − g_old`.
struct Step {
    s: Vec<f64>,
    y: Vec<f64>,
    scale: f64,
}

impl<'a, Pb: Problem> Search<'a, Pb> {
    fn start(
        p: &'a mut Pb,
        bounds: &'a Bounds,
        x0: &[f64],
        opts: &'a Options,
    ) -> Result<Self, Pb::Error> {
        let d = p.dim();
        let mut x = x0.to_vec();
        bounds.project(&mut x);
        let mut g = vec![0.0; d];
        let f = p.cost_gradient(&x, &mut g)?;
        Ok(Self {
            p,
            bounds,
            opts,
            x,
            f,
            g,
            evaluations: 1,
            stalls: 0,
            trial_x: vec![0.0; d],
            trial_g: vec![0.0; d],
        })
    }

    fn pg(&self) -> f64 {
        self.bounds.projected_gradient_norm(&self.x, &self.g)
    }

    fn converged(&self) -> bool {
        self.pg() <= self.opts.gtol * self.f.abs().max(1.0)
    }

    /// Armijo backtracking along `x(s) = Π(x + s·d)` from `s = s0`:
    /// accept the first `s` with `f(x(s)) ≤ f + c·∇fᵀ(x(s) − x)` and `∇fᵀ(x(s) − x) < 0`.
    fn arc_search(&mut self, d: &[f64], s0: f64) -> Option<Step> {
        let mut s = s0;
        for _ in 0..=self.opts.max_backtracks {
            for ((t, x), di) in self.trial_x.iter_mut().zip(&self.x).zip(d) {
                *t = x + s * di;
            }
            self.bounds.project(&mut self.trial_x);
            let slope: f64 = (0..d.len())
                .map(|i| self.g[i] * (self.trial_x[i] - self.x[i]))
                .sum();
            if slope >= 0.0 {
                // Not a descent step (or no move at all): shortening cannot help a projected
                // direction that is not descent, so let the caller fall back.
                if self.trial_x == self.x {
                    return None;
                }
                s *= 0.5;
                continue;
            }
            self.evaluations += 1;
            let ft = self.p.cost_gradient(&self.trial_x, &mut self.trial_g);
            if let Ok(ft) = ft
                && ft.is_finite()
                && ft <= self.f + self.opts.armijo * slope
            {
                let step = Step {
                    s: (0..d.len()).map(|i| self.trial_x[i] - self.x[i]).collect(),
                    y: (0..d.len()).map(|i| self.trial_g[i] - self.g[i]).collect(),
                    scale: s,
                };
                let decrease = self.f - ft;
                self.stalls = if decrease < self.opts.ftol * ft.abs().max(1.0) {
                    self.stalls + 1
                } else {
                    0
                };
                self.x.copy_from_slice(&self.trial_x);
                self.g.copy_from_slice(&self.trial_g);
                self.f = ft;
                return Some(step);
            }
            s *= 0.5;
        }
        None
    }

    /// `−∇f`, and a first trial step along it that is a unit move in the box's normalised
    /// scale.
    fn steepest(&self) -> (Vec<f64>, f64) {
        let gmax = max_abs(&self.g);
        let s0 = if gmax > 0.0 { 0.1 / gmax } else { 1.0 };
        (self.g.iter().map(|v| -v).collect(), s0)
    }

    /// Reports iteration `it` after an accepted step; whether progress has stalled.
    fn report(&self, it: usize, progress: &mut dyn FnMut(&Iterate)) -> bool {
        progress(&Iterate {
            iteration: it + 1,
            f: self.f,
            projected_gradient: self.pg(),
        });
        self.stalls >= 3
    }

    /// The result once every iteration has been used.
    fn out_of_iterations(self) -> Minimum {
        let t = if self.converged() {
            Termination::Gradient
        } else {
            Termination::MaxIterations
        };
        let n = self.opts.max_iterations;
        self.finish(n, t)
    }

    fn finish(self, iterations: usize, termination: Termination) -> Minimum {
        let projected_gradient = self.pg();
        Minimum {
            x: self.x,
            f: self.f,
            grad: self.g,
            iterations,
            evaluations: self.evaluations,
            projected_gradient,
            termination,
        }
    }
}

/// Projected steepest descent with an Armijo search along the projection arc.
#[derive(Debug, Clone, Copy, Default)]
pub struct ProjectedGradient;

impl Solver for ProjectedGradient {
    fn name(&self) -> &'static str {
        "projected-gradient"
    }

    fn minimise<Pb: Problem>(
        &self,
        p: &mut Pb,
        bounds: &Bounds,
        x0: &[f64],
        opts: &Options,
        progress: &mut dyn FnMut(&Iterate),
    ) -> Result<Minimum, Pb::Error> {
        let mut st = Search::start(p, bounds, x0, opts)?;
        let mut s0 = st.steepest().1;
        for it in 0..opts.max_iterations {
            if st.converged() {
                return Ok(st.finish(it, Termination::Gradient));
            }
            let (d, _) = st.steepest();
            let Some(step) = st.arc_search(&d, s0) else {
                return Ok(st.finish(it, Termination::LineSearch));
            };
            if st.report(it, progress) {
                return Ok(st.finish(it + 1, Termination::NoProgress));
            }
            // Barzilai–Borwein: sᵀs / sᵀy, a curvature-scaled trial step for the next search.
            let ss: f64 = step.s.iter().map(|v| v * v).sum();
            let sy: f64 = step.s.iter().zip(&step.y).map(|(a, b)| a * b).sum();
            s0 = if sy > 0.0 {
                (ss / sy).clamp(1e-10, 1e10)
            } else {
                (step.scale * 2.0).min(1e10)
            };
        }
        Ok(st.out_of_iterations())
    }
}

/// Projected BFGS with an ε-active set (Bertsekas, "Projected Newton methods for optimization
/// problems with simple constraints", SIAM J. Control Optim. 20, 1982), damped BFGS updates
/// (Powell) so the Hessian model stays positive definite.
#[derive(Debug, Clone, Copy, Default)]
pub struct ProjectedBfgs;

impl ProjectedBfgs {
    /// Variables held this iteration: within `eps` of a bound with the gradient pushing out.
    fn active(bounds: &Bounds, x: &[f64], g: &[f64], eps: f64) -> Vec<bool> {
        (0..x.len())
            .map(|i| {
                bounds.lo[i] == bounds.hi[i]
                    || (x[i] <= bounds.lo[i] + eps && g[i] > 0.0)
                    || (x[i] >= bounds.hi[i] - eps && g[i] < 0.0)
            })
            .collect()
    }

    /// `d_F = −B_FF⁻¹ g_F` on the free set, `d_A = −g_A` on the held set (which the projection
    /// turns into "stay on the bound"). `None` if `B_FF` is not positive definite.
    fn direction(b: &DMatrix<f64>, g: &[f64], active: &[bool]) -> Option<Vec<f64>> {
        let free: Vec<usize> = (0..g.len()).filter(|&i| !active[i]).collect();
        let mut d: Vec<f64> = g.iter().map(|v| -v).collect();
        if free.is_empty() {
            return Some(d);
        }
        let bff = DMatrix::from_fn(free.len(), free.len(), |r, c| b[(free[r], free[c])]);
        let gf = DVector::from_iterator(free.len(), free.iter().map(|&i| -g[i]));
        let sol = bff.cholesky()?.solve(&gf);
        for (r, &i) in free.iter().enumerate() {
            d[i] = sol[r];
        }
        Some(d)
    }

    /// Powell-damped BFGS update of the Hessian model `b`.
    fn update(b: &mut DMatrix<f64>, step: &Step, first: bool) {
        let s = DVector::from_column_slice(&step.s);
        let y = DVector::from_column_slice(&step.y);
        let sy = s.dot(&y);
        if first && sy > 0.0 {
            // Shanno–Phua scaling of the initial model to the observed curvature.
            *b = DMatrix::identity(s.len(), s.len()) * (y.dot(&y) / sy);
        }
        let bs = &*b * &s;
        let sbs = s.dot(&bs);
        // Also refuses NaN: no update from a step without usable curvature.
        if sbs.is_nan() || sbs <= 0.0 {
            return;
        }
        let r = if sy >= 0.2 * sbs {
            y
        } else {
            let theta = 0.8 * sbs / (sbs - sy);
            &y * theta + &bs * (1.0 - theta)
        };
        let sr = s.dot(&r);
        if sr.is_nan() || sr <= 0.0 {
            return;
        }
        *b -= &bs * bs.transpose() / sbs;
        *b += &r * r.transpose() / sr;
    }
}

impl Solver for ProjectedBfgs {
    fn name(&self) -> &'static str {
        "projected-bfgs"
    }

    fn minimise<Pb: Problem>(
        &self,
        p: &mut Pb,
        bounds: &Bounds,
        x0: &[f64],
        opts: &Options,
        progress: &mut dyn FnMut(&Iterate),
    ) -> Result<Minimum, Pb::Error> {
        let dim = p.dim();
        let mut st = Search::start(p, bounds, x0, opts)?;
        // Initial model: a steepest-descent step that moves at most a tenth of the box.
        let unit_model = |g: &[f64]| {
            let gmax = max_abs(g);
            DMatrix::<f64>::identity(dim, dim) * if gmax > 0.0 { gmax / 0.1 } else { 1.0 }
        };
        let mut b = unit_model(&st.g);
        let mut first = true;
        for it in 0..opts.max_iterations {
            if st.converged() {
                return Ok(st.finish(it, Termination::Gradient));
            }
            let eps = st.pg().min(1e-3);
            let active = Self::active(bounds, &st.x, &st.g, eps);
            let step = match Self::direction(&b, &st.g, &active) {
                Some(d) => st.arc_search(&d, 1.0),
                None => None,
            };
            let step = match step {
                Some(s) => s,
                None => {
                    // Model gone bad: restart from scaled steepest descent.
                    b = unit_model(&st.g);
                    first = true;
                    let (d, s0) = st.steepest();
                    match st.arc_search(&d, s0) {
                        Some(s) => s,
                        None => return Ok(st.finish(it, Termination::LineSearch)),
                    }
                }
            };
            Self::update(&mut b, &step, first);
            first = false;
            if st.report(it, progress) {
                return Ok(st.finish(it + 1, Termination::NoProgress));
            }
        }
        Ok(st.out_of_iterations())
    }
}

// ---------------------------------------------------------------------------------------------
// The gain problem.

/// `J` as a function of box-normalised gains `z ∈ [0, 1]^{4P}`, `k = lo + z·(hi − lo)` (index
/// `j·P + i` is `k_{j+1,i}`). Normalising makes the four gains, whose ranges differ by a factor
/// of 20, equally scaled for the solvers.
pub struct GainProblem<'a, const N: usize, const NU: usize, const M: usize, H> {
    pub sens: SensitivityEvaluator<'a, N, NU, M, H>,
    pub bounds: [[f64; 2]; 4],
    /// The last evaluation, for the caller's monitors.
    pub last: Option<crate::sensitivity::Gradient<N, NU>>,
}

impl<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>>
    GainProblem<'_, N, NU, M, H>
{
    fn width(&self, j: usize) -> f64 {
        self.bounds[j][1] - self.bounds[j][0]
    }

    pub fn to_gains(&self, z: &[f64]) -> [[f64; NU]; 4] {
        std::array::from_fn(|j| {
            std::array::from_fn(|i| self.bounds[j][0] + z[j * NU + i] * self.width(j))
        })
    }

    pub fn to_unit(&self, k: &[[f64; NU]; 4]) -> Vec<f64> {
        let mut z = vec![0.0; 4 * NU];
        for j in 0..4 {
            for i in 0..NU {
                let w = self.width(j);
                z[j * NU + i] = if w > 0.0 {
                    (k[j][i] - self.bounds[j][0]) / w
                } else {
                    0.0
                };
            }
        }
        z
    }

    /// Bounds in normalised coordinates: `[0, 1]`, or `[0, 0]` for a gain whose box is a point.
    pub fn unit_bounds(&self) -> Bounds {
        let mut b = Bounds::unit(4 * NU);
        for j in 0..4 {
            if self.width(j) == 0.0 {
                for i in 0..NU {
                    b.hi[j * NU + i] = 0.0;
                }
            }
        }
        b
    }
}

impl<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>> Problem
    for GainProblem<'_, N, NU, M, H>
{
    type Error = OdeError;
    fn dim(&self) -> usize {
        4 * NU
    }
    fn cost_gradient(&mut self, z: &[f64], grad: &mut [f64]) -> Result<f64, OdeError> {
        let k = self.to_gains(z);
        let r = self.sens.evaluate_raw(&k)?;
        for j in 0..4 {
            for i in 0..NU {
                grad[j * NU + i] = r.dj_dk[j][i] * self.width(j);
            }
        }
        self.last = Some(r);
        Ok(r.j())
    }
}

/// Which solver [`optimise_gains`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    ProjectedGradient,
    #[default]
    ProjectedBfgs,
}

impl Method {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "projected-gradient" | "pg" => Some(Self::ProjectedGradient),
            "projected-bfgs" | "bfgs" => Some(Self::ProjectedBfgs),
            _ => None,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Self::ProjectedGradient => "projected-gradient",
            Self::ProjectedBfgs => "projected-bfgs",
        }
    }
}

/// Settings of one [`optimise_gains`] run beyond the scenario's `[optimiser]` table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthesisOptions {
    pub method: Method,
    pub solver: Options,
    pub tol: Tolerances,
    /// Seed of the perturbed starts (deterministic).
    pub seed: u64,
    /// Times `w` may be halved while Theorem 1's margin is negative at the result.
    pub max_weight_halvings: usize,
    /// Relative step of the finite-difference Hessian (times each gain's box width).
    pub hessian_step: f64,
}

impl Default for SynthesisOptions {
    fn default() -> Self {
        Self {
            method: Method::ProjectedBfgs,
            solver: Options::default(),
            tol: Tolerances::DEFAULT,
            seed: 0x0b5e_4ab1_e5ee_d500,
            max_weight_halvings: 8,
            hessian_step: 1e-4,
        }
    }
}

/// Progress of [`optimise_gains`], for a progress bar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Which weight round (0 until `w` is first lowered).
    pub round: usize,
    pub w: f64,
    /// Start `start` of `starts` (0-based).
    pub start: usize,
    pub starts: usize,
    pub iteration: usize,
    pub max_iterations: usize,
    pub f: f64,
    pub best: f64,
}

/// What the Hessian says about the result (on the free gains).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Curvature {
    /// Positive definite on the free gains: a strict local minimum.
    Minimum,
    /// A negative eigenvalue: a saddle (or maximum) along the free gains.
    Saddle,
    /// Smallest eigenvalue zero to the finite-difference accuracy: a flat direction.
    Flat,
    /// Every gain held at a bound: the first-order conditions decide alone.
    Vertex,
}

impl Curvature {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Minimum => "minimum",
            Self::Saddle => "saddle",
            Self::Flat => "flat",
            Self::Vertex => "vertex",
        }
    }
}

/// Central differences of the exact gradient at the result, on the free gains.
#[derive(Debug, Clone, PartialEq)]
pub struct Hessian {
    /// `(j, i)` of each free gain (`k_{j+1}` of input `i`), in matrix order.
    pub free: Vec<(usize, usize)>,
    /// `k2…k4` of inputs with `k1 = 0`: `S_ii ≡ 0`, so `J` does not depend on them at all and
    /// they are left out (they would only add exact zero eigenvalues).
    pub inert: Vec<(usize, usize)>,
    /// In gain units (not normalised).
    pub matrix: DMatrix<f64>,
    pub min_eig: f64,
    pub max_eig: f64,
    pub curvature: Curvature,
}

/// One start's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct StartOutcome {
    pub start: Vec<f64>,
    pub j: f64,
    pub iterations: usize,
    pub termination: Termination,
}

/// The synthesised gains and everything the CLI reports.
#[derive(Debug, Clone, PartialEq)]
pub struct Synthesis<const N: usize, const NU: usize> {
    pub gains: Gains<NU>,
    /// Evaluation of `gains` at the final weights.
    pub optimum: Evaluation<N>,
    pub gradient: [[f64; NU]; 4],
    /// Pure LQR (`k1 = 0`) at the final weights: `J_lqr` and its Gramian.
    pub lqr: Evaluation<N>,
    /// The final `w` and `α` (after the Theorem 1 rule).
    pub weights: CostWeights,
    pub weight_halvings: usize,
    /// Theorem 1 holds at the result (`l1 − w·l2 > 0` on the horizon).
    pub theorem1_ok: bool,
    pub method: Method,
    /// Solver iterations and gradient evaluations, summed over starts and rounds.
    pub iterations: usize,
    pub evaluations: usize,
    /// Starts of the last round.
    pub starts: Vec<StartOutcome>,
    pub projected_gradient: f64,
    pub termination: Termination,
    pub hessian: Hessian,
}

/// Why gain synthesis failed.
#[derive(Debug, thiserror::Error)]
pub enum SynthesisError {
    #[error("integration failed at the {what}: {source}")]
    Integration {
        what: &'static str,
        #[source]
        source: OdeError,
    },
    #[error("{0}")]
    Gains(#[from] crate::gains::GainError),
    #[error("optimiser.{name}_bounds = [{lo}, {hi}]: the start {value} lies outside")]
    StartOutside {
        name: &'static str,
        lo: f64,
        hi: f64,
        value: f64,
    },
}

/// The start and `restarts` perturbed copies, in normalised coordinates. Each perturbed start
/// is halfway between the given start and a uniform point of the box, drawn independently for
/// every input (so no two inputs share gains: identical gains keep `holonomic` on the
/// unobservable ray), with `k1` at least a tenth of its range (at `k1 = 0` the gradient in
/// `k2…k4` vanishes).
pub fn starts(start: &[f64], restarts: usize, p: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = crate::rng::SplitMix64(seed);
    let mut out = vec![start.to_vec()];
    for _ in 0..restarts {
        let mut z: Vec<f64> = start
            .iter()
            .map(|s| 0.5 * s + 0.5 * rng.next_f64())
            .collect();
        for v in z.iter_mut().take(p) {
            *v = v.max(0.1);
        }
        out.push(z);
    }
    out
}

/// Minimises `J` over the box of `settings` from its start and `settings.restarts` perturbed
/// starts; then, while Theorem 1's margin `l1 − w·l2` is negative at the best result, halves `w`
/// and continues from that result (the paper's rule after Theorem 1). Reports the Hessian of
/// the result and `J_lqr` at the final weights.
#[allow(clippy::too_many_arguments)]
pub fn optimise_gains<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>>(
    lqr: &Lqr<N, NU>,
    model: &H,
    weights: CostWeights,
    x0: nalgebra::SVector<f64, N>,
    settings: &OptimiserSettings,
    opts: &SynthesisOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Synthesis<N, NU>, SynthesisError> {
    let start = Gains::<NU>::from_table(&settings.start)?;
    for ((name, [lo, hi]), row) in GAIN_NAMES.iter().zip(settings.bounds).zip(start.as_array()) {
        for &v in row {
            if !(lo..=hi).contains(&v) {
                return Err(SynthesisError::StartOutside {
                    name,
                    lo,
                    hi,
                    value: v,
                });
            }
        }
    }
    let mut sens = SensitivityEvaluator::new(lqr, model, weights, x0);
    sens.tol = opts.tol;
    let mut problem = GainProblem {
        sens,
        bounds: settings.bounds,
        last: None,
    };
    let bounds = problem.unit_bounds();
    let solver_opts = Options {
        max_iterations: settings.max_iterations,
        ..opts.solver
    };
    let mut candidates = starts(
        &problem.to_unit(start.as_array()),
        settings.restarts,
        NU,
        opts.seed,
    );
    let mut iterations = 0;
    let mut evaluations = 0;
    let mut halvings = 0;
    let integration = |what| move |source| SynthesisError::Integration { what, source };
    loop {
        let w = problem.sens.weights.w;
        let mut best: Option<Minimum> = None;
        let mut outcomes = Vec::with_capacity(candidates.len());
        let n_starts = candidates.len();
        for (si, z0) in candidates.iter().enumerate() {
            let best_f = best.as_ref().map_or(f64::INFINITY, |b| b.f);
            let mut report = |it: &Iterate| {
                progress(&Progress {
                    round: halvings,
                    w,
                    start: si,
                    starts: n_starts,
                    iteration: it.iteration,
                    max_iterations: solver_opts.max_iterations,
                    f: it.f,
                    best: best_f.min(it.f),
                })
            };
            let m = match opts.method {
                Method::ProjectedGradient => {
                    ProjectedGradient.minimise(&mut problem, &bounds, z0, &solver_opts, &mut report)
                }
                Method::ProjectedBfgs => {
                    ProjectedBfgs.minimise(&mut problem, &bounds, z0, &solver_opts, &mut report)
                }
            };
            // A start whose own trajectory cannot be integrated is skipped, not fatal.
            let Ok(m) = m else { continue };
            iterations += m.iterations;
            evaluations += m.evaluations;
            outcomes.push(StartOutcome {
                start: problem.to_gains(z0).iter().flatten().copied().collect(),
                j: m.f,
                iterations: m.iterations,
                termination: m.termination,
            });
            if best.as_ref().is_none_or(|b| m.f < b.f) {
                best = Some(m);
            }
        }
        let best = match best {
            Some(b) => b,
            None => {
                let source = problem
                    .cost_gradient(&candidates[0], &mut vec![0.0; 4 * NU])
                    .err()
                    .unwrap_or(OdeError::NonFinite { t: 0.0 });
                return Err(SynthesisError::Integration {
                    what: "every start",
                    source,
                });
            }
        };
        let k = problem.to_gains(&best.x);
        let at = problem
            .sens
            .evaluate_raw(&k)
            .map_err(integration("result"))?;
        let violated = at.evaluation.theorem1_violated();
        if violated && halvings < opts.max_weight_halvings {
            problem.sens.weights.w *= 0.5;
            halvings += 1;
            candidates = vec![best.x.clone()];
            continue;
        }
        let gains = Gains::new(k)?;
        let weights = problem.sens.weights;
        let hessian = hessian(
            &mut problem.sens,
            &k,
            &at.dj_dk,
            &settings.bounds,
            &best,
            opts.hessian_step,
        )
        .map_err(integration("Hessian"))?;
        let mut lqr_eval = CostEvaluator::new(lqr, model, weights, x0);
        lqr_eval.tol = opts.tol;
        let lqr_result = lqr_eval
            .evaluate(&Gains::LQR)
            .map_err(integration("LQR gains"))?;
        return Ok(Synthesis {
            gains,
            optimum: at.evaluation,
            gradient: at.dj_dk,
            lqr: lqr_result,
            weights,
            weight_halvings: halvings,
            theorem1_ok: !violated,
            method: opts.method,
            iterations,
            evaluations,
            starts: outcomes,
            projected_gradient: best.projected_gradient,
            termination: best.termination,
            hessian,
        });
    }
}

/// [`optimise_gains`] for a scenario's system, measurement, `[cost]` and `[optimiser]` tables.
pub fn optimise_scenario<const N: usize, const NU: usize, const M: usize>(
    s: &SizedScenario<N, NU, M>,
    opts: &SynthesisOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Synthesis<N, NU>, SynthesisError> {
    optimise_gains(
        &s.lqr,
        &s.model,
        CostWeights::from(&s.cost),
        s.x0,
        &s.optimiser,
        opts,
        progress,
    )
}

/// Central differences of the exact gradient on the free gains: those not held at a bound by an
/// outward gradient. Steps may leave the box (the formulas are smooth across it).
fn hessian<const N: usize, const NU: usize, const M: usize, H: Measurement<N, M>>(
    sens: &mut SensitivityEvaluator<'_, N, NU, M, H>,
    k: &[[f64; NU]; 4],
    grad: &[[f64; NU]; 4],
    bounds: &[[f64; 2]; 4],
    m: &Minimum,
    rel_step: f64,
) -> Result<Hessian, OdeError> {
    let mut free = Vec::new();
    let mut inert = Vec::new();
    for j in 0..4 {
        let [lo, hi] = bounds[j];
        let width = hi - lo;
        for i in 0..NU {
            let v = k[j][i];
            let g = grad[j][i];
            let tol = 1e-9 * width.max(1.0);
            let held = width == 0.0
                || (v <= lo + tol && g * width > m.projected_gradient.max(1e-9))
                || (v >= hi - tol && -g * width > m.projected_gradient.max(1e-9));
            if j > 0 && k[0][i] == 0.0 {
                inert.push((j, i));
            } else if !held {
                free.push((j, i));
            }
        }
    }
    let nf = free.len();
    let mut h = DMatrix::zeros(nf, nf);
    for (c, &(j, i)) in free.iter().enumerate() {
        let step = rel_step * (bounds[j][1] - bounds[j][0]).max(1e-3);
        let mut kp = *k;
        kp[j][i] += step;
        let gp = sens.evaluate_raw(&kp)?.dj_dk;
        let mut km = *k;
        km[j][i] -= step;
        let gm = sens.evaluate_raw(&km)?.dj_dk;
        for (r, &(jr, ir)) in free.iter().enumerate() {
            h[(r, c)] = (gp[jr][ir] - gm[jr][ir]) / (2.0 * step);
        }
    }
    let h = (&h + h.transpose()) * 0.5;
    let (min_eig, max_eig, curvature) = if nf == 0 {
        (f64::NAN, f64::NAN, Curvature::Vertex)
    } else {
        let eig = h.clone().symmetric_eigenvalues();
        let (lo, hi) = (eig.min(), eig.max());
        let tol = 1e-6 * lo.abs().max(hi.abs());
        let c = if lo > tol {
            Curvature::Minimum
        } else if lo < -tol {
            Curvature::Saddle
        } else {
            Curvature::Flat
        };
        (lo, hi, c)
    };
    Ok(Hessian {
        free,
        inert,
        matrix: h,
        min_eig,
        max_eig,
        curvature,
    })
}
