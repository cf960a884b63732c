//! Gain admission at the loop's period: the largest `k1` that keeps the *sampled* closed loop
//! stable.
//!
//! Proposition 1 (`V̇ < 0` for every `k1 ≥ 0`) is a statement about the continuous-time loop.
//! obsloop runs a sampled one: the plant holds `u_k = u(x_k)` over `[t_k, t_{k+1}]` (zero-order
//! hold at the period `T`). The pipeline adds no further delay: tick `k`'s control is computed
//! from tick `k`'s state and is the one the plant integrates over the next period (`sim.rs`'s
//! tick order, which the runtime's plant task follows: it applies the newest control of a past
//! tick, `seq < k`). A late control (a deadline miss) is a fault, not part of this model. With
//! `S = diag(s)` frozen, one tick is
//!
//! `x_{k+1} = Φ(s) x_k`, `Φ(s) = Ad − Bd (K + diag(s) BᵀP)` ([`sampled_closed_loop_into`]),
//!
//! affine in `s`, and for large `s` it is unstable: `Φ ≈ −T·B diag(s) BᵀP`.
//!
//! **The test.** `Φ(s)` is Schur stable iff its spectral radius is below 1; [`is_schur_stable`]
//! decides it without eigenvalues (and without allocating) by repeated squaring:
//! `‖Φ^m‖_F < 1` for some `m = 2^j` proves `ρ < 1`, `|tr Φ^m| > n` proves `ρ > 1`. A set is
//! admitted ([`Admission::check`]) iff
//! 1. every `k1_i` is at most [`Admission::bound`]`[i]`: the first `s_i` at which `Φ(s_i e_i)` loses
//!    stability, found by a geometric scan from 0 and a bisection (input `i` augmented alone), and
//! 2. with two or more inputs augmented, `Φ(s)` is stable at every vertex of the box
//!    `0 ≤ s ≤ k1` (all of them for up to [`MAX_VERTEX_INPUTS`] augmented inputs, else only
//!    `s = k1`).
//!
//! **What that guarantees, precisely.** The law's `S(x)` stays in the box `0 ≤ S_ii ≤ k1_i`.
//! With `k2 = k3 = 0`, `k4 = π/2` it is the vertex `S ≡ diag(k1)` for every `x`, so the loop is
//! exactly `Φ(k1)`: the rule is then necessary and sufficient (the brute-force tests check it at
//! ±5 % of the bound). For any other `S` held constant on an axis (one input augmented) it is
//! exact too, up to an unstable window narrower than the scan's step (ratio [`SCAN_RATIO`]).
//! It does **not** guarantee stability for an `S(x)` that varies from tick to tick inside the
//! box (that needs a common Lyapunov function over the vertices, a stronger and more
//! conservative test that obsloop does not make), nor for a constant `S` strictly inside a
//! multi-input box. A set the rule refuses is one that a realisable constant `S` makes
//! unstable; a set it admits can still be destabilised only by switching `S`.
//! The EKF is left out: the rule is for state feedback (`x̂ = x`).

use core::fmt;

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OMatrix, OVector, U1};

use crate::dims::{Alloc, InputDim};
use crate::gains::Gains;
use crate::plant::zoh;
use crate::scenario::{OptimiserSettings, Scenario, ScenarioError, SizedScenario, WithDims};
use crate::system::{Lqr, LqrAlloc};

/// Squarings [`is_schur_stable`] tries before calling a matrix unstable (`m` up to `2^64`):
/// `ρ = 1 − δ` is proven stable for `δ` down to about `2^{−60}` times the log of its transient.
const SQUARINGS: usize = 64;
/// The scan's first nonzero `s` and the ratio between its steps.
const SCAN_START: f64 = 1e-3;
/// The scan's step ratio: an unstable window narrower than this factor can be missed.
pub const SCAN_RATIO: f64 = 1.25;
/// Where the scan stops: an input whose `S_ii` cannot destabilise the loop (a zero column of
/// `Bd` or row of `BᵀP`) gets this bound.
pub const BOUND_CAP: f64 = 1e15;
/// Bisection steps after the scan (a relative precision of `0.25·2^{−50}`).
const BISECTIONS: usize = 50;
/// Most augmented inputs whose every vertex [`Admission::check`] tests (`2^q − q − 1` vertices).
pub const MAX_VERTEX_INPUTS: usize = 8;

/// Why a gain set is refused at the loop's rate. `Display` allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AdmissionError {
    /// `k1_i` above its own bound.
    Exceeds {
        /// The input `i`.
        index: usize,
        /// Its `k1_i`.
        value: f64,
        /// The largest `k1_i` the loop stays stable with ([`Admission::bound`]).
        bound: f64,
        /// The loop rate, in Hz.
        rate_hz: f64,
    },
    /// Each `k1_i` within its bound, but the inputs of `mask` at their `k1` together unstable.
    Joint {
        /// Bit `i` set for each augmented input `i` of the unstable vertex.
        mask: u64,
        /// The loop rate, in Hz.
        rate_hz: f64,
    },
}

/// A bound as printed: one decimal from 1 up, four below, in exponent form from 1e9.
struct Bound(f64);

impl fmt::Display for Bound {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            b if b >= 1e9 => write!(f, "{b:.3e}"),
            b if b >= 1.0 => write!(f, "{b:.1}"),
            b => write!(f, "{b:.4}"),
        }
    }
}

/// A value as printed: as written up to 1e9, in exponent form beyond (`f64`'s `Display`
/// writes all 309 digits of 1e308, more than a status message holds).
struct Value(f64);

impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            v if v.abs() >= 1e9 || (v != 0.0 && v.abs() < 1e-6) => write!(f, "{v:e}"),
            v => write!(f, "{v}"),
        }
    }
}

impl fmt::Display for AdmissionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Exceeds {
                index,
                value,
                bound,
                rate_hz,
            } => write!(
                f,
                "gains.k1[{index}] = {} exceeds {}, the largest that keeps this loop stable at {} Hz",
                Value(value),
                Bound(bound),
                Value(rate_hz)
            ),
            Self::Joint { mask, rate_hz } => {
                write!(f, "gains.k1 of inputs")?;
                for i in (0..64).filter(|i| (mask >> i) & 1 == 1) {
                    write!(f, " {i}")?;
                }
                write!(
                    f,
                    " together make this loop unstable at {} Hz (each is within its own bound)",
                    Value(rate_hz)
                )
            }
        }
    }
}

impl std::error::Error for AdmissionError {}

/// Is `m` Schur stable (`ρ(m) < 1`)? By repeated squaring, normalised so nothing overflows:
/// `‖m^k‖_F < 1` proves `ρ < 1`, `|tr m^k| > n` proves `ρ > 1` (`|tr m^k| ≤ n ρ^k`); still
/// undecided after [`SQUARINGS`] squarings (`ρ` within about `2^{−60}` of 1) counts as unstable.
/// `a` and `b` are workspace of `m`'s shape; nothing is allocated.
pub fn is_schur_stable<N: Dim>(
    m: &OMatrix<f64, N, N>,
    a: &mut OMatrix<f64, N, N>,
    b: &mut OMatrix<f64, N, N>,
) -> bool
where
    DefaultAllocator: Allocator<N, N>,
{
    let ln_n = (m.nrows() as f64).ln();
    a.copy_from(m);
    // m^k = e^{log_scale}·a.
    let mut log_scale = 0.0;
    for _ in 0..SQUARINGS {
        let norm = a.norm();
        if norm == 0.0 {
            return true;
        }
        if !norm.is_finite() {
            return false;
        }
        let ln_norm = log_scale + norm.ln();
        if ln_norm < 0.0 {
            return true;
        }
        if log_scale + a.trace().abs().ln() > ln_n {
            return false;
        }
        a.unscale_mut(norm);
        a.mul_to(a, b);
        core::mem::swap(a, b);
        log_scale = 2.0 * ln_norm;
    }
    false
}

/// `Φ(s) = Ad − Bd (K + diag(s) BᵀP)` into `out`: one tick of the loop of eq. `TV_opt_ctrl`
/// sampled with a zero-order hold, `S = diag(s)` frozen (`pb = PB`, so each input is the
/// rank-one term `s_i · Bd_i (PB)_iᵀ`). No allocation.
pub fn sampled_closed_loop_into<N: Dim, NU: Dim>(
    phi0: &OMatrix<f64, N, N>,
    bd: &OMatrix<f64, N, NU>,
    pb: &OMatrix<f64, N, NU>,
    s: impl Iterator<Item = (usize, f64)>,
    out: &mut OMatrix<f64, N, N>,
) where
    DefaultAllocator: LqrAlloc<N, NU>,
{
    out.copy_from(phi0);
    for (i, si) in s {
        out.ger(-si, &bd.column(i), &pb.column(i), 1.0);
    }
}

/// The admission rule of one loop (system and period), with its per-input bounds computed once
/// and the workspace for the joint check: [`Admission::check`] allocates nothing.
#[derive(Debug, Clone)]
pub struct Admission<N: Dim, NU: Dim>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<NU>,
{
    rate_hz: f64,
    /// `Φ(0) = Ad − Bd K`, the sampled LQR loop.
    phi0: OMatrix<f64, N, N>,
    bd: OMatrix<f64, N, NU>,
    pb: OMatrix<f64, N, NU>,
    bound: OVector<f64, NU>,
    /// `Φ` of a vertex and the squaring workspace.
    ws: [OMatrix<f64, N, N>; 3],
}

impl<N: Dim, NU: Dim> Admission<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU> + Allocator<NU>,
{
    /// The rule for `lqr`'s loop at `period` seconds (finite, > 0).
    pub fn new(lqr: &Lqr<N, NU>, period: f64) -> Self {
        let (ad, bd) = zoh(&lqr.a, &lqr.b, period);
        let phi0 = ad - &bd * &lqr.k;
        let pb = lqr.bt_p.transpose();
        let p = lqr.b.shape_generic().1;
        let mut a = Self {
            rate_hz: 1.0 / period,
            ws: [phi0.clone(), phi0.clone(), phi0.clone()],
            phi0,
            bd,
            pb,
            bound: OVector::zeros_generic(p, U1),
        };
        for i in 0..p.value() {
            a.bound[i] = a.axis_bound(i);
        }
        a
    }

    /// The loop's rate (Hz).
    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    /// Per input, the largest `k1_i` with which the loop (that input augmented alone) is stable.
    /// 0 when even LQR is unstable at this rate.
    pub fn bound(&self) -> &OVector<f64, NU> {
        &self.bound
    }

    /// Is `Φ(s)` stable, `s` given as `(input, s_i)` pairs (the others 0)?
    fn stable_at(&mut self, s: impl Iterator<Item = (usize, f64)>) -> bool {
        let [phi, a, b] = &mut self.ws;
        sampled_closed_loop_into(&self.phi0, &self.bd, &self.pb, s, phi);
        is_schur_stable(phi, a, b)
    }

    /// The first `s` at which `Φ(s e_i)` is unstable, to the bisection's precision (its stable
    /// end): a geometric scan from [`SCAN_START`] by [`SCAN_RATIO`], then [`BISECTIONS`] halvings.
    fn axis_bound(&mut self, i: usize) -> f64 {
        if !self.stable_at(core::iter::empty()) {
            return 0.0;
        }
        let (mut lo, mut hi) = (0.0, SCAN_START);
        while self.stable_at(core::iter::once((i, hi))) {
            if hi >= BOUND_CAP {
                return BOUND_CAP;
            }
            (lo, hi) = (hi, hi * SCAN_RATIO);
        }
        for _ in 0..BISECTIONS {
            let mid = 0.5 * (lo + hi);
            if self.stable_at(core::iter::once((i, mid))) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// Admits `k1` (one value per input, each already validated `≥ 0`) at this rate, or says
    /// why not (see the module doc for what admission guarantees). No allocation.
    pub fn check(&mut self, k1: &[f64]) -> Result<(), AdmissionError> {
        let rate_hz = self.rate_hz;
        for (index, (&value, &bound)) in k1.iter().zip(self.bound.iter()).enumerate() {
            if value > bound {
                return Err(AdmissionError::Exceeds {
                    index,
                    value,
                    bound,
                    rate_hz,
                });
            }
        }
        let on = k1
            .iter()
            .enumerate()
            .filter(|(i, v)| **v > 0.0 && *i < 64)
            .fold(0u64, |m, (i, _)| m | 1 << i);
        let every = on.count_ones() as usize <= MAX_VERTEX_INPUTS;
        for mask in subsets(on).filter(|m| m.count_ones() >= 2 && (every || *m == on)) {
            let s = k1
                .iter()
                .copied()
                .enumerate()
                .filter(|(i, _)| *i < 64 && (mask >> i) & 1 == 1);
            if !self.stable_at(s) {
                return Err(AdmissionError::Joint { mask, rate_hz });
            }
        }
        Ok(())
    }
}

/// A scenario's bounds at one rate and the verdict on a gain set, as `evaluate`, `optimise` and
/// `run` report them.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RateBounds {
    /// The loop rate, in Hz.
    pub rate_hz: f64,
    /// Per input, the largest `k1_i` that keeps the loop stable ([`Admission::bound`]).
    pub k1_max: Vec<f64>,
    /// Why the gain set is refused at this rate (`None`: admitted).
    pub refused: Option<String>,
}

impl RateBounds {
    /// `s`'s loop at `rate_hz` (finite, > 0) and the verdict on `gains`.
    pub fn of<N: Dim, NU: InputDim, M: Dim>(
        s: &SizedScenario<N, NU, M>,
        rate_hz: f64,
        gains: &Gains<NU>,
    ) -> (Self, Admission<N, NU>)
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let mut a = Admission::new(&s.lqr, 1.0 / rate_hz);
        let refused = a
            .check(gains.as_array()[0].as_slice())
            .err()
            .map(|e| e.to_string());
        let rb = Self {
            rate_hz,
            k1_max: a.bound().as_slice().to_vec(),
            refused,
        };
        (rb, a)
    }
}

/// [`RateBounds::of`] a scenario's own gains (`[gains]`) at `rate_hz`.
pub fn scenario_bounds(sc: &Scenario, rate_hz: f64) -> Result<RateBounds, ScenarioError> {
    struct AtRate(f64);
    impl WithDims for AtRate {
        type Output = RateBounds;
        fn run<N: Dim, NU: InputDim, M: Dim>(self, s: &SizedScenario<N, NU, M>) -> RateBounds
        where
            DefaultAllocator: Alloc<N, NU, M>,
        {
            RateBounds::of(s, self.0, &s.gains).0
        }
    }
    sc.with_dims(AtRate(rate_hz))
}

/// Every subset of the bits of `set`, as masks (Gosper-free: `sub = (sub − 1) & set`).
fn subsets(set: u64) -> impl Iterator<Item = u64> {
    let mut sub = Some(set);
    core::iter::from_fn(move || {
        let cur = sub?;
        sub = (cur != 0).then(|| cur.wrapping_sub(1) & set);
        Some(cur)
    })
}

/// Clips the `[optimiser]` box's `k1` range, and its start's `k1`, to the smallest per-input
/// bound of `bound`, so a synthesis never proposes a set the rule refuses on its own bounds (a
/// joint refusal remains possible on a coupled system, and is the controller's to make).
pub fn clip_optimiser_box<NU: Dim>(o: &mut OptimiserSettings, bound: &OVector<f64, NU>)
where
    DefaultAllocator: Allocator<NU>,
{
    let cap = bound.iter().copied().fold(f64::INFINITY, f64::min);
    let [lo, hi] = &mut o.bounds[0];
    *hi = hi.min(cap).max(*lo);
    let hi = *hi;
    o.start.k1.iter_mut().for_each(|k| *k = k.min(hi));
}

/// `s` with its optimiser box clipped for a loop at `rate_hz` ([`clip_optimiser_box`]).
pub fn clipped_to_rate<N: Dim, NU: InputDim, M: Dim>(
    s: &SizedScenario<N, NU, M>,
    rate_hz: f64,
) -> SizedScenario<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    let mut out = s.clone();
    let a = Admission::new(&s.lqr, 1.0 / rate_hz);
    clip_optimiser_box(&mut out.optimiser, a.bound());
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Const, DMatrix, SMatrix};

    /// The spectral radius by eigenvalues (independent of the squaring test).
    fn rho(m: &DMatrix<f64>) -> f64 {
        m.complex_eigenvalues()
            .iter()
            .map(|z| z.norm())
            .fold(0.0, f64::max)
    }

    fn decide(m: &DMatrix<f64>) -> bool {
        let (mut a, mut b) = (m.clone(), m.clone());
        is_schur_stable(m, &mut a, &mut b)
    }

    #[test]
    fn squaring_test_agrees_with_eigenvalues_on_random_matrices() {
        let mut rng = crate::rng::SplitMix64(7);
        let mut checked = 0;
        for trial in 0..400 {
            let n = 1 + trial % 7;
            let m = DMatrix::from_fn(n, n, |_, _| rng.next_f64() * 2.0 - 1.0);
            let r = rho(&m);
            if r == 0.0 {
                continue;
            }
            // Scale to a radius just inside or outside 1.
            let target = if trial % 2 == 0 { 0.999 } else { 1.001 };
            let scaled = &m * (target / r);
            assert_eq!(decide(&scaled), target < 1.0, "n = {n}: {scaled}");
            checked += 1;
        }
        assert!(checked > 350);
    }

    #[test]
    fn squaring_test_handles_transients_nilpotents_and_rotations() {
        // Non-normal: ‖m‖ ≈ 1e3 but ρ = 0.99.
        assert!(decide(&DMatrix::from_row_slice(
            2,
            2,
            &[0.99, 1e3, 0.0, 0.99]
        )));
        assert!(decide(&DMatrix::from_row_slice(
            2,
            2,
            &[0.0, 1e6, 0.0, 0.0]
        )));
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let rot = DMatrix::from_row_slice(2, 2, &[c, -s, s, c]);
        assert!(!decide(&(&rot * 1.0001)));
        assert!(decide(&(&rot * 0.9999)));
        // Within rounding of ρ = 1 the answer is rounding's; 1e-9 off it is not.
        assert!(!decide(&(&rot * (1.0 + 1e-9))));
        assert!(decide(&(&rot * (1.0 - 1e-9))));
        assert!(!decide(&DMatrix::from_element(2, 2, f64::NAN)));
    }

    #[test]
    fn holonomic_bound_is_the_closed_form() {
        // A = 0, B = Q = R = I: P = K = I and Φ(s) = diag(1 − T(1 + s_i)), stable iff
        // s_i < 2/T − 1.
        let sc = crate::scenario::Scenario::load("holonomic").unwrap();
        let lqr = crate::scenario::SizedScenario::<Const<2>, Const<2>, Const<1>>::fixed(&sc)
            .unwrap()
            .lqr;
        assert!((lqr.p - SMatrix::<f64, 2, 2>::identity()).abs().max() < 1e-9);
        for hz in [10.0, 1000.0, 10_000.0] {
            let mut a = Admission::new(&lqr, 1.0 / hz);
            let exact = 2.0 * hz - 1.0;
            for b in a.bound().iter() {
                assert!((b - exact).abs() < 1e-6 * exact, "{hz} Hz: {b} vs {exact}");
            }
            assert!(a.check(&[0.99 * exact, 0.99 * exact]).is_ok());
            let e = a.check(&[0.0, 1.01 * exact]).unwrap_err();
            assert!(matches!(e, AdmissionError::Exceeds { index: 1, .. }), "{e}");
        }
    }

    #[test]
    fn subsets_lists_every_subset_once() {
        let mut v: Vec<u64> = subsets(0b1011).collect();
        v.sort();
        assert_eq!(v, vec![0, 1, 2, 3, 8, 9, 10, 11]);
        assert_eq!(subsets(0).collect::<Vec<_>>(), vec![0]);
    }

    #[test]
    fn reasons_name_the_bound_and_the_rate_and_fit_a_status_message() {
        let e = AdmissionError::Exceeds {
            index: 0,
            value: 5000.0,
            bound: 1998.99999,
            rate_hz: 1000.0,
        };
        let s = e.to_string();
        assert_eq!(
            s,
            "gains.k1[0] = 5000 exceeds 1999.0, the largest that keeps this loop stable at 1000 Hz"
        );
        let j = AdmissionError::Joint {
            mask: (1 << 16) - 1,
            rate_hz: 100_000.0,
        };
        assert!(j.to_string().contains("inputs 0 1 2"), "{j}");
        // The status message's reason holds 160 bytes; the longest Exceeds reason fits.
        let worst = AdmissionError::Exceeds {
            index: 31,
            value: -f64::MIN_POSITIVE * 3.3,
            bound: BOUND_CAP,
            rate_hz: 1e5 / 3.0,
        };
        assert!(
            worst.to_string().len() <= 160,
            "{}",
            worst.to_string().len()
        );
    }
}
