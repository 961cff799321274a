//! Tiny deterministic random numbers: integer hashes for the lattice noise, and the engine's
//! SplitMix64 stream ([`scout_core::rng`]).
//!
//! Written here rather than taken from a crate so that the synthetic data can never change when a
//! dependency is upgraded: the same seed gives the same bytes forever. Nothing here calls libm, so
//! the noise is also bit-identical across platforms.

pub(crate) use scout_core::rng::{GOLDEN, SplitMix64, stream_seed};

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_map_into_the_unit_interval() {
        assert!((0..1000).map(|i| unit_f32(hash3(i, 2, 3))).all(|u| (0.0..1.0).contains(&u)));
    }
}
