//! Scalars the paper's formulas are evaluated in: `f64` on the hot path, and a forward-mode dual
//! number when the optimiser needs exact derivatives of the same formulas (eq. `XK_0_dot`).
//!
//! Writing each formula once, generic over [`Real`], is what keeps the controller the optimiser
//! differentiates identical to the controller the loop runs.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub, SubAssign};

use num_traits::{One, Zero};

/// The arithmetic the paper's formulas need.
pub trait Real:
    Copy
    + Debug
    + PartialEq
    + 'static
    + Zero
    + One
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Add<f64, Output = Self>
    + Mul<f64, Output = Self>
{
    /// `v` as a constant (no derivative parts).
    fn from_f64(v: f64) -> Self;
    /// The value without derivative parts.
    fn re(self) -> f64;
    /// The exponential function.
    fn exp(self) -> Self;
    /// Sine, in radians.
    fn sin(self) -> Self;
    /// Cosine, in radians.
    fn cos(self) -> Self;
    /// Square root.
    fn sqrt(self) -> Self;
    /// The four-quadrant angle of `(x, self)`, in `(−π, π]`.
    fn atan2(self, x: Self) -> Self;
    /// Integer power.
    fn powi(self, n: i32) -> Self;
}

impl Real for f64 {
    #[inline]
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline]
    fn re(self) -> f64 {
        self
    }
    #[inline]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline]
    fn sin(self) -> Self {
        f64::sin(self)
    }
    #[inline]
    fn cos(self) -> Self {
        f64::cos(self)
    }
    #[inline]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline]
    fn atan2(self, x: Self) -> Self {
        f64::atan2(self, x)
    }
    #[inline]
    fn powi(self, n: i32) -> Self {
        f64::powi(self, n)
    }
}

/// Forward-mode dual number `re + Σ eps[a][b]·ε_ab` with `A·B` independent infinitesimals.
///
/// The two-level shape lets a gain set `k1…k4` of `P` inputs be `Dual<4, P>` without const
/// arithmetic on generics (`4·P` is not expressible in stable Rust).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dual<const A: usize, const B: usize> {
    /// The value.
    pub re: f64,
    /// The derivative with respect to each independent variable `(a, b)`.
    pub eps: [[f64; B]; A],
}

impl<const A: usize, const B: usize> Dual<A, B> {
    /// The constant `re` (all derivative parts zero).
    pub const fn constant(re: f64) -> Self {
        Self {
            re,
            eps: [[0.0; B]; A],
        }
    }

    /// The independent variable number `(a, b)` with value `re`.
    pub fn variable(re: f64, a: usize, b: usize) -> Self {
        let mut d = Self::constant(re);
        d.eps[a][b] = 1.0;
        d
    }

    /// `f(re) + f'(re)·eps`: the chain rule for a scalar function.
    #[inline]
    fn chain(self, value: f64, slope: f64) -> Self {
        let mut eps = self.eps;
        for row in eps.iter_mut() {
            for e in row.iter_mut() {
                *e *= slope;
            }
        }
        Self { re: value, eps }
    }

    #[inline]
    fn zip(self, o: Self, f: impl Fn(f64, f64) -> f64) -> [[f64; B]; A] {
        let mut eps = self.eps;
        for (row, orow) in eps.iter_mut().zip(o.eps.iter()) {
            for (e, oe) in row.iter_mut().zip(orow.iter()) {
                *e = f(*e, *oe);
            }
        }
        eps
    }
}

impl<const A: usize, const B: usize> Zero for Dual<A, B> {
    fn zero() -> Self {
        Self::constant(0.0)
    }
    fn is_zero(&self) -> bool {
        self.re == 0.0 && self.eps.iter().flatten().all(|e| *e == 0.0)
    }
}

impl<const A: usize, const B: usize> One for Dual<A, B> {
    fn one() -> Self {
        Self::constant(1.0)
    }
}

impl<const A: usize, const B: usize> Add for Dual<A, B> {
    type Output = Self;
    #[inline]
    fn add(self, o: Self) -> Self {
        Self {
            re: self.re + o.re,
            eps: self.zip(o, |a, b| a + b),
        }
    }
}

impl<const A: usize, const B: usize> Sub for Dual<A, B> {
    type Output = Self;
    #[inline]
    fn sub(self, o: Self) -> Self {
        Self {
            re: self.re - o.re,
            eps: self.zip(o, |a, b| a - b),
        }
    }
}

impl<const A: usize, const B: usize> Mul for Dual<A, B> {
    type Output = Self;
    #[inline]
    // The product rule adds: `d(ab) = da·b + a·db`.
    #[allow(clippy::suspicious_arithmetic_impl)]
    fn mul(self, o: Self) -> Self {
        let (a, b) = (self.re, o.re);
        Self {
            re: a * b,
            eps: self.zip(o, |da, db| da * b + a * db),
        }
    }
}

impl<const A: usize, const B: usize> Div for Dual<A, B> {
    type Output = Self;
    #[inline]
    fn div(self, o: Self) -> Self {
        let (a, b) = (self.re, o.re);
        let inv = 1.0 / b;
        Self {
            re: a * inv,
            eps: self.zip(o, |da, db| (da - a * inv * db) * inv),
        }
    }
}

impl<const A: usize, const B: usize> Neg for Dual<A, B> {
    type Output = Self;
    #[inline]
    fn neg(self) -> Self {
        self.chain(-self.re, -1.0)
    }
}

impl<const A: usize, const B: usize> Add<f64> for Dual<A, B> {
    type Output = Self;
    #[inline]
    fn add(mut self, o: f64) -> Self {
        self.re += o;
        self
    }
}

impl<const A: usize, const B: usize> Mul<f64> for Dual<A, B> {
    type Output = Self;
    #[inline]
    fn mul(self, o: f64) -> Self {
        self.chain(self.re * o, o)
    }
}

macro_rules! assign_ops {
    ($($tr:ident $f:ident $op:tt),*) => {$(
        impl<const A: usize, const B: usize> $tr for Dual<A, B> {
            #[inline]
            fn $f(&mut self, o: Self) {
                *self = *self $op o;
            }
        }
    )*};
}
assign_ops!(AddAssign add_assign +, SubAssign sub_assign -, MulAssign mul_assign *, DivAssign div_assign /);

impl<const A: usize, const B: usize> Real for Dual<A, B> {
    fn from_f64(v: f64) -> Self {
        Self::constant(v)
    }
    #[inline]
    fn re(self) -> f64 {
        self.re
    }
    #[inline]
    fn exp(self) -> Self {
        let e = self.re.exp();
        self.chain(e, e)
    }
    #[inline]
    fn sin(self) -> Self {
        self.chain(self.re.sin(), self.re.cos())
    }
    #[inline]
    fn cos(self) -> Self {
        self.chain(self.re.cos(), -self.re.sin())
    }
    #[inline]
    fn sqrt(self) -> Self {
        let s = self.re.sqrt();
        self.chain(s, 0.5 / s)
    }
    #[inline]
    fn atan2(self, x: Self) -> Self {
        let (y0, x0) = (self.re, x.re);
        let r2 = x0 * x0 + y0 * y0;
        Self {
            re: y0.atan2(x0),
            eps: self.zip(x, |dy, dx| (x0 * dy - y0 * dx) / r2),
        }
    }
    #[inline]
    fn powi(self, n: i32) -> Self {
        self.chain(self.re.powi(n), f64::from(n) * self.re.powi(n - 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd(f: impl Fn(f64) -> f64, x: f64) -> f64 {
        let h = 1e-6;
        (f(x + h) - f(x - h)) / (2.0 * h)
    }

    #[test]
    fn derivatives_match_central_differences() {
        let x0 = 0.7;
        let g = |x: Dual<1, 1>| (x.sin() * x.exp() + x.sqrt() / (x + 2.0)).powi(3) - x.cos();
        let gf = |x: f64| (x.sin() * x.exp() + x.sqrt() / (x + 2.0)).powi(3) - x.cos();
        let d = g(Dual::variable(x0, 0, 0));
        assert!((d.re - gf(x0)).abs() < 1e-15);
        assert!((d.eps[0][0] - fd(gf, x0)).abs() < 1e-8, "{d:?}");
    }

    #[test]
    fn atan2_partials_are_the_polar_angle_gradient() {
        let y = Dual::<1, 2>::variable(0.3, 0, 0);
        let x = Dual::<1, 2>::variable(-1.2, 0, 1);
        let a = y.atan2(x);
        let r2 = 0.3f64.powi(2) + 1.2f64.powi(2);
        assert!((a.eps[0][0] - (-1.2 / r2)).abs() < 1e-15);
        assert!((a.eps[0][1] - (-0.3 / r2)).abs() < 1e-15);
    }
}
