//! A differentiable, per-pixel weighted D-SSIM for the render loss.
//!
//! The 3DGS SSIM: per colour channel an 11×11 Gaussian window (σ 1.5) with zero padding (PyTorch
//! `conv2d(padding=5)`), `C1 = 0.01²`, `C2 = 0.03²`, and
//!
//! ```text
//! S = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))
//! ```
//!
//! with `σx² = G∗x² − μx²`, `σxy = G∗(xy) − μx μy`. The loss is `Σ_p w_p (1 − S̄_p)` with `S̄_p` the
//! mean of the three channels' SSIM at pixel `p` and `w_p` the caller's per-pixel weight (the
//! mapper's `1/u²` divided by the pixel count), so an uncertain pixel's window contributes less.
//!
//! Gradient (observed image `y` fixed): writing `S` as a function of the five window statistics
//! `μx, μy, Exx = G∗x², Eyy, Exy = G∗(xy)` and `g_p = ∂L/∂S_p = −w_p / 3`,
//!
//! ```text
//! ∂S/∂μx  = S (2μy/A1 − 2μy/A2 − 2μx/B1 + 2μx/B2)     A1 = 2μxμy + C1,  A2 = 2σxy + C2,
//! ∂S/∂Exx = −S / B2                                 B1 = μx² + μy² + C1,  B2 = σx² + σy² + C2
//! ∂S/∂Exy = 2S / A2
//! ∂L/∂x   = G∗(g ∂S/∂μx) + 2x · G∗(g ∂S/∂Exx) + y · G∗(g ∂S/∂Exy)
//! ```
//!
//! using that a symmetric kernel with zero padding is its own adjoint. Computed in `f64` (the
//! mapping images are small) and checked against central differences.

use std::ops::{Add, AddAssign, Div, Mul, Sub};

use crate::image::blur::{gaussian_taps, separable_blur, ssim_planes};

/// Side of the window (3DGS: 11).
pub(crate) const WINDOW: usize = 11;
/// σ of the window, pixels (3DGS: 1.5).
pub(crate) const SIGMA: f64 = 1.5;
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// The arithmetic [`weighted_dssim`] runs in: `f32` in the mapper (the SSIM of 3DGS is
/// computed in `f32` too, and its blurs take twice the SIMD lanes), `f64` where the tests check
/// the gradient against central differences.
pub(crate) trait Precision:
    Copy
    + Default
    + From<f32>
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + AddAssign
{
    fn of_f64(v: f64) -> Self;
    fn to_f32(self) -> f32;
    fn to_f64(self) -> f64;
}

impl Precision for f32 {
    fn of_f64(v: f64) -> Self {
        v as f32
    }
    fn to_f32(self) -> f32 {
        self
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}

impl Precision for f64 {
    fn of_f64(v: f64) -> Self {
        v
    }
    fn to_f32(self) -> f32 {
        self as f32
    }
    fn to_f64(self) -> f64 {
        self
    }
}

/// `Σ_p weights[p] · (1 − S̄_p)` between `rendered` and `observed` (interleaved RGB, `width ×
/// height`), adding its gradient with respect to `rendered` into `grad` (interleaved RGB).
/// The caller guarantees the lengths (`3·w·h`, `w·h`). Computed in the arithmetic `T` (the
/// mapper's is `f32`); the loss is summed in `f64`.
pub(crate) fn weighted_dssim<T: Precision + Send + Sync>(
    rendered: &[f32],
    observed: &[f32],
    width: usize,
    height: usize,
    weights: &[f32],
    grad: &mut [f32],
) -> f64 {
    let n = width * height;
    let kernel: Vec<T> = gaussian_taps(WINDOW, SIGMA).into_iter().map(T::of_f64).collect();
    let (c1, c2, two) = (T::of_f64(C1), T::of_f64(C2), T::of_f64(2.0));
    // The 15 window statistics (5 per channel) and then the 9 adjoint blurs are independent
    // planes: blurred on the engine's threads, in plane order, so the sums are those of a
    // serial run.
    let planes: Vec<Vec<T>> = ssim_planes(rendered, observed, n);
    let stats = crate::parallel::map_ordered(&planes, |plane| separable_blur(plane, width, height, &kernel));
    let mut loss = 0.0;
    let mut adjoints: Vec<Vec<T>> = Vec::with_capacity(9);
    for c in 0..3 {
        let [mu_x, mu_y, exx, eyy, exy] = [0, 1, 2, 3, 4].map(|k| &stats[5 * c + k]);
        let (mut g_mu, mut g_xx, mut g_xy) = (vec![T::default(); n], vec![T::default(); n], vec![T::default(); n]);
        for p in 0..n {
            let (mx, my) = (mu_x[p], mu_y[p]);
            let a1 = two * mx * my + c1;
            let a2 = two * (exy[p] - mx * my) + c2;
            let b1 = mx * mx + my * my + c1;
            let b2 = (exx[p] - mx * mx) + (eyy[p] - my * my) + c2;
            let s = a1 * a2 / (b1 * b2);
            let w = weights[p];
            loss += f64::from(w) * (1.0 - s.to_f64()) / 3.0;
            let g = T::from(-w / 3.0);
            g_mu[p] = g * s * (two * my / a1 - two * my / a2 - two * mx / b1 + two * mx / b2);
            g_xx[p] = T::default() - g * s / b2;
            g_xy[p] = g * two * s / a2;
        }
        adjoints.extend([g_mu, g_xx, g_xy]);
    }
    let adjoints = crate::parallel::map_ordered(&adjoints, |plane| separable_blur(plane, width, height, &kernel));
    for c in 0..3 {
        let (x, y) = (&planes[5 * c], &planes[5 * c + 1]);
        let [d_mu, d_xx, d_xy] = [0, 1, 2].map(|k| &adjoints[3 * c + k]);
        for p in 0..n {
            grad[3 * p + c] += (d_mu[p] + two * x[p] * d_xx[p] + y[p] * d_xy[p]).to_f32();
        }
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn random_image(rng: &mut SplitMix64, n: usize) -> Vec<f32> {
        (0..3 * n).map(|_| rng.uniform(0.1, 0.9) as f32).collect()
    }

    /// A rendered and an observed image of `n` pixels and weights in `[0, 2 · weight_scale)`.
    fn random_pair(seed: u64, n: usize, weight_scale: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut rng = SplitMix64::new(seed);
        let rendered = random_image(&mut rng, n);
        let observed = random_image(&mut rng, n);
        let weights = (0..n).map(|_| rng.uniform(0.0, 2.0) as f32 * weight_scale).collect();
        (rendered, observed, weights)
    }

    #[test]
    fn identical_images_have_zero_loss_and_gradient() {
        let (w, h) = (13, 9);
        let mut rng = SplitMix64::new(3);
        let image = random_image(&mut rng, w * h);
        let weights = vec![1.0; w * h];
        let mut grad = vec![0.0; 3 * w * h];
        let loss = weighted_dssim::<f32>(&image, &image, w, h, &weights, &mut grad);
        assert!(loss.abs() < 1e-9, "{loss}");
        assert!(grad.iter().all(|g| g.abs() < 1e-5));
    }

    #[test]
    fn gradient_matches_central_differences() {
        let (w, h) = (14, 10);
        let (rendered, observed, weights) = random_pair(5, w * h, 1.0);
        let mut grad = vec![0.0; 3 * w * h];
        weighted_dssim::<f64>(&rendered, &observed, w, h, &weights, &mut grad);
        let eval = |x: &[f32]| {
            let mut scratch = vec![0.0; 3 * w * h];
            weighted_dssim::<f64>(x, &observed, w, h, &weights, &mut scratch)
        };
        let step = 1e-3f32;
        for k in (0..3 * w * h).step_by(7) {
            let mut plus = rendered.clone();
            plus[k] += step;
            let mut minus = rendered.clone();
            minus[k] -= step;
            // The perturbation is applied in f32, so use the step actually taken.
            let taken = f64::from(plus[k]) - f64::from(minus[k]);
            let numeric = (eval(&plus) - eval(&minus)) / taken;
            let analytic = f64::from(grad[k]);
            assert!((numeric - analytic).abs() < 1e-4 + 1e-3 * analytic.abs(), "{k}: {analytic} vs {numeric}");
        }
    }

    #[test]
    fn f32_matches_f64() {
        // Mapping-sized values: colours in [0.1, 0.9], weights of `1/u²` over the pixel count.
        let (w, h) = (40, 30);
        let (rendered, observed, weights) = random_pair(11, w * h, 1.0 / (w * h) as f32);
        let (mut g32, mut g64) = (vec![0.0; 3 * w * h], vec![0.0; 3 * w * h]);
        let l32 = weighted_dssim::<f32>(&rendered, &observed, w, h, &weights, &mut g32);
        let l64 = weighted_dssim::<f64>(&rendered, &observed, w, h, &weights, &mut g64);
        assert!((l32 - l64).abs() < 1e-5 * l64.abs(), "{l32} vs {l64}");
        let scale = g64.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        for (a, b) in g32.iter().zip(&g64) {
            assert!((a - b).abs() < 1e-4 * scale, "{a} vs {b} (largest {scale})");
        }
    }

    #[test]
    fn zero_weight_pixels_do_not_pull() {
        // With weight zero on the right half, the gradient there comes only from windows centred
        // on the left half (within the 5-pixel window radius of the boundary).
        let (w, h) = (30, 8);
        let mut rng = SplitMix64::new(9);
        let rendered = random_image(&mut rng, w * h);
        let observed = random_image(&mut rng, w * h);
        let weights: Vec<f32> = (0..w * h).map(|i| if i % w < 15 { 1.0 } else { 0.0 }).collect();
        let mut grad = vec![0.0; 3 * w * h];
        weighted_dssim::<f32>(&rendered, &observed, w, h, &weights, &mut grad);
        for y in 0..h {
            for x in 21..w {
                assert!((0..3).all(|c| grad[3 * (y * w + x) + c] == 0.0), "pixel {x},{y}");
            }
        }
        assert!(grad.iter().any(|g| *g != 0.0));
    }
}
