//! Measurement models `y = h(x)` behind one trait: the paper's ratio ("bearing-only") outputs,
//! bearing angles and ranges to fixed beacons (single-beacon and long-baseline navigation), and a
//! linear `y = Cx` for checks against linear theory.

use std::f64::consts::PI;

use nalgebra::{SMatrix, SVector};

use crate::real::Real;

/// Smallest `|x_den| / max(‖x‖, 1)` for which a ratio output is trusted.
pub const RATIO_MIN_REL_DEN: f64 = 1e-6;
/// Smallest beacon distance for which a bearing or range output is defined.
pub const BEACON_MIN_DISTANCE: f64 = 1e-9;

/// A measurement `y = h(x) ∈ R^M` of a state `x ∈ R^N`.
pub trait Measurement<const N: usize, const M: usize> {
    /// `h(x)`, generic so the optimiser can differentiate it with dual numbers.
    fn h<T: Real>(&self, x: &SVector<T, N>) -> SVector<T, M>;
    /// `∂h/∂x` at `x` (analytic).
    fn jacobian(&self, x: &SVector<f64, N>) -> SMatrix<f64, M, N>;
    /// Whether `h` is defined and well conditioned at `x` (e.g. `x1` not near 0 for `x2/x1`).
    fn is_valid(&self, x: &SVector<f64, N>) -> bool;
    /// `a − b` as an output difference: angles are wrapped to `(−π, π]`, so a bearing crossing
    /// the branch cut is not a jump of `2π`.
    fn difference<T: Real>(&self, a: &SVector<T, M>, b: &SVector<T, M>) -> SVector<T, M> {
        a - b
    }
}

/// `y_j = x[num_j] / x[den_j]`: the paper's bearing `x2/x1` and the consensus `[x2/x1, x3/x1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ratio<const M: usize> {
    pub num: [usize; M],
    pub den: [usize; M],
}

impl<const N: usize, const M: usize> Measurement<N, M> for Ratio<M> {
    #[inline]
    fn h<T: Real>(&self, x: &SVector<T, N>) -> SVector<T, M> {
        SVector::from_fn(|j, _| x[self.num[j]] / x[self.den[j]])
    }
    fn jacobian(&self, x: &SVector<f64, N>) -> SMatrix<f64, M, N> {
        let mut jac = SMatrix::zeros();
        for j in 0..M {
            let d = x[self.den[j]];
            jac[(j, self.num[j])] += 1.0 / d;
            jac[(j, self.den[j])] -= x[self.num[j]] / (d * d);
        }
        jac
    }
    fn is_valid(&self, x: &SVector<f64, N>) -> bool {
        let scale = x.norm().max(1.0);
        x.iter().all(|v| v.is_finite())
            && self
                .den
                .iter()
                .all(|&d| x[d].abs() > RATIO_MIN_REL_DEN * scale)
    }
}

/// Fixed beacons in the plane or in space; the vehicle position is `x[0..dim]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Beacons<const M: usize> {
    pub at: [[f64; 3]; M],
    /// 2 or 3.
    pub dim: usize,
}

impl<const M: usize> Beacons<M> {
    fn distance<const N: usize>(&self, j: usize, x: &SVector<f64, N>) -> f64 {
        (0..self.dim)
            .map(|d| (x[d] - self.at[j][d]).powi(2))
            .sum::<f64>()
            .sqrt()
    }
    fn all_apart<const N: usize>(&self, x: &SVector<f64, N>) -> bool {
        x.iter().all(|v| v.is_finite()) && (0..M).all(|j| self.distance(j, x) > BEACON_MIN_DISTANCE)
    }
}

/// `y_j = atan2(x2 − b_j2, x1 − b_j1)`: the planar angle from beacon `j` to the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bearing<const M: usize>(pub Beacons<M>);

impl<const N: usize, const M: usize> Measurement<N, M> for Bearing<M> {
    #[inline]
    fn h<T: Real>(&self, x: &SVector<T, N>) -> SVector<T, M> {
        SVector::from_fn(|j, _| {
            let b = self.0.at[j];
            (x[1] + -b[1]).atan2(x[0] + -b[0])
        })
    }
    fn jacobian(&self, x: &SVector<f64, N>) -> SMatrix<f64, M, N> {
        let mut jac = SMatrix::zeros();
        for j in 0..M {
            let (dx, dy) = (x[0] - self.0.at[j][0], x[1] - self.0.at[j][1]);
            let r2 = dx * dx + dy * dy;
            jac[(j, 0)] = -dy / r2;
            jac[(j, 1)] = dx / r2;
        }
        jac
    }
    fn is_valid(&self, x: &SVector<f64, N>) -> bool {
        let planar = Beacons { dim: 2, ..self.0 };
        planar.all_apart(x)
    }
    fn difference<T: Real>(&self, a: &SVector<T, M>, b: &SVector<T, M>) -> SVector<T, M> {
        SVector::from_fn(|j, _| wrap_angle(a[j] - b[j]))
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
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range<const M: usize>(pub Beacons<M>);

impl<const N: usize, const M: usize> Measurement<N, M> for Range<M> {
    #[inline]
    fn h<T: Real>(&self, x: &SVector<T, N>) -> SVector<T, M> {
        SVector::from_fn(|j, _| {
            let mut s = T::zero();
            for d in 0..self.0.dim {
                let e = x[d] + -self.0.at[j][d];
                s += e * e;
            }
            s.sqrt()
        })
    }
    fn jacobian(&self, x: &SVector<f64, N>) -> SMatrix<f64, M, N> {
        let mut jac = SMatrix::zeros();
        for j in 0..M {
            let r = self.0.distance(j, x);
            for d in 0..self.0.dim {
                jac[(j, d)] = (x[d] - self.0.at[j][d]) / r;
            }
        }
        jac
    }
    fn is_valid(&self, x: &SVector<f64, N>) -> bool {
        self.0.all_apart(x)
    }
}

/// `y = Cx`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linear<const N: usize, const M: usize> {
    pub c: SMatrix<f64, M, N>,
}

impl<const N: usize, const M: usize> Measurement<N, M> for Linear<N, M> {
    #[inline]
    fn h<T: Real>(&self, x: &SVector<T, N>) -> SVector<T, M> {
        SVector::from_fn(|j, _| {
            let mut s = T::zero();
            for i in 0..N {
                s += x[i] * self.c[(j, i)];
            }
            s
        })
    }
    fn jacobian(&self, _x: &SVector<f64, N>) -> SMatrix<f64, M, N> {
        self.c
    }
    fn is_valid(&self, x: &SVector<f64, N>) -> bool {
        x.iter().all(|v| v.is_finite())
    }
}

/// The model a scenario selects, as one concrete type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Model<const N: usize, const M: usize> {
    Ratio(Ratio<M>),
    Bearing(Bearing<M>),
    Range(Range<M>),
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

impl<const N: usize, const M: usize> Measurement<N, M> for Model<N, M> {
    #[inline]
    fn h<T: Real>(&self, x: &SVector<T, N>) -> SVector<T, M> {
        each_model!(self, m => Measurement::<N, M>::h(m, x))
    }
    #[inline]
    fn jacobian(&self, x: &SVector<f64, N>) -> SMatrix<f64, M, N> {
        each_model!(self, m => Measurement::<N, M>::jacobian(m, x))
    }
    #[inline]
    fn is_valid(&self, x: &SVector<f64, N>) -> bool {
        each_model!(self, m => Measurement::<N, M>::is_valid(m, x))
    }
    #[inline]
    fn difference<T: Real>(&self, a: &SVector<T, M>, b: &SVector<T, M>) -> SVector<T, M> {
        each_model!(self, m => Measurement::<N, M>::difference(m, a, b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_jacobian<const N: usize, const M: usize>(
        m: &impl Measurement<N, M>,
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

    fn models() -> Vec<Model<3, 2>> {
        let beacons = Beacons {
            at: [[0.0, 0.0, 0.0], [10.0, -2.0, 1.0]],
            dim: 2,
        };
        vec![
            Model::Ratio(Ratio {
                num: [1, 2],
                den: [0, 0],
            }),
            Model::Bearing(Bearing(beacons)),
            Model::Range(Range(beacons)),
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
        let m = Ratio { num: [1], den: [0] };
        let y: SVector<f64, 1> = m.h(&SVector::<f64, 2>::new(4.0, 2.0));
        assert_eq!(y[0], 0.5);
        assert!(!Measurement::<2, 1>::is_valid(
            &m,
            &SVector::<f64, 2>::new(0.0, 2.0)
        ));
        assert!(Measurement::<2, 1>::is_valid(
            &m,
            &SVector::<f64, 2>::new(0.1, 2.0)
        ));
    }

    #[test]
    fn bearing_difference_wraps_across_the_branch_cut() {
        let b = Bearing(Beacons {
            at: [[0.0; 3]],
            dim: 2,
        });
        let above: SVector<f64, 1> = b.h(&SVector::<f64, 2>::new(-1.0, 1e-3));
        let below: SVector<f64, 1> = b.h(&SVector::<f64, 2>::new(-1.0, -1e-3));
        let d = Measurement::<2, 1>::difference(&b, &above, &below)[0];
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
