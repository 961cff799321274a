//! WildGS-SLAM's modified SSIM residual `L'_SSIM`, the per-pixel photometric evidence MUNet is
//! trained on (from NeRF On-the-go).
//!
//! Per colour channel, with a 7×7 Gaussian window (σ 1.5, zero padding as PyTorch's `conv2d`):
//! means `μ`, variances `σ²` (floored at `f32::EPSILON`) and covariance `σ12` (clipped to
//! `±σ1σ2`), then the three SSIM factors
//!
//! ```text
//! l = (2 μ1 μ2 + C1) / (μ1² + μ2² + C1)
//! c = (2 σ1 σ2 + C2) / (σ1² + σ2² + C2)          clipped to at most 0.98
//! s = (σ12 + C3) / (σ1 σ2 + C3)                  clipped to at most 0.98
//! ```
//!
//! with `C1 = 0.01²`, `C2 = 0.03²`, `C3 = C2/2`, each averaged over the three channels, and
//!
//! ```text
//! L'_SSIM = min(opacity · 668.4 · (1 − l)(1 − s)(1 − c), 5)
//! ```
//!
//! `668.4 = 100 + 900·bias(0.3, 0.8)`, `bias(x, s) = x / (1 + (1 − x)(1/s − 2))`. The clipping of
//! `c` and `s` keeps `(1 − c)(1 − s) ≥ 0.0004`, so a pure brightness change still registers.
//! For MUNet the map is then brought to the feature grid: bilinear sampling (as PyTorch's
//! `interpolate`, no anti-aliasing) and a 5×5 median filter with reflected borders
//! ([`to_feature_grid`]).

use crate::EngineError;
use crate::image::ImageF32;
use crate::image::blur::{gaussian_taps, separable_blur, ssim_planes};

/// Gaussian window size (WildGS-SLAM `ssim_window_size`).
pub const DEFAULT_WINDOW: usize = 7;
/// Gaussian window σ, pixels.
pub const DEFAULT_SIGMA: f32 = 1.5;
/// Upper clip of the contrast and structure factors.
pub const DEFAULT_COMPONENT_CLIP: f32 = 0.98;
/// Upper clip of the residual.
pub const DEFAULT_MAX_RESIDUAL: f32 = 5.0;
/// Median filter size on the feature grid (WildGS-SLAM `ssim_median_filter_size`).
pub const DEFAULT_MEDIAN: usize = 5;
/// SSIM constants of luminance and contrast (`(0.01·L)²`, `(0.03·L)²` for `L = 1`).
const C1: f32 = 0.01 * 0.01;
const C2: f32 = 0.03 * 0.03;
const C3: f32 = C2 / 2.0;

/// NeRF On-the-go's bias curve `x / (1 + (1 − x)(1/s − 2))`.
pub fn bias_factor(x: f64, s: f64) -> f64 {
    x / (1.0 + (1.0 - x) * (1.0 / s - 2.0))
}

/// The residual's scale `100 + 900·bias(0.3, 0.8) ≈ 668.42`.
pub fn default_weight() -> f32 {
    (100.0 + 900.0 * bias_factor(0.3, 0.8)) as f32
}

/// Settings of [`modified_ssim`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SsimConfig {
    /// Odd window size. Default [`DEFAULT_WINDOW`].
    pub window: usize,
    /// Gaussian σ in pixels. Default [`DEFAULT_SIGMA`].
    pub sigma: f32,
    /// Upper clip of `c` and `s`. Default [`DEFAULT_COMPONENT_CLIP`].
    pub component_clip: f32,
    /// Scale of `(1 − l)(1 − s)(1 − c)`. Default [`default_weight`].
    pub weight: f32,
    /// Upper clip of the result. Default [`DEFAULT_MAX_RESIDUAL`].
    pub max_residual: f32,
}

impl Default for SsimConfig {
    fn default() -> Self {
        Self {
            window: DEFAULT_WINDOW,
            sigma: DEFAULT_SIGMA,
            component_clip: DEFAULT_COMPONENT_CLIP,
            weight: default_weight(),
            max_residual: DEFAULT_MAX_RESIDUAL,
        }
    }
}

/// The per-pixel `L'_SSIM` map between a rendered and an observed image, both interleaved RGB
/// `f32` in `[0, 1]` of `width × height`; `opacity` (per pixel, the render's accumulated alpha)
/// scales it when given.
pub fn modified_ssim(
    rendered: &[f32],
    observed: &[f32],
    width: usize,
    height: usize,
    opacity: Option<&[f32]>,
    config: &SsimConfig,
) -> Result<ImageF32, EngineError> {
    let n = width * height;
    if n == 0 || rendered.len() != 3 * n || observed.len() != 3 * n {
        return Err(EngineError::InvalidInput(format!(
            "SSIM needs two {width}x{height} RGB images, got {} and {} values",
            rendered.len(),
            observed.len()
        )));
    }
    if opacity.is_some_and(|o| o.len() != n) {
        return Err(EngineError::InvalidInput(format!("opacity map does not have {n} pixels")));
    }
    if config.window.is_multiple_of(2) || config.sigma.is_nan() || config.sigma <= 0.0 {
        return Err(EngineError::InvalidInput(format!("SSIM window {} / σ {} invalid", config.window, config.sigma)));
    }
    let kernel = gaussian_taps(config.window, config.sigma);
    let (mut l_sum, mut c_sum, mut s_sum) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    // The 15 window sums (5 per channel) are independent planes, blurred on the engine's threads.
    let planes: Vec<Vec<f32>> = ssim_planes(rendered, observed, n);
    let sums = crate::parallel::map_ordered(&planes, |plane| separable_blur(plane, width, height, &kernel));
    for channel in 0..3 {
        let [mu_a, mu_b, aa, bb, ab] = [0, 1, 2, 3, 4].map(|k| &sums[5 * channel + k]);
        for i in 0..n {
            let (m1, m2) = (mu_a[i], mu_b[i]);
            let var1 = (aa[i] - m1 * m1).max(f32::EPSILON);
            let var2 = (bb[i] - m2 * m2).max(f32::EPSILON);
            let (sd1, sd2) = (var1.sqrt(), var2.sqrt());
            let cov = ab[i] - m1 * m2;
            let cov = cov.signum() * (sd1 * sd2).min(cov.abs());
            l_sum[i] += (2.0 * m1 * m2 + C1) / (m1 * m1 + m2 * m2 + C1);
            c_sum[i] += ((2.0 * sd1 * sd2 + C2) / (var1 + var2 + C2)).min(config.component_clip);
            s_sum[i] += ((cov + C3) / (sd1 * sd2 + C3)).min(config.component_clip);
        }
    }
    let data = (0..n)
        .map(|i| {
            let (l, c, s) = (l_sum[i] / 3.0, c_sum[i] / 3.0, s_sum[i] / 3.0);
            let alpha = opacity.map_or(1.0, |o| o[i]);
            (alpha * config.weight * (1.0 - l) * (1.0 - s) * (1.0 - c)).min(config.max_residual)
        })
        .collect();
    Ok(ImageF32 { width: width as u32, height: height as u32, data })
}

/// Brings a full-resolution residual map to the feature grid (`width × height`): bilinear
/// sampling at `(x + 0.5)·scale − 0.5` (no anti-aliasing, as PyTorch's `interpolate`), then a
/// `median × median` median filter with reflected borders (`median` odd; 1 disables it).
pub fn to_feature_grid(map: &ImageF32, width: usize, height: usize, median: usize) -> Result<ImageF32, EngineError> {
    if width == 0 || height == 0 || map.width == 0 || map.height == 0 || median.is_multiple_of(2) {
        return Err(EngineError::InvalidInput(format!(
            "cannot bring a {}x{} map to a {width}x{height} grid with a {median}-median",
            map.width, map.height
        )));
    }
    let (sw, sh) = (map.width as usize, map.height as usize);
    let mut small = vec![0.0f32; width * height];
    for y in 0..height {
        let v = ((y as f32 + 0.5) * sh as f32 / height as f32 - 0.5).clamp(0.0, (sh - 1) as f32);
        for x in 0..width {
            let u = ((x as f32 + 0.5) * sw as f32 / width as f32 - 0.5).clamp(0.0, (sw - 1) as f32);
            small[y * width + x] = map.sample(u, v).unwrap_or(0.0);
        }
    }
    if median <= 1 {
        return Ok(ImageF32 { width: width as u32, height: height as u32, data: small });
    }
    let r = (median / 2) as isize;
    let reflect = |i: isize, n: usize| -> usize {
        let n = n as isize;
        let mut i = i;
        // Reflection without repeating the edge (PyTorch `mode="reflect"`); maps stay in range
        // for any radius by folding repeatedly.
        while i < 0 || i >= n {
            if n == 1 {
                return 0;
            }
            i = if i < 0 { -i } else { 2 * (n - 1) - i };
        }
        i as usize
    };
    let mut window = Vec::with_capacity(median * median);
    let mut out = vec![0.0f32; width * height];
    for y in 0..height {
        for x in 0..width {
            window.clear();
            for dy in -r..=r {
                let yy = reflect(y as isize + dy, height);
                for dx in -r..=r {
                    window.push(small[yy * width + reflect(x as isize + dx, width)]);
                }
            }
            let mid = window.len() / 2;
            let (_, m, _) = window.select_nth_unstable_by(mid, f32::total_cmp);
            out[y * width + x] = *m;
        }
    }
    Ok(ImageF32 { width: width as u32, height: height as u32, data: out })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn identical_images_give_zero() {
        let (w, h) = (20, 15);
        let image: Vec<f32> = (0..w * h * 3).map(|i| ((i * 37) % 101) as f32 / 100.0).collect();
        let map = modified_ssim(&image, &image, w, h, None, &SsimConfig::default()).unwrap();
        assert!(map.data.iter().all(|v| v.abs() < 1e-5), "max {}", map.data.iter().fold(0.0f32, |a, b| a.max(*b)));
    }

    #[test]
    fn constant_images_match_the_closed_form() {
        // Two flat images 0.2 and 0.8: σ = √ε, so c = 1 and s ≈ 1, both clipped to 0.98;
        // l = (2·0.16 + C1)/(0.68 + C1). Away from the zero-padded border:
        // L' = 668.42 · (1 − l) · 0.02 · 0.02.
        let (w, h) = (16, 12);
        let a = vec![0.2f32; w * h * 3];
        let b = vec![0.8f32; w * h * 3];
        let map = modified_ssim(&a, &b, w, h, None, &SsimConfig::default()).unwrap();
        let l = (2.0 * 0.16 + 1e-4) / (0.68 + 1e-4);
        let expected = default_weight() * (1.0 - l) * 0.02 * 0.02;
        for y in 3..h - 3 {
            for x in 3..w - 3 {
                assert!((map.at(x, y) - expected).abs() < 1e-4 * expected.max(1.0), "{} vs {expected}", map.at(x, y));
            }
        }
        assert!((expected - 0.14148).abs() < 1e-3);
        // Opacity scales it, the clip caps it.
        let half = vec![0.5f32; w * h];
        let scaled = modified_ssim(&a, &b, w, h, Some(&half), &SsimConfig::default()).unwrap();
        assert!((scaled.at(8, 6) - 0.5 * expected).abs() < 1e-5);
        let capped =
            modified_ssim(&a, &b, w, h, None, &SsimConfig { max_residual: 0.1, ..SsimConfig::default() }).unwrap();
        assert!(capped.data.iter().all(|v| *v <= 0.1));
        assert!((default_weight() - 668.42).abs() < 0.01);
    }

    #[test]
    fn structure_change_scores_higher_than_a_small_brightness_change() {
        let (w, h) = (24, 24);
        let texture: Vec<f32> = (0..w * h * 3).map(|i| 0.5 + 0.3 * ((i / 3 % w) as f32 * 0.9).sin()).collect();
        let brighter: Vec<f32> = texture.iter().map(|v| v + 0.02).collect();
        let flipped: Vec<f32> = texture.iter().map(|v| 1.0 - v).collect();
        let config = SsimConfig::default();
        let small = modified_ssim(&texture, &brighter, w, h, None, &config).unwrap();
        let large = modified_ssim(&texture, &flipped, w, h, None, &config).unwrap();
        assert!(large.at(12, 12) > 10.0 * small.at(12, 12));
        assert!(modified_ssim(&texture, &brighter[1..], w, h, None, &config).is_err());
    }

    #[test]
    fn feature_grid_downsampling_and_median() {
        // A single hot pixel survives bilinear sampling only near its cell and the median removes it.
        let mut map = ImageF32::zeros(56, 42);
        map.data.iter_mut().enumerate().for_each(|(i, v)| *v = (i % 56) as f32 / 56.0);
        let grid = to_feature_grid(&map, 4, 3, 1).unwrap();
        // Cell x samples source column (x + 0.5)·14 − 0.5.
        assert!((grid.at(1, 1) - 20.5 / 56.0).abs() < 1e-5);
        let mut spiky = ImageF32::zeros(10, 10);
        spiky.data[55] = 5.0;
        let filtered = to_feature_grid(&spiky, 10, 10, 5).unwrap();
        assert!(filtered.data.iter().all(|v| *v == 0.0));
        assert!(to_feature_grid(&spiky, 10, 10, 4).is_err());
    }
}
