//! Tiny deterministic random numbers: integer hashes and a splitmix64 stream.
//!
//! Written here rather than taken from a crate so that the synthetic data can never change when a
//! dependency is upgraded: the same seed gives the same bytes forever. Nothing here calls libm, so
//! the noise is also bit-identical across platforms.

/// Golden-ratio increment of splitmix64; also used to spread small integers over 64 bits.
pub(crate) const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// 32-bit integer hash of three words ("lowbias32" finaliser); drives the lattice noise.
#[inline]
pub(crate) fn hash3(a: u32, b: u32, c: u32) -> u32 {
    let mut h = a.wrapping_mul(0x8da6_b343) ^ b.wrapping_mul(0xd816_3841) ^ c.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

/// Maps a hash to `[0, 1)` using its top 24 bits (exact in `f32`).
#[inline]
pub(crate) fn unit_f32(h: u32) -> f32 {
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// The splitmix64 finaliser: a bijective 64-bit mix, good enough to hash seeds and indices.
#[inline]
pub(crate) fn mix64(x: u64) -> u64 {
    let mut z = x;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A seed for one independent stream, named by `(seed, tag, index)`.
///
/// Every random decision is keyed this way (for example by seed, "colour noise", frame index),
/// so frame `i` can be rendered on its own without replaying frames `0..i`.
#[inline]
pub(crate) fn stream_seed(seed: u64, tag: u64, index: u64) -> u64 {
    mix64(seed ^ mix64(tag.wrapping_mul(GOLDEN) ^ mix64(index.wrapping_add(GOLDEN))))
}

/// The splitmix64 generator.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator starting from `seed`.
    pub(crate) fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 random bits.
    #[inline]
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix64(self.state)
    }

    /// A uniform sample in `[0, 1)` with 53 random bits.
    #[inline]
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// An approximately standard-normal sample: the sum of four 16-bit uniforms, centred and
    /// scaled to unit variance (Irwin–Hall). Within a few percent of a Gaussian in the body, no
    /// tails beyond ±3.46σ, and, unlike Box–Muller, no `ln`/`cos` whose last bits vary by platform.
    #[inline]
    pub(crate) fn next_gaussian(&mut self) -> f64 {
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
    fn gaussian_has_unit_variance_and_zero_mean() {
        let mut rng = SplitMix64::new(42);
        let n = 200_000;
        let samples: Vec<f64> = (0..n).map(|_| rng.next_gaussian()).collect();
        let mean = samples.iter().sum::<f64>() / n as f64;
        let var = samples.iter().map(|s| (s - mean) * (s - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "variance {var}");
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = {
            let mut r = SplitMix64::new(stream_seed(7, 1, 3));
            (0..4).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = SplitMix64::new(stream_seed(7, 1, 3));
            (0..4).map(|_| r.next_u64()).collect()
        };
        let c: Vec<u64> = {
            let mut r = SplitMix64::new(stream_seed(7, 1, 4));
            (0..4).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!((0..1000).map(|i| unit_f32(hash3(i, 2, 3))).all(|u| (0.0..1.0).contains(&u)));
    }
}
