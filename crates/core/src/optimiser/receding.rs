//! One receding-horizon replan: the gain synthesis of [`super::optimise_gains`] restarted from
//! where the loop is (an estimate `x̂` instead of `cost.x0`, the horizon `optimiser.horizon`
//! instead of `cost.tf`), warm-started from the gains in force, and a verdict on whether the
//! result is worth publishing. Knows nothing about processes:
//! `crates/runtime/src/processes/optimiser.rs` calls it on a schedule.
//!
//! Unlike [`super::optimise_gains`] there is no Theorem 1 rule (halving `w` would change the
//! cost the two gain sets are compared under), no Hessian and no LQR comparison: a replan has
//! to fit in its period.

use nalgebra::{DefaultAllocator, OVector};

use super::{GainProblem, MultiStart, StartOutcome, SynthesisError, SynthesisOptions, integration};
use crate::cost::{CostEvaluator, CostWeights};
use crate::dims::{Alloc, InputDim};
use crate::gains::Gains;
use crate::scenario::{Receding, SizedScenario};
use crate::sensitivity::SensitivityEvaluator;
use crate::system::Lqr;

/// The result of one replan from one estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct Replan<NU: InputDim>
where
    DefaultAllocator:
        nalgebra::allocator::Allocator<NU> + nalgebra::allocator::Allocator<nalgebra::U4, NU>,
{
    /// The best gains found.
    pub gains: Gains<NU>,
    /// `J` of the gains in force and of [`Replan::gains`], from the same `x̂` over the same
    /// horizon, both by [`CostEvaluator`] (so the comparison does not depend on the solver).
    pub j_before: f64,
    /// `J` of [`Replan::gains`] (see [`Replan::j_before`]).
    pub j_after: f64,
    /// `j_after` improves on `j_before` by the margin: worth publishing.
    pub better: bool,
    /// The searches: the warm start first, then `optimiser.start`.
    pub starts: Vec<StartOutcome>,
    /// Solver iterations, summed over the searches.
    pub iterations: usize,
    /// Gradient evaluations, summed over the searches.
    pub evaluations: usize,
    /// A search reached `opts.deadline` and stopped at its best point so far.
    pub cut_short: bool,
}

/// Whether `j_after` improves on `j_before` by more than `margin · |j_before|` (relative, so the
/// test means the same as the state, and with it `J`, shrinks towards the origin).
pub fn improves(j_before: f64, j_after: f64, margin: f64) -> bool {
    j_after.is_finite() && j_before.is_finite() && j_after < j_before - margin * j_before.abs()
}

/// The smallest state scale a replan uses (`‖x̂‖/‖x0‖`): at the origin itself the normalised
/// state is undefined, and below this the stop ball of the skip rules holds anyway.
pub const MIN_STATE_SCALE: f64 = 1e-6;

/// What a replan from `x̂` minimises: eq. `ModCost` for the state in units of `s = ‖x̂‖/‖x0‖`
/// (at least [`MIN_STATE_SCALE`]), over the replan's horizon. The Gramian is that of `x/s`
/// (perturbations `±ε·s`, [`CostWeights::state_scale`]) and `l1` is divided by `s²` (`Q/s²`,
/// `R/s²`; the law reads `K` and `BᵀP`, which a common scale of `Q` and `R` leaves unchanged).
/// At `x̂ = x0` this is the paper's problem; near the origin `J` neither vanishes with `‖x̂‖²` nor
/// grows like `1/‖x̂‖²` (a bearing's Gramian at a fixed `ε`), so replans stay comparable.
#[derive(Debug, Clone)]
pub struct ReplanCost<N: nalgebra::Dim, NU: InputDim>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    /// The scenario's system with `Q` and `R` divided by `s²`.
    pub lqr: Lqr<N, NU>,
    /// The cost's weights with the replan's horizon and state scale `s`.
    pub weights: CostWeights,
}

impl<N: nalgebra::Dim, NU: InputDim> ReplanCost<N, NU>
where
    DefaultAllocator: Alloc<N, NU, nalgebra::U1>,
{
    /// The cost of a replan of `s` under `r` from the estimate `x_hat`.
    pub fn new<M: nalgebra::Dim>(
        s: &SizedScenario<N, NU, M>,
        r: &Receding,
        x_hat: &OVector<f64, N>,
    ) -> Self
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let scale = (x_hat.norm() / s.x0.norm()).max(MIN_STATE_SCALE);
        let l1_scale = 1.0 / (scale * scale);
        let mut lqr = s.lqr.clone();
        lqr.q *= l1_scale;
        lqr.r *= l1_scale;
        Self {
            lqr,
            weights: CostWeights {
                tf: r.horizon,
                state_scale: scale,
                ..CostWeights::from(&s.cost)
            },
        }
    }
}

/// Why a replan near the origin is not worth running (`optimiser.stop_sigmas`,
/// `optimiser.stop_index`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// `‖x̂‖ ≤ stop_sigmas·‖σ‖`: the estimate cannot tell the state from the origin.
    WithinUncertainty,
    /// The live scale-free index reached `stop_index`: every direction is seen already.
    Observable,
    /// The measurement is singular at `x̂` (holonomic's bearing at `x̂1 ≈ 0`), where the EKF
    /// skips its update too: the estimate is the prediction alone, and `J` from there is
    /// dominated by the measurement's blow-up, not comparable to any other replan's.
    Singular,
}

/// The stop rules for an estimate `x̂` with standard deviations `σ`, live scale-free index
/// `index_rel` (NaN while unknown: never a stop) and whether the measurement is defined and
/// well conditioned at `x̂` (`measurement_valid`: the EKF's own test, `Model::is_valid`).
pub fn stop<N: nalgebra::Dim>(
    x_hat: &OVector<f64, N>,
    sigma: &OVector<f64, N>,
    index_rel: f64,
    measurement_valid: bool,
    r: &Receding,
) -> Option<Stop>
where
    DefaultAllocator: nalgebra::allocator::Allocator<N>,
{
    if x_hat.norm() <= r.stop_sigmas * sigma.norm() {
        Some(Stop::WithinUncertainty)
    } else if index_rel >= r.stop_index {
        Some(Stop::Observable)
    } else if !measurement_valid {
        Some(Stop::Singular)
    } else {
        None
    }
}

/// Re-optimises the gains from the estimate `x_hat` over `r.horizon`, warm-started from
/// `in_force` (projected into the `[optimiser]` box), with `[optimiser] start` as a second
/// candidate: a loop still on LQR gains has `k1 = 0`, where `k2…k4` are inert, and on holonomic
/// identical gains on both inputs keep the state on its unobservable ray, so the warm start alone
/// could never leave them. The verdict compares `J` of the result with `J` of `in_force` (not of
/// its projection: those are the gains the loop would keep).
pub fn replan<N: nalgebra::Dim, NU: InputDim, M: nalgebra::Dim>(
    s: &SizedScenario<N, NU, M>,
    x_hat: OVector<f64, N>,
    in_force: &Gains<NU>,
    r: &Receding,
    opts: &SynthesisOptions,
) -> Result<Replan<NU>, SynthesisError>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    if !x_hat.iter().all(|v| v.is_finite()) {
        return Err(SynthesisError::NonFiniteEstimate);
    }
    let cost = ReplanCost::new(s, r, &x_hat);
    let mut evaluator = CostEvaluator::new(&cost.lqr, &s.model, cost.weights, x_hat.clone());
    evaluator.tol = opts.tol;
    let j_before = evaluator
        .evaluate(in_force)
        .map_err(integration("gains in force"))?
        .j;
    let mut sens = SensitivityEvaluator::new(&cost.lqr, &s.model, cost.weights, x_hat);
    sens.tol = opts.tol;
    sens.method = s.optimiser.gradient;
    let mut problem = GainProblem {
        sens,
        bounds: s.optimiser.bounds,
        last: None,
        robust: None,
    };
    let mut candidates = vec![problem.to_unit(in_force.as_array())];
    let cold = problem.to_unit(s.start_gains().as_array());
    if cold != candidates[0] {
        candidates.push(cold);
    }
    let mut search = MultiStart::new(problem.unit_bounds(), &s.optimiser, opts);
    let (best, starts) = search.round(&mut problem, &candidates, &mut |_| {})?;
    let gains = Gains::from_rows(problem.to_gains(&best.x))?;
    let j_after = evaluator.evaluate(&gains).map_err(integration("result"))?.j;
    Ok(Replan {
        gains,
        j_before,
        j_after,
        better: improves(j_before, j_after, r.margin),
        cut_short: starts
            .iter()
            .any(|o| o.termination == super::solver::Termination::Deadline),
        starts,
        iterations: search.iterations,
        evaluations: search.evaluations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{U2, Vector2};

    fn stop_of(x: [f64; 2], index_rel: f64, valid: bool) -> Option<Stop> {
        let r = Receding {
            stop_index: 0.5,
            ..Receding::DEFAULT
        };
        let sigma = Vector2::new(0.1, 0.1);
        stop::<U2>(&Vector2::from(x), &sigma, index_rel, valid, &r)
    }

    #[test]
    fn the_stop_rules_apply_in_order_and_only_where_they_hold() {
        // Inside the 3σ ball: within uncertainty, whatever else holds.
        assert_eq!(
            stop_of([0.1, 0.1], 0.9, false),
            Some(Stop::WithinUncertainty)
        );
        // Outside it: the index next, then the measurement's singular point.
        assert_eq!(stop_of([1.0, 1.0], 0.9, false), Some(Stop::Observable));
        assert_eq!(stop_of([1.0, 1.0], 0.1, false), Some(Stop::Singular));
        assert_eq!(stop_of([1.0, 1.0], f64::NAN, false), Some(Stop::Singular));
        // None of them: the replan runs.
        assert_eq!(stop_of([1.0, 1.0], 0.1, true), None);
        assert_eq!(stop_of([1.0, 1.0], f64::NAN, true), None);
    }
}
