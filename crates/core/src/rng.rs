//! SplitMix64 (Steele, Lea & Flood, "Fast splittable pseudorandom number generators", 2014):
//! the one small deterministic generator behind every seeded choice that is not measurement
//! noise (the optimiser's perturbed starts, the Schur retries' scrambling, the noise
//! generator's seed expansion) and behind the tests' random cases, so that results never depend
//! on a global RNG and every failure is reproducible from its seed.

/// The generator; the field is its state (any value, the seed included, is a valid state).
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`, from the top 53 bits.
    #[inline]
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    #[inline]
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }
}

// Sampled sets (the scenario's `x0_set`).

/// A box `lo ≤ x ≤ hi`, `count` uniform samples from SplitMix64 seeded with `seed`.
pub fn sample_box(lo: &[f64], hi: &[f64], count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64(seed);
    (0..count)
        .map(|_| {
            lo.iter()
                .zip(hi)
                .map(|(l, h)| rng.uniform(*l, *h))
                .collect()
        })
        .collect()
}

/// The ball `‖x − center‖ ≤ radius`, `count` uniform samples: a Gaussian direction (Box–Muller)
/// times `radius·u^{1/n}`, from SplitMix64 seeded with `seed`.
pub fn sample_ball(center: &[f64], radius: f64, count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64(seed);
    let n = center.len();
    (0..count)
        .map(|_| {
            let mut d: Vec<f64> = (0..n).map(|_| gaussian(&mut rng)).collect();
            let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            let r = radius * rng.next_f64().powf(1.0 / n as f64);
            for (v, c) in d.iter_mut().zip(center) {
                *v = c + *v / norm * r;
            }
            d
        })
        .collect()
}

/// A standard normal deviate (Box–Muller; `1 − u` keeps the logarithm finite).
fn gaussian(rng: &mut SplitMix64) -> f64 {
    let (u, v) = (1.0 - rng.next_f64(), rng.next_f64());
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_values_and_range() {
        // The reference outputs of splitmix64 seeded with 0 (Vigna's splitmix64.c).
        let mut r = SplitMix64(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        let mut r = SplitMix64(42);
        for _ in 0..10_000 {
            let u = r.next_f64();
            assert!((0.0..1.0).contains(&u));
        }
    }
}
