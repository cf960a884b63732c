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

pub mod solver;

use nalgebra::DMatrix;

use self::solver::{
    Bounds, Iterate, Minimum, Options, Problem, ProjectedBfgs, ProjectedGradient, Solver,
    Termination,
};
use crate::cost::{CostEvaluator, CostWeights, Evaluation};
use crate::gains::{GAIN_NAMES, Gains};
use crate::measurement::Measurement;
use crate::ode::{OdeError, Tolerances};
use crate::scenario::{OptimiserSettings, SizedScenario};
use crate::sensitivity::SensitivityEvaluator;
use crate::system::Lqr;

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

/// Which solver [`optimise_gains`] uses. On the command line (`--method`) and in serde the
/// names are `bfgs` and `pg`; the long names of [`SolverKind::as_str`] are accepted too.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
pub enum SolverKind {
    /// Projected gradient ([`ProjectedGradient`]).
    #[value(name = "pg", alias = "projected-gradient")]
    #[serde(rename = "pg", alias = "projected-gradient")]
    ProjectedGradient,
    /// Projected BFGS ([`ProjectedBfgs`]).
    #[default]
    #[value(name = "bfgs", alias = "projected-bfgs")]
    #[serde(rename = "bfgs", alias = "projected-bfgs")]
    ProjectedBfgs,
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
    pub method: SolverKind,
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
            method: SolverKind::ProjectedBfgs,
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
    pub method: SolverKind,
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
                SolverKind::ProjectedGradient => {
                    ProjectedGradient.minimise(&mut problem, &bounds, z0, &solver_opts, &mut report)
                }
                SolverKind::ProjectedBfgs => {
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
