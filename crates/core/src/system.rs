//! The linear plant `ẋ = Ax + Bu` with its LQR solution, as fixed-size matrices for the hot paths.

use nalgebra::allocator::Allocator;
use nalgebra::{DMatrix, DefaultAllocator, Dim, OMatrix};

use crate::dims::sized;

use crate::lqr::{CareError, CareSolution, solve_care};

/// A validated system with dynamic sizes, as read from a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearSystem {
    /// State matrix `A` (`n×n`).
    pub a: DMatrix<f64>,
    /// Input matrix `B` (`n×p`).
    pub b: DMatrix<f64>,
    /// State weight `Q = Qᵀ ≻ 0` of the LQR cost.
    pub q: DMatrix<f64>,
    /// Input weight `R = Rᵀ ≻ 0` of the LQR cost.
    pub r: DMatrix<f64>,
}

impl LinearSystem {
    /// The number of states `n`.
    pub fn n(&self) -> usize {
        self.a.nrows()
    }
    /// The number of inputs `p`.
    pub fn p(&self) -> usize {
        self.b.ncols()
    }
    /// Eq. `CARE`, solved once; fails for non-stabilisable or ill-posed systems.
    pub fn solve_care(&self) -> Result<CareSolution, CareError> {
        solve_care(&self.a, &self.b, &self.q, &self.r)
    }
}

/// The matrix shapes of [`Lqr`] (implied by [`crate::dims::Alloc`]).
pub trait LqrAlloc<N: Dim, NU: Dim>:
    Allocator<N, N> + Allocator<N, NU> + Allocator<NU, N> + Allocator<NU, NU>
{
}

impl<N: Dim, NU: Dim> LqrAlloc<N, NU> for DefaultAllocator where
    DefaultAllocator: Allocator<N, N> + Allocator<N, NU> + Allocator<NU, N> + Allocator<NU, NU>
{
}

/// Everything the controller, the cost and the sensitivities need, at compile-time (`Const`) or run-time (`Dyn`) sizes.
#[derive(Debug, Clone, PartialEq)]
pub struct Lqr<N: Dim, NU: Dim>
where
    DefaultAllocator: LqrAlloc<N, NU>,
{
    /// State matrix `A`.
    pub a: OMatrix<f64, N, N>,
    /// Input matrix `B`.
    pub b: OMatrix<f64, N, NU>,
    /// State weight `Q`.
    pub q: OMatrix<f64, N, N>,
    /// Input weight `R`.
    pub r: OMatrix<f64, NU, NU>,
    /// The stabilising solution `P` of eq. `CARE`.
    pub p: OMatrix<f64, N, N>,
    /// `K = R⁻¹BᵀP` (eq. `u_LQR`).
    pub k: OMatrix<f64, NU, N>,
    /// `BᵀP`, the common factor of eq. `TV_opt_ctrl`.
    pub bt_p: OMatrix<f64, NU, N>,
    /// `R⁻¹`.
    pub r_inv: OMatrix<f64, NU, NU>,
    /// Relative residual of eq. `CARE` at `P` ([`crate::lqr::care_residual`]).
    pub care_residual: f64,
}

impl<N: Dim, NU: Dim> Copy for Lqr<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU>,
    OMatrix<f64, N, N>: Copy,
    OMatrix<f64, N, NU>: Copy,
    OMatrix<f64, NU, N>: Copy,
    OMatrix<f64, NU, NU>: Copy,
{
}

impl<N: Dim, NU: Dim> Lqr<N, NU>
where
    DefaultAllocator: LqrAlloc<N, NU>,
{
    /// Solves eq. `CARE` for `sys` and stores its matrices at the sizes `(n, p)`.
    ///
    /// # Panics
    /// If `sys` is not `n × p` (a dimension dispatch bug).
    pub fn new(sys: &LinearSystem, n: N, p: NU) -> Result<Self, CareError> {
        let sol = sys.solve_care()?;
        let b = sized(&sys.b, n, p);
        let r = sized(&sys.r, p, p);
        let pm = sized(&sol.p, n, n);
        let r_inv = r
            .clone()
            .try_inverse()
            .ok_or(CareError::NotPositiveDefinite { field: "system.r" })?;
        Ok(Self {
            a: sized(&sys.a, n, n),
            bt_p: b.transpose() * &pm,
            b,
            q: sized(&sys.q, n, n),
            r,
            p: pm,
            k: sized(&sol.k, p, n),
            r_inv,
            care_residual: sol.residual,
        })
    }

    /// The number of states.
    pub fn n(&self) -> N {
        self.a.shape_generic().0
    }

    /// The number of inputs.
    pub fn p(&self) -> NU {
        self.b.shape_generic().1
    }

    /// `A − BK`.
    pub fn a_closed(&self) -> OMatrix<f64, N, N> {
        &self.a - &self.b * &self.k
    }
}
