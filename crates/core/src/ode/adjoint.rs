//! The discrete adjoint of DOP853: the exact reverse-mode derivative of the steps an
//! [`Integrator::integrate`](super::Integrator::integrate) call accepted.
//!
//! A step `y' = y + h Σ_i b_i K_i`, `K_i = f(t + c_i h, Y_i)`, `Y_i = y + h Σ_{j<i} a_ij K_j`,
//! carries a running cost `q' = q + h Σ_i b_i L(t + c_i h, Y_i)` (the quadratures integrated
//! beside the state). Going back from `λ' = ∂J/∂y'`:
//! `Λ_i = h b_i λ' + h Σ_{j>i} a_ji ξ_j`, `ξ_i = f_yᵀ Λ_i + h b_i L_yᵀ`, `λ = λ' + Σ_i ξ_i`, and
//! the parameters collect `Σ_i f_pᵀ Λ_i + h b_i L_p`. The step's stages are recomputed from its
//! checkpoint `y` (one forward step, the caller keeps only the accepted states), so the memory is
//! one state per accepted step plus two stage sets here.
//!
//! This is the gradient of the discrete `J` at the accepted step sizes; the step sizes depend on
//! the parameters only through the error control, so it equals the continuous gradient to the
//! integrator's tolerance, like the forward sensitivities.

use super::tableaux::dop853 as c;
use super::{OdeSystem, stage};

/// Stages of a DOP853 step (without the FSAL evaluation).
const STAGES: usize = 12;

/// The vector-Jacobian products of a right-hand side `f(t, y; p)` and its running cost
/// `L(t, y; p)`.
pub trait AdjointSystem: OdeSystem {
    /// `ξ = (∂f/∂y)ᵀ·lam + w·(∂L/∂y)ᵀ` at `(t, y)` into `xi` (overwritten), and adds
    /// `(∂f/∂p)ᵀ·lam + w·∂L/∂p` to `pbar`.
    fn vjp(&mut self, t: f64, y: &[f64], lam: &[f64], w: f64, xi: &mut [f64], pbar: &mut [f64]);
}

/// The workspace of the backward sweep: the recomputed stages of one step and their adjoints,
/// allocated once.
#[derive(Debug, Clone)]
pub struct Dop853Adjoint {
    dim: usize,
    /// `K_i`, stage-major.
    k: Vec<f64>,
    /// `Y_i`, stage-major.
    ys: Vec<f64>,
    /// `Λ_i`, stage-major.
    lams: Vec<f64>,
    xi: Vec<f64>,
}

/// `b_i` of stage `i` (zero for the stages the solution does not weigh).
fn weight(i: usize) -> f64 {
    c::B.iter().find(|(j, _)| *j == i).map_or(0.0, |(_, b)| *b)
}

impl Dop853Adjoint {
    /// Allocates the sweep's workspace for systems of dimension `dim`.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            k: vec![0.0; STAGES * dim],
            ys: vec![0.0; STAGES * dim],
            lams: vec![0.0; STAGES * dim],
            xi: vec![0.0; dim],
        }
    }

    /// The dimension the workspace was allocated for.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Recomputes the stages `Y_i` of the step of size `h` from `(t, y)`.
    fn replay<S: OdeSystem + ?Sized>(&mut self, sys: &mut S, t: f64, h: f64, y: &[f64]) {
        let n = self.dim;
        let (k, ys) = (&mut self.k, &mut self.ys);
        ys[..n].copy_from_slice(y);
        sys.rhs(t, y, &mut k[..n]);
        macro_rules! stages {
            ($($s:literal $row:ident),*) => {$(
                stage(sys, k, &mut ys[$s * n..($s + 1) * n], y, t, h, $s, c::C[$s], &c::$row);
            )*};
        }
        stages!(1 A2, 2 A3, 3 A4, 4 A5, 5 A6, 6 A7, 7 A8, 8 A9, 9 A10, 10 A11, 11 A12);
    }

    /// One step back: `y` is the checkpoint at `t`, `h` the accepted step from it. `lam` holds
    /// `∂J/∂y(t + h)` on entry and `∂J/∂y(t)` on return; the parameters' part is added to `pbar`.
    pub fn step_back<S: AdjointSystem + ?Sized>(
        &mut self,
        sys: &mut S,
        t: f64,
        h: f64,
        y: &[f64],
        lam: &mut [f64],
        pbar: &mut [f64],
    ) {
        let n = self.dim;
        assert!(y.len() == n && lam.len() == n, "adjoint: state length");
        self.replay(sys, t, h, y);
        for i in 0..STAGES {
            let b = h * weight(i);
            for (l, v) in self.lams[i * n..(i + 1) * n].iter_mut().zip(&*lam) {
                *l = b * v;
            }
        }
        for j in (0..STAGES).rev() {
            let (yj, lj) = (&self.ys[j * n..][..n], &self.lams[j * n..][..n]);
            sys.vjp(t + c::C[j] * h, yj, lj, h * weight(j), &mut self.xi, pbar);
            for (l, x) in lam.iter_mut().zip(&self.xi) {
                *l += x;
            }
            for &(i, a) in c::ROWS[j] {
                for (l, x) in self.lams[i * n..(i + 1) * n].iter_mut().zip(&self.xi) {
                    *l += h * a * x;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::ops::ControlFlow;

    use super::*;
    use crate::ode::{Integrator, Scheme, Tolerances};

    /// `y' = −p·y + sin t`, `L = y²`, one parameter `p`.
    struct Decay {
        p: f64,
    }

    impl OdeSystem for Decay {
        fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
            dy[0] = -self.p * y[0] + t.sin();
            dy[1] = y[0] * y[0];
        }
    }

    impl AdjointSystem for Decay {
        fn vjp(&mut self, _t: f64, y: &[f64], lam: &[f64], w: f64, xi: &mut [f64], pb: &mut [f64]) {
            xi[0] = -self.p * lam[0] + 2.0 * w * y[0];
            xi[1] = 0.0;
            pb[0] += -y[0] * lam[0];
        }
    }

    /// `q(T)` and the accepted states.
    fn forward(p: f64, tol: Tolerances) -> (f64, Vec<(f64, [f64; 2])>) {
        let mut ig = Integrator::new(Scheme::Dop853, 2);
        let mut y = [1.5, 0.0];
        let mut at = Vec::new();
        ig.integrate(&mut Decay { p }, 0.0, 4.0, &mut y, tol, |t, y| {
            at.push((t, [y[0], y[1]]));
            ControlFlow::Continue(())
        })
        .unwrap();
        (y[1], at)
    }

    #[test]
    fn adjoint_of_the_accepted_steps_matches_differences_and_initial_state_derivative() {
        let p = 0.7;
        let (_, at) = forward(p, Tolerances::DEFAULT);
        let mut adj = Dop853Adjoint::new(2);
        // ∂q/∂y(T) = (0, 1): q is the second component, read at the end.
        let mut lam = [0.0, 1.0];
        let mut pbar = [0.0];
        for w in at.windows(2).rev() {
            let (t, y) = w[0];
            adj.step_back(&mut Decay { p }, t, w[1].0 - t, &y, &mut lam, &mut pbar);
        }
        let h = 1e-4;
        let q = |p| forward(p, Tolerances::TIGHT).0;
        let fd = (45.0 * (q(p + h) - q(p - h)) - 9.0 * (q(p + 2.0 * h) - q(p - 2.0 * h))
            + (q(p + 3.0 * h) - q(p - 3.0 * h)))
            / (60.0 * h);
        assert!(
            (pbar[0] - fd).abs() <= 1e-8 * fd.abs(),
            "adjoint {} vs differences {fd}",
            pbar[0]
        );
        // ∂q/∂y0 by the linearity of y in y0: y = y0·e^{−pt} + particular.
        let dy0 = {
            let mut ig = Integrator::new(Scheme::Dop853, 2);
            let mut f = |y0: f64| {
                let mut y = [y0, 0.0];
                let mut sys = Decay { p };
                ig.integrate(&mut sys, 0.0, 4.0, &mut y, Tolerances::TIGHT, |_, _| {
                    ControlFlow::Continue(())
                })
                .unwrap();
                y[1]
            };
            (f(1.5 + 1e-3) - f(1.5 - 1e-3)) / 2e-3
        };
        assert!(
            (lam[0] - dy0).abs() <= 1e-8 * dy0.abs(),
            "{} vs {dy0}",
            lam[0]
        );
    }
}
