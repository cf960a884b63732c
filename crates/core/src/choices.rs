//! The closed choices of a scenario's settings, below everything that acts on them: which
//! observability measure the cost rewards ([`Objective`]), how the gradient is computed
//! ([`GradientMethod`]) and how a set of starts is aggregated ([`Aggregate`]). The scenario
//! names them and the evaluators (`crate::cost`, `crate::sensitivity`, `crate::robust`) act on
//! them, so they live apart from both.

use std::str::FromStr;

/// Which measure `φ` of the discounted Gramian `W_α(t_f) = ∫₀^{t_f} e^{−αt} G(t) dt` the cost
/// rewards, `G` the integrand of eq. `EmpObsGram`. `J = ∫₀^{t_f} l1 dt − w·φ(W_α(t_f))`.
///
/// | objective | `φ(W)` | power mean of `λ(W)` |
/// |---|---|---|
/// | `trace` (the paper's) | `tr W` | arithmetic (times `n`) |
/// | `log_det` | `log det(W + δI) / n` | ln of the geometric (D-optimal) |
/// | `inv_trace` | `ln n − ln tr((W + δI)⁻¹)` | ln of the harmonic (A-optimal) |
/// | `min_eig` | `−ln(Σ (λ_i + δ)^{−q})/q`, `q` = [`crate::cost::MIN_EIG_POWER`] | ln of a smooth minimum (E-optimal) |
///
/// For `trace` that is the paper's `J = ∫ (l1 − w·l2) dt` exactly, because
/// `l2 = e^{−αt} tr G(t)`; it is computed as before (the running cost `x_{n+1}`). The other three
/// reward the logarithm of a mean eigenvalue, so scaling the output (its units) by `c` shifts `J`
/// by the constant `−2w ln c` and leaves the optimal gains unchanged; `w` is the cost of one
/// e-fold of the measure. The trace has no such invariance: how much observability is worth
/// depends on the units of `y`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// `tr W`: the paper's `l2` (default).
    #[default]
    Trace,
    /// `ln λ_min(W)`, smoothed by a power mean.
    MinEig,
    /// `log det(W + δI) / n`.
    LogDet,
    /// `−ln tr((W + δI)⁻¹)` (plus `ln n`).
    InvTrace,
}

impl Objective {
    /// Every objective, in the order of [`crate::cost::ObjectiveReport::j`].
    pub const ALL: [Objective; 4] = [Self::Trace, Self::MinEig, Self::LogDet, Self::InvTrace];

    /// The name in scenario files and on the command line (`[cost] objective`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Trace => "trace",
            Self::MinEig => "min_eig",
            Self::LogDet => "log_det",
            Self::InvTrace => "inv_trace",
        }
    }
}

impl crate::names::Named for Objective {
    const ALL: &'static [Self] = &Self::ALL;
    fn name(self) -> &'static str {
        self.as_str()
    }
}

impl std::fmt::Display for Objective {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How `crate::sensitivity::SensitivityEvaluator` computes `∂J/∂k` (`[optimiser] gradient`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GradientMethod {
    /// The forward sensitivities of eq. `XK_0_dot` (`4p` directions of every state).
    Forward,
    /// The adjoint sweep of `crate::adjoint` (one adjoint of every state).
    Adjoint,
    /// Forward below [`ADJOINT_FROM_STATES`] states, adjoint from there.
    #[default]
    Auto,
}

/// Smallest `n` at which `auto` takes the adjoint: where the two cost the same in
/// `cargo bench --bench scaling` (figures in docs/measurements/2026-12-22-scaling.md). The
/// built-in examples below it (holonomic, consensus) keep the paper's forward sensitivities at
/// compile-time sizes.
pub const ADJOINT_FROM_STATES: usize = 4;

impl crate::names::Named for GradientMethod {
    const ALL: &'static [Self] = &[Self::Forward, Self::Adjoint, Self::Auto];
    fn name(self) -> &'static str {
        match self {
            Self::Forward => "forward",
            Self::Adjoint => "adjoint",
            Self::Auto => "auto",
        }
    }
}

impl GradientMethod {
    /// `Forward` or `Adjoint` for `n` states.
    pub fn resolve(self, n: usize) -> Self {
        match self {
            Self::Auto if n >= ADJOINT_FROM_STATES => Self::Adjoint,
            Self::Auto => Self::Forward,
            m => m,
        }
    }
}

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
