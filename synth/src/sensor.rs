//! The sensor model: 8-bit colour with Gaussian noise, and Kinect-like depth.
//!
//! Depth noise is σ = 1.5 mm · z² (z in metres), readings are quantised to 1/5000 m (the 16-bit
//! PNG unit) and missing (0) outside 0.4–4.5 m, at grazing angles, on about half the pixels
//! along depth discontinuities and on 0.5 % of pixels at random. Every random draw is keyed by
//! (seed, frame index, pixel), so a frame renders the same alone or in sequence.
//!
//! Optionally ([`super::SynthConfig::depth_holes`]) depth is also missing on dark surfaces and
//! on glossy ones at grazing or specular angles, as structured-light sensors lose them.

use super::DEPTH_SCALE;
use super::rng::{GOLDEN, SplitMix64, stream_seed};
use scout_core::image::{DepthImage, RgbImage};

/// Depth noise at one metre, metres; it grows with the square of depth.
pub(crate) const DEPTH_SIGMA_AT_1M: f64 = 0.0015;
/// Closest reading, metres.
pub(crate) const MIN_RANGE_M: f32 = 0.4;
/// Farthest reading, metres.
pub(crate) const MAX_RANGE_M: f32 = 4.5;
/// Fraction of pixels without depth for no visible reason.
const RANDOM_DROPOUT: f64 = 0.005;
/// Probability of a dropout next to a depth discontinuity.
const EDGE_DROPOUT: f64 = 0.5;
/// Surfaces seen more obliquely than this `|cos|` give no return.
const GRAZING_COS: f32 = 0.08;

/// Dark surfaces: albedo luma at or below this always gives a hole…
const DARK_ALWAYS: f32 = 0.10;
/// …and above this never (in between the hole probability falls linearly).
const DARK_NEVER: f32 = 0.25;
/// Glossy surfaces: at `|cos|` below this always a hole…
const GLOSSY_GRAZING_ALWAYS: f32 = 0.3;
/// …and above this no grazing hole (in between the probability falls linearly).
const GLOSSY_GRAZING_NEVER: f32 = 0.5;
/// Glossy surfaces seen more head-on than this `|cos|` reflect the projector straight back.
const GLOSSY_SPECULAR_COS: f32 = 0.985;

const TAG_COLOR: u64 = 1;
const TAG_DEPTH: u64 = 2;
const TAG_HOLES: u64 = 3;

/// Per-pixel surface facts for depth holes: albedo luma and glossiness of the first hit.
#[derive(Debug, Clone, Copy)]
pub(crate) struct HoleSurfaces<'a> {
    /// Albedo luma per pixel.
    pub(crate) albedo_luma: &'a [f32],
    /// Glossiness per pixel.
    pub(crate) glossy: &'a [bool],
}

/// Probability that a surface with `luma`, glossiness `glossy` seen at `|cos| = cos` gives no depth.
pub(crate) fn hole_probability(luma: f32, glossy: bool, cos: f32) -> f32 {
    let ramp = |x: f32, always: f32, never: f32| ((never - x) / (never - always)).clamp(0.0, 1.0);
    let dark = ramp(luma, DARK_ALWAYS, DARK_NEVER);
    let gloss = if !glossy {
        0.0
    } else if cos > GLOSSY_SPECULAR_COS {
        1.0
    } else {
        ramp(cos, GLOSSY_GRAZING_ALWAYS, GLOSSY_GRAZING_NEVER)
    };
    dark.max(gloss)
}

/// Quantises linear colour to 8 bits, adding Gaussian noise of `sigma` (full-scale units).
pub(crate) fn to_rgb8(color: &[[f32; 3]], width: u32, height: u32, sigma: f32, seed: u64, frame: u64) -> RgbImage {
    let frame_seed = stream_seed(seed, TAG_COLOR, frame);
    let mut data = Vec::with_capacity(color.len() * 3);
    for (i, c) in color.iter().enumerate() {
        let mut rng = SplitMix64::new(frame_seed ^ (i as u64).wrapping_mul(GOLDEN));
        for &channel in c {
            let noise = if sigma > 0.0 { sigma * rng.portable_normal() as f32 } else { 0.0 };
            data.push(((channel + noise) * 255.0).round().clamp(0.0, 255.0) as u8);
        }
    }
    RgbImage { width, height, data }
}

/// Quantises a metric depth to the nearest 1/5000 m, as the 16-bit PNG stores it.
#[inline]
pub(crate) fn quantise(depth_m: f64) -> f32 {
    ((depth_m * DEPTH_SCALE).round() / DEPTH_SCALE) as f32
}

/// Turns exact depth into a sensor reading; with `noisy` false only the range limits and the
/// quantisation apply (and the holes, when `holes` gives the surfaces).
pub(crate) fn to_sensor_depth(
    depth_m: &[f32],
    cos_incidence: &[f32],
    width: u32,
    height: u32,
    noisy: bool,
    holes: Option<HoleSurfaces<'_>>,
    seed: u64,
    frame: u64,
) -> DepthImage {
    let (w, h) = (width as usize, height as usize);
    let frame_seed = stream_seed(seed, TAG_DEPTH, frame);
    let holes_seed = stream_seed(seed, TAG_HOLES, frame);
    let mut out = DepthImage::zeros(width, height);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let z = depth_m[i];
            if !(MIN_RANGE_M..=MAX_RANGE_M).contains(&z) {
                continue;
            }
            if let Some(surfaces) = holes {
                let p = hole_probability(surfaces.albedo_luma[i], surfaces.glossy[i], cos_incidence[i]);
                // Certain holes need no draw; partial ones flicker from frame to frame.
                if p >= 1.0
                    || (p > 0.0
                        && (SplitMix64::new(holes_seed ^ (i as u64).wrapping_mul(GOLDEN)).next_f64() as f32) < p)
                {
                    continue;
                }
            }
            if !noisy {
                out.data[i] = quantise(f64::from(z));
                continue;
            }
            let mut rng = SplitMix64::new(frame_seed ^ (i as u64).wrapping_mul(GOLDEN));
            let (drop_draw, noise) = (rng.next_f64(), rng.portable_normal());
            if cos_incidence[i] < GRAZING_COS || drop_draw < RANDOM_DROPOUT {
                continue;
            }
            // A jump of more than 3 cm + 4 % of depth to a 4-neighbour counts as a discontinuity.
            let threshold = 0.03 + 0.04 * z;
            let jump = |j: usize| (depth_m[j] - z).abs() > threshold;
            let at_edge = (x > 0 && jump(i - 1))
                || (x + 1 < w && jump(i + 1))
                || (y > 0 && jump(i - w))
                || (y + 1 < h && jump(i + w));
            if at_edge && drop_draw < RANDOM_DROPOUT + EDGE_DROPOUT {
                continue;
            }
            let zf = f64::from(z);
            let noisy_z = zf + DEPTH_SIGMA_AT_1M * zf * zf * noise;
            out.data[i] = quantise(noisy_z);
        }
    }
    out
}
