//! The sensor stage `y = h(x) + v`, `v ~ N(0, diag(noise_std²))`, and the seedable normal stream
//! used for every simulated noise.
//!
//! The generator is hand-written (xoshiro256++ seeded through SplitMix64, Box–Muller) rather than
//! `rand::StdRng`: its output is fixed by this file, not by a crate version, so a seed names the
//! same run bit for bit on every machine and every future build.

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use crate::measurement::{Measurement, Model};
use crate::stage::Stage;

/// A stream of standard normal draws, reproducible from its seed. No allocation, 40 bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    s: [u64; 4],
    spare: Option<f64>,
}

impl Gaussian {
    /// The stream of `seed` (a xoshiro256++ state expanded from it by SplitMix64).
    pub fn new(seed: u64) -> Self {
        // SplitMix64 expands the seed so that nearby seeds give unrelated xoshiro states.
        let mut z = crate::rng::SplitMix64(seed);
        Self {
            s: [z.next_u64(), z.next_u64(), z.next_u64(), z.next_u64()],
            spare: None,
        }
    }

    /// xoshiro256++.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let out = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        out
    }

    /// Uniform on `(0, 1]`, so `ln` below never sees 0.
    #[inline]
    fn next_open01(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A standard normal draw (Box–Muller; the second value of each pair is kept for the next call).
    #[inline]
    pub fn next_normal(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let r = (-2.0 * self.next_open01().ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * self.next_open01()).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}

/// One sensor reading. `valid = false` means `h` is undefined or ill-conditioned at the true
/// state (e.g. `x1 ≈ 0` for `x2/x1`); `y` is then all zeros, never NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct Reading<M: Dim>
where
    DefaultAllocator: Allocator<M>,
{
    /// The measured output `y = h(x) + v`.
    pub y: OVector<f64, M>,
    /// Whether `h` could be evaluated at the true state.
    pub valid: bool,
}

impl<M: Dim> Copy for Reading<M>
where
    DefaultAllocator: Allocator<M>,
    OVector<f64, M>: Copy,
{
}

impl<M: Dim> Reading<M>
where
    DefaultAllocator: Allocator<M>,
{
    /// An invalid reading of `m` zeros: the output buffer a sensor stage writes into.
    pub fn zeros(m: M) -> Self {
        Self {
            y: OVector::zeros_generic(m, U1),
            valid: false,
        }
    }
}

impl<const M: usize> Default for Reading<nalgebra::Const<M>> {
    fn default() -> Self {
        Self::zeros(nalgebra::Const)
    }
}

/// The sensor stage. Input: the true state; output: a noisy [`Reading`].
#[derive(Debug, Clone)]
pub struct Sensor<N: Dim, M: Dim, H = Model<N, M>>
where
    DefaultAllocator: Allocator<M, N> + Allocator<M>,
{
    model: H,
    noise_std: OVector<f64, M>,
    rng: Gaussian,
    invalid: u64,
    /// Workspace for one noise draw.
    v: OVector<f64, M>,
    states: std::marker::PhantomData<fn() -> N>,
}

impl<N: Dim, M: Dim, H: Measurement<N, M>> Sensor<N, M, H>
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    /// `noise_std[j]` is the standard deviation of output `j` (validated `> 0` by the scenario;
    /// 0 gives a noise-free sensor).
    pub fn new(model: H, noise_std: OVector<f64, M>, seed: u64) -> Self {
        Self {
            model,
            v: noise_std.clone(),
            noise_std,
            rng: Gaussian::new(seed),
            invalid: 0,
            states: std::marker::PhantomData,
        }
    }

    /// The measurement model `h`.
    pub fn model(&self) -> &H {
        &self.model
    }

    /// Standard deviation of each output's noise `v`.
    pub fn noise_std(&self) -> &OVector<f64, M> {
        &self.noise_std
    }

    /// How many readings were flagged invalid so far.
    pub fn invalid_count(&self) -> u64 {
        self.invalid
    }
}

impl<N: Dim, M: Dim, H: Measurement<N, M>> Stage for Sensor<N, M, H>
where
    DefaultAllocator: Allocator<N> + Allocator<M> + Allocator<M, N>,
{
    type Input = OVector<f64, N>;
    type Output = Reading<M>;

    #[inline]
    fn step(&mut self, x: &OVector<f64, N>, out: &mut Reading<M>) {
        // Draw first, whatever the validity: the noise stream stays aligned with the tick count.
        for (v, s) in self.v.iter_mut().zip(self.noise_std.iter()) {
            *v = s * self.rng.next_normal();
        }
        if self.model.is_valid(x) {
            self.model.h_into(x, &mut out.y);
            out.y += &self.v;
            if out.y.iter().all(|e| e.is_finite()) {
                out.valid = true;
                return;
            }
        }
        self.invalid += 1;
        out.y.fill(0.0);
        out.valid = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::Ratio;
    use nalgebra::{SVector, U2};

    #[test]
    fn normal_stream_has_unit_moments_and_is_reproducible() {
        let mut g = Gaussian::new(7);
        let n = 200_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let v = g.next_normal();
            s1 += v;
            s2 += v * v;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.01, "{var}");
        let (mut a, mut b, mut c) = (Gaussian::new(7), Gaussian::new(7), Gaussian::new(8));
        let xa: Vec<u64> = (0..10).map(|_| a.next_normal().to_bits()).collect();
        let xb: Vec<u64> = (0..10).map(|_| b.next_normal().to_bits()).collect();
        let xc: Vec<u64> = (0..10).map(|_| c.next_normal().to_bits()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn xoshiro_matches_reference_vector() {
        // Reference: xoshiro256++ from state [1, 2, 3, 4] (Blackman & Vigna's C code).
        let mut g = Gaussian {
            s: [1, 2, 3, 4],
            spare: None,
        };
        let got: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
        assert_eq!(got, [41943041, 58720359, 3588806011781223]);
    }

    #[test]
    fn invalid_state_is_flagged_not_nan() {
        let model = Ratio {
            num: vec![1],
            den: vec![0],
        };
        let mut s = Sensor::<U2, U1, _>::new(model, SVector::<f64, 1>::new(0.01), 1);
        let mut r = Reading::default();
        s.step(&SVector::<f64, 2>::new(0.0, 1.0), &mut r);
        assert!(!r.valid);
        assert_eq!(r.y[0], 0.0);
        assert_eq!(s.invalid_count(), 1);
        s.step(&SVector::<f64, 2>::new(2.0, 1.0), &mut r);
        assert!(r.valid);
        assert!((r.y[0] - 0.5).abs() < 0.1);
    }
}
