//! Separable convolution of one image plane with zero padding (same-size output), the window
//! sums of SSIM and of the spatial smoothing of `u` maps; the Gaussian window's taps and the
//! planes whose window sums SSIM takes.
//!
//! Both passes run tap-outer over whole rows, so the inner loop is a plain multiply-add over
//! contiguous slices, which the compiler vectorises. Each output still sums its taps in kernel
//! order from zero, so the result is that of the textbook per-pixel loop to the bit.

use std::ops::{AddAssign, Mul};

use nalgebra::RealField;

/// The normalised 1-D Gaussian of `size` taps with standard deviation `sigma` pixels, computed in
/// `T` (the SSIM windows: 11 taps σ 1.5 for the render loss, 7 taps σ 1.5 for MUNet's evidence).
pub fn gaussian_taps<T: RealField + Copy>(size: usize, sigma: T) -> Vec<T> {
    let centre = T::from_subset(&((size / 2) as f64));
    let two = T::one() + T::one();
    let taps: Vec<T> =
        (0..size).map(|k| (-(T::from_subset(&(k as f64)) - centre).powi(2) / (two * sigma * sigma)).exp()).collect();
    let mut sum = T::zero();
    for tap in &taps {
        sum += *tap;
    }
    taps.into_iter().map(|t| t / sum).collect()
}

/// The 15 planes whose window means SSIM needs, five per colour channel of two interleaved RGB
/// images of `pixels` pixels: `x, y, x², y², x·y` for channel 0, then 1, then 2.
pub fn ssim_planes<T: Copy + From<f32> + Mul<Output = T>>(x: &[f32], y: &[f32], pixels: usize) -> Vec<Vec<T>> {
    let mut planes = Vec::with_capacity(15);
    for channel in 0..3 {
        let a: Vec<T> = (0..pixels).map(|i| T::from(x[3 * i + channel])).collect();
        let b: Vec<T> = (0..pixels).map(|i| T::from(y[3 * i + channel])).collect();
        let product = |p: &[T], q: &[T]| p.iter().zip(q).map(|(u, v)| *u * *v).collect::<Vec<T>>();
        let (aa, bb, ab) = (product(&a, &a), product(&b, &b), product(&a, &b));
        planes.extend([a, b, aa, bb, ab]);
    }
    planes
}

/// Convolves the `width × height` plane `plane` (row-major) with `kernel` (odd length, centred)
/// along rows and then along columns, treating pixels outside the image as zero.
pub fn separable_blur<T>(plane: &[T], width: usize, height: usize, kernel: &[T]) -> Vec<T>
where
    T: Copy + Default + Mul<Output = T> + AddAssign,
{
    assert_eq!(plane.len(), width * height, "plane is not width × height");
    let r = kernel.len() / 2;
    let mut rows = vec![T::default(); width * height];
    for (src, dst) in plane.chunks_exact(width.max(1)).zip(rows.chunks_exact_mut(width.max(1))) {
        for (k, &tap) in kernel.iter().enumerate() {
            // dst[x] += tap · src[x + k - r] where the source index is inside the row.
            let (x0, s0) = if k < r { (r - k, 0) } else { (0, k - r) };
            if x0 >= width || s0 >= width {
                continue;
            }
            let len = (width - x0).min(width - s0);
            for (o, s) in dst[x0..x0 + len].iter_mut().zip(&src[s0..s0 + len]) {
                *o += tap * *s;
            }
        }
    }
    let mut out = vec![T::default(); width * height];
    for y in 0..height {
        let dst = &mut out[y * width..(y + 1) * width];
        for (k, &tap) in kernel.iter().enumerate() {
            let Some(sy) = (y + k).checked_sub(r).filter(|sy| *sy < height) else { continue };
            for (o, s) in dst.iter_mut().zip(&rows[sy * width..(sy + 1) * width]) {
                *o += tap * *s;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-pixel definition: `out[y][x] = Σ_{i,j} k[i] k[j] plane[y+i-r][x+j-r]`, zero outside.
    fn direct(plane: &[f64], w: usize, h: usize, kernel: &[f64]) -> Vec<f64> {
        let r = kernel.len() as isize / 2;
        let mut out = vec![0.0; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut acc = 0.0;
                for (i, ki) in kernel.iter().enumerate() {
                    for (j, kj) in kernel.iter().enumerate() {
                        let (sy, sx) = (y + i as isize - r, x + j as isize - r);
                        if (0..h as isize).contains(&sy) && (0..w as isize).contains(&sx) {
                            acc += ki * kj * plane[(sy * w as isize + sx) as usize];
                        }
                    }
                }
                out[(y * w as isize + x) as usize] = acc;
            }
        }
        out
    }

    #[test]
    fn matches_the_direct_sum_with_zero_padding() {
        let kernel = [0.1, 0.2, 0.4, 0.2, 0.1];
        // Narrower and wider than the kernel, one row and several.
        for (w, h) in [(1, 1), (3, 2), (7, 5), (12, 9)] {
            let plane: Vec<f64> = (0..w * h).map(|i| ((i * 37 % 11) as f64) - 4.0).collect();
            let got = separable_blur(&plane, w, h, &kernel);
            let want = direct(&plane, w, h, &kernel);
            for (g, d) in got.iter().zip(&want) {
                assert!((g - d).abs() < 1e-12, "{w}x{h}: {g} vs {d}");
            }
        }
    }

    #[test]
    fn an_empty_plane_stays_empty() {
        assert!(separable_blur::<f32>(&[], 0, 0, &[1.0]).is_empty());
    }
}
