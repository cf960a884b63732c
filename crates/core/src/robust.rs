//! Gains robust over a set of initial states: the paper's `J` (eq. `ModCost`) evaluated from each
//! `x0` of a set `X0 = {x0_1, …, x0_N}` (`[cost] x0_set`) and aggregated by a mean, a smooth
//! maximum or a conditional value at risk (`[cost] aggregate`).
//!
//! Every aggregate here is a weighted sum `J_X = Σ_i ω_i J_i` whose weights `ω_i` are themselves
//! functions of the `J_i`, chosen so that the gradient is exactly `∂J_X/∂k = Σ_i ω_i ∂J_i/∂k` (for
//! the smooth maximum because `∂ LSE/∂J_i = ω_i`; for the tail mean because the Rockafellar–Uryasev
//! minimiser `t*` makes `∂/∂t` vanish). The per-start gradients come from
//! [`SensitivityEvaluator`], one evaluator per thread, so `J_X` and its gradient are as exact as
//! the paper's. The per-start results are combined in start order, so nothing depends on how
//! many threads computed them.

use std::str::FromStr;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use crate::cost::Evaluation;
use crate::dims::{Alloc, InputDim};
use crate::gains::GainRows;
use crate::measurement::Measurement;
use crate::ode::{OdeError, Stats};
use crate::rng::SplitMix64;
use crate::sensitivity::{Gradient, SensitivityEvaluator};

/// Temperature `τ` of the smooth maximum when `aggregate = "max"` gives none (in units of `J`).
pub const MAX_TEMPERATURE: f64 = 1e-2;

/// How the per-start costs `J_i` of an initial-state set become one objective
/// (`[cost] aggregate`, `--aggregate`): `"mean"`, `"max"` (or `"max:τ"`), `"cvar:β"`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Aggregate {
    /// `(1/N) Σ J_i`; `ω_i = 1/N`.
    #[default]
    Mean,
    /// The smooth maximum `LSE_τ(J) = m + τ ln Σ exp((J_i − m)/τ)`, `m = max J_i`: never below
    /// `max J_i` nor above it by more than `τ ln N`, smooth everywhere (a hard maximum has no
    /// gradient where two starts tie, which is where a minimax design ends up). `ω` is the
    /// softmax of `J/τ`. Chosen over the epigraph form (`min t` s.t. `J_i ≤ t`) because the
    /// optimiser's solvers handle a box, not general constraints.
    Max {
        /// The smoothing `τ`, in units of `J`.
        temperature: f64,
    },
    /// The conditional value at risk at level `β ∈ (0, 1)`: the mean of the worst `(1 − β)`
    /// fraction of the starts, `CVaR_β = min_t t + Σ_i max(J_i − t, 0)/((1 − β)N)`
    /// (Rockafellar & Uryasev 2000), at `t*` = the value at risk. `ω_i = 1/((1 − β)N)` for the
    /// starts above `t*`, the remainder of the mass on the start at `t*`, 0 below. The gradient is
    /// exact wherever no two `J_i` tie at `t*` (piecewise smooth).
    Cvar {
        /// The level `β ∈ (0, 1)`.
        beta: f64,
    },
}

impl Aggregate {
    /// Checks `τ > 0` finite and `β ∈ (0, 1)`; the message says what is wrong.
    pub fn checked(self) -> Result<Self, String> {
        match self {
            Self::Max { temperature } if !(temperature.is_finite() && temperature > 0.0) => Err(
                format!("max: the temperature must be a finite number > 0, got {temperature}"),
            ),
            Self::Cvar { beta } if !(beta > 0.0 && beta < 1.0) => Err(format!(
                "cvar: the level must lie in (0, 1) (mean and max have their own names), got {beta}"
            )),
            a => Ok(a),
        }
    }

    /// `J_X` and its weights `ω` (so `∂J_X = Σ ω_i ∂J_i`) for per-start costs `j` (not empty).
    pub fn combine(self, j: &[f64]) -> (f64, Vec<f64>) {
        let w = self.weights(j);
        // Σ ω_i J_i in start order: a one-start set gives 1·J_1 = J_1 exactly.
        let total = w.iter().zip(j).fold(0.0, |s, (w, j)| s + w * j);
        match self {
            Self::Max { temperature } => (max_lse(j, temperature), w),
            _ => (total, w),
        }
    }

    /// The weights `ω_i` of [`Aggregate::combine`].
    fn weights(self, j: &[f64]) -> Vec<f64> {
        let n = j.len();
        match self {
            Self::Mean => vec![1.0 / n as f64; n],
            Self::Max { temperature } => {
                let m = j.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = j.iter().map(|v| ((v - m) / temperature).exp()).collect();
                let s: f64 = e.iter().sum();
                e.iter().map(|e| e / s).collect()
            }
            Self::Cvar { beta } => {
                // The worst first; ties keep start order, so the weights are deterministic.
                let mut order: Vec<usize> = (0..n).collect();
                order.sort_by(|&a, &b| j[b].total_cmp(&j[a]).then(a.cmp(&b)));
                let mass = (1.0 - beta) * n as f64;
                let full = (mass.floor() as usize).min(n);
                let mut w = vec![0.0; n];
                for &i in &order[..full] {
                    w[i] = 1.0 / mass;
                }
                if full < n {
                    w[order[full]] = (mass - full as f64) / mass;
                }
                w
            }
        }
    }
}

/// `m + τ ln Σ exp((J_i − m)/τ)`, `m = max J_i` (no overflow: every term is at most 1).
fn max_lse(j: &[f64], tau: f64) -> f64 {
    let m = j.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let s: f64 = j.iter().map(|v| ((v - m) / tau).exp()).sum();
    m + tau * s.ln()
}

impl FromStr for Aggregate {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let number = |v: &str, what: &str| {
            v.trim()
                .parse::<f64>()
                .map_err(|_| format!("{what}: `{v}` is not a number"))
        };
        let a = match s.split_once(':') {
            None if s == "mean" => Self::Mean,
            None if s == "max" => Self::Max {
                temperature: MAX_TEMPERATURE,
            },
            Some(("max", t)) => Self::Max {
                temperature: number(t, "max")?,
            },
            Some(("cvar", b)) => Self::Cvar {
                beta: number(b, "cvar")?,
            },
            _ => {
                return Err(format!(
                    "unknown aggregate `{s}`: expected \"mean\", \"max\", \"max:TEMPERATURE\" or \
                     \"cvar:LEVEL\" (e.g. \"cvar:0.9\")"
                ));
            }
        };
        a.checked()
    }
}

impl std::fmt::Display for Aggregate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Mean => f.write_str("mean"),
            Self::Max { temperature } if *temperature == MAX_TEMPERATURE => f.write_str("max"),
            Self::Max { temperature } => write!(f, "max:{temperature}"),
            Self::Cvar { beta } => write!(f, "cvar:{beta}"),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Sampled sets.

/// A box `lo ≤ x ≤ hi`, `count` uniform samples from SplitMix64 seeded with `seed`.
pub fn sample_box(lo: &[f64], hi: &[f64], count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64(seed);
    (0..count)
        .map(|_| {
            lo.iter()
                .zip(hi)
                .map(|(l, h)| rng.uniform(*l, *h))
                .collect()
        })
        .collect()
}

/// The ball `‖x − center‖ ≤ radius`, `count` uniform samples: a Gaussian direction (Box–Muller)
/// times `radius·u^{1/n}`, from SplitMix64 seeded with `seed`.
pub fn sample_ball(center: &[f64], radius: f64, count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64(seed);
    let n = center.len();
    (0..count)
        .map(|_| {
            let mut d: Vec<f64> = (0..n).map(|_| gaussian(&mut rng)).collect();
            let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            let r = radius * rng.next_f64().powf(1.0 / n as f64);
            for (v, c) in d.iter_mut().zip(center) {
                *v = c + *v / norm * r;
            }
            d
        })
        .collect()
}

/// A standard normal deviate (Box–Muller; `1 − u` keeps the logarithm finite).
fn gaussian(rng: &mut SplitMix64) -> f64 {
    let (u, v) = (1.0 - rng.next_f64(), rng.next_f64());
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

// ---------------------------------------------------------------------------------------------
// The evaluator over a set.

/// `J_X`, its exact gradient, and every start's own evaluation.
#[derive(Debug, Clone)]
pub struct RobustGradient<N: Dim, NU: Dim>
where
    DefaultAllocator: Alloc<N, NU, U1>,
{
    /// `J_X` and `∂J_X/∂k`, with the evaluation of [`combined`] (the least observable start's
    /// Gramian, the smallest Theorem 1 margin of any start).
    pub total: Gradient<N, NU>,
    /// Start `i`'s own `J_i`, gradient, Gramian and margin, in set order.
    pub per_start: Vec<Gradient<N, NU>>,
    /// `ω_i` of [`Aggregate::combine`].
    pub weights: Vec<f64>,
}

/// The evaluation that stands for the whole set: `j` the aggregate, the Gramian (and discounted
/// Gramian and `x_final`) of the start with the smallest `λ_min(W)` — the set is only as
/// observable as its least observable start —, the smallest Theorem 1 margin over the starts
/// (so the paper's rule of lowering `w` sees a violation from any start), the summed step counts.
pub fn combined<N: Dim>(j: f64, per_start: &[Evaluation<N>]) -> Evaluation<N>
where
    DefaultAllocator: nalgebra::allocator::Allocator<N, N> + nalgebra::allocator::Allocator<N>,
{
    let least = per_start
        .iter()
        .min_by(|a, b| a.gramian.min_eig.total_cmp(&b.gramian.min_eig))
        .expect("a set has at least one start");
    let tight = per_start
        .iter()
        .min_by(|a, b| a.theorem1_margin.total_cmp(&b.theorem1_margin))
        .expect("a set has at least one start");
    let mut stats = Stats::default();
    for e in per_start {
        stats.steps += e.stats.steps;
        stats.rejected += e.stats.rejected;
        stats.rhs_evals += e.stats.rhs_evals;
    }
    Evaluation {
        j,
        theorem1_margin: tight.theorem1_margin,
        theorem1_margin_t: tight.theorem1_margin_t,
        stats,
        ..least.clone()
    }
}

/// The initial-state set of a synthesis and the evaluators that integrate it, one per thread.
pub struct RobustSet<'a, N: Dim, NU: Dim, M: Dim, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The initial states `x0` the aggregate is over.
    pub states: Vec<OVector<f64, N>>,
    /// How the per-start `J` are combined.
    pub aggregate: Aggregate,
    /// Most threads the starts are integrated on (at least 1).
    pub threads: usize,
    pool: Vec<SensitivityEvaluator<'a, N, NU, M, H>>,
}

impl<'a, N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>> RobustSet<'a, N, NU, M, H>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    /// The set `states` (each of the system's length, at least one).
    pub fn new(states: Vec<OVector<f64, N>>, aggregate: Aggregate, threads: usize) -> Self {
        assert!(!states.is_empty(), "an initial-state set needs a state");
        Self {
            states,
            aggregate,
            threads: threads.max(1),
            pool: Vec::new(),
        }
    }

    /// The same set with no evaluators yet, on at most `threads` threads.
    pub fn fresh(&self, threads: usize) -> Self {
        Self::new(self.states.clone(), self.aggregate, threads)
    }

    /// `J_X` and its gradient at gains `k` (any reals, as
    /// [`SensitivityEvaluator::evaluate_raw`]), every start integrated with `template`'s system,
    /// weights, tolerances and gradient method. The first start (in set order) that cannot be
    /// integrated fails the whole.
    pub fn gradient(
        &mut self,
        template: &SensitivityEvaluator<'a, N, NU, M, H>,
        k: &GainRows<f64, NU>,
    ) -> Result<RobustGradient<N, NU>, OdeError> {
        let threads = self.threads.min(self.states.len());
        while self.pool.len() < threads {
            let t = template;
            self.pool.push(SensitivityEvaluator::new(
                t.lqr,
                t.model,
                t.weights,
                self.states[0].clone(),
            ));
        }
        for ev in &mut self.pool {
            ev.weights = template.weights;
            ev.tol = template.tol;
            ev.method = template.method;
        }
        let results = if threads <= 1 {
            let ev = &mut self.pool[0];
            self.states
                .iter()
                .map(|x0| {
                    ev.x0.copy_from(x0);
                    ev.evaluate_raw(k)
                })
                .collect()
        } else {
            on_threads(&mut self.pool[..threads], &self.states, k)
        };
        let per_start = results.into_iter().collect::<Result<Vec<_>, _>>()?;
        let j: Vec<f64> = per_start.iter().map(|g| g.evaluation.j).collect();
        let (total_j, weights) = self.aggregate.combine(&j);
        let mut dj_dk = k.clone().map(|r| r * 0.0);
        for (g, w) in per_start.iter().zip(&weights) {
            for (row, grow) in dj_dk.iter_mut().zip(&g.dj_dk) {
                for (v, d) in row.iter_mut().zip(grow.iter()) {
                    *v += w * d;
                }
            }
        }
        let evs: Vec<Evaluation<N>> = per_start.iter().map(|g| g.evaluation.clone()).collect();
        Ok(RobustGradient {
            total: Gradient {
                evaluation: combined(total_j, &evs),
                dj_dk,
            },
            per_start,
            weights,
        })
    }
}

/// What the worker threads share: the set and the gains (read only).
struct Shared<'s, N: Dim, NU: Dim>
where
    DefaultAllocator: Alloc<N, NU, U1>,
{
    states: &'s [OVector<f64, N>],
    k: &'s GainRows<f64, NU>,
    next: AtomicUsize,
}

/// A worker's evaluator, moved into its thread, and what it hands back.
struct Owned<T>(T);

// SAFETY: as for the optimiser's `ThreadProblem`: the evaluator holds shared references to the
// `Lqr` and the measurement (immutable data read through `&self`, the contract documented on
// `Measurement`) and owned nalgebra storage, every buffer of which `DefaultAllocator` makes as an
// `ArrayStorage` or `VecStorage` of `f64` (`Send + Sync`; the compiler cannot see that through
// the generic `Allocator::Buffer`). The results are such storage too. Nothing outlives the scope.
unsafe impl<N: Dim, NU: Dim, M: Dim, H> Send for Owned<&mut SensitivityEvaluator<'_, N, NU, M, H>> where
    DefaultAllocator: Alloc<N, NU, M>
{
}
// SAFETY: f64 storage only (see above).
unsafe impl<N: Dim, NU: Dim> Send for Owned<Vec<(usize, Result<Gradient<N, NU>, OdeError>)>> where
    DefaultAllocator: Alloc<N, NU, U1>
{
}
// SAFETY: read-only f64 storage and an atomic (see above).
unsafe impl<N: Dim, NU: Dim> Sync for Shared<'_, N, NU> where DefaultAllocator: Alloc<N, NU, U1> {}

/// Every start's gradient on one thread per evaluator of `pool`, each taking the next start as it
/// finishes one; the results in set order.
fn on_threads<N: Dim, NU: InputDim, M: Dim, H: Measurement<N, M>>(
    pool: &mut [SensitivityEvaluator<'_, N, NU, M, H>],
    states: &[OVector<f64, N>],
    k: &GainRows<f64, NU>,
) -> Vec<Result<Gradient<N, NU>, OdeError>>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let shared = Shared {
        states,
        k,
        next: AtomicUsize::new(0),
    };
    let mut slots: Vec<Option<Result<Gradient<N, NU>, OdeError>>> = vec![None; states.len()];
    std::thread::scope(|scope| {
        let handles: Vec<_> = pool
            .iter_mut()
            .map(|ev| {
                let (own, shared) = (Owned(ev), &shared);
                scope.spawn(move || {
                    let ev = own;
                    let mut out = Vec::new();
                    loop {
                        let i = shared.next.fetch_add(1, Ordering::Relaxed);
                        let Some(x0) = shared.states.get(i) else {
                            break;
                        };
                        ev.0.x0.copy_from(x0);
                        out.push((i, ev.0.evaluate_raw(shared.k)));
                    }
                    Owned(out)
                })
            })
            .collect();
        for h in handles {
            match h.join() {
                Ok(Owned(out)) => {
                    for (i, r) in out {
                        slots[i] = Some(r);
                    }
                }
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
    });
    slots
        .into_iter()
        .map(|r| r.expect("every start was taken by a worker"))
        .collect()
}

/// A scenario's `[cost] x0_set` at its size, with its aggregate (`None`: the paper's one `x0`).
#[allow(clippy::type_complexity)]
pub fn scenario_set<N: Dim, NU: Dim, M: Dim>(
    s: &crate::scenario::SizedScenario<N, NU, M>,
) -> Option<(Vec<OVector<f64, N>>, Aggregate)>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let n = s.lqr.n();
    s.cost.x0_set.as_ref().map(|set| {
        let states = set
            .iter()
            .map(|x| OVector::from_column_slice_generic(n, U1, x))
            .collect();
        (states, s.cost.aggregate)
    })
}
