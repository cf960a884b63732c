//! Tests of the `CARE` solver against closed forms, an independent solver and its error
//! contract.

use nalgebra::{Complex, DMatrix, DVector, Schur};
use obsloop::lqr::{CareError, care_residual, solve_care};
use obsloop::rng::SplitMix64;

// ---------------------------------------------------------------------------------------
// helpers

/// splitmix64 mapped to a uniform sample in [−1, 1).
struct Rng(SplitMix64);

impl Rng {
    fn seeded(seed: u64) -> Self {
        Self(SplitMix64(seed))
    }

    fn next(&mut self) -> f64 {
        2.0 * self.0.next_f64() - 1.0
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * 0.5 * (self.next() + 1.0)
    }

    fn matrix(&mut self, rows: usize, cols: usize) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |_, _| self.next())
    }

    /// Symmetric positive definite MᵀM + I.
    fn spd(&mut self, n: usize) -> DMatrix<f64> {
        let m = self.matrix(n, n);
        m.transpose() * &m + DMatrix::identity(n, n)
    }

    /// Well-conditioned similarity transform I + E with ‖E‖₂ ≲ 0.6.
    fn similarity(&mut self, n: usize) -> (DMatrix<f64>, DMatrix<f64>) {
        let t = DMatrix::identity(n, n) + self.matrix(n, n) * (0.5 / (n as f64).sqrt());
        let t_inv = t.clone().try_inverse().expect("I + small E is invertible");
        (t, t_inv)
    }
}

fn m(rows: usize, cols: usize, data: &[f64]) -> DMatrix<f64> {
    DMatrix::from_row_slice(rows, cols, data)
}

fn eye(n: usize) -> DMatrix<f64> {
    DMatrix::identity(n, n)
}

/// Eigenvalues with a bounded QR iteration. nalgebra's QR can stall on some matrices with a
/// ±λ-symmetric spectrum (Hamiltonians), so a stalled attempt is repeated on a random
/// orthogonal similarity instead of hanging.
fn eigenvalues(a: &DMatrix<f64>) -> Vec<Complex<f64>> {
    let n = a.nrows();
    let mut rng = Rng::seeded(0x5EED);
    for attempt in 0..4 {
        let m = if attempt == 0 {
            a.clone()
        } else {
            let v = rng.matrix(n, n).qr().q();
            v.transpose() * a * &v
        };
        if let Some(schur) = Schur::try_new(m, f64::EPSILON, 100 * n.max(10)) {
            return schur.complex_eigenvalues().iter().copied().collect();
        }
    }
    panic!("test-side Schur form did not converge")
}

fn max_real_part(a: &DMatrix<f64>) -> f64 {
    eigenvalues(a)
        .iter()
        .map(|l| l.re)
        .fold(f64::NEG_INFINITY, f64::max)
}

fn relative_difference(x: &DMatrix<f64>, y: &DMatrix<f64>) -> f64 {
    (x - y).norm() / y.norm()
}

/// Independent reference: Potter's method. Eigenvectors of the Hamiltonian for its stable
/// eigenvalues by complex inverse iteration, V = [X; Y], P = Y X⁻¹. Shares no code path with
/// the solver under test (no sign function, no Newton step, no Lyapunov solve).
fn potter_reference(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> DMatrix<f64> {
    let n = a.nrows();
    let g = b * r.clone().try_inverse().expect("R invertible") * b.transpose();
    let mut h = DMatrix::<f64>::zeros(2 * n, 2 * n);
    h.view_mut((0, 0), (n, n)).copy_from(a);
    h.view_mut((0, n), (n, n)).copy_from(&(-&g));
    h.view_mut((n, 0), (n, n)).copy_from(&(-q));
    h.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));
    let stable: Vec<Complex<f64>> = eigenvalues(&h).into_iter().filter(|l| l.re < 0.0).collect();
    assert_eq!(
        stable.len(),
        n,
        "Hamiltonian must have n stable eigenvalues"
    );

    let hc = h.map(|x| Complex::new(x, 0.0));
    let scale = h.norm();
    let mut rng = Rng::seeded(0xDEAD_BEEF);
    let mut v = DMatrix::<Complex<f64>>::zeros(2 * n, n);
    for (col, lambda) in stable.iter().enumerate() {
        // A tiny offset keeps the shifted matrix numerically invertible.
        let shift = lambda + Complex::new(1e-13 * scale, 1e-13 * scale);
        let shifted = &hc - DMatrix::<Complex<f64>>::identity(2 * n, 2 * n) * shift;
        let lu = shifted.lu();
        let mut x =
            DVector::<Complex<f64>>::from_fn(2 * n, |_, _| Complex::new(rng.next(), rng.next()));
        for _ in 0..3 {
            x = lu.solve(&x).expect("shifted Hamiltonian invertible");
            let norm = x.norm();
            x /= Complex::new(norm, 0.0);
        }
        v.set_column(col, &x);
    }
    let x_top = v.rows(0, n).clone_owned();
    let y_bottom = v.rows(n, n).clone_owned();
    // P = Y X⁻¹  ⇔  Xᵀ Pᵀ = Yᵀ.
    let pt = x_top
        .transpose()
        .lu()
        .solve(&y_bottom.transpose())
        .expect("X invertible for a stabilisable, detectable problem");
    let p = pt.transpose();
    let imaginary = p.map(|z| z.im).norm();
    let real = p.map(|z| z.re);
    assert!(
        imaginary <= 1e-8 * real.norm(),
        "Potter P not real: {imaginary:e}"
    );
    real
}

/// Independent reference for small n: Kleinman's iteration P ← Lyap(A − BK, Q + KᵀRK) from a
/// Bass stabilising gain, each Lyapunov equation solved through its Kronecker form.
fn kleinman_reference(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> DMatrix<f64> {
    let n = a.nrows();
    let r_inv = r.clone().try_inverse().expect("R invertible");
    // Bass: (A + βI) Z + Z (A + βI)ᵀ = 2BBᵀ with β beyond the spectrum; K = BᵀZ⁻¹ gives
    // closed-loop eigenvalues with real part −β.
    let beta = max_real_part(a).max(0.0) + 1.0;
    let shifted = a + eye(n) * beta;
    let z = kronecker_lyapunov(&shifted.transpose(), &(-(b * b.transpose()) * 2.0));
    let mut k = b.transpose() * z.try_inverse().expect("controllable: Z ≻ 0");
    assert!(
        max_real_part(&(a - b * &k)) < 0.0,
        "Bass gain must stabilise"
    );
    let mut p = DMatrix::<f64>::zeros(n, n);
    for _ in 0..200 {
        let ac = a - b * &k;
        let rhs = q + k.transpose() * r * &k;
        let next = kronecker_lyapunov(&ac, &rhs);
        let change = (&next - &p).norm() / next.norm();
        p = next;
        k = &r_inv * b.transpose() * &p;
        if change < 1e-13 {
            break;
        }
    }
    p
}

/// Solves AᵀX + XA = −M via the n²×n² Kronecker system (small n only).
fn kronecker_lyapunov(a: &DMatrix<f64>, m: &DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    let at = a.transpose();
    let i = eye(n);
    let big = i.kronecker(&at) + at.kronecker(&i);
    let rhs = DVector::from_column_slice((-m).as_slice());
    let x = big.lu().solve(&rhs).expect("Lyapunov operator invertible");
    let x = DMatrix::from_column_slice(n, n, x.as_slice());
    (&x + x.transpose()) * 0.5
}

#[derive(Default)]
struct Stats {
    cases: usize,
    max_residual: f64,
    max_reference_difference: f64,
}

/// Solves and checks everything a caller relies on, recording residual and reference
/// difference in `stats`.
fn check_case(
    label: &str,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    stats: &mut Stats,
) {
    let n = a.nrows();
    let sol = solve_care(a, b, q, r).unwrap_or_else(|e| panic!("{label}: {e}"));
    assert_eq!(sol.p.shape(), (n, n), "{label}");
    assert_eq!(sol.k.shape(), (b.ncols(), n), "{label}");
    assert!(sol.iterations > 0, "{label}");

    let residual = care_residual(a, b, q, r, &sol.p);
    assert!(residual <= 1e-10, "{label}: residual {residual:e}");
    assert!(
        sol.residual <= 1e-10,
        "{label}: reported residual {:e}",
        sol.residual
    );

    let asym = (&sol.p - sol.p.transpose()).norm() / sol.p.norm();
    assert!(asym <= 1e-14, "{label}: P asymmetry {asym:e}");
    let min_eig = sol.p.clone().symmetric_eigenvalues().min();
    assert!(
        min_eig > 0.0,
        "{label}: P not positive definite ({min_eig:e})"
    );

    let k_expected = r.clone().try_inverse().expect("R invertible") * b.transpose() * &sol.p;
    assert!(
        relative_difference(&sol.k, &k_expected) <= 1e-10,
        "{label}: K is not R⁻¹BᵀP"
    );
    let closed = max_real_part(&(a - b * &sol.k));
    assert!(
        closed < 0.0,
        "{label}: closed loop not Hurwitz ({closed:e})"
    );

    let reference = potter_reference(a, b, q, r);
    let diff = relative_difference(&sol.p, &reference);
    assert!(
        diff <= 1e-8,
        "{label}: differs from Potter reference by {diff:e}"
    );

    stats.cases += 1;
    stats.max_residual = stats.max_residual.max(residual);
    stats.max_reference_difference = stats.max_reference_difference.max(diff);
}

fn report(name: &str, stats: &Stats) {
    eprintln!(
        "{name}: {} cases, max residual {:.2e}, max relative difference to reference {:.2e}",
        stats.cases, stats.max_residual, stats.max_reference_difference
    );
}

fn input_counts(n: usize, choices: &[fn(usize) -> usize]) -> Vec<usize> {
    let mut ps: Vec<usize> = choices.iter().map(|f| f(n).clamp(1, n)).collect();
    ps.sort_unstable();
    ps.dedup();
    ps
}

// ---------------------------------------------------------------------------------------
// closed forms

#[test]
fn holonomic_identity() {
    let sol = solve_care(&DMatrix::zeros(2, 2), &eye(2), &eye(2), &eye(2)).expect("solvable");
    assert!((&sol.p - eye(2)).amax() <= 1e-12, "P = {}", sol.p);
    assert!((&sol.k - eye(2)).amax() <= 1e-12, "K = {}", sol.k);
    assert!(sol.residual <= 1e-14);
}

#[test]
fn consensus_gain() {
    let a = m(3, 3, &[-2.0, 1.0, 1.0, 1.0, -2.0, 1.0, 1.0, 1.0, -2.0]);
    let b = m(3, 1, &[1.0, 1.0, 1.0]);
    let sol = solve_care(&a, &b, &eye(3), &eye(1)).expect("solvable");
    let expected = m(1, 3, &[1.0, 1.0, 1.0]) / 3f64.sqrt();
    assert!((&sol.k - &expected).amax() <= 1e-9, "K = {}", sol.k);
}

#[test]
fn scalar_closed_form() {
    let cases = [
        (0.0, 1.0, 1.0, 1.0),
        (1.0, 1.0, 1.0, 1.0),
        (-1.0, 1.0, 1.0, 1.0),
        (3.0, 0.5, 2.0, 0.1),
        (-20.0, 2.0, 0.01, 5.0),
        (1e3, 1.0, 1.0, 1.0),
        (0.5, -2.0, 10.0, 1e-4),
        (-1e-3, 1e-3, 1.0, 1.0),
        // No input at all: a stable a is left alone, P solves 2ap + q = 0.
        (-1.0, 0.0, 1.0, 1.0),
    ];
    for (a, b, q, r) in cases {
        let sol = solve_care(
            &m(1, 1, &[a]),
            &m(1, 1, &[b]),
            &m(1, 1, &[q]),
            &m(1, 1, &[r]),
        )
        .unwrap_or_else(|e| panic!("a={a} b={b} q={q} r={r}: {e}"));
        let root = (a * a * r * r + b * b * q * r).sqrt();
        // The textbook form cancels for a < 0; the conjugate form is the same number.
        let p = if a >= 0.0 {
            (a * r + root) / (b * b)
        } else {
            q * r / (root - a * r)
        };
        let k = b * p / r;
        assert!(
            (sol.p[(0, 0)] - p).abs() <= 1e-12 * p,
            "a={a} b={b} q={q} r={r}: p={} expected {p}",
            sol.p[(0, 0)]
        );
        assert!((sol.k[(0, 0)] - k).abs() <= 1e-12 * k.abs());
        assert!(a - b * sol.k[(0, 0)] < 0.0);
    }
}

#[test]
fn double_integrator_closed_form_including_extreme_weights() {
    // For A = [[0,1],[0,0]], B = [0;1], Q = qI, R = r:
    // p12 = √(qr), p22 = √(r(q + 2 p12)), p11 = p12 p22 / r.
    let a = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
    let b = m(2, 1, &[0.0, 1.0]);
    for (q, r) in [
        (1.0, 1.0),
        (1e6, 1e-6),
        (1e-6, 1e6),
        (1e8, 1e-4),
        (3.0, 7.0),
    ] {
        let sol = solve_care(&a, &b, &(eye(2) * q), &m(1, 1, &[r]))
            .unwrap_or_else(|e| panic!("q={q} r={r}: {e}"));
        let p12: f64 = (q * r).sqrt();
        let p22 = (r * (q + 2.0 * p12)).sqrt();
        let p11 = p12 * p22 / r;
        let expected = m(2, 2, &[p11, p12, p12, p22]);
        assert!(
            relative_difference(&sol.p, &expected) <= 1e-10,
            "q={q} r={r}: P = {} expected {expected}",
            sol.p
        );
    }
}

#[test]
fn input_rescaling_leaves_p_unchanged() {
    // (B, R) → (βB, β²R) describes the same cost, so P must not move, and the scale-aware
    // PBH test must not call the scaled pair unstabilisable.
    let mut rng = Rng::seeded(5);
    let n = 6;
    let a = rng.matrix(n, n) + eye(n) * 0.5;
    let b = rng.matrix(n, 2);
    let q = rng.spd(n);
    let r = rng.spd(2);
    let base = solve_care(&a, &b, &q, &r).expect("solvable");
    for beta in [1e-6, 1e-3, 1e4] {
        let scaled = solve_care(&a, &(&b * beta), &q, &(&r * (beta * beta)))
            .unwrap_or_else(|e| panic!("beta={beta}: {e}"));
        assert!(
            relative_difference(&scaled.p, &base.p) <= 1e-9,
            "beta={beta}"
        );
    }
}

#[test]
fn kleinman_reference_agrees_for_small_systems() {
    let mut rng = Rng::seeded(99);
    for n in 1..=8 {
        for p in input_counts(n, &[|_| 1, |n| n.div_ceil(2), |n| n]) {
            let a = rng.matrix(n, n) + eye(n) * 0.4;
            let b = rng.matrix(n, p);
            let q = rng.spd(n);
            let r = rng.spd(p);
            let sol = solve_care(&a, &b, &q, &r).unwrap_or_else(|e| panic!("n={n} p={p}: {e}"));
            let reference = kleinman_reference(&a, &b, &q, &r);
            let diff = relative_difference(&sol.p, &reference);
            assert!(diff <= 1e-9, "n={n} p={p}: {diff:e}");
        }
    }
}

#[test]
fn structured_matrix_that_stalls_plain_qr() {
    // The 8×8 cyclic shift makes nalgebra's Francis QR cycle without converging; the
    // solver must still find the eigenvalues (for PBH and the Hurwitz check) and solve.
    let n = 8;
    let mut a = DMatrix::<f64>::zeros(n, n);
    for i in 0..n {
        a[((i + 1) % n, i)] = 1.0;
    }
    let mut b = DMatrix::<f64>::zeros(n, 1);
    b[(0, 0)] = 1.0;
    let mut stats = Stats::default();
    check_case("cyclic shift", &a, &b, &eye(n), &eye(1), &mut stats);
}

#[test]
fn undamped_spring_chain_with_few_actuators() {
    // 25 masses in a chain, n = 50: every open-loop eigenvalue is on the imaginary axis, so
    // the PBH test must examine (and pass) all of them.
    let masses = 25;
    let n = 2 * masses;
    let mut a = DMatrix::<f64>::zeros(n, n);
    for i in 0..masses {
        a[(i, masses + i)] = 1.0;
        a[(masses + i, i)] = -2.0;
        if i > 0 {
            a[(masses + i, i - 1)] = 1.0;
        }
        if i + 1 < masses {
            a[(masses + i, i + 1)] = 1.0;
        }
    }
    let mut stats = Stats::default();
    for actuated in [vec![0], vec![0, 12, 24]] {
        let mut b = DMatrix::<f64>::zeros(n, actuated.len());
        for (j, &i) in actuated.iter().enumerate() {
            b[(masses + i, j)] = 1.0;
        }
        let p = b.ncols();
        let label = format!("spring chain p={p}");
        check_case(&label, &a, &b, &eye(n), &eye(p), &mut stats);
    }
    // Actuating the middle mass alone cannot reach the modes that are antisymmetric about it.
    let mut b = DMatrix::<f64>::zeros(n, 1);
    b[(masses + 12, 0)] = 1.0;
    match expect_error(&a, &b, &eye(n), &eye(1)) {
        CareError::NotStabilisable { eigenvalue_re, .. } => {
            assert!(eigenvalue_re.abs() <= 1e-9, "{eigenvalue_re}")
        }
        other => panic!("expected NotStabilisable, got {other:?}"),
    }
}

// ---------------------------------------------------------------------------------------
// random suites, n = 2..=50

/// Random dense A with exactly `unstable` eigenvalues in the right half plane (one more when
/// the cut would split a conjugate pair), by shifting a random matrix.
fn dense_with_unstable_modes(rng: &mut Rng, n: usize, unstable: usize) -> DMatrix<f64> {
    let m = rng.matrix(n, n);
    let mut re: Vec<f64> = eigenvalues(&m).iter().map(|l| l.re).collect();
    re.sort_by(|x, y| y.total_cmp(x));
    let mut u = unstable.clamp(1, n);
    while u < n && re[u - 1] - re[u] < 1e-6 {
        u += 1;
    }
    let shift = if u < n {
        -0.5 * (re[u - 1] + re[u])
    } else {
        0.5 - re[n - 1]
    };
    let a = m + eye(n) * shift;
    let count = eigenvalues(&a).iter().filter(|l| l.re > 0.0).count();
    assert_eq!(count, u, "n={n}: generator must place {u} unstable modes");
    a
}

#[test]
fn random_dense_unstable_systems() {
    let mut rng = Rng::seeded(1);
    let mut stats = Stats::default();
    for n in 2..=50 {
        for p in input_counts(n, &[|_| 1, |_| 2, |n| n.div_ceil(3), |n| n]) {
            // A random dense A is poorly controllable from few inputs: with one input and
            // three or more unstable modes κ(P) already reaches 1e7, and backward-stable
            // methods (residual 1e-17) then disagree by 1e-7 through conditioning alone.
            // Two unstable modes per input keeps 1e-8 agreement meaningful;
            // `ill_conditioned_single_input_systems` covers the rest.
            let unstable = (2 * p).min(n / 2 + 1);
            let a = dense_with_unstable_modes(&mut rng, n, unstable);
            let b = rng.matrix(n, p);
            let q = rng.spd(n);
            let r = rng.spd(p);
            check_case(&format!("dense n={n} p={p}"), &a, &b, &q, &r, &mut stats);
        }
    }
    report("dense unstable", &stats);
}

#[test]
fn ill_conditioned_single_input_systems() {
    // One input against most of the spectrum unstable: κ(P) grows exponentially with n
    // (1e13 by n = 20). Whatever the solver returns must still be a verified stabilising
    // solution; refusing with NoConvergence is allowed once precision runs out.
    let mut rng = Rng::seeded(4);
    let mut solved = 0;
    for n in (4..=50).step_by(2) {
        let a = dense_with_unstable_modes(&mut rng, n, (2 * n) / 3);
        let b = rng.matrix(n, 1);
        let q = rng.spd(n);
        let r = rng.spd(1);
        match solve_care(&a, &b, &q, &r) {
            Ok(sol) => {
                solved += 1;
                let residual = care_residual(&a, &b, &q, &r, &sol.p);
                assert!(residual <= 1e-10, "n={n}: residual {residual:e}");
                assert!(
                    max_real_part(&(&a - &b * &sol.k)) < 0.0,
                    "n={n}: not Hurwitz"
                );
                assert!(sol.p.clone().cholesky().is_some(), "n={n}: P not PD");
            }
            Err(CareError::NoConvergence { .. }) => {
                assert!(
                    n > 16,
                    "n={n}: a moderately conditioned case must be solved"
                );
            }
            Err(other) => panic!("n={n}: unexpected {other:?}"),
        }
    }
    assert!(solved >= 7, "solved only {solved}");
}

#[test]
fn random_lightly_damped_systems() {
    let mut rng = Rng::seeded(2);
    let mut stats = Stats::default();
    for n in 2..=50 {
        for p in input_counts(n, &[|_| 1, |n| n / 4]) {
            // Oscillators with damping ratios 1e-4..1e-2, every third one growing, in a
            // non-modal coordinate system.
            let mut d = DMatrix::<f64>::zeros(n, n);
            let mut i = 0;
            let mut mode = 0;
            while i + 1 < n {
                let omega = rng.uniform(0.2, 5.0);
                let zeta = 10f64.powf(rng.uniform(-4.0, -2.0));
                let sigma = if mode % 3 == 0 {
                    zeta * omega
                } else {
                    -zeta * omega
                };
                d[(i, i)] = sigma;
                d[(i + 1, i + 1)] = sigma;
                d[(i, i + 1)] = omega;
                d[(i + 1, i)] = -omega;
                i += 2;
                mode += 1;
            }
            if i < n {
                d[(i, i)] = rng.uniform(-1.0, 1.0);
            }
            let (t, t_inv) = rng.similarity(n);
            let a = &t * d * t_inv;
            let b = rng.matrix(n, p);
            let q = rng.spd(n);
            let r = rng.spd(p) * rng.uniform(0.01, 10.0);
            check_case(
                &format!("lightly damped n={n} p={p}"),
                &a,
                &b,
                &q,
                &r,
                &mut stats,
            );
        }
    }
    report("lightly damped", &stats);
}

#[test]
fn random_stabilisable_but_uncontrollable_systems() {
    let mut rng = Rng::seeded(3);
    let mut stats = Stats::default();
    for n in 2..=50 {
        // The last k states are stable and unreachable from the input.
        let k = (n / 4).max(1);
        let c = n - k;
        for p in input_counts(c, &[|_| 1, |_| 2, |c| c.div_ceil(2)]) {
            let mut a = rng.matrix(n, n);
            for i in c..n {
                for j in 0..c {
                    a[(i, j)] = 0.0;
                }
            }
            let a11 = dense_with_unstable_modes(&mut rng, c, (2 * p).min(c / 2 + 1));
            a.view_mut((0, 0), (c, c)).copy_from(&a11);
            let mut a22 = a.view((c, c), (k, k)).clone_owned();
            let spectral_bound = a22.norm();
            a22 -= eye(k) * (spectral_bound + 0.5);
            a.view_mut((c, c), (k, k)).copy_from(&a22);
            let mut b = rng.matrix(n, p);
            for i in c..n {
                for j in 0..p {
                    b[(i, j)] = 0.0;
                }
            }
            let (t, t_inv) = rng.similarity(n);
            let a = &t * a * &t_inv;
            let b = &t * b;
            let q = rng.spd(n);
            let r = rng.spd(p);
            check_case(
                &format!("uncontrollable n={n} p={p}"),
                &a,
                &b,
                &q,
                &r,
                &mut stats,
            );
        }
    }
    report("stabilisable, uncontrollable", &stats);
}

// ---------------------------------------------------------------------------------------
// care_residual

#[test]
fn residual_formula_on_a_known_wrong_answer() {
    // Holonomic system with P = 2I: Ric = I − 4I = −3I, so the ratio is
    // 3√2 / (√2 + 0 + 8√2) = 1/3.
    let zero = DMatrix::zeros(2, 2);
    let value = care_residual(&zero, &eye(2), &eye(2), &eye(2), &(eye(2) * 2.0));
    assert!((value - 1.0 / 3.0).abs() <= 1e-15, "{value}");
    assert_eq!(
        care_residual(&zero, &eye(2), &eye(2), &eye(2), &eye(2)),
        0.0
    );
}

#[test]
fn residual_is_nan_for_inconsistent_shapes() {
    let zero = DMatrix::zeros(2, 2);
    assert!(care_residual(&zero, &eye(3), &eye(2), &eye(2), &eye(2)).is_nan());
    assert!(care_residual(&zero, &eye(2), &eye(2), &eye(2), &eye(3)).is_nan());
    assert!(care_residual(&zero, &eye(2), &eye(2), &DMatrix::zeros(2, 2), &eye(2)).is_nan());
}

// ---------------------------------------------------------------------------------------
// errors

fn expect_error(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> CareError {
    match solve_care(a, b, q, r) {
        Ok(sol) => panic!("expected an error, got P = {}", sol.p),
        Err(e) => e,
    }
}

fn assert_shape_error(error: CareError, field: &str) {
    match &error {
        CareError::Shape { field: f, .. } => assert_eq!(*f, field, "{error}"),
        other => panic!("expected Shape for {field}, got {other:?}"),
    }
    assert!(error.to_string().contains(field), "{error}");
}

#[test]
fn shape_errors_name_the_field() {
    let a2 = DMatrix::zeros(2, 2);
    let b2 = m(2, 1, &[0.0, 1.0]);
    let q2 = eye(2);
    let r1 = eye(1);

    assert_shape_error(
        expect_error(&DMatrix::zeros(2, 3), &b2, &q2, &r1),
        "system.a",
    );
    assert_shape_error(
        expect_error(&DMatrix::zeros(0, 0), &DMatrix::zeros(0, 1), &eye(0), &r1),
        "system.a",
    );

    let err = expect_error(&a2, &DMatrix::zeros(3, 1), &q2, &r1);
    assert_eq!(
        err.to_string(),
        "system.b has 3 rows but system.a is 2x2: b must be 2xp"
    );
    assert_shape_error(err, "system.b");
    assert_shape_error(
        expect_error(&a2, &DMatrix::zeros(2, 0), &q2, &eye(0)),
        "system.b",
    );

    let err = expect_error(&a2, &b2, &eye(3), &r1);
    assert_eq!(
        err,
        CareError::Shape {
            field: "system.q",
            expected: "system.a is 2x2: q must be 2x2".into(),
            got: "shape 3x3".into(),
        }
    );
    assert_shape_error(err, "system.q");
    assert_shape_error(
        expect_error(&a2, &b2, &DMatrix::zeros(2, 1), &r1),
        "system.q",
    );

    let err = expect_error(&a2, &b2, &q2, &eye(2));
    assert!(err.to_string().contains("r must be 1x1"), "{err}");
    assert_shape_error(err, "system.r");
}

#[test]
fn non_finite_entries_are_rejected_per_field() {
    let a = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
    let b = m(2, 1, &[0.0, 1.0]);
    let q = eye(2);
    let r = eye(1);
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut a_bad = a.clone();
        a_bad[(1, 0)] = bad;
        let mut b_bad = b.clone();
        b_bad[(0, 0)] = bad;
        let mut q_bad = q.clone();
        q_bad[(1, 1)] = bad;
        let mut r_bad = r.clone();
        r_bad[(0, 0)] = bad;
        for (err, field) in [
            (expect_error(&a_bad, &b, &q, &r), "system.a"),
            (expect_error(&a, &b_bad, &q, &r), "system.b"),
            (expect_error(&a, &b, &q_bad, &r), "system.q"),
            (expect_error(&a, &b, &q, &r_bad), "system.r"),
        ] {
            assert_eq!(err, CareError::NonFinite { field });
            assert!(err.to_string().contains(field), "{err}");
        }
    }
}

#[test]
fn symmetry_errors() {
    let a = DMatrix::zeros(2, 2);
    let b = eye(2);
    let r_bad = m(2, 2, &[2.0, 0.5, 0.0, 2.0]);
    let err = expect_error(&a, &b, &eye(2), &r_bad);
    assert_eq!(err, CareError::NotSymmetric { field: "system.r" });
    assert!(err.to_string().contains("system.r"));

    let q_bad = m(2, 2, &[2.0, 1e-6, 0.0, 2.0]);
    let err = expect_error(&a, &b, &q_bad, &eye(2));
    assert_eq!(err, CareError::NotSymmetric { field: "system.q" });
    assert!(err.to_string().contains("system.q"));

    // Rounding-level asymmetry is not an error.
    let q_noisy = m(2, 2, &[2.0, 0.3, 0.3 + 1e-16, 2.0]);
    assert!(solve_care(&a, &b, &q_noisy, &eye(2)).is_ok());
}

#[test]
fn definiteness_errors() {
    let a = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
    let b = m(2, 1, &[0.0, 1.0]);
    for q_bad in [
        m(2, 2, &[1.0, 0.0, 0.0, -1.0]),
        DMatrix::zeros(2, 2),
        m(2, 2, &[1.0, 2.0, 2.0, 1.0]),
    ] {
        let err = expect_error(&a, &b, &q_bad, &eye(1));
        assert_eq!(err, CareError::NotPositiveDefinite { field: "system.q" });
        assert!(err.to_string().contains("system.q"));
    }
    for r_bad in [m(1, 1, &[0.0]), m(1, 1, &[-2.0])] {
        let err = expect_error(&a, &b, &eye(2), &r_bad);
        assert_eq!(err, CareError::NotPositiveDefinite { field: "system.r" });
        assert!(err.to_string().contains("system.r"));
    }
    let err = expect_error(
        &DMatrix::zeros(2, 2),
        &eye(2),
        &eye(2),
        &m(2, 2, &[1.0, 2.0, 2.0, 1.0]),
    );
    assert_eq!(err, CareError::NotPositiveDefinite { field: "system.r" });
}

#[test]
fn unstabilisable_real_mode() {
    let a = m(2, 2, &[1.0, 0.0, 0.0, -1.0]);
    let b = m(2, 1, &[0.0, 1.0]);
    match expect_error(&a, &b, &eye(2), &eye(1)) {
        CareError::NotStabilisable {
            eigenvalue_re,
            eigenvalue_im,
        } => {
            assert!((eigenvalue_re - 1.0).abs() <= 1e-12, "{eigenvalue_re}");
            assert_eq!(eigenvalue_im, 0.0);
        }
        other => panic!("expected NotStabilisable, got {other:?}"),
    }
    let message = expect_error(&a, &b, &eye(2), &eye(1)).to_string();
    assert!(
        message.contains("system.a") && message.contains("system.b"),
        "{message}"
    );
}

#[test]
fn unstabilisable_without_inputs() {
    // B = 0 leaves every mode uncontrollable; the unstable one must be reported.
    let a = m(2, 2, &[-1.0, 0.0, 0.0, 0.5]);
    match expect_error(&a, &DMatrix::zeros(2, 1), &eye(2), &eye(1)) {
        CareError::NotStabilisable { eigenvalue_re, .. } => {
            assert!((eigenvalue_re - 0.5).abs() <= 1e-12)
        }
        other => panic!("expected NotStabilisable, got {other:?}"),
    }
}

#[test]
fn unstabilisable_marginal_and_complex_modes() {
    // An undriven integrator is not stabilisable (Re λ = 0 counts as unstable).
    let a = m(2, 2, &[0.0, 0.0, 0.0, -1.0]);
    let b = m(2, 1, &[0.0, 1.0]);
    assert!(matches!(
        expect_error(&a, &b, &eye(2), &eye(1)),
        CareError::NotStabilisable { .. }
    ));

    // A growing oscillation that the input cannot reach, hidden by a change of basis.
    let mut rng = Rng::seeded(17);
    let a = m(3, 3, &[0.1, 2.0, 0.0, -2.0, 0.1, 0.0, 0.0, 0.0, -1.0]);
    let b = m(3, 1, &[0.0, 0.0, 1.0]);
    let (t, t_inv) = rng.similarity(3);
    let err = expect_error(&(&t * a * t_inv), &(&t * b), &eye(3), &eye(1));
    match err {
        CareError::NotStabilisable {
            eigenvalue_re,
            eigenvalue_im,
        } => {
            assert!((eigenvalue_re - 0.1).abs() <= 1e-10, "{eigenvalue_re}");
            assert!(
                (eigenvalue_im.abs() - 2.0).abs() <= 1e-10,
                "{eigenvalue_im}"
            );
        }
        other => panic!("expected NotStabilisable, got {other:?}"),
    }
}

#[test]
fn uncontrollable_unstable_mode_in_a_larger_system() {
    let mut rng = Rng::seeded(23);
    let n = 20;
    let mut a = rng.matrix(n, n);
    for j in 0..n - 1 {
        a[(n - 1, j)] = 0.0;
    }
    a[(n - 1, n - 1)] = 0.25;
    let mut b = rng.matrix(n, 3);
    for j in 0..3 {
        b[(n - 1, j)] = 0.0;
    }
    let (t, t_inv) = rng.similarity(n);
    match expect_error(&(&t * a * t_inv), &(&t * b), &rng.spd(n), &rng.spd(3)) {
        CareError::NotStabilisable { eigenvalue_re, .. } => {
            assert!((eigenvalue_re - 0.25).abs() <= 1e-9, "{eigenvalue_re}");
        }
        other => panic!("expected NotStabilisable, got {other:?}"),
    }
}

#[test]
fn error_messages_are_readable() {
    let cases = [
        CareError::NonFinite { field: "system.q" },
        CareError::NotSymmetric { field: "system.r" },
        CareError::NotPositiveDefinite { field: "system.q" },
        CareError::NotStabilisable {
            eigenvalue_re: 1.0,
            eigenvalue_im: -2.0,
        },
        CareError::NoConvergence {
            iterations: 7,
            residual: 1e-3,
        },
    ];
    let texts: Vec<String> = cases.iter().map(|e| e.to_string()).collect();
    assert!(texts[0].starts_with("system.q "), "{}", texts[0]);
    assert!(texts[1].starts_with("system.r "), "{}", texts[1]);
    assert!(texts[2].contains("positive definite"), "{}", texts[2]);
    assert!(texts[3].contains("1-2i"), "{}", texts[3]);
    assert!(
        texts[4].contains("7 iterations") && texts[4].contains("1.000e-3"),
        "{}",
        texts[4]
    );
}

/// Stiff but stabilisable problems are solved, not refused as "not stabilisable" (issue 24):
/// `b = diag(1e8, 1)` on two integrators has `P = diag(1e-8, 1)` (`p_i = √(q r)/b_i`); a
/// double integrator beside an undriven stable mode at −1e8 has the double integrator's
/// closed form (`p11 = p22 = √3`, `p12 = 1`) and `p33 = q/(2·1e8)`.
#[test]
fn stiff_stabilisable_problems_are_solved() {
    let sol = solve_care(
        &DMatrix::zeros(2, 2),
        &m(2, 2, &[1e8, 0.0, 0.0, 1.0]),
        &eye(2),
        &eye(2),
    )
    .unwrap_or_else(|e| panic!("b = diag(1e8, 1): {e}"));
    let rel = |got: f64, want: f64| ((got - want) / want).abs();
    assert!(rel(sol.p[(0, 0)], 1e-8) < 1e-9, "{}", sol.p);
    assert!(rel(sol.p[(1, 1)], 1.0) < 1e-12, "{}", sol.p);
    assert!(sol.p[(0, 1)].abs() < 1e-15, "{}", sol.p);

    let a = m(3, 3, &[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1e8]);
    let b = m(3, 1, &[0.0, 1.0, 0.0]);
    let sol =
        solve_care(&a, &b, &eye(3), &eye(1)).unwrap_or_else(|e| panic!("stable mode at -1e8: {e}"));
    let s3 = 3f64.sqrt();
    let di = m(2, 2, &[s3, 1.0, 1.0, s3]);
    assert!(
        relative_difference(&sol.p.view((0, 0), (2, 2)).clone_owned(), &di) < 1e-10,
        "{}",
        sol.p
    );
    assert!(rel(sol.p[(2, 2)], 0.5e-8) < 1e-6, "{}", sol.p);
    assert!(care_residual(&a, &b, &eye(3), &eye(1), &sol.p) < 1e-12);
}
