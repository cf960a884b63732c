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

use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use crate::cost::Evaluation;
use crate::dims::{Alloc, InputDim};
use crate::gains::GainRows;
use crate::measurement::Measurement;
use crate::ode::{OdeError, Stats};
use crate::sensitivity::{Gradient, SensitivityEvaluator};

pub use crate::choices::{Aggregate, MAX_TEMPERATURE};
pub use crate::rng::{sample_ball, sample_box};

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
