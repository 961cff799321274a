//! Render quality: PSNR and SSIM between two RGB images, optionally over a subset of pixels
//! (docs/DESIGN.md §6: renders against the input views with dynamic pixels left out, and on synthetic
//! data against the static views where the moving objects stood).
//!
//! - PSNR `= 10 log10(1 / MSE)` on values in `[0, 1]` (8-bit values / 255), MSE over the three
//!   channels of the counted pixels; infinite for identical images.
//! - SSIM (Wang et al. 2004) per channel with the standard 11×11 Gaussian window, σ 1.5,
//!   `C1 = 0.01²`, `C2 = 0.03²`, computed at every pixel with zero padding outside the image —
//!   the 3DGS / SLAM-paper evaluation code (`utils/loss_utils.py::ssim`) — and averaged over the
//!   counted pixels and the three channels. With a mask this is the "masked mean" of the SSIM
//!   map, as WildGS-SLAM reports; the windows themselves still see every pixel.

use crate::EngineError;
use crate::image::RgbImage;

/// Window side of [`ssim`].
pub const SSIM_WINDOW: usize = 11;
/// Window σ of [`ssim`], pixels.
pub const SSIM_SIGMA: f64 = 1.5;
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

fn check(a: &RgbImage, b: &RgbImage, mask: Option<&[bool]>) -> Result<usize, EngineError> {
    let n = a.width as usize * a.height as usize;
    if a.width != b.width || a.height != b.height || a.data.len() != 3 * n || b.data.len() != 3 * n {
        return Err(EngineError::InvalidInput(format!(
            "render quality needs two RGB images of one size, got {}x{} and {}x{}",
            a.width, a.height, b.width, b.height
        )));
    }
    if let Some(m) = mask
        && m.len() != n
    {
        return Err(EngineError::InvalidInput(format!("mask has {} pixels, the images {n}", m.len())));
    }
    let counted = mask.map_or(n, |m| m.iter().filter(|v| **v).count());
    if counted == 0 {
        return Err(EngineError::InvalidInput("render quality over no pixels".into()));
    }
    Ok(n)
}

/// PSNR in dB between `a` and `b` over the pixels where `mask` is true (all without a mask).
pub fn psnr(a: &RgbImage, b: &RgbImage, mask: Option<&[bool]>) -> Result<f64, EngineError> {
    let n = check(a, b, mask)?;
    let (mut sum, mut count) = (0.0f64, 0usize);
    for p in 0..n {
        if mask.is_some_and(|m| !m[p]) {
            continue;
        }
        for c in 0..3 {
            let d = (f64::from(a.data[3 * p + c]) - f64::from(b.data[3 * p + c])) / 255.0;
            sum += d * d;
        }
        count += 3;
    }
    let mse = sum / count as f64;
    Ok(if mse == 0.0 { f64::INFINITY } else { -10.0 * mse.log10() })
}

/// Mean SSIM between `a` and `b` over the pixels where `mask` is true (all without a mask).
pub fn ssim(a: &RgbImage, b: &RgbImage, mask: Option<&[bool]>) -> Result<f64, EngineError> {
    let n = check(a, b, mask)?;
    let (w, h) = (a.width as usize, a.height as usize);
    let kernel = crate::image::blur::gaussian_taps(SSIM_WINDOW, SSIM_SIGMA);
    let blur = |p: &[f64]| crate::image::blur::separable_blur(p, w, h, &kernel);
    let (mut sum, mut count) = (0.0f64, 0usize);
    for c in 0..3 {
        let x: Vec<f64> = (0..n).map(|p| f64::from(a.data[3 * p + c]) / 255.0).collect();
        let y: Vec<f64> = (0..n).map(|p| f64::from(b.data[3 * p + c]) / 255.0).collect();
        let prod = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(p, q)| p * q).collect::<Vec<f64>>();
        let (mx, my) = (blur(&x), blur(&y));
        let (exx, eyy, exy) = (blur(&prod(&x, &x)), blur(&prod(&y, &y)), blur(&prod(&x, &y)));
        for p in 0..n {
            if mask.is_some_and(|m| !m[p]) {
                continue;
            }
            let (ux, uy) = (mx[p], my[p]);
            let (vx, vy, cxy) = (exx[p] - ux * ux, eyy[p] - uy * uy, exy[p] - ux * uy);
            sum += (2.0 * ux * uy + C1) * (2.0 * cxy + C2) / ((ux * ux + uy * uy + C1) * (vx + vy + C2));
            count += 1;
        }
    }
    Ok(sum / count as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: u32, h: u32, f: impl Fn(usize, usize, usize) -> u8) -> RgbImage {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h as usize {
            for x in 0..w as usize {
                for c in 0..3 {
                    data.push(f(x, y, c));
                }
            }
        }
        RgbImage { width: w, height: h, data }
    }

    #[test]
    fn psnr_of_known_errors() {
        let a = image(8, 6, |x, y, c| ((x * 13 + y * 7 + c * 50) % 200) as u8);
        assert_eq!(psnr(&a, &a, None).unwrap(), f64::INFINITY);
        // Every value off by 10 levels: MSE = (10/255)², PSNR = 20 log10(25.5) = 28.13 dB.
        let b = image(8, 6, |x, y, c| ((x * 13 + y * 7 + c * 50) % 200 + 10) as u8);
        assert!((psnr(&a, &b, None).unwrap() - 20.0 * 25.5f64.log10()).abs() < 1e-9);
        // Only the masked pixels count: corrupt the unmasked half.
        let mut c = a.clone();
        for p in 0..24 {
            c.data[3 * p] = 255;
        }
        let mask: Vec<bool> = (0..48).map(|p| p >= 24).collect();
        assert_eq!(psnr(&a, &c, Some(&mask)).unwrap(), f64::INFINITY);
        assert!(psnr(&a, &c, None).unwrap().is_finite());
        assert!(psnr(&a, &c, Some(&[false; 48])).is_err());
        assert!(psnr(&a, &image(4, 6, |_, _, _| 0), None).is_err());
    }

    #[test]
    fn ssim_of_known_cases() {
        let a = image(24, 20, |x, y, c| ((x * 31 + y * 17 + c * 40) % 256) as u8);
        assert!((ssim(&a, &a, None).unwrap() - 1.0).abs() < 1e-12);
        // Two flat images 51 and 204 (0.2, 0.8): away from the zero-padded border σ = 0, so
        // SSIM = (2·0.16 + C1) / (0.68 + C1) exactly.
        let dark = image(30, 30, |_, _, _| 51);
        let light = image(30, 30, |_, _, _| 204);
        let mask: Vec<bool> = (0..900).map(|p| (5..25).contains(&(p % 30)) && (5..25).contains(&(p / 30))).collect();
        let expected = (2.0 * 0.16 + C1) / (0.68 + C1);
        assert!((ssim(&dark, &light, Some(&mask)).unwrap() - expected).abs() < 1e-9);
        // An inverted texture is strongly dissimilar.
        let inverted = image(24, 20, |x, y, c| 255 - ((x * 31 + y * 17 + c * 40) % 256) as u8);
        assert!(ssim(&a, &inverted, None).unwrap() < 0.0);
        // A little noise lowers it a little.
        let noisy = image(24, 20, |x, y, c| {
            let v = ((x * 31 + y * 17 + c * 40) % 256) as i32 + if (x + y) % 2 == 0 { 3 } else { -3 };
            v.clamp(0, 255) as u8
        });
        let s = ssim(&a, &noisy, None).unwrap();
        assert!(s > 0.9 && s < 1.0, "{s}");
    }
}
