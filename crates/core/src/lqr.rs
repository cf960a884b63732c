//! Continuous-time algebraic Riccati equation (`CARE` in the paper) for LQR design.
//!
//! Solves `Q + AᵀP + PA − P B R⁻¹ Bᵀ P = 0` for the symmetric positive definite
//! stabilising solution `P` and returns the gain `K = R⁻¹ Bᵀ P`, so that the feedback
//! `u = −K x` makes `A − B K` Hurwitz.
//!
//! Method: the matrix sign function of the Hamiltonian
//! `H = [[A, −BR⁻¹Bᵀ], [−Q, −Aᵀ]]` (Newton iteration with determinant scaling, run on the
//! symmetric matrix `J H` so the Hamiltonian structure survives rounding), `P` from the
//! stable invariant subspace by least squares, then Newton–Kleinman refinement steps whose
//! Lyapunov equations are solved by Bartels–Stewart on a real Schur form. A solution is
//! returned only after the closed loop has been found Hurwitz, `P` positive definite and
//! the relative residual small; otherwise a [`CareError`] says why.

use nalgebra::{Cholesky, Complex, DMatrix, DVector, SVD, Schur};

/// Result of [`solve_care`].
#[derive(Debug, Clone)]
pub struct CareSolution {
    /// Stabilising solution `P = Pᵀ ≻ 0` of `CARE` (n×n).
    pub p: DMatrix<f64>,
    /// Optimal state-feedback gain `K = R⁻¹ Bᵀ P` (p×n); the control law is `u = −K x`.
    pub k: DMatrix<f64>,
    /// relative residual of `CARE` at `p`, as defined by [`care_residual`].
    pub residual: f64,
    /// Sign-function iterations plus Newton–Kleinman refinement steps.
    pub iterations: usize,
}

/// Why [`solve_care`] refused or failed to produce a solution.
///
/// Field names are TOML paths (`system.a`, `system.b`, `system.q`, `system.r`) so that a
/// message can be shown to the author of a configuration file as it is.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CareError {
    /// A matrix has the wrong shape for the system it belongs to.
    #[error("{field} has {got} but {expected}")]
    Shape {
        /// The matrix (`system.a`, …).
        field: &'static str,
        /// The shape it must have.
        expected: String,
        /// The shape it has.
        got: String,
    },
    /// A matrix contains NaN or an infinity.
    #[error("{field} contains a non-finite entry (NaN or infinity)")]
    NonFinite {
        /// The matrix (`system.a`, …).
        field: &'static str,
    },
    /// `q` or `r` differs from its transpose by more than rounding.
    #[error("{field} is not symmetric: it must equal its transpose")]
    NotSymmetric {
        /// The matrix (`system.q` or `system.r`).
        field: &'static str,
    },
    /// `q` or `r` is not positive definite.
    #[error("{field} is not positive definite: its Cholesky factorisation failed")]
    NotPositiveDefinite {
        /// The matrix (`system.q` or `system.r`).
        field: &'static str,
    },
    /// An eigenvalue of `A` with non-negative real part is not controllable through `B`
    /// (PBH test), so no feedback can stabilise it.
    #[error(
        "(system.a, system.b) is not stabilisable: the mode of system.a with eigenvalue \
         {eigenvalue_re}{eigenvalue_im:+}i has non-negative real part and cannot be moved \
         through system.b"
    )]
    NotStabilisable {
        /// Real part of the unstabilisable eigenvalue.
        eigenvalue_re: f64,
        /// Imaginary part of the unstabilisable eigenvalue.
        eigenvalue_im: f64,
    },
    /// The iterations did not reach the stabilising solution to the required accuracy.
    #[error(
        "the CARE solver found no verified stabilising solution after {iterations} \
         iterations (relative residual {residual:.3e}; P must also be positive definite and \
         A - BK Hurwitz in double precision): the problem is too ill-conditioned, e.g. \
         nearly unstabilisable or with badly scaled system.a, system.b, system.q, system.r"
    )]
    NoConvergence {
        /// Sign-function and refinement iterations run.
        iterations: usize,
        /// The relative residual of `CARE` at the last iterate.
        residual: f64,
    },
}

/// Symmetry is judged against the largest entry so that decimal input typed into a
/// config file, or a Q assembled in floating point, is not rejected for rounding noise.
const SYMMETRY_TOL: f64 = 1e-12;
/// Smallest singular value of the normalised PBH matrix below which a mode counts as
/// uncontrollable. √ε-sized because a computed eigenvalue of a defective (Jordan) mode is
/// only accurate to about √ε, and a mode this weakly controllable would need a gain of
/// order 1/√ε anyway.
const PBH_TOL: f64 = 1e-8;
/// A PBH row or column this small relative to the largest is rounding, not coupling.
const EQUILIBRATE_NOISE: f64 = 1e3 * f64::EPSILON;
/// Relative to ‖A‖_F: modes this close to the imaginary axis are treated as marginal, since
/// rounding in the eigenvalue computation cannot tell them from Re λ = 0.
const STABILITY_MARGIN: f64 = 1e-9;
const MAX_SIGN_ITERATIONS: usize = 100;
/// Once the relative change of the sign iterate is this small, scaling only slows the
/// final quadratic convergence.
const SIGN_SCALING_OFF: f64 = 1e-2;
const SIGN_TOL: f64 = 1e-12;
const MAX_NEWTON_STEPS: usize = 10;
/// A Newton step that improves the residual by less than this factor means rounding
/// dominates; further steps would only cost time.
const NEWTON_STALL_FACTOR: f64 = 0.5;
/// Residuals at this level are already at the rounding floor of the residual evaluation.
const NEWTON_DONE: f64 = 1e-15;
/// Largest relative residual accepted as a solution.
const ACCEPT_RESIDUAL: f64 = 1e-8;

/// Solves the continuous algebraic Riccati equation `CARE`,
/// `Q + AᵀP + PA − P B R⁻¹ Bᵀ P = 0`, for its stabilising solution and the LQR gain
/// `K = R⁻¹ Bᵀ P`.
///
/// `a` is n×n, `b` is n×p, `q` is n×n symmetric positive definite and `r` is p×p symmetric
/// positive definite; `(a, b)` must be stabilisable.
///
/// Method: Hamiltonian matrix-sign-function iteration with determinant scaling on
/// `H = [[A, −BR⁻¹Bᵀ], [−Q, −Aᵀ]]`, `P` extracted from `sign(H)` by least squares, then
/// Newton–Kleinman refinement (Bartels–Stewart Lyapunov solves on a real Schur form).
/// Stabilisability is checked beforehand by the PBH test on the eigenvalues of `A` with
/// `Re λ ≥ 0`; afterwards the answer is returned only if `A − BK` is Hurwitz, `P` is positive
/// definite and the relative residual (see [`care_residual`]) is at most `1e-8`.
pub fn solve_care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<CareSolution, CareError> {
    check_shapes(a, b, q, r)?;
    for (field, m) in [
        ("system.a", a),
        ("system.b", b),
        ("system.q", q),
        ("system.r", r),
    ] {
        if !all_finite(m) {
            return Err(CareError::NonFinite { field });
        }
    }
    let q = symmetric_part("system.q", q)?;
    let r = symmetric_part("system.r", r)?;
    if Cholesky::new(q.clone()).is_none() {
        return Err(CareError::NotPositiveDefinite { field: "system.q" });
    }
    let r_chol =
        Cholesky::new(r.clone()).ok_or(CareError::NotPositiveDefinite { field: "system.r" })?;

    // G = B R⁻¹ Bᵀ is formed as F Fᵀ with F = B L⁻ᵀ (R = L Lᵀ) so that it is symmetric
    // positive semidefinite by construction rather than up to rounding.
    let f = r_chol
        .l()
        .solve_lower_triangular(&b.transpose())
        .ok_or(CareError::NotPositiveDefinite { field: "system.r" })?
        .transpose();
    // F has the controllable subspace of B but weighs each input by its cost, which is how
    // the Riccati equation sees it: an input that is tiny in B but cheap in R is no weaker.
    check_stabilisable(a, &f)?;
    let mut g = &f * f.transpose();
    symmetrise(&mut g);

    let (p0, sign_iterations) =
        hamiltonian_sign_solution(a, &g, &q).map_err(|iterations| CareError::NoConvergence {
            iterations,
            residual: f64::INFINITY,
        })?;
    let (p, residual, newton_steps) = newton_refine(a, &g, &q, p0);
    let iterations = sign_iterations + newton_steps;
    let fail = CareError::NoConvergence {
        iterations,
        residual,
    };

    // Written so that a NaN residual fails too.
    let accurate = residual <= ACCEPT_RESIDUAL;
    if !all_finite(&p) || !accurate {
        return Err(fail);
    }
    if Cholesky::new(p.clone()).is_none() {
        return Err(fail);
    }
    let k = r_chol.solve(&(b.transpose() * &p));
    let closed_loop = a - b * &k;
    if !is_hurwitz(&closed_loop, &p) {
        return Err(fail);
    }
    Ok(CareSolution {
        p,
        k,
        residual,
        iterations,
    })
}

/// Relative residual of `CARE` at `p`:
/// `‖Q + AᵀP + PA − PBR⁻¹BᵀP‖_F / (‖Q‖_F + 2‖A‖_F‖P‖_F + ‖P‖_F²‖BR⁻¹Bᵀ‖_F)`.
///
/// The matrices are used exactly as given (no symmetrisation). Returns NaN if the shapes
/// are inconsistent or `r` is singular, and 0 when the denominator vanishes (then so does
/// the numerator).
pub fn care_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> f64 {
    let n = a.nrows();
    let m = b.ncols();
    if a.ncols() != n
        || b.nrows() != n
        || q.shape() != (n, n)
        || r.shape() != (m, m)
        || p.shape() != (n, n)
    {
        return f64::NAN;
    }
    let Some(rinv_bt) = r.clone().lu().solve(&b.transpose()) else {
        return f64::NAN;
    };
    let g = b * rinv_bt;
    relative_residual(a, &g, q, p)
}

fn riccati_matrix(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> DMatrix<f64> {
    let pa = p * a;
    q + pa.transpose() + &pa - p * g * p
}

fn relative_residual(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> f64 {
    let numerator = riccati_matrix(a, g, q, p).norm();
    let pn = p.norm();
    let denominator = q.norm() + 2.0 * a.norm() * pn + pn * pn * g.norm();
    if denominator > 0.0 {
        numerator / denominator
    } else {
        numerator
    }
}

fn check_shapes(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), CareError> {
    let (n, na) = a.shape();
    if n != na {
        return Err(CareError::Shape {
            field: "system.a",
            expected: "a must be square (nxn)".into(),
            got: format!("shape {n}x{na}"),
        });
    }
    if n == 0 {
        return Err(CareError::Shape {
            field: "system.a",
            expected: "a must be nxn with n >= 1".into(),
            got: "shape 0x0".into(),
        });
    }
    if b.nrows() != n {
        return Err(CareError::Shape {
            field: "system.b",
            expected: format!("system.a is {n}x{n}: b must be {n}xp"),
            got: format!("{} rows", b.nrows()),
        });
    }
    let m = b.ncols();
    if m == 0 {
        return Err(CareError::Shape {
            field: "system.b",
            expected: format!("b must be {n}xp with p >= 1 inputs"),
            got: "0 columns".into(),
        });
    }
    if q.shape() != (n, n) {
        return Err(CareError::Shape {
            field: "system.q",
            expected: format!("system.a is {n}x{n}: q must be {n}x{n}"),
            got: format!("shape {}x{}", q.nrows(), q.ncols()),
        });
    }
    if r.shape() != (m, m) {
        return Err(CareError::Shape {
            field: "system.r",
            expected: format!("system.b is {n}x{m}: r must be {m}x{m}"),
            got: format!("shape {}x{}", r.nrows(), r.ncols()),
        });
    }
    Ok(())
}

fn all_finite(m: &DMatrix<f64>) -> bool {
    m.iter().all(|x| x.is_finite())
}

fn symmetrise(m: &mut DMatrix<f64>) {
    let n = m.nrows();
    for j in 0..n {
        for i in (j + 1)..n {
            let v = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

/// Checks approximate symmetry and returns the exactly symmetric part, so that later
/// factorisations do not depend on which triangle they happen to read.
fn symmetric_part(field: &'static str, m: &DMatrix<f64>) -> Result<DMatrix<f64>, CareError> {
    let scale = m.amax();
    let n = m.nrows();
    for j in 0..n {
        for i in (j + 1)..n {
            if (m[(i, j)] - m[(j, i)]).abs() > SYMMETRY_TOL * scale {
                return Err(CareError::NotSymmetric { field });
            }
        }
    }
    let mut s = m.clone();
    symmetrise(&mut s);
    Ok(s)
}

/// PBH test: every eigenvalue λ of A with Re λ ≥ 0 must satisfy rank [A − λI, B] = n
/// (called with the cost-weighted input matrix, which has the same rank).
///
/// Each PBH matrix is equilibrated before its smallest singular value is compared with
/// [`PBH_TOL`]: rows, then columns, to unit norm ([`equilibrate`]). Scaling rows and columns
/// by invertible diagonals leaves the rank unchanged, while an absolute tolerance on a matrix
/// scaled as a whole would not: with `A` divided by `‖A‖`, a stable mode at −1e8 shrinks a
/// double integrator's coupling to 1e-8, and with `B` divided by `‖B‖`, `b = diag(1e8, 1)`
/// shrinks its second input to 1e-8; both were refused as "not stabilisable" though neither is.
fn check_stabilisable(a: &DMatrix<f64>, b: &DMatrix<f64>) -> Result<(), CareError> {
    // Without a Schur form the test cannot run; the closed-loop checks after solving still
    // refuse to return a non-stabilising answer.
    let Some((_, t)) = real_schur(a) else {
        return Ok(());
    };
    let n = a.nrows();
    let p = b.ncols();
    let a_scale = positive_or_one(a.norm());
    // σₙ([A − λI, B]) ≥ σₙ(B) for every λ, so a B of full row rank settles the test at once.
    if p >= n && smallest_singular_value(equilibrate(b.clone())).is_some_and(|s| s > PBH_TOL) {
        return Ok(());
    }
    for lambda in quasi_triangular_eigenvalues(&t) {
        // A conjugate pair shares its controllability, so one member suffices.
        if lambda.im < 0.0 || lambda.re < -STABILITY_MARGIN * a_scale {
            continue;
        }
        let pbh_real = DMatrix::from_fn(n, n + p, |i, j| {
            if j < n {
                a[(i, j)] - if i == j { lambda.re } else { 0.0 }
            } else {
                b[(i, j - n)]
            }
        });
        // Real eigenvalues get a real SVD, about four times cheaper than a complex one.
        let sigma_min = if lambda.im == 0.0 {
            smallest_singular_value(equilibrate(pbh_real))
        } else {
            let mut pbh = pbh_real.map(|x| Complex::new(x, 0.0));
            for i in 0..n {
                pbh[(i, i)].im = -lambda.im;
            }
            smallest_singular_value(equilibrate(pbh))
        };
        if sigma_min.is_some_and(|s| s <= PBH_TOL) {
            return Err(CareError::NotStabilisable {
                eigenvalue_re: lambda.re,
                eigenvalue_im: lambda.im,
            });
        }
    }
    Ok(())
}

/// `m` with every row, then every column, scaled to unit norm. A row or column at rounding
/// level ([`EQUILIBRATE_NOISE`] of the largest) is set to zero instead: scaled up it would
/// look independent, and an uncontrollable mode whose PBH row is rounding noise would pass.
fn equilibrate<T: nalgebra::ComplexField<RealField = f64>>(mut m: DMatrix<T>) -> DMatrix<T> {
    let rows: Vec<f64> = (0..m.nrows()).map(|i| m.row(i).norm()).collect();
    let floor = EQUILIBRATE_NOISE * rows.iter().copied().fold(0.0, f64::max);
    for (i, &norm) in rows.iter().enumerate() {
        if norm > floor {
            m.row_mut(i).unscale_mut(norm);
        } else {
            m.row_mut(i).fill(T::zero());
        }
    }
    let cols: Vec<f64> = (0..m.ncols()).map(|j| m.column(j).norm()).collect();
    let floor = EQUILIBRATE_NOISE * cols.iter().copied().fold(0.0, f64::max);
    for (j, &norm) in cols.iter().enumerate() {
        if norm > floor {
            m.column_mut(j).unscale_mut(norm);
        } else {
            m.column_mut(j).fill(T::zero());
        }
    }
    m
}

fn smallest_singular_value<T: nalgebra::ComplexField<RealField = f64>>(
    m: DMatrix<T>,
) -> Option<f64> {
    // A bound instead of nalgebra's "iterate forever"; an SVD that has not converged by then
    // leaves the test to the closed-loop checks.
    let max_sweeps = 1000 * m.nrows().max(m.ncols());
    SVD::try_new_unordered(m, false, false, 5.0 * f64::EPSILON, max_sweeps)
        .map(|svd| svd.singular_values.min())
}

fn positive_or_one(x: f64) -> f64 {
    if x > 0.0 { x } else { 1.0 }
}

/// Sign-function iteration on the Hamiltonian, returning an approximation of the
/// stabilising P and the iteration count; `Err(iterations)` when an iterate became singular
/// or non-finite, which happens when H has eigenvalues on or very near the imaginary axis.
///
/// The Newton iteration Z ← (cZ + (cZ)⁻¹)/2 is run on W = J Z (J = [[0, I], [−I, 0]]),
/// which is symmetric for every Hamiltonian Z: W ← (cW + c⁻¹ J W⁻¹ J)/2. Symmetrising W
/// each step keeps the iterates exactly Hamiltonian, which the plain iteration loses to
/// rounding.
fn hamiltonian_sign_solution(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
) -> Result<(DMatrix<f64>, usize), usize> {
    let n = a.nrows();
    let mut w = DMatrix::<f64>::zeros(2 * n, 2 * n);
    w.view_mut((0, 0), (n, n)).copy_from(&(-q));
    w.view_mut((0, n), (n, n)).copy_from(&(-a.transpose()));
    w.view_mut((n, 0), (n, n)).copy_from(&(-a));
    w.view_mut((n, n), (n, n)).copy_from(g);

    let mut scaling = true;
    let mut previous_change = f64::INFINITY;
    let mut iterations = 0;
    while iterations < MAX_SIGN_ITERATIONS {
        iterations += 1;
        let lu = w.clone().lu();
        let mut log_det = 0.0;
        for d in lu.u().diagonal().iter() {
            if *d == 0.0 || !d.is_finite() {
                return Err(iterations);
            }
            log_det += d.abs().ln();
        }
        let Some(inv) = lu.try_inverse() else {
            return Err(iterations);
        };
        let c = if scaling {
            (-log_det / (2 * n) as f64).exp()
        } else {
            1.0
        };
        let mut next = (&w * c + j_sandwich(&inv, n) / c) * 0.5;
        symmetrise(&mut next);
        let change = (&next - &w).norm() / next.norm();
        w = next;
        if !change.is_finite() {
            return Err(iterations);
        }
        if change < SIGN_SCALING_OFF {
            scaling = false;
        }
        if change <= SIGN_TOL {
            break;
        }
        // In the quadratic phase the change only grows again once rounding dominates.
        if !scaling && change < 1e-6 && change >= previous_change {
            break;
        }
        previous_change = change;
    }

    // sign(H) = −J W = [[−W21, −W22], [W11, W12]], and (sign(H) + I) [I; P] = 0 gives the
    // overdetermined system [−W22; W12 + I] P = [W21 − I; −W11].
    let identity = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::<f64>::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&(-w.view((n, n), (n, n))));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(w.view((0, n), (n, n)) + &identity));
    let mut rhs = DMatrix::<f64>::zeros(2 * n, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(w.view((n, 0), (n, n)) - &identity));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-w.view((0, 0), (n, n))));
    let qr = lhs.qr();
    let qt_rhs = qr.q().tr_mul(&rhs);
    let Some(mut p) = qr.r().solve_upper_triangular(&qt_rhs) else {
        return Err(iterations);
    };
    if !all_finite(&p) {
        return Err(iterations);
    }
    symmetrise(&mut p);
    Ok((p, iterations))
}

/// J X J for J = [[0, I], [−I, 0]], by block shuffling instead of two products.
fn j_sandwich(x: &DMatrix<f64>, n: usize) -> DMatrix<f64> {
    let mut out = DMatrix::<f64>::zeros(2 * n, 2 * n);
    out.view_mut((0, 0), (n, n))
        .copy_from(&(-x.view((n, n), (n, n))));
    out.view_mut((0, n), (n, n))
        .copy_from(&x.view((n, 0), (n, n)));
    out.view_mut((n, 0), (n, n))
        .copy_from(&x.view((0, n), (n, n)));
    out.view_mut((n, n), (n, n))
        .copy_from(&(-x.view((0, 0), (n, n))));
    out
}

/// Newton–Kleinman refinement in correction form: with A_c = A − G P, solve
/// A_cᵀ Δ + Δ A_c = −Ric(P) and set P ← P + Δ. Working on the residual rather than on
/// `Q + KᵀRK` keeps the step accurate when P is already close. Returns the best P found,
/// its relative residual and the number of steps taken.
fn newton_refine(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    mut p: DMatrix<f64>,
) -> (DMatrix<f64>, f64, usize) {
    let mut residual = relative_residual(a, g, q, &p);
    let mut steps = 0;
    while steps < MAX_NEWTON_STEPS {
        if steps > 0 && residual <= NEWTON_DONE {
            break;
        }
        let mut ric = riccati_matrix(a, g, q, &p);
        symmetrise(&mut ric);
        let closed_loop = a - g * &p;
        steps += 1;
        let Some(delta) = solve_lyapunov(&closed_loop, &ric) else {
            break;
        };
        let mut candidate = &p + delta;
        symmetrise(&mut candidate);
        let candidate_residual = relative_residual(a, g, q, &candidate);
        let improved = candidate_residual < residual;
        if !improved {
            break;
        }
        let stalled = candidate_residual > NEWTON_STALL_FACTOR * residual;
        p = candidate;
        residual = candidate_residual;
        if stalled {
            break;
        }
    }
    (p, residual, steps)
}

/// Solves the Lyapunov equation `A_cᵀ X + X A_c = −M` for symmetric `M` (Bartels–Stewart,
/// O(n³)). Falls back to a sign-function Lyapunov iteration when no Schur form can be
/// computed. `None` if the equation is (numerically) singular, i.e. λᵢ + λⱼ ≈ 0.
fn solve_lyapunov(ac: &DMatrix<f64>, m: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let mut x = match real_schur(ac) {
        Some((u, t)) => {
            let c = u.tr_mul(&(m * &u));
            let y = solve_quasi_triangular_lyapunov(&t, &c)?;
            &u * y * u.transpose()
        }
        None => sign_lyapunov(ac, m)?,
    };
    symmetrise(&mut x);
    all_finite(&x).then_some(x)
}

/// Solves `Tᵀ Y + Y T = −C` for upper quasi-triangular `T`, block column by block column;
/// within a column the blocks of `Tᵀ` are lower triangular, so rows go forward too.
fn solve_quasi_triangular_lyapunov(t: &DMatrix<f64>, c: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = t.nrows();
    let blocks = quasi_triangular_blocks(t);
    let mut y = DMatrix::<f64>::zeros(n, n);
    for &(j0, sj) in &blocks {
        let mut column_rhs = -c.columns(j0, sj);
        if j0 > 0 {
            column_rhs -= y.columns(0, j0) * t.view((0, j0), (j0, sj));
        }
        let t_jj = t.view((j0, j0), (sj, sj)).clone_owned();
        for &(i0, si) in &blocks {
            let mut f = column_rhs.rows(i0, si).clone_owned();
            if i0 > 0 {
                f -= t.view((0, i0), (i0, si)).tr_mul(&y.view((0, j0), (i0, sj)));
            }
            let t_ii = t.view((i0, i0), (si, si)).clone_owned();
            let z = solve_small_sylvester(&t_ii, &t_jj, &f)?;
            y.view_mut((i0, j0), (si, sj)).copy_from(&z);
        }
    }
    Some(y)
}

/// Solves `T_IIᵀ Z + Z T_JJ = F` for blocks of size at most 2 via its Kronecker form
/// (at most 4×4).
fn solve_small_sylvester(
    t_ii: &DMatrix<f64>,
    t_jj: &DMatrix<f64>,
    f: &DMatrix<f64>,
) -> Option<DMatrix<f64>> {
    let si = t_ii.nrows();
    let sj = t_jj.nrows();
    let k = si * sj;
    let mut kron = DMatrix::<f64>::zeros(k, k);
    for col in 0..sj {
        for row in 0..si {
            let eq = row + si * col;
            for l in 0..si {
                kron[(eq, l + si * col)] += t_ii[(l, row)];
            }
            for l in 0..sj {
                kron[(eq, row + si * l)] += t_jj[(l, col)];
            }
        }
    }
    let rhs = DVector::from_column_slice(f.as_slice());
    let z = kron.lu().solve(&rhs)?;
    Some(DMatrix::from_column_slice(si, sj, z.as_slice()))
}

/// Sign-function (Roberts) Lyapunov solver: sign([[A_cᵀ, M], [0, −A_c]]) has `2X` as its
/// upper-right block. Needs A_c Hurwitz, which holds wherever a Newton step is meaningful.
fn sign_lyapunov(ac: &DMatrix<f64>, m: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = ac.nrows();
    let mut z = ac.clone();
    let mut e = m.clone();
    let mut scaling = true;
    for _ in 0..MAX_SIGN_ITERATIONS {
        let lu = z.clone().lu();
        let mut log_det = 0.0;
        for d in lu.u().diagonal().iter() {
            if *d == 0.0 || !d.is_finite() {
                return None;
            }
            log_det += d.abs().ln();
        }
        let inv = lu.try_inverse()?;
        let c = if scaling {
            (-log_det / n as f64).exp()
        } else {
            1.0
        };
        let next_z = (&z * c + &inv / c) * 0.5;
        let mut next_e = (&e * c + inv.tr_mul(&(&e * &inv)) / c) * 0.5;
        symmetrise(&mut next_e);
        let change = (&next_z - &z).norm() / next_z.norm();
        z = next_z;
        e = next_e;
        if !change.is_finite() {
            return None;
        }
        if change < SIGN_SCALING_OFF {
            scaling = false;
        }
        if change <= SIGN_TOL {
            break;
        }
    }
    Some(e * 0.5)
}

/// Closed-loop stability: all eigenvalues in the open left half plane. When no Schur form
/// can be computed, accept only a Lyapunov certificate: P ≻ 0 with A_cᵀP + PA_c ≺ 0.
fn is_hurwitz(ac: &DMatrix<f64>, p: &DMatrix<f64>) -> bool {
    if let Some((_, t)) = real_schur(ac) {
        return quasi_triangular_eigenvalues(&t)
            .iter()
            .all(|lambda| lambda.re < 0.0);
    }
    let pac = p * ac;
    let mut n = -(pac.transpose() + &pac);
    symmetrise(&mut n);
    Cholesky::new(p.clone()).is_some() && Cholesky::new(n).is_some()
}

/// Real Schur form `M = U T Uᵀ`, validated (quasi-triangular structure, reconstruction)
/// because its eigenvalues decide stabilisability and stability.
///
/// nalgebra's Francis double-shift QR has no exceptional shifts and can cycle forever on
/// structured matrices (an 8×8 cyclic permutation, some matrices with a ±λ-symmetric
/// spectrum); a fixed orthogonal change of basis breaks that structure without changing the
/// spectrum, so it is tried next.
fn real_schur(m: &DMatrix<f64>) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    if let Some(ut) = validated_schur(m) {
        return Some(ut);
    }
    for seed in SCRAMBLE_SEEDS {
        let v = scrambling_orthogonal(m.nrows(), seed);
        let scrambled = v.tr_mul(&(m * &v));
        if let Some((u, t)) = validated_schur(&scrambled) {
            let u = v * u;
            if reconstructs(m, &u, &t) {
                return Some((u, t));
            }
        }
    }
    None
}

/// One retry has always sufficed in experiments (about 1.6% of random Hamiltonian-like
/// matrices stall on the first attempt); the others are cheap insurance.
const SCRAMBLE_SEEDS: [u64; 3] = [
    0x9E37_79B9_7F4A_7C15,
    0x2545_F491_4F6C_DD1D,
    0x1234_5678_9ABC_DEF1,
];

fn validated_schur(m: &DMatrix<f64>) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let n = m.nrows();
    let max_sweeps = 30 * n.max(10);
    let (u, t) = Schur::try_new(m.clone(), f64::EPSILON, max_sweeps)?.unpack();
    if !all_finite(&t) || !all_finite(&u) {
        return None;
    }
    // Two consecutive non-zero subdiagonal entries would mean an unreduced 3×3 block.
    if (1..n.saturating_sub(1)).any(|i| t[(i, i - 1)] != 0.0 && t[(i + 1, i)] != 0.0) {
        return None;
    }
    reconstructs(m, &u, &t).then_some((u, t))
}

fn reconstructs(m: &DMatrix<f64>, u: &DMatrix<f64>, t: &DMatrix<f64>) -> bool {
    let n = m.nrows() as f64;
    let error = (u * t * u.transpose() - m).norm();
    error <= 1e3 * n * f64::EPSILON * m.norm().max(f64::MIN_POSITIVE)
}

/// Deterministic pseudo-random orthogonal matrix (Q factor of a splitmix64-filled matrix), so
/// that results do not depend on a global RNG and failures are reproducible.
fn scrambling_orthogonal(n: usize, seed: u64) -> DMatrix<f64> {
    let mut rng = crate::rng::SplitMix64(seed);
    let filler = DMatrix::<f64>::from_fn(n, n, |_, _| rng.next_f64() - 0.5);
    filler.qr().q()
}

/// Diagonal blocks of a quasi-triangular matrix as (start, size) with size 1 or 2.
fn quasi_triangular_blocks(t: &DMatrix<f64>) -> Vec<(usize, usize)> {
    let n = t.nrows();
    let mut blocks = Vec::with_capacity(n);
    let mut i = 0;
    while i < n {
        if i + 1 < n && t[(i + 1, i)] != 0.0 {
            blocks.push((i, 2));
            i += 2;
        } else {
            blocks.push((i, 1));
            i += 1;
        }
    }
    blocks
}

fn quasi_triangular_eigenvalues(t: &DMatrix<f64>) -> Vec<Complex<f64>> {
    let mut out = Vec::with_capacity(t.nrows());
    for (i, size) in quasi_triangular_blocks(t) {
        if size == 1 {
            out.push(Complex::new(t[(i, i)], 0.0));
            continue;
        }
        let (a, b, c, d) = (t[(i, i)], t[(i, i + 1)], t[(i + 1, i)], t[(i + 1, i + 1)]);
        let half_trace = 0.5 * (a + d);
        let half_gap = 0.5 * (a - d);
        let discriminant = half_gap * half_gap + b * c;
        if discriminant >= 0.0 {
            let root = discriminant.sqrt();
            out.push(Complex::new(half_trace + root, 0.0));
            out.push(Complex::new(half_trace - root, 0.0));
        } else {
            let root = (-discriminant).sqrt();
            out.push(Complex::new(half_trace, root));
            out.push(Complex::new(half_trace, -root));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Uniform in [−1, 1), advancing the splitmix64 `state`.
    fn splitmix(state: &mut u64) -> f64 {
        let mut r = crate::rng::SplitMix64(*state);
        let v = 2.0 * r.next_f64() - 1.0;
        *state = r.0;
        v
    }

    fn random_matrix(rows: usize, cols: usize, state: &mut u64) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |_, _| splitmix(state))
    }

    #[test]
    fn lyapunov_bartels_stewart_solves_random_stable_equations() {
        let mut state = 7;
        for n in [1usize, 2, 3, 5, 10, 31] {
            let shift = DMatrix::<f64>::identity(n, n) * (n as f64).sqrt() * 1.5;
            let ac = random_matrix(n, n, &mut state) - shift;
            let mut m = random_matrix(n, n, &mut state);
            m = &m * m.transpose();
            let x = solve_lyapunov(&ac, &m).expect("stable Lyapunov equation is solvable");
            let res = (ac.transpose() * &x + &x * &ac + &m).norm();
            assert!(
                res <= 1e-12 * (m.norm() + 2.0 * ac.norm() * x.norm()),
                "n={n} res={res:e}"
            );
        }
    }

    #[test]
    fn lyapunov_sign_fallback_agrees_with_bartels_stewart() {
        let mut state = 11;
        let n = 12;
        let ac = random_matrix(n, n, &mut state) - DMatrix::<f64>::identity(n, n) * 6.0;
        let m = DMatrix::<f64>::identity(n, n);
        let x1 = solve_lyapunov(&ac, &m).expect("solvable");
        let x2 = sign_lyapunov(&ac, &m).expect("solvable");
        assert!((&x1 - &x2).norm() <= 1e-10 * x1.norm());
    }

    #[test]
    fn schur_retry_handles_cyclic_permutation() {
        let n = 8;
        let mut c = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            c[((i + 1) % n, i)] = 1.0;
        }
        let (u, t) = real_schur(&c).expect("scrambled Schur form converges");
        assert!(reconstructs(&c, &u, &t));
        for lambda in quasi_triangular_eigenvalues(&t) {
            assert!((lambda.norm() - 1.0).abs() < 1e-10, "{lambda}");
        }
    }

    #[test]
    fn lyapunov_is_refused_when_singular() {
        // Eigenvalues 1 and −1 give λ₁ + λ₂ = 0.
        let ac = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        let m = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0]);
        assert!(solve_lyapunov(&ac, &m).is_none());
    }
}
