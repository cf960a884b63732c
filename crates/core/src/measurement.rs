//! Measurement models `y = h(x)` behind one trait: the paper's ratio ("bearing-only") outputs,
//! bearing angles and ranges to fixed beacons (single-beacon and long-baseline navigation), and a
//! linear `y = Cx` for checks against linear theory.

use std::f64::consts::PI;

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OMatrix, OVector, U1};

use crate::real::Real;

/// Smallest `|x_den| / max(‖x‖, 1)` for which a ratio output is trusted.
pub const RATIO_MIN_REL_DEN: f64 = 1e-6;
/// Smallest beacon distance for which a bearing or range output is defined.
pub const BEACON_MIN_DISTANCE: f64 = 1e-9;

/// A measurement `y = h(x) ∈ R^M` of a state `x ∈ R^N`.
///
/// The `_into` methods write into a preallocated output (the sensor and the EKF call them every
/// tick); the others are conveniences that return a new value.
///
/// Contract: a model is immutable data read through `&self` (no interior mutability), because
/// the optimiser's parallel starts read one model from several threads. The built-in models
/// are plain numbers; a `Sync` bound cannot say so for generic sizes, since nalgebra's
/// `Allocator::Buffer` is not provably `Sync` through a generic `Dim`.
pub trait Measurement<N: Dim, M: Dim>
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    /// The number of outputs.
    fn m(&self) -> M;
    /// `h(x)` into `y`, generic so the optimiser can differentiate it with dual numbers.
    fn h_into<T: Real>(&self, x: &OVector<T, N>, y: &mut OVector<T, M>);
    /// `∂h/∂x` at `x` (analytic) into `jac`; entries it does not set are left as they are, so
    /// `jac` must start zeroed.
    fn jacobian_into(&self, x: &OVector<f64, N>, jac: &mut OMatrix<f64, M, N>);
    /// Whether `h` is defined and well conditioned at `x` (e.g. `x1` not near 0 for `x2/x1`).
    fn is_valid(&self, x: &OVector<f64, N>) -> bool;
    /// `a − b` as an output difference, into `a`: angles are wrapped to `(−π, π]`, so a bearing
    /// crossing the branch cut is not a jump of `2π`.
    fn difference_in_place<T: Real>(&self, a: &mut OVector<T, M>, b: &OVector<T, M>) {
        for (x, y) in a.iter_mut().zip(b.iter()) {
            *x -= *y;
        }
    }
    /// `h(x)` as a new vector.
    fn h<T: Real>(&self, x: &OVector<T, N>) -> OVector<T, M> {
        let mut y = OVector::from_element_generic(self.m(), U1, T::zero());
        self.h_into(x, &mut y);
        y
    }
    /// `∂h/∂x` at `x` as a new matrix.
    fn jacobian(&self, x: &OVector<f64, N>) -> OMatrix<f64, M, N> {
        let mut jac = OMatrix::zeros_generic(self.m(), x.shape_generic().0);
        self.jacobian_into(x, &mut jac);
        jac
    }
    /// `a − b` as an output difference (see [`Measurement::difference_in_place`]).
    fn difference<T: Real>(&self, a: &OVector<T, M>, b: &OVector<T, M>) -> OVector<T, M> {
        let mut d = a.clone();
        self.difference_in_place(&mut d, b);
        d
    }
}

/// `y_j = x[num_j] / x[den_j]`: the paper's bearing `x2/x1` and the consensus `[x2/x1, x3/x1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Ratio {
    /// Numerator state index of each output.
    pub num: Vec<usize>,
    /// Denominator state index of each output.
    pub den: Vec<usize>,
}

impl<N: Dim, M: Dim> Measurement<N, M> for Ratio
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    fn m(&self) -> M {
        M::from_usize(self.num.len())
    }
    #[inline]
    fn h_into<T: Real>(&self, x: &OVector<T, N>, y: &mut OVector<T, M>) {
        for (j, yj) in y.iter_mut().enumerate() {
            *yj = x[self.num[j]] / x[self.den[j]];
        }
    }
    fn jacobian_into(&self, x: &OVector<f64, N>, jac: &mut OMatrix<f64, M, N>) {
        for j in 0..self.num.len() {
            let d = x[self.den[j]];
            jac[(j, self.num[j])] += 1.0 / d;
            jac[(j, self.den[j])] -= x[self.num[j]] / (d * d);
        }
    }
    fn is_valid(&self, x: &OVector<f64, N>) -> bool {
        let scale = x.norm().max(1.0);
        x.iter().all(|v| v.is_finite())
            && self
                .den
                .iter()
                .all(|&d| x[d].abs() > RATIO_MIN_REL_DEN * scale)
    }
}

/// Fixed beacons in the plane or in space; the vehicle position is `x[0..dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Beacons {
    /// Beacon positions (`z` 0 in the plane).
    pub at: Vec<[f64; 3]>,
    /// 2 (plane) or 3 (space).
    pub dim: usize,
}

impl Beacons {
    fn distance<N: Dim>(&self, j: usize, x: &OVector<f64, N>) -> f64
    where
        DefaultAllocator: Allocator<N>,
    {
        (0..self.dim)
            .map(|d| (x[d] - self.at[j][d]).powi(2))
            .sum::<f64>()
            .sqrt()
    }
    fn all_apart<N: Dim>(&self, x: &OVector<f64, N>) -> bool
    where
        DefaultAllocator: Allocator<N>,
    {
        x.iter().all(|v| v.is_finite())
            && (0..self.at.len()).all(|j| self.distance(j, x) > BEACON_MIN_DISTANCE)
    }
}

/// `y_j = atan2(x2 − b_j2, x1 − b_j1)`: the planar angle from beacon `j` to the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Bearing(pub Beacons);

impl<N: Dim, M: Dim> Measurement<N, M> for Bearing
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    fn m(&self) -> M {
        M::from_usize(self.0.at.len())
    }
    #[inline]
    fn h_into<T: Real>(&self, x: &OVector<T, N>, y: &mut OVector<T, M>) {
        for (yj, b) in y.iter_mut().zip(&self.0.at) {
            *yj = (x[1] + -b[1]).atan2(x[0] + -b[0]);
        }
    }
    fn jacobian_into(&self, x: &OVector<f64, N>, jac: &mut OMatrix<f64, M, N>) {
        for (j, b) in self.0.at.iter().enumerate() {
            let (dx, dy) = (x[0] - b[0], x[1] - b[1]);
            let r2 = dx * dx + dy * dy;
            jac[(j, 0)] = -dy / r2;
            jac[(j, 1)] = dx / r2;
        }
    }
    fn is_valid(&self, x: &OVector<f64, N>) -> bool {
        // A bearing is planar: only the first two coordinates matter.
        let planar = Beacons {
            dim: 2,
            ..self.0.clone()
        };
        planar.all_apart(x)
    }
    fn difference_in_place<T: Real>(&self, a: &mut OVector<T, M>, b: &OVector<T, M>) {
        for (x, y) in a.iter_mut().zip(b.iter()) {
            *x = wrap_angle(*x - *y);
        }
    }
}
/// An angle difference mapped to `(−π, π]` (derivative parts unchanged: the shift is constant).
#[inline]
pub fn wrap_angle<T: Real>(d: T) -> T {
    let turns = ((d.re() + PI) / (2.0 * PI)).floor();
    let shift = if d.re() - turns * 2.0 * PI == -PI {
        turns - 1.0
    } else {
        turns
    };
    d + -(shift * 2.0 * PI)
}

/// `y_j = ‖x[0..dim] − b_j‖`: range to beacon `j` (single-beacon or long-baseline navigation).
#[derive(Debug, Clone, PartialEq)]
pub struct Range(pub Beacons);

impl<N: Dim, M: Dim> Measurement<N, M> for Range
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    fn m(&self) -> M {
        M::from_usize(self.0.at.len())
    }
    #[inline]
    fn h_into<T: Real>(&self, x: &OVector<T, N>, y: &mut OVector<T, M>) {
        for (yj, b) in y.iter_mut().zip(&self.0.at) {
            let mut s = T::zero();
            for (d, bd) in b.iter().enumerate().take(self.0.dim) {
                let e = x[d] + -*bd;
                s += e * e;
            }
            *yj = s.sqrt();
        }
    }
    fn jacobian_into(&self, x: &OVector<f64, N>, jac: &mut OMatrix<f64, M, N>) {
        for (j, b) in self.0.at.iter().enumerate() {
            let r = self.0.distance(j, x);
            for (d, bd) in b.iter().enumerate().take(self.0.dim) {
                jac[(j, d)] = (x[d] - bd) / r;
            }
        }
    }
    fn is_valid(&self, x: &OVector<f64, N>) -> bool {
        self.0.all_apart(x)
    }
}

/// `y = Cx`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear<N: Dim, M: Dim>
where
    DefaultAllocator: Allocator<M, N>,
{
    /// The output matrix `C`.
    pub c: OMatrix<f64, M, N>,
}

impl<N: Dim, M: Dim> Measurement<N, M> for Linear<N, M>
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    fn m(&self) -> M {
        self.c.shape_generic().0
    }
    #[inline]
    fn h_into<T: Real>(&self, x: &OVector<T, N>, y: &mut OVector<T, M>) {
        let n = self.c.ncols();
        for (j, yj) in y.iter_mut().enumerate() {
            let mut s = T::zero();
            for i in 0..n {
                s += x[i] * self.c[(j, i)];
            }
            *yj = s;
        }
    }
    fn jacobian_into(&self, _x: &OVector<f64, N>, jac: &mut OMatrix<f64, M, N>) {
        jac.copy_from(&self.c);
    }
    fn is_valid(&self, x: &OVector<f64, N>) -> bool {
        x.iter().all(|v| v.is_finite())
    }
}

/// The model a scenario selects, as one concrete type.
#[derive(Debug, Clone, PartialEq)]
pub enum Model<N: Dim, M: Dim>
where
    DefaultAllocator: Allocator<M, N>,
{
    /// [`Ratio`].
    Ratio(Ratio),
    /// [`Bearing`].
    Bearing(Bearing),
    /// [`Range`].
    Range(Range),
    /// [`Linear`].
    Linear(Linear<N, M>),
}

macro_rules! each_model {
    ($self:ident, $m:ident => $e:expr) => {
        match $self {
            Model::Ratio($m) => $e,
            Model::Bearing($m) => $e,
            Model::Range($m) => $e,
            Model::Linear($m) => $e,
        }
    };
}

impl<N: Dim, M: Dim> Measurement<N, M> for Model<N, M>
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    #[inline]
    fn m(&self) -> M {
        each_model!(self, m => Measurement::<N, M>::m(m))
    }
    #[inline]
    fn h_into<T: Real>(&self, x: &OVector<T, N>, y: &mut OVector<T, M>) {
        each_model!(self, m => Measurement::<N, M>::h_into(m, x, y))
    }
    #[inline]
    fn jacobian_into(&self, x: &OVector<f64, N>, jac: &mut OMatrix<f64, M, N>) {
        each_model!(self, m => Measurement::<N, M>::jacobian_into(m, x, jac))
    }
    #[inline]
    fn is_valid(&self, x: &OVector<f64, N>) -> bool {
        each_model!(self, m => Measurement::<N, M>::is_valid(m, x))
    }
    #[inline]
    fn difference_in_place<T: Real>(&self, a: &mut OVector<T, M>, b: &OVector<T, M>) {
        each_model!(self, m => Measurement::<N, M>::difference_in_place(m, a, b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Const, SMatrix, SVector, U2, U3};

    fn fd_jacobian<const N: usize, const M: usize>(
        m: &impl Measurement<Const<N>, Const<M>>,
        x: &SVector<f64, N>,
    ) -> SMatrix<f64, M, N> {
        let h = 1e-6;
        SMatrix::from_fn(|j, i| {
            let mut xp = *x;
            let mut xm = *x;
            xp[i] += h;
            xm[i] -= h;
            m.difference(&m.h(&xp), &m.h(&xm))[j] / (2.0 * h)
        })
    }

    fn models() -> Vec<Model<U3, U2>> {
        let beacons = Beacons {
            at: vec![[0.0, 0.0, 0.0], [10.0, -2.0, 1.0]],
            dim: 2,
        };
        vec![
            Model::Ratio(Ratio {
                num: vec![1, 2],
                den: vec![0, 0],
            }),
            Model::Bearing(Bearing(beacons.clone())),
            Model::Range(Range(beacons.clone())),
            Model::Range(Range(Beacons { dim: 3, ..beacons })),
            Model::Linear(Linear {
                c: SMatrix::<f64, 2, 3>::new(1.0, 2.0, 0.0, 0.0, -1.0, 3.0),
            }),
        ]
    }

    #[test]
    fn analytic_jacobians_match_finite_differences() {
        let x = SVector::<f64, 3>::new(1.3, -0.7, 2.1);
        for m in models() {
            let err = (m.jacobian(&x) - fd_jacobian(&m, &x)).abs().max();
            assert!(err < 1e-7, "{m:?}: {err}");
        }
    }

    #[test]
    fn ratio_is_the_papers_bearing() {
        let m = Ratio {
            num: vec![1],
            den: vec![0],
        };
        let y: SVector<f64, 1> = m.h(&SVector::<f64, 2>::new(4.0, 2.0));
        assert_eq!(y[0], 0.5);
        assert!(!Measurement::<U2, U1>::is_valid(
            &m,
            &SVector::<f64, 2>::new(0.0, 2.0)
        ));
        assert!(Measurement::<U2, U1>::is_valid(
            &m,
            &SVector::<f64, 2>::new(0.1, 2.0)
        ));
    }

    #[test]
    fn bearing_difference_wraps_across_the_branch_cut() {
        let b = Bearing(Beacons {
            at: vec![[0.0; 3]],
            dim: 2,
        });
        let above: SVector<f64, 1> = b.h(&SVector::<f64, 2>::new(-1.0, 1e-3));
        let below: SVector<f64, 1> = b.h(&SVector::<f64, 2>::new(-1.0, -1e-3));
        let d = Measurement::<U2, U1>::difference(&b, &above, &below)[0];
        assert!((d + 2e-3).abs() < 1e-9, "{d}");
    }

    #[test]
    fn wrap_angle_maps_into_half_open_interval() {
        for k in -5..=5 {
            let d = 0.25 + 2.0 * PI * f64::from(k);
            assert!((wrap_angle(d) - 0.25).abs() < 1e-12);
        }
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
    }
}
