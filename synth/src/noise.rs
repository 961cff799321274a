//! Procedural noise and pre-filtered pattern primitives for the textures.
//!
//! Every primitive takes the pixel footprint on the surface (`footprint_m`, metres per pixel) and
//! fades out detail finer than the pixel grid can carry. That is the anti-aliasing of texture:
//! without it a 320×240 view of a wall three metres away would be aliased noise, and a
//! photometric tracker would see a different random pattern at every step.

use super::rng::{hash3, unit_f32};

/// Weight of a pattern component with `cycles_per_pixel` cycles in one pixel: 1 well below the
/// Nyquist limit (0.5), fading linearly to 0 just above it.
#[inline]
pub(crate) fn band_weight(cycles_per_pixel: f32) -> f32 {
    ((0.6 - cycles_per_pixel) * (1.0 / 0.3)).clamp(0.0, 1.0)
}

#[inline]
fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in `[0, 1]` on the unit lattice: hashed lattice values, smoothly interpolated.
/// `floor` as an integer, without the libm call `f32::floor` becomes in the opt-level-1 build.
#[inline]
fn floor_i32(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}

/// Value noise in `[0, 1]` on the unit lattice: hashed lattice values, smoothly interpolated.
#[inline]
pub(crate) fn value_noise(seed: u32, x: f32, y: f32) -> f32 {
    let xi = floor_i32(x);
    let yi = floor_i32(y);
    let tx = smooth(x - xi as f32);
    let ty = smooth(y - yi as f32);
    // Wrapping casts: only the lattice identity matters.
    let (xi, yi) = (xi as u32, yi as u32);
    let h00 = unit_f32(hash3(xi, yi, seed));
    let h10 = unit_f32(hash3(xi.wrapping_add(1), yi, seed));
    let h01 = unit_f32(hash3(xi, yi.wrapping_add(1), seed));
    let h11 = unit_f32(hash3(xi.wrapping_add(1), yi.wrapping_add(1), seed));
    let top = h00 + (h10 - h00) * tx;
    let bottom = h01 + (h11 - h01) * tx;
    top + (bottom - top) * ty
}

/// Fractal (multi-octave) value noise, zero-mean, roughly in `[-0.5, 0.5]`.
///
/// Octave `k` has frequency `base_cycles_per_m · 2^k` and amplitude `gain^k`; each octave's
/// lattice is rotated against the previous one so no axis-aligned grid shows. Octaves the pixel
/// cannot resolve are faded to their mean, as a mip-map would.
pub(crate) fn fbm(seed: u32, u: f32, v: f32, base_cycles_per_m: f32, octaves: u32, gain: f32, footprint_m: f32) -> f32 {
    // cos/sin of 0.6 rad: the per-octave lattice rotation.
    const C: f32 = 0.825_335_6;
    const S: f32 = 0.564_642_5;
    let mut x = u * base_cycles_per_m;
    let mut y = v * base_cycles_per_m;
    let mut cycles_per_pixel = base_cycles_per_m * footprint_m;
    let mut amplitude = 1.0;
    let mut sum = 0.0;
    let mut norm = 0.0;
    for k in 0..octaves {
        let weight = band_weight(cycles_per_pixel);
        if weight <= 0.0 {
            // Every finer octave is filtered out too: only their share of the norm remains.
            norm += amplitude * (1.0 - gain.powi((octaves - k) as i32)) / (1.0 - gain);
            break;
        }
        sum += amplitude * weight * (value_noise(seed.wrapping_add(k.wrapping_mul(0x9e37)), x, y) - 0.5);
        norm += amplitude;
        amplitude *= gain;
        cycles_per_pixel *= 2.0;
        let (nx, ny) = (2.0 * (C * x - S * y) + 17.3, 2.0 * (S * x + C * y) - 9.1);
        x = nx;
        y = ny;
    }
    // Normalised by all octaves, fading included: filtering lowers contrast, it does not rescale.
    2.0 * sum / norm
}

/// Fraction of a pixel footprint centred at `x` that falls inside `[lo, hi]` (a box-filtered step).
#[inline]
pub(crate) fn interval_coverage(x: f32, lo: f32, hi: f32, footprint_m: f32) -> f32 {
    let w = footprint_m.max(1e-4);
    let a = (x - 0.5 * w).max(lo);
    let b = (x + 0.5 * w).min(hi);
    ((b - a) / w).clamp(0.0, 1.0)
}

/// Box-filtered coverage of a rectangle `[u0, u1] × [v0, v1]`.
#[inline]
pub(crate) fn rect_coverage(u: f32, v: f32, u0: f32, u1: f32, v0: f32, v1: f32, footprint_m: f32) -> f32 {
    interval_coverage(u, u0, u1, footprint_m) * interval_coverage(v, v0, v1, footprint_m)
}

/// Box-filtered coverage of lines `width` wide repeating every `period` (centred on multiples of
/// it); tends to the mean coverage `width / period` once a pixel spans a whole period.
#[inline]
pub(crate) fn line_coverage(x: f32, period: f32, width: f32, footprint_m: f32) -> f32 {
    let w = footprint_m.max(1e-4);
    let d = (x / period - (x / period).round()).abs() * period;
    let half = 0.5 * width;
    let single = (((d + 0.5 * w).min(half) - (d - 0.5 * w).max(-half)) / w).clamp(0.0, 1.0);
    let blend = (2.0 * w / period - 1.0).clamp(0.0, 1.0);
    single + (width / period - single) * blend
}

/// Smooth stripes in `[0, 1]` (a raised sinusoid of period `period`), faded to 0.5 when too fine.
#[inline]
pub(crate) fn stripes(x: f32, period: f32, footprint_m: f32) -> f32 {
    let weight = band_weight(footprint_m / period);
    0.5 + 0.5 * weight * (x * (std::f32::consts::TAU / period)).sin()
}

/// Linear interpolation between colours.
#[inline]
pub(crate) fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

/// A colour scaled by a brightness factor.
#[inline]
pub(crate) fn scale(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fbm_is_zero_mean_and_fades_when_filtered() {
        let n = 100;
        let (mut sum, mut sum_abs_fine, mut sum_abs_coarse) = (0.0, 0.0, 0.0);
        for i in 0..n {
            for j in 0..n {
                let (u, v) = (i as f32 * 0.37, j as f32 * 0.41);
                let fine = fbm(3, u, v, 1.0, 6, 0.6, 0.0);
                sum += fine;
                sum_abs_fine += (fbm(3, u, v, 8.0, 1, 0.6, 0.001)).abs();
                sum_abs_coarse += (fbm(3, u, v, 8.0, 1, 0.6, 0.2)).abs();
            }
        }
        let count = (n * n) as f32;
        assert!((sum / count).abs() < 0.1);
        assert!(sum_abs_fine / count > 0.05);
        assert_eq!(sum_abs_coarse, 0.0, "an octave finer than a pixel must vanish");
    }

    #[test]
    fn coverage_helpers_are_box_filters() {
        assert_eq!(interval_coverage(0.5, 0.0, 1.0, 0.1), 1.0);
        assert!((interval_coverage(1.0, 0.0, 1.0, 0.1) - 0.5).abs() < 1e-6);
        assert_eq!(interval_coverage(2.0, 0.0, 1.0, 0.1), 0.0);
        assert!((line_coverage(0.0, 1.0, 0.02, 0.04) - 0.5).abs() < 1e-5);
        assert!((line_coverage(0.3, 1.0, 0.02, 10.0) - 0.02).abs() < 1e-6);
        assert!((stripes(0.1, 0.2, 1.0) - 0.5).abs() < 1e-6);
    }
}
