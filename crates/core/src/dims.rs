//! System sizes and time spans: the one place that says how large a scenario may be and how
//! long any duration, timeout or delay may be ([`MAX_SECONDS`]), and the nalgebra
//! dimension plumbing that lets every formula be written once for compile-time sizes
//! (`Const<k>`, the small built-in examples) and run-time sizes (`Dyn`, everything else).
//!
//! Generic code takes `N: Dim` (states), `P: Dim` (inputs), `M: Dim` (outputs) and asks for
//! `DefaultAllocator: Alloc<N, P, M>`, the single bound that bundles every matrix shape the
//! mathematics uses (supertraits of a where-clause are elaborated, so one line suffices).

use nalgebra::allocator::Allocator;
use nalgebra::{Const, DMatrix, DefaultAllocator, Dim, Dyn, OMatrix, U1, U4};

use crate::real::{Dual, Real};

/// Most states `n` a scenario may have in `evaluate`, `optimise`, `simulate`, `reproduce` and
/// `gains push` (the CARE and the cost integration are tested to this size).
pub const MAX_STATES: usize = 50;
/// Most inputs `p` (every command). Also the width of the dual numbers at run-time sizes.
pub const MAX_INPUTS: usize = 16;
/// Most outputs `m` in the offline commands.
pub const MAX_OUTPUTS: usize = 50;
/// Most states and outputs in `obsloop run`: the fixed capacity of the message payloads
/// (`runtime::msg::MAX_DIM`; raised from 8 with contract v2).
pub const MAX_RUN_DIM: usize = 32;
/// Most states in `obsloop run`.
pub const MAX_RUN_STATES: usize = MAX_RUN_DIM;
/// Most inputs in `obsloop run`: the optimiser process runs the offline synthesis.
pub const MAX_RUN_INPUTS: usize = if MAX_INPUTS < MAX_RUN_DIM {
    MAX_INPUTS
} else {
    MAX_RUN_DIM
};
/// Most outputs in `obsloop run`.
pub const MAX_RUN_OUTPUTS: usize = MAX_RUN_DIM;

/// One size limit: the field it bounds, its value, and where it applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limit {
    /// The size it bounds, as printed (`states n`, `inputs p`, `outputs m`).
    pub what: &'static str,
    /// The scenario field whose shape sets this size.
    pub field: &'static str,
    /// The largest value allowed.
    pub max: usize,
}

/// The limits of the offline commands, as `(n, p, m)`.
pub const LIMITS: [Limit; 3] = [
    Limit {
        what: "states n",
        field: "system.a",
        max: MAX_STATES,
    },
    Limit {
        what: "inputs p",
        field: "system.b",
        max: MAX_INPUTS,
    },
    Limit {
        what: "outputs m",
        field: "measurement",
        max: MAX_OUTPUTS,
    },
];

/// The limits of `obsloop run`, as `(n, p, m)`.
pub const RUN_LIMITS: [Limit; 3] = [
    Limit {
        what: "states n",
        field: "system.a",
        max: MAX_RUN_STATES,
    },
    Limit {
        what: "inputs p",
        field: "system.b",
        max: MAX_RUN_INPUTS,
    },
    Limit {
        what: "outputs m",
        field: "measurement",
        max: MAX_RUN_OUTPUTS,
    },
];

/// The first of `limits` that `(n, p, m)` exceeds: the field that sets that size, and a message
/// naming the limit.
pub fn exceeded(
    limits: &[Limit; 3],
    n: usize,
    p: usize,
    m: usize,
) -> Option<(&'static str, String)> {
    limits
        .iter()
        .zip([n, p, m])
        .find(|(l, v)| *v > l.max)
        .map(|(l, v)| {
            (
                l.field,
                format!("{} = {v} exceeds obsloop's limit of {}", l.what, l.max),
            )
        })
}

/// The longest duration, timeout or delay any option or scenario field may name, in seconds
/// (one day): `--duration`, `runtime.duration_s`, `--gain-delay`, `--connect-timeout`,
/// `gains push --timeout`, `watch`/`bridge --duration`, `top --wait`. Far below where seconds
/// stop fitting a monotonic clock in nanoseconds (u64 ns wraps after 584 years), so every
/// deadline computed from one is exact.
pub const MAX_SECONDS: f64 = 86_400.0;

/// Most initial states in a robust design's set (`[cost] x0_set`, `--x0-set`): each is one
/// evaluation of `J` and its gradient per optimiser iteration.
pub const MAX_X0_SET: usize = 10_000;

/// `v` as a span of seconds in `[0, MAX_SECONDS]` (`0` only with `allow_zero`), or what is wrong
/// with it, naming the value and the bound (the caller names the field).
pub fn check_seconds(v: f64, allow_zero: bool) -> Result<f64, String> {
    let low_ok = v > 0.0 || (allow_zero && v == 0.0);
    if v.is_finite() && low_ok && v <= MAX_SECONDS {
        return Ok(v);
    }
    let low = if allow_zero { ">=" } else { ">" };
    // As typed, for the values a bound is about (`1e308`, not 309 digits).
    let got = if v.abs() >= 1e9 && v.is_finite() {
        format!("{v:e}")
    } else {
        v.to_string()
    };
    Err(format!(
        "must be a number of seconds {low} 0 and at most {MAX_SECONDS} (one day), got {got}"
    ))
}

/// Every matrix and vector shape the mathematics allocates, for states `N`, inputs `P` and
/// outputs `M`. A blanket impl makes `DefaultAllocator` satisfy it at every size.
pub trait Alloc<N: Dim, P: Dim, M: Dim>:
    Allocator<N, N>
    + Allocator<N, P>
    + Allocator<P, N>
    + Allocator<P, P>
    + Allocator<M, N>
    + Allocator<N, M>
    + Allocator<M, M>
    + Allocator<N>
    + Allocator<P>
    + Allocator<M>
    + Allocator<U1, N>
    + Allocator<U1, P>
    + Allocator<U1, M>
    + Allocator<U4, P>
{
}

impl<N: Dim, P: Dim, M: Dim> Alloc<N, P, M> for DefaultAllocator where
    DefaultAllocator: Allocator<N, N>
        + Allocator<N, P>
        + Allocator<P, N>
        + Allocator<P, P>
        + Allocator<M, N>
        + Allocator<N, M>
        + Allocator<M, M>
        + Allocator<N>
        + Allocator<P>
        + Allocator<M>
        + Allocator<U1, N>
        + Allocator<U1, P>
        + Allocator<U1, M>
        + Allocator<U4, P>
{
}

/// The `R × C` matrix of a dynamically sized one (validated to that shape at load).
pub fn sized<R: Dim, C: Dim>(m: &DMatrix<f64>, r: R, c: C) -> OMatrix<f64, R, C>
where
    DefaultAllocator: Allocator<R, C>,
{
    assert_eq!(
        (m.nrows(), m.ncols()),
        (r.value(), c.value()),
        "dims::sized: dimension dispatch mismatch"
    );
    OMatrix::from_column_slice_generic(r, c, m.as_slice())
}

/// The dual number of eq. `XK_0_dot` for `P` inputs: one infinitesimal per gain `k_{j,i}`.
///
/// At compile-time sizes it is exactly `4·P` wide. At run-time sizes the width is picked per
/// call from `p`: the narrowest of [`DUAL_WIDTHS`] inputs with room for it, so at most half of
/// the infinitesimals are padding (one fixed width of [`MAX_INPUTS`] made the gradient of a
/// 4-input system do four times the work it needs).
pub trait InputDim: Dim {
    /// Runs `f` with the dual number for `p` inputs of this dimension.
    fn with_gain_dual<F: WithGainDual>(p: usize, f: F) -> F::Output;
}

/// A computation generic over the dual number type (a closure generic over a type, which Rust
/// has no syntax for): see [`InputDim::with_gain_dual`].
pub trait WithGainDual {
    /// What the computation returns.
    type Output;
    /// Runs the computation with dual number type `D`.
    fn run<D: GainDual>(self) -> Self::Output;
}

/// The input counts run-time sizes have a dual number for (up to [`MAX_INPUTS`]).
pub const DUAL_WIDTHS: [usize; 5] = [1, 2, 4, 8, 16];
const _: () = assert!(DUAL_WIDTHS[DUAL_WIDTHS.len() - 1] == MAX_INPUTS);

impl<const P: usize> InputDim for Const<P> {
    #[inline]
    fn with_gain_dual<F: WithGainDual>(_p: usize, f: F) -> F::Output {
        f.run::<Dual<4, P>>()
    }
}

impl InputDim for Dyn {
    #[inline]
    fn with_gain_dual<F: WithGainDual>(p: usize, f: F) -> F::Output {
        match p {
            0 | 1 => f.run::<Dual<4, 1>>(),
            2 => f.run::<Dual<4, 2>>(),
            3 | 4 => f.run::<Dual<4, 4>>(),
            5..=8 => f.run::<Dual<4, 8>>(),
            9..=MAX_INPUTS => f.run::<Dual<4, MAX_INPUTS>>(),
            _ => panic!("dims: p = {p} inputs exceeds MAX_INPUTS = {MAX_INPUTS} (checked at load)"),
        }
    }
}

/// A dual number whose infinitesimals are indexed by gain `(j, i)` (`k_{j+1}` of input `i`).
pub trait GainDual: Real {
    /// How many inputs' gains it has infinitesimals for.
    const INPUTS: usize;
    /// The value `re` with infinitesimal parts `eps(j, i)` for `i < p` (the others zero).
    fn from_parts(re: f64, eps: impl Fn(usize, usize) -> f64, p: usize) -> Self;
    /// The value `re` with the infinitesimals stored as `rows` (`4·p` reals: gain `k_{j+1}` of
    /// the `p` inputs, row by row), the others zero.
    fn from_rows(re: f64, rows: &[f64], p: usize) -> Self;
    /// Stores the infinitesimals as `rows` (the layout of [`GainDual::from_rows`]).
    fn write_rows(&self, rows: &mut [f64], p: usize);
}

impl<const B: usize> GainDual for Dual<4, B> {
    const INPUTS: usize = B;
    #[inline]
    fn from_parts(re: f64, eps: impl Fn(usize, usize) -> f64, p: usize) -> Self {
        Dual {
            re,
            eps: std::array::from_fn(|j| {
                std::array::from_fn(|i| if i < p { eps(j, i) } else { 0.0 })
            }),
        }
    }
    #[inline]
    fn from_rows(re: f64, rows: &[f64], p: usize) -> Self {
        let mut eps = [[0.0; B]; 4];
        // `p == B` at compile-time sizes: fixed-length copies, not a memcpy call per row.
        if p == B {
            for (e, r) in eps.iter_mut().zip(rows.chunks_exact(B)) {
                e.copy_from_slice(r);
            }
        } else {
            for (e, r) in eps.iter_mut().zip(rows.chunks_exact(p)) {
                e[..p].copy_from_slice(r);
            }
        }
        Dual { re, eps }
    }
    #[inline]
    fn write_rows(&self, rows: &mut [f64], p: usize) {
        if p == B {
            for (r, e) in rows.chunks_exact_mut(B).zip(&self.eps) {
                r.copy_from_slice(e);
            }
        } else {
            for (r, e) in rows.chunks_exact_mut(p).zip(&self.eps) {
                r.copy_from_slice(&e[..p]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Width;
    impl WithGainDual for Width {
        type Output = usize;
        fn run<D: GainDual>(self) -> usize {
            D::INPUTS
        }
    }

    #[test]
    fn run_time_sizes_get_the_narrowest_dual_with_room_for_every_input() {
        for p in 1..=MAX_INPUTS {
            let w = Dyn::with_gain_dual(p, Width);
            let narrowest = DUAL_WIDTHS.into_iter().find(|&w| w >= p).unwrap();
            assert_eq!(w, narrowest, "p = {p}");
            assert!(w < 2 * p, "p = {p}: width {w} is mostly padding");
        }
        assert_eq!(Const::<3>::with_gain_dual(3, Width), 3);
    }

    #[test]
    fn seconds_above_the_bound_or_not_finite_are_refused_naming_value_and_bound() {
        assert_eq!(check_seconds(MAX_SECONDS, false), Ok(MAX_SECONDS));
        assert_eq!(check_seconds(0.0, true), Ok(0.0));
        for (v, zero, shown) in [
            (1e308, false, "got 1e308"),
            (1e19, true, "got 1e19"),
            (86_400.5, true, "got 86400.5"),
            (f64::INFINITY, true, "got inf"),
            (f64::NAN, true, "got NaN"),
        ] {
            let e = check_seconds(v, zero).unwrap_err();
            assert!(e.ends_with(shown) && e.contains("at most 86400"), "{e}");
        }
        assert!(check_seconds(0.0, false).is_err());
        assert!(check_seconds(-1.0, true).is_err());
        // The bound in nanoseconds, added to any monotonic reading of a century, still fits.
        const { assert!((MAX_SECONDS * 1e9) as u64 <= u64::MAX - 100 * 365 * 86_400 * 1_000_000_000) };
    }
}
