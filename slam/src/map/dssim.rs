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

use crate::image::blur::separable_blur;

/// Side of the window (3DGS: 11).
pub(crate) const WINDOW: usize = 11;
/// σ of the window, pixels (3DGS: 1.5).
pub(crate) const SIGMA: f64 = 1.5;
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// The normalised 1-D Gaussian taps of the window.
pub(crate) fn gaussian_taps(size: usize, sigma: f64) -> Vec<f64> {
    let centre = (size / 2) as f64;
    let taps: Vec<f64> = (0..size).map(|k| (-(k as f64 - centre).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f64 = taps.iter().sum();
    taps.into_iter().map(|t| t / sum).collect()
}

/// `Σ_p weights[p] · (1 − S̄_p)` between `rendered` and `observed` (interleaved RGB, `width ×
/// height`), adding its gradient with respect to `rendered` into `grad` (interleaved RGB).
/// The caller guarantees the lengths (`3·w·h`, `w·h`).
pub(crate) fn weighted_dssim(
    rendered: &[f32],
    observed: &[f32],
    width: usize,
    height: usize,
    weights: &[f32],
    grad: &mut [f32],
) -> f64 {
    let n = width * height;
    let kernel = gaussian_taps(WINDOW, SIGMA);
    // The 15 window statistics (5 per channel) and then the 9 adjoint blurs are independent
    // planes: blurred on the engine's threads, in plane order, so the sums are those of a
    // serial run.
    let mut planes: Vec<Vec<f64>> = Vec::with_capacity(15);
    for c in 0..3 {
        let x: Vec<f64> = (0..n).map(|i| f64::from(rendered[3 * i + c])).collect();
        let y: Vec<f64> = (0..n).map(|i| f64::from(observed[3 * i + c])).collect();
        let prod = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<f64>>();
        let (xx, yy, xy) = (prod(&x, &x), prod(&y, &y), prod(&x, &y));
        planes.extend([x, y, xx, yy, xy]);
    }
    let stats = crate::parallel::map_ordered(&planes, |plane| separable_blur(plane, width, height, &kernel));
    let mut loss = 0.0;
    let mut adjoints: Vec<Vec<f64>> = Vec::with_capacity(9);
    for c in 0..3 {
        let [mu_x, mu_y, exx, eyy, exy] = [0, 1, 2, 3, 4].map(|k| &stats[5 * c + k]);
        let (mut g_mu, mut g_xx, mut g_xy) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for p in 0..n {
            let (mx, my) = (mu_x[p], mu_y[p]);
            let a1 = 2.0 * mx * my + C1;
            let a2 = 2.0 * (exy[p] - mx * my) + C2;
            let b1 = mx * mx + my * my + C1;
            let b2 = (exx[p] - mx * mx) + (eyy[p] - my * my) + C2;
            let s = a1 * a2 / (b1 * b2);
            let w = f64::from(weights[p]);
            loss += w * (1.0 - s) / 3.0;
            let g = -w / 3.0;
            g_mu[p] = g * s * (2.0 * my / a1 - 2.0 * my / a2 - 2.0 * mx / b1 + 2.0 * mx / b2);
            g_xx[p] = g * (-s / b2);
            g_xy[p] = g * (2.0 * s / a2);
        }
        adjoints.extend([g_mu, g_xx, g_xy]);
    }
    let adjoints = crate::parallel::map_ordered(&adjoints, |plane| separable_blur(plane, width, height, &kernel));
    for c in 0..3 {
        let (x, y) = (&planes[5 * c], &planes[5 * c + 1]);
        let [d_mu, d_xx, d_xy] = [0, 1, 2].map(|k| &adjoints[3 * c + k]);
        for p in 0..n {
            grad[3 * p + c] += (d_mu[p] + 2.0 * x[p] * d_xx[p] + y[p] * d_xy[p]) as f32;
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

    #[test]
    fn identical_images_have_zero_loss_and_gradient() {
        let (w, h) = (13, 9);
        let mut rng = SplitMix64::new(3);
        let image = random_image(&mut rng, w * h);
        let weights = vec![1.0; w * h];
        let mut grad = vec![0.0; 3 * w * h];
        let loss = weighted_dssim(&image, &image, w, h, &weights, &mut grad);
        assert!(loss.abs() < 1e-9, "{loss}");
        assert!(grad.iter().all(|g| g.abs() < 1e-5));
    }

    #[test]
    fn gradient_matches_central_differences() {
        let (w, h) = (14, 10);
        let mut rng = SplitMix64::new(5);
        let rendered = random_image(&mut rng, w * h);
        let observed = random_image(&mut rng, w * h);
        let weights: Vec<f32> = (0..w * h).map(|_| rng.uniform(0.0, 2.0) as f32).collect();
        let mut grad = vec![0.0; 3 * w * h];
        weighted_dssim(&rendered, &observed, w, h, &weights, &mut grad);
        let eval = |x: &[f32]| {
            let mut scratch = vec![0.0; 3 * w * h];
            weighted_dssim(x, &observed, w, h, &weights, &mut scratch)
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
    fn zero_weight_pixels_do_not_pull() {
        // With weight zero on the right half, the gradient there comes only from windows centred
        // on the left half (within the 5-pixel window radius of the boundary).
        let (w, h) = (30, 8);
        let mut rng = SplitMix64::new(9);
        let rendered = random_image(&mut rng, w * h);
        let observed = random_image(&mut rng, w * h);
        let weights: Vec<f32> = (0..w * h).map(|i| if i % w < 15 { 1.0 } else { 0.0 }).collect();
        let mut grad = vec![0.0; 3 * w * h];
        weighted_dssim(&rendered, &observed, w, h, &weights, &mut grad);
        for y in 0..h {
            for x in 21..w {
                assert!((0..3).all(|c| grad[3 * (y * w + x) + c] == 0.0), "pixel {x},{y}");
            }
        }
        assert!(grad.iter().any(|g| *g != 0.0));
    }
}
