//! Gain synthesis: minimise `J(k1…k4)` (eq. `ModCost`) over the `[optimiser]` box with the
//! exact forward-sensitivity gradient of [`crate::sensitivity`] (the paper's "recursive
//! gradient-based algorithm", §4 Optimization Algorithm).
//!
//! The minimiser itself is generic and lives in [`solver`] (a [`Problem`]/[`Solver`] split in
//! the manner of argmin, with [`ProjectedGradient`] and [`ProjectedBfgs`]). This module is the
//! policy around it: [`GainProblem`] maps the gain box to unit coordinates, [`optimise_gains`]
//! runs the chosen [`SolverKind`] from the scenario's start and symmetry-breaking perturbed
//! starts, applies the paper's rule after Theorem 1 (halve `w` while `l1 − w·l2` goes negative
//! at the result) and computes a finite-difference Hessian of the exact gradient to tell a
//! minimum from a saddle (the paper's closing remark of §4).

pub mod receding;
pub mod solver;

use nalgebra::{DMatrix, DVector, DefaultAllocator, Dim, OVector, U1};

use self::solver::{
    Bounds, Iterate, Minimum, Options, Problem, ProjectedBfgs, ProjectedGradient, Solver,
    Termination,
};
use crate::cost::{CostEvaluator, CostWeights, Evaluation};
use crate::dims::{Alloc, InputDim};
use crate::gains::{GAIN_NAMES, GainRows, Gains};
use crate::measurement::Measurement;
use crate::ode::{OdeError, Tolerances};
use crate::robust::{Aggregate, RobustSet};
use crate::scenario::{OptimiserSettings, SizedScenario};
use crate::sensitivity::SensitivityEvaluator;
use crate::system::Lqr;

// ---------------------------------------------------------------------------------------------
// The gain problem.

/// `J` as a function of box-normalised gains `z ∈ [0, 1]^{4P}`, `k = lo + z·(hi − lo)` (index
/// `j·P + i` is `k_{j+1,i}`). Normalising makes the four gains, whose ranges differ by a factor
/// of 20, equally scaled for the solvers.
pub struct GainProblem<'a, N: Dim, NU: InputDim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// `J` and its exact gradient of one initial state.
    pub sens: SensitivityEvaluator<'a, N, NU, M, H>,
    /// `[lo, hi]` of `k1…k4`, every input alike.
    pub bounds: [[f64; 2]; 4],
    /// The last evaluation, for the caller's monitors.
    pub last: Option<crate::sensitivity::Gradient<N, NU>>,
    /// When set, `J` is the aggregate over this set of initial states ([`crate::robust`]),
    /// integrated with `sens`'s system, weights and tolerances (`sens.x0` unused).
    pub robust: Option<RobustSet<'a, N, NU, M, H>>,
}

impl<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>> GainProblem<'_, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    fn width(&self, j: usize) -> f64 {
        self.bounds[j][1] - self.bounds[j][0]
    }

    /// `∂J/∂z` of `r` into `grad`: the gain gradient times each gain's box width.
    fn scaled_gradient(&self, r: &crate::sensitivity::Gradient<N, NU>, grad: &mut [f64]) {
        let p = self.inputs();
        for j in 0..4 {
            for i in 0..p {
                grad[j * p + i] = r.dj_dk[j][i] * self.width(j);
            }
        }
    }

    /// The number of inputs `p`.
    fn inputs(&self) -> usize {
        self.sens.lqr.b.ncols()
    }

    /// A problem with the same settings and its own evaluator (one per thread of the
    /// multistart; a set's starts then run on that thread alone).
    fn fresh(&self) -> Self {
        let e = &self.sens;
        let mut sens = SensitivityEvaluator::new(e.lqr, e.model, e.weights, e.x0.clone());
        sens.tol = e.tol;
        sens.method = e.method;
        Self {
            sens,
            bounds: self.bounds,
            last: None,
            robust: self.robust.as_ref().map(|r| r.fresh(1)),
        }
    }

    /// `J` and `∂J/∂k` at `k`: of `sens.x0`, or the set's aggregate.
    pub fn gradient_at(
        &mut self,
        k: &GainRows<f64, NU>,
    ) -> Result<crate::sensitivity::Gradient<N, NU>, OdeError> {
        match &mut self.robust {
            Some(set) => Ok(set.gradient(&self.sens, k)?.total),
            None => self.sens.evaluate_raw(k),
        }
    }

    /// The gains at unit coordinates `z`: `k = lo + z·(hi − lo)`.
    pub fn to_gains(&self, z: &[f64]) -> GainRows<f64, NU> {
        let p = self.inputs();
        std::array::from_fn(|j| {
            OVector::from_fn_generic(self.sens.lqr.p(), U1, |i, _| {
                self.bounds[j][0] + z[j * p + i] * self.width(j)
            })
        })
    }

    /// The unit coordinates of `k` (0 for a gain whose box is a point).
    pub fn to_unit(&self, k: &GainRows<f64, NU>) -> Vec<f64> {
        let p = self.inputs();
        let mut z = vec![0.0; 4 * p];
        for j in 0..4 {
            for i in 0..p {
                let w = self.width(j);
                z[j * p + i] = if w > 0.0 {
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
        let p = self.inputs();
        let mut b = Bounds::unit(4 * p);
        for j in 0..4 {
            if self.width(j) == 0.0 {
                for i in 0..p {
                    b.hi[j * p + i] = 0.0;
                }
            }
        }
        b
    }
}

impl<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>> Problem for GainProblem<'_, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    type Error = OdeError;
    fn dim(&self) -> usize {
        4 * self.inputs()
    }
    fn cost_gradient(&mut self, z: &[f64], grad: &mut [f64]) -> Result<f64, OdeError> {
        let r = self.gradient_at(&self.to_gains(z))?;
        self.scaled_gradient(&r, grad);
        let j = r.j();
        self.last = Some(r);
        Ok(j)
    }
    /// A set's aggregate runs whole (its members' gradients are needed together); a single
    /// start defers its gradient to [`Problem::gradient`].
    fn cost(&mut self, z: &[f64], grad: &mut [f64]) -> Result<f64, OdeError> {
        if self.robust.is_some() {
            return self.cost_gradient(z, grad);
        }
        self.sens.cost_raw(&self.to_gains(z))
    }
    fn gradient(&mut self, z: &[f64], grad: &mut [f64]) -> Result<(), OdeError> {
        if self.robust.is_some() {
            return Ok(());
        }
        let r = self.sens.gradient_raw(&self.to_gains(z))?;
        self.scaled_gradient(&r, grad);
        self.last = Some(r);
        Ok(())
    }
}

/// Which solver [`optimise_gains`] uses. On the command line (`--method`) and in serde the
/// names are `bfgs` and `pg`; the long names of [`SolverKind::as_str`] are accepted too.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum SolverKind {
    /// Projected gradient ([`ProjectedGradient`]).
    #[serde(rename = "pg", alias = "projected-gradient")]
    ProjectedGradient,
    /// Projected BFGS ([`ProjectedBfgs`]).
    #[default]
    #[serde(rename = "bfgs", alias = "projected-bfgs")]
    ProjectedBfgs,
}

/// The short names are the command line's and the files'; the solvers' own names are accepted.
impl crate::names::Named for SolverKind {
    const ALL: &'static [Self] = &[Self::ProjectedGradient, Self::ProjectedBfgs];
    fn name(self) -> &'static str {
        match self {
            Self::ProjectedGradient => "pg",
            Self::ProjectedBfgs => "bfgs",
        }
    }
    fn aliases(self) -> &'static [&'static str] {
        match self {
            Self::ProjectedGradient => &["projected-gradient"],
            Self::ProjectedBfgs => &["projected-bfgs"],
        }
    }
}

impl SolverKind {
    /// The solver's [`Solver::name`], as reported by `obsloop optimise`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::ProjectedGradient => ProjectedGradient.name(),
            Self::ProjectedBfgs => ProjectedBfgs.name(),
        }
    }
}

/// Settings of one [`optimise_gains`] run beyond the scenario's `[optimiser]` table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthesisOptions {
    /// Which minimiser runs.
    pub method: SolverKind,
    /// The minimiser's limits and tolerances.
    pub solver: Options,
    /// Integrator tolerances of every evaluation.
    pub tol: Tolerances,
    /// Seed of the perturbed starts (deterministic).
    pub seed: u64,
    /// Times `w` may be halved while Theorem 1's margin is negative at the result.
    pub max_weight_halvings: usize,
    /// Whether the result's second-order check runs ([`Hessian`]): two gradients per free gain,
    /// more than the search itself from a few states on. Off, the curvature is
    /// [`Curvature::Unchecked`] (`obsloop optimise --no-hessian`).
    pub hessian: bool,
    /// Relative step of the finite-difference Hessian (times each gain's box width).
    pub hessian_step: f64,
    /// Most threads the starts run on (at least 1; `obsloop optimise --threads`). The result
    /// does not depend on it.
    pub threads: usize,
    /// When set, every search stops at its best point so far once this instant has passed
    /// ([`Termination::Deadline`]; a receding replan's period).
    pub deadline: Option<std::time::Instant>,
}

/// The cores of this machine (the default of [`SynthesisOptions::threads`]).
pub fn available_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl Default for SynthesisOptions {
    fn default() -> Self {
        Self {
            method: SolverKind::ProjectedBfgs,
            solver: Options::default(),
            tol: Tolerances::DEFAULT,
            seed: 0x0b5e_4ab1_e5ee_d500,
            max_weight_halvings: 8,
            hessian: true,
            hessian_step: 1e-4,
            threads: available_threads(),
            deadline: None,
        }
    }
}

/// Progress of [`optimise_gains`], for a progress bar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Which weight round (0 until `w` is first lowered).
    pub round: usize,
    /// The weight `w` of this round.
    pub w: f64,
    /// Start `start` of `starts` (0-based).
    pub start: usize,
    /// The number of starts.
    pub starts: usize,
    /// This start's iteration.
    pub iteration: usize,
    /// The iteration limit of a start.
    pub max_iterations: usize,
    /// `J` at this iterate.
    pub f: f64,
    /// Lowest `J` reported so far in this round.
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
    /// Not computed ([`SynthesisOptions::hessian`] off).
    Unchecked,
}

impl Curvature {
    /// The name printed by `obsloop optimise`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Minimum => "minimum",
            Self::Saddle => "saddle",
            Self::Flat => "flat",
            Self::Vertex => "vertex",
            Self::Unchecked => "unchecked",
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
    /// Smallest eigenvalue of `matrix`.
    pub min_eig: f64,
    /// Largest eigenvalue of `matrix`.
    pub max_eig: f64,
    /// What the eigenvalues say.
    pub curvature: Curvature,
}

/// One start's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct StartOutcome {
    /// The start's gains in gain units: `k1` of every input, then `k2`, `k3`, `k4`.
    pub start: Vec<f64>,
    /// `J` where the start's search ended.
    pub j: f64,
    /// Solver iterations of the search.
    pub iterations: usize,
    /// Why the search stopped.
    pub termination: Termination,
}

/// The synthesised gains and everything the CLI reports.
#[derive(Debug, Clone, PartialEq)]
pub struct Synthesis<N: Dim, NU: InputDim>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    /// The best gains found.
    pub gains: Gains<NU>,
    /// Evaluation of `gains` at the final weights.
    pub optimum: Evaluation<N>,
    /// `∂J/∂k` at `gains`.
    pub gradient: GainRows<f64, NU>,
    /// Pure LQR (`k1 = 0`) at the final weights: `J_lqr` and its Gramian.
    pub lqr: Evaluation<N>,
    /// The final `w` and `α` (after the Theorem 1 rule).
    pub weights: CostWeights,
    /// How often `w` was halved by the Theorem 1 rule.
    pub weight_halvings: usize,
    /// Theorem 1 holds at the result (`l1 − w·l2 > 0` on the horizon).
    pub theorem1_ok: bool,
    /// The minimiser that ran.
    pub method: SolverKind,
    /// Solver iterations and gradient evaluations, summed over starts and rounds.
    pub iterations: usize,
    /// Gradient evaluations, summed likewise.
    pub evaluations: usize,
    /// Starts of the last round.
    pub starts: Vec<StartOutcome>,
    /// `‖Π(z − ∇J) − z‖∞` at the result, in unit coordinates (0 at a KKT point of the box).
    pub projected_gradient: f64,
    /// Why the best start's search stopped.
    pub termination: Termination,
    /// The second-order check at the result.
    pub hessian: Hessian,
}

/// Why gain synthesis failed.
#[derive(Debug, thiserror::Error)]
pub enum SynthesisError {
    /// The cost or its gradient could not be integrated.
    #[error("integration failed at the {what}: {source}")]
    Integration {
        /// Which evaluation failed (`result`, `Hessian`, `LQR gains`, `every start`).
        what: &'static str,
        /// The integrator's error.
        #[source]
        source: OdeError,
    },
    /// The result is not a valid gain set.
    #[error("{0}")]
    Gains(#[from] crate::gains::GainError),
    /// A receding replan was asked to start from a non-finite estimate.
    #[error("the estimate is not finite")]
    NonFiniteEstimate,
    /// The scenario's start is outside the `[optimiser]` box.
    #[error("optimiser.{name}_bounds = [{lo}, {hi}]: the start {value} lies outside")]
    StartOutside {
        /// The gain (`k1`…`k4`).
        name: &'static str,
        /// The box's lower bound.
        lo: f64,
        /// The box's upper bound.
        hi: f64,
        /// The start's value.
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
pub fn optimise_gains<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    lqr: &Lqr<N, NU>,
    model: &H,
    weights: CostWeights,
    x0: OVector<f64, N>,
    settings: &OptimiserSettings,
    opts: &SynthesisOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Synthesis<N, NU>, SynthesisError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    optimise_gains_over(lqr, model, weights, x0, None, settings, opts, progress)
}

/// [`optimise_gains`] of the aggregate `J` over an initial-state set when `set` is given
/// ([`crate::robust`]; `J_lqr` and the Hessian are then the aggregate's too). A set of more than
/// one state spends `opts.threads` on its starts and runs the multistart's searches one after
/// another, so the two never oversubscribe the cores.
#[allow(clippy::too_many_arguments)]
pub fn optimise_gains_over<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    lqr: &Lqr<N, NU>,
    model: &H,
    weights: CostWeights,
    x0: OVector<f64, N>,
    set: Option<(Vec<OVector<f64, N>>, Aggregate)>,
    settings: &OptimiserSettings,
    opts: &SynthesisOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Synthesis<N, NU>, SynthesisError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let start = checked_start(lqr.p(), settings)?;
    let mut sens = SensitivityEvaluator::new(lqr, model, weights, x0.clone());
    sens.tol = opts.tol;
    sens.method = settings.gradient;
    let robust = set.map(|(states, a)| RobustSet::new(states, a, opts.threads));
    let parallel_set = robust.as_ref().is_some_and(|r| r.states.len() > 1);
    let mut problem = GainProblem {
        sens,
        bounds: settings.bounds,
        last: None,
        robust,
    };
    let opts = &SynthesisOptions {
        threads: if parallel_set { 1 } else { opts.threads },
        ..*opts
    };
    let mut search = MultiStart::new(problem.unit_bounds(), settings, opts);
    let candidates = starts(
        &problem.to_unit(start.as_array()),
        settings.restarts,
        lqr.b.ncols(),
        opts.seed,
    );
    let round = theorem1_rounds(
        &mut problem,
        &mut search,
        candidates,
        opts.max_weight_halvings,
        progress,
    )?;
    let gains = Gains::from_rows(round.k.clone())?;
    let threads = if lqr.a.nrows() >= PARALLEL_HESSIAN_FROM_STATES {
        search.threads
    } else {
        1
    };
    let hessian = hessian(&mut problem, threads, &round, opts).map_err(integration("Hessian"))?;
    let weights = problem.sens.weights;
    let lqr_result = match problem.robust.is_some() {
        true => problem
            .gradient_at(Gains::lqr(lqr.p()).as_array())
            .map(|g| g.evaluation),
        false => {
            let mut lqr_eval = CostEvaluator::new(lqr, model, weights, x0.clone());
            lqr_eval.tol = opts.tol;
            lqr_eval.evaluate(&Gains::lqr(lqr.p()))
        }
    }
    .map_err(integration("LQR gains"))?;
    Ok(synthesis(
        gains, round, &search, weights, lqr_result, hessian,
    ))
}

/// Maps an integration failure at `what` to [`SynthesisError::Integration`].
fn integration(what: &'static str) -> impl Fn(OdeError) -> SynthesisError {
    move |source| SynthesisError::Integration { what, source }
}

/// The `[optimiser]` start as gains, each inside its box.
fn checked_start<NU: InputDim>(
    p: NU,
    settings: &OptimiserSettings,
) -> Result<Gains<NU>, SynthesisError>
where
    DefaultAllocator:
        nalgebra::allocator::Allocator<NU> + nalgebra::allocator::Allocator<nalgebra::U4, NU>,
{
    let start = Gains::from_table_at(p, &settings.start)?;
    for ((name, [lo, hi]), row) in GAIN_NAMES.iter().zip(settings.bounds).zip(start.as_array()) {
        for &v in row.iter() {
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
    Ok(start)
}

/// The solver settings of every search, and the work and weight rounds so far.
struct MultiStart {
    bounds: Bounds,
    solver: Options,
    method: SolverKind,
    threads: usize,
    /// Solver iterations and gradient evaluations, summed over starts and rounds.
    iterations: usize,
    evaluations: usize,
    /// Times `w` has been halved (the current round).
    halvings: usize,
}

/// The best result of the last weight round, evaluated with its gradient.
struct Round<N: Dim, NU: InputDim>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    best: Minimum,
    outcomes: Vec<StartOutcome>,
    k: GainRows<f64, NU>,
    at: crate::sensitivity::Gradient<N, NU>,
    violated: bool,
}

/// The paper's rule after Theorem 1: search from `candidates`; while the margin is negative at
/// the best result (and halvings remain), halve `w` and search again from that result.
fn theorem1_rounds<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    problem: &mut GainProblem<'_, N, NU, M, H>,
    search: &mut MultiStart,
    mut candidates: Vec<Vec<f64>>,
    max_halvings: usize,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Round<N, NU>, SynthesisError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    loop {
        let (best, outcomes) = search.round(problem, &candidates, progress)?;
        let k = problem.to_gains(&best.x);
        let at = problem.gradient_at(&k).map_err(integration("result"))?;
        let violated = at.evaluation.theorem1_violated();
        if violated && search.halvings < max_halvings {
            problem.sens.weights.w *= 0.5;
            search.halvings += 1;
            candidates = vec![best.x.clone()];
            continue;
        }
        return Ok(Round {
            best,
            outcomes,
            k,
            at,
            violated,
        });
    }
}

impl MultiStart {
    /// No work done yet, at the scenario's weights.
    fn new(bounds: Bounds, settings: &OptimiserSettings, opts: &SynthesisOptions) -> Self {
        Self {
            bounds,
            solver: Options {
                max_iterations: settings.max_iterations,
                deadline: opts.deadline,
                ..opts.solver
            },
            method: opts.method,
            threads: opts.threads.max(1),
            iterations: 0,
            evaluations: 0,
            halvings: 0,
        }
    }

    /// One weight round: a search from each candidate (on up to `threads` threads, each with its
    /// own evaluator), the best result and every start's outcome, in start order whatever the
    /// threads. A start whose own trajectory cannot be integrated is skipped, not fatal.
    fn round<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
        &mut self,
        problem: &mut GainProblem<'_, N, NU, M, H>,
        candidates: &[Vec<f64>],
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<(Minimum, Vec<StartOutcome>), SynthesisError>
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let w = problem.sens.weights.w;
        let mut best_f = f64::INFINITY;
        let mut report = |si: usize, it: &Iterate| {
            best_f = best_f.min(it.f);
            progress(&Progress {
                round: self.halvings,
                w,
                start: si,
                starts: candidates.len(),
                iteration: it.iteration,
                max_iterations: self.solver.max_iterations,
                f: it.f,
                best: best_f,
            })
        };
        let results = self.searches(problem, candidates, &mut report);
        let mut best: Option<Minimum> = None;
        let mut outcomes = Vec::with_capacity(candidates.len());
        for (z0, m) in candidates.iter().zip(results) {
            let Some(m) = m else { continue };
            self.iterations += m.iterations;
            self.evaluations += m.evaluations;
            outcomes.push(StartOutcome {
                start: problem
                    .to_gains(z0)
                    .iter()
                    .flat_map(|r| r.iter().copied())
                    .collect(),
                j: m.f,
                iterations: m.iterations,
                termination: m.termination,
            });
            if best.as_ref().is_none_or(|b| m.f < b.f) {
                best = Some(m);
            }
        }
        match best {
            Some(b) => Ok((b, outcomes)),
            None => Err(every_start_failed(problem, &candidates[0])),
        }
    }

    /// The search from every candidate, in candidate order (`None` where it failed), on up to
    /// `threads` threads ([`on_workers`]); each iterate reaches `report` with its start's index.
    fn searches<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
        &self,
        problem: &mut GainProblem<'_, N, NU, M, H>,
        candidates: &[Vec<f64>],
        report: &mut dyn FnMut(usize, &Iterate),
    ) -> Vec<Option<Minimum>>
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        on_workers(
            problem,
            self.threads,
            candidates.len(),
            |p, si, on| self.search(p, &candidates[si], &mut |it| on(*it)).ok(),
            &mut |si, it| report(si, &it),
        )
    }

    /// One search from `z0` with the chosen solver.
    fn search<Pb: Problem>(
        &self,
        problem: &mut Pb,
        z0: &[f64],
        report: &mut dyn FnMut(&Iterate),
    ) -> Result<Minimum, Pb::Error> {
        let (b, o) = (&self.bounds, &self.solver);
        match self.method {
            SolverKind::ProjectedGradient => ProjectedGradient.minimise(problem, b, z0, o, report),
            SolverKind::ProjectedBfgs => ProjectedBfgs.minimise(problem, b, z0, o, report),
        }
    }
}

/// `job(problem, i, report)` for every `i < count`, the results in index order whatever the
/// threads: on this thread with `problem` if one thread is allowed, else on up to `threads`
/// worker threads that take the next index as they finish one, each with its own
/// [`GainProblem::fresh`]. What a job passes to its `report` reaches `on_report` on this thread,
/// with the job's index.
fn on_workers<N, NU, M, H, T, R, J>(
    problem: &mut GainProblem<'_, N, NU, M, H>,
    threads: usize,
    count: usize,
    job: J,
    on_report: &mut dyn FnMut(usize, R),
) -> Vec<T>
where
    N: Dim,
    NU: InputDim,
    M: Dim,
    H: Measurement<N, M>,
    T: Send,
    R: Send,
    J: Fn(&mut GainProblem<'_, N, NU, M, H>, usize, &mut dyn FnMut(R)) -> T + Sync,
    DefaultAllocator: Alloc<N, NU, M>,
{
    let threads = threads.min(count);
    if threads <= 1 {
        return (0..count)
            .map(|i| job(problem, i, &mut |r| on_report(i, r)))
            .collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<T, R>)>();
    let mut results: Vec<Option<T>> = (0..count).map(|_| None).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            let (tx, next, job) = (tx.clone(), &next, &job);
            let mut own = ThreadProblem(problem.fresh());
            scope.spawn(move || {
                let own = &mut own;
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= count {
                        break;
                    }
                    let t = job(&mut own.0, i, &mut |r| drop(tx.send((i, Err(r)))));
                    drop(tx.send((i, Ok(t))));
                }
            });
        }
        drop(tx);
        for (i, msg) in rx {
            match msg {
                Ok(t) => results[i] = Some(t),
                Err(r) => on_report(i, r),
            }
        }
    });
    // Every index was taken by a worker and answered before the channel closed, unless a job
    // panicked, and then the scope has already re-raised that panic.
    results.into_iter().flatten().collect()
}

/// A worker's own problem, moved into its thread.
struct ThreadProblem<T>(T);

// SAFETY: a `GainProblem` holds shared references to the `Lqr` and the measurement, and owned
// nalgebra storage. Every buffer `DefaultAllocator` makes is an `ArrayStorage` or a
// `VecStorage` of `f64`, both `Send + Sync`; the compiler cannot see that through the generic
// `Allocator::Buffer`. The measurement is immutable data read through `&self` (the contract
// documented on `Measurement`), so sharing `&H` is sound. Nothing in the worker outlives the
// scope.
unsafe impl<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>> Send
    for ThreadProblem<GainProblem<'_, N, NU, M, H>>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
}

/// The error when no start could be integrated: the first start's own failure.
fn every_start_failed<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    problem: &mut GainProblem<'_, N, NU, M, H>,
    z0: &[f64],
) -> SynthesisError
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let source = problem
        .cost_gradient(z0, &mut vec![0.0; z0.len()])
        .err()
        .unwrap_or(OdeError::NonFinite { t: 0.0 });
    SynthesisError::Integration {
        what: "every start",
        source,
    }
}

/// Assembles the report of a finished synthesis.
fn synthesis<N: Dim, NU: InputDim>(
    gains: Gains<NU>,
    round: Round<N, NU>,
    search: &MultiStart,
    weights: CostWeights,
    lqr: Evaluation<N>,
    hessian: Hessian,
) -> Synthesis<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    Synthesis {
        gains,
        optimum: round.at.evaluation,
        gradient: round.at.dj_dk,
        lqr,
        weights,
        weight_halvings: search.halvings,
        theorem1_ok: !round.violated,
        method: search.method,
        iterations: search.iterations,
        evaluations: search.evaluations,
        starts: round.outcomes,
        projected_gradient: round.best.projected_gradient,
        termination: round.best.termination,
        hessian,
    }
}

/// [`optimise_gains`] for a scenario's system, measurement, `[cost]` and `[optimiser]` tables.
pub fn optimise_scenario<N: Dim, NU: InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    opts: &SynthesisOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Synthesis<N, NU>, SynthesisError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    optimise_gains_over(
        &s.lqr,
        &s.model,
        CostWeights::from(&s.cost),
        s.x0.clone(),
        crate::robust::scenario_set(s),
        &s.optimiser,
        opts,
        progress,
    )
}

/// Smallest `n` whose Hessian check runs its columns on several threads. Below it a column is
/// two gradients of a small system, and worker threads with fresh evaluators cost more than they
/// save (measured on the built-in examples: docs/measurements/2026-12-22-scaling.md).
pub const PARALLEL_HESSIAN_FROM_STATES: usize = 4;

/// Central differences of the exact gradient on the free gains (those not held at a bound by an
/// outward gradient) at the round's result, a column per free gain on up to `threads` threads.
/// Steps may leave the box (the formulas are smooth across it). With `opts.hessian` off, only
/// which gains are free.
fn hessian<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    problem: &mut GainProblem<'_, N, NU, M, H>,
    threads: usize,
    round: &Round<N, NU>,
    opts: &SynthesisOptions,
) -> Result<Hessian, OdeError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let bounds = problem.bounds;
    let (free, inert) = free_gains(&round.k, &round.at.dj_dk, &bounds, &round.best);
    let (h, (min_eig, max_eig, curvature)) = if opts.hessian {
        let h = difference_matrix(problem, threads, &round.best.x, &free, opts.hessian_step)?;
        let c = curvature(&h);
        (h, c)
    } else {
        (
            DMatrix::zeros(0, 0),
            (f64::NAN, f64::NAN, Curvature::Unchecked),
        )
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

/// `(free, inert)` gains `(j, i)` (see [`Hessian`]); the rest are held at a bound by an outward
/// gradient larger than the solver's final projected gradient.
#[allow(clippy::type_complexity)]
fn free_gains<NU: InputDim>(
    k: &GainRows<f64, NU>,
    grad: &GainRows<f64, NU>,
    bounds: &[[f64; 2]; 4],
    m: &Minimum,
) -> (Vec<(usize, usize)>, Vec<(usize, usize)>)
where
    DefaultAllocator:
        nalgebra::allocator::Allocator<NU> + nalgebra::allocator::Allocator<nalgebra::U4, NU>,
{
    let mut free = Vec::new();
    let mut inert = Vec::new();
    for j in 0..4 {
        let [lo, hi] = bounds[j];
        let width = hi - lo;
        for i in 0..k[0].len() {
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
    (free, inert)
}

/// The symmetrised central-difference matrix of the exact gradient on `free`, in gain units, at
/// the unit-box point `z` (a free gain's box has a width: a point box is never free).
fn difference_matrix<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    problem: &mut GainProblem<'_, N, NU, M, H>,
    threads: usize,
    z: &[f64],
    free: &[(usize, usize)],
    rel_step: f64,
) -> Result<DMatrix<f64>, OdeError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let column = |p: &mut GainProblem<'_, N, NU, M, H>, c: usize| -> Result<Vec<f64>, OdeError> {
        let (j, i) = free[c];
        let width = p.width(j);
        let step = rel_step * width.max(1e-3);
        let mut gradient_at = |sign: f64| {
            let mut zs = z.to_vec();
            zs[j * p.inputs() + i] += sign * step / width;
            p.gradient_at(&p.to_gains(&zs)).map(|r| r.dj_dk)
        };
        let (gp, gm) = (gradient_at(1.0)?, gradient_at(-1.0)?);
        Ok(free
            .iter()
            .map(|&(jr, ir)| (gp[jr][ir] - gm[jr][ir]) / (2.0 * step))
            .collect())
    };
    let columns = on_workers(
        problem,
        threads,
        free.len(),
        |p, c, _| column(p, c),
        &mut |_, ()| {},
    );
    let nf = free.len();
    let mut h = DMatrix::zeros(nf, nf);
    for (c, col) in columns.into_iter().enumerate() {
        h.set_column(c, &DVector::from_vec(col?));
    }
    Ok((&h + h.transpose()) * 0.5)
}

/// `(min_eig, max_eig, curvature)` of the Hessian on the free gains.
fn curvature(h: &DMatrix<f64>) -> (f64, f64, Curvature) {
    if h.nrows() == 0 {
        return (f64::NAN, f64::NAN, Curvature::Vertex);
    }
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
}
