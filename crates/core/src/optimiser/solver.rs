//! A generic bound-constrained minimiser, with problem and solver kept apart in the manner of
//! the argmin crate: a [`Problem`] is a smooth function with its gradient; a [`Solver`]
//! minimises any problem over a box ([`Bounds`]). Nothing here knows about gains or the paper.
//! Two solvers are provided:
//! - [`ProjectedGradient`]: steepest descent projected onto the box, with an Armijo
//!   backtracking search along the projection arc `x(s) = Π(x − s∇f)` and Barzilai–Borwein
//!   trial steps;
//! - [`ProjectedBfgs`]: a projected quasi-Newton method (Bertsekas' projected Newton with an
//!   ε-active set): variables at a bound whose gradient pushes outward are held, the rest take
//!   a damped-BFGS Newton step, and the same arc search keeps every iterate in the box. The
//!   BFGS matrix is dense rather than limited-memory as in L-BFGS-B: the problems here have at
//!   most a dozen variables, where a dense matrix is both cheaper and simpler.
//!
//! Both share one `Search` state (the iterate, the arc search and the stopping tests) and
//! return a [`Minimum`].

use std::fmt;

use nalgebra::{DMatrix, DVector};

/// A smooth objective `f: Rᵈ → R` with its gradient.
pub trait Problem {
    /// Why an evaluation failed.
    type Error: fmt::Display;
    /// The number of variables `d`.
    fn dim(&self) -> usize;
    /// `f(x)`, writing `∇f(x)` into `grad` (`grad.len() == dim()`).
    fn cost_gradient(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, Self::Error>;
    /// `f(x)` at a trial point the search may reject; if it keeps it, it calls
    /// [`Problem::gradient`] at the same `x` before anything else. Override both where `f`
    /// alone costs less than `f` with `∇f` (an adjoint gradient); by default this is
    /// [`Problem::cost_gradient`] and `gradient` has nothing left to do.
    fn cost(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, Self::Error> {
        self.cost_gradient(x, grad)
    }
    /// `∇f(x)` into `grad` at the `x` of the last [`Problem::cost`], which wrote `grad` last.
    fn gradient(&mut self, x: &[f64], grad: &mut [f64]) -> Result<(), Self::Error> {
        let _ = (x, grad);
        Ok(())
    }
}

/// The box `lo ≤ x ≤ hi` (`lo_i == hi_i` fixes variable `i`).
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    /// Lower bound of each variable.
    pub lo: Vec<f64>,
    /// Upper bound of each variable.
    pub hi: Vec<f64>,
}

impl Bounds {
    /// The unit box `[0, 1]^dim`.
    pub fn unit(dim: usize) -> Self {
        Self {
            lo: vec![0.0; dim],
            hi: vec![1.0; dim],
        }
    }

    /// Clamps `x` into the box, in place (the projection `Π`).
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
    /// Most iterations of one search.
    pub max_iterations: usize,
    /// Stop when `‖Π(x − ∇f) − x‖∞ ≤ gtol·max(1, |f|)`.
    pub gtol: f64,
    /// Stop when `f` decreased by less than `ftol·max(1, |f|)` in three consecutive iterations.
    pub ftol: f64,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
    /// Backtracking halvings before the line search gives up.
    pub max_backtracks: usize,
    /// Stop at the best point so far after the first iteration that ends past this instant
    /// (so a search overruns it by at most one iteration).
    pub deadline: Option<std::time::Instant>,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            gtol: 1e-7,
            ftol: 1e-11,
            armijo: 1e-4,
            max_backtracks: 30,
            deadline: None,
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
    /// [`Options::max_iterations`] reached.
    MaxIterations,
    /// [`Options::deadline`] passed: the best point so far, cut short.
    Deadline,
}

impl Termination {
    /// A phrase for reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Gradient => "projected gradient below tolerance",
            Self::NoProgress => "no further decrease",
            Self::LineSearch => "line search found no decrease",
            Self::MaxIterations => "iteration limit",
            Self::Deadline => "cut short at its deadline",
        }
    }
}

/// One solver iteration, for progress display.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Iterate {
    /// The iteration's number (1-based).
    pub iteration: usize,
    /// `f` at the iterate.
    pub f: f64,
    /// `‖Π(x − ∇f) − x‖∞` at the iterate.
    pub projected_gradient: f64,
}

/// A solver's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum {
    /// The best point found.
    pub x: Vec<f64>,
    /// `f(x)`.
    pub f: f64,
    /// `∇f(x)`.
    pub grad: Vec<f64>,
    /// Iterations run.
    pub iterations: usize,
    /// Objective-and-gradient evaluations, including rejected line-search trials.
    pub evaluations: usize,
    /// `‖Π(x − ∇f) − x‖∞` at `x`.
    pub projected_gradient: f64,
    /// Why the search stopped.
    pub termination: Termination,
}

/// A bound-constrained minimiser.
pub trait Solver {
    /// The solver's name in reports.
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
            let ft = self.p.cost(&self.trial_x, &mut self.trial_g);
            if let Ok(ft) = ft
                && ft.is_finite()
                && ft <= self.f + self.opts.armijo * slope
                && self.p.gradient(&self.trial_x, &mut self.trial_g).is_ok()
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

    /// Reports iteration `it` after an accepted step; why to stop now, if progress has stalled
    /// or the deadline has passed.
    fn report(&self, it: usize, progress: &mut dyn FnMut(&Iterate)) -> Option<Termination> {
        progress(&Iterate {
            iteration: it + 1,
            f: self.f,
            projected_gradient: self.pg(),
        });
        if self.stalls >= 3 {
            Some(Termination::NoProgress)
        } else if self
            .opts
            .deadline
            .is_some_and(|d| std::time::Instant::now() >= d)
        {
            Some(Termination::Deadline)
        } else {
            None
        }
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
            if let Some(t) = st.report(it, progress) {
                return Ok(st.finish(it + 1, t));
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
            if let Some(t) = st.report(it, progress) {
                return Ok(st.finish(it + 1, t));
            }
        }
        Ok(st.out_of_iterations())
    }
}
