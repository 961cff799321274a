//! The engine's one deterministic random generator: network initialisation, fixed projections,
//! sampling in the mapper and the tracker, the synthetic sequences, and tests.
//!
//! SplitMix64 (Steele, Lea & Flood 2014): one `u64` of state, no dependency, and the same seed
//! gives the same stream on every machine and every dependency upgrade. [`SplitMix64::normal`]
//! uses Box–Muller, whose `ln`/`cos` may differ in the last bits between platforms;
//! [`SplitMix64::portable_normal`] uses no libm, for data that must be bit-identical everywhere.

/// Golden-ratio increment of SplitMix64; also used to spread small integers over 64 bits.
pub const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// The SplitMix64 finaliser: a bijective 64-bit mix, good enough to hash seeds and indices.
#[inline]
pub fn mix64(x: u64) -> u64 {
    let mut z = x;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A seed for one independent stream, named by `(seed, tag, index)`: every random decision of
/// the synthetic sequences is keyed this way (for example by seed, "colour noise", frame index),
/// so frame `i` can be rendered on its own without replaying frames `0..i`.
#[inline]
pub fn stream_seed(seed: u64, tag: u64, index: u64) -> u64 {
    mix64(seed ^ mix64(tag.wrapping_mul(GOLDEN) ^ mix64(index.wrapping_add(GOLDEN))))
}

/// The SplitMix64 generator.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator whose stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix64(self.state)
    }

    /// Uniform in `[0, 1)`, 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// A standard normal sample (Box–Muller; the second value of each pair is discarded so the
    /// stream has no hidden state besides the counter).
    pub fn normal(&mut self) -> f64 {
        // `1 - u` lies in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// An approximately standard-normal sample without libm: the sum of four 16-bit uniforms,
    /// centred and scaled to unit variance (Irwin–Hall). Within a few percent of a Gaussian in
    /// the body, no tails beyond ±3.46σ, and bit-identical on every platform.
    #[inline]
    pub fn portable_normal(&mut self) -> f64 {
        let bits = self.next_u64();
        let sum: u64 = (0..4).map(|k| (bits >> (16 * k)) & 0xffff).sum();
        // Each uniform is (v + 0.5) / 65536 on (0, 1): mean 0.5, variance 1/12.
        let uniform_sum = (sum as f64 + 2.0) / 65_536.0;
        (uniform_sum - 2.0) * 3.0f64.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn portable_normal_has_unit_variance_and_zero_mean() {
        let mut rng = SplitMix64::new(42);
        let n = 200_000;
        let samples: Vec<f64> = (0..n).map(|_| rng.portable_normal()).collect();
        let mean = samples.iter().sum::<f64>() / n as f64;
        let var = samples.iter().map(|s| (s - mean) * (s - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "variance {var}");
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let stream = |tag, index| {
            let mut r = SplitMix64::new(stream_seed(7, tag, index));
            (0..4).map(|_| r.next_u64()).collect::<Vec<_>>()
        };
        assert_eq!(stream(1, 3), stream(1, 3));
        assert_ne!(stream(1, 3), stream(1, 4));
    }

    #[test]
    fn same_seed_same_stream_and_plausible_moments() {
        let mut a = SplitMix64::new(7);
        let mut b = SplitMix64::new(7);
        assert!((0..10).all(|_| a.next_u64() == b.next_u64()));
        let mut rng = SplitMix64::new(1);
        let n = 20_000;
        let samples: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let mean = samples.iter().sum::<f64>() / n as f64;
        let var = samples.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
        let u: Vec<f64> = (0..n).map(|_| rng.uniform(-2.0, 3.0)).collect();
        assert!(u.iter().all(|x| (-2.0..3.0).contains(x)));
    }
}
