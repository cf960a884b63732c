//! The linear plant `ẋ = Ax + Bu` with its LQR solution, as fixed-size matrices for the hot paths.

use nalgebra::{DMatrix, SMatrix};

use crate::lqr::{CareError, CareSolution, solve_care};

/// A validated system with dynamic sizes, as read from a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearSystem {
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub q: DMatrix<f64>,
    pub r: DMatrix<f64>,
}

impl LinearSystem {
    pub fn n(&self) -> usize {
        self.a.nrows()
    }
    pub fn p(&self) -> usize {
        self.b.ncols()
    }
    /// Eq. `CARE`, solved once; fails for non-stabilisable or ill-posed systems.
    pub fn solve_care(&self) -> Result<CareSolution, CareError> {
        solve_care(&self.a, &self.b, &self.q, &self.r)
    }
}

/// Everything the controller, the cost and the sensitivities need, sized at compile time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lqr<const N: usize, const NU: usize> {
    pub a: SMatrix<f64, N, N>,
    pub b: SMatrix<f64, N, NU>,
    pub q: SMatrix<f64, N, N>,
    pub r: SMatrix<f64, NU, NU>,
    /// The stabilising solution of eq. `CARE`.
    pub p: SMatrix<f64, N, N>,
    /// `K = R⁻¹BᵀP` (eq. `u_LQR`: `u = −Kx`).
    pub k: SMatrix<f64, NU, N>,
    pub bt_p: SMatrix<f64, NU, N>,
    pub r_inv: SMatrix<f64, NU, NU>,
    /// Relative residual of eq. `CARE` at `p`.
    pub care_residual: f64,
}

impl<const N: usize, const NU: usize> Lqr<N, NU> {
    /// Solves eq. `CARE` for `sys` and fixes the sizes. The caller has checked `sys` is `N×P`.
    ///
    /// # Panics
    /// If `sys` is not `N` states by `P` inputs (a dispatch bug, not a user error).
    pub fn new(sys: &LinearSystem) -> Result<Self, CareError> {
        assert_eq!(
            (sys.n(), sys.p()),
            (N, NU),
            "Lqr::new: dimension dispatch mismatch"
        );
        let sol = sys.solve_care()?;
        let fix = |m: &DMatrix<f64>| m.fixed_view::<N, N>(0, 0).into_owned();
        let b = sys.b.fixed_view::<N, NU>(0, 0).into_owned();
        let r = sys.r.fixed_view::<NU, NU>(0, 0).into_owned();
        let p = fix(&sol.p);
        let r_inv = r
            .try_inverse()
            .ok_or(CareError::NotPositiveDefinite { field: "system.r" })?;
        Ok(Self {
            a: fix(&sys.a),
            b,
            q: fix(&sys.q),
            r,
            p,
            k: sol.k.fixed_view::<NU, N>(0, 0).into_owned(),
            bt_p: b.transpose() * p,
            r_inv,
            care_residual: sol.residual,
        })
    }

    /// Closed-loop matrix of pure LQR, `Ā = A − BK`.
    pub fn a_closed(&self) -> SMatrix<f64, N, N> {
        self.a - self.b * self.k
    }
}
