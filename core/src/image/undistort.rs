//! Image rectification: removes lens distortion from raw colour and depth images with a remap
//! table computed once per camera.
//!
//! The rectified image has the raw image's size and intrinsics (fx fy cx cy) and no distortion,
//! so everything downstream can use the plain pinhole model. The table stores, for every pixel
//! of the rectified image, the sub-pixel position in the raw image it samples. It is built with
//! the *forward* model ([`Distortion::distort_normalized`]), which needs no iterative inversion,
//! so building it costs one polynomial evaluation per pixel.

use nalgebra::Point2;

use crate::CoreError;
use crate::geom::camera::{Distortion, PinholeCamera};
use crate::image::{DepthImage, RgbImage};

/// Marks a table entry whose source lies outside the raw image (or beyond the model's fold).
const INVALID: u32 = u32::MAX;

/// Fractional bits of the fixed-point bilinear weights: 1/16384 px resolution is far below what
/// 8-bit output can show, and `255 · 2^14` leaves plenty of headroom in a `u32` sum.
const WEIGHT_BITS: u32 = 14;

/// One precomputed bilinear tap: the top-left source pixel and the four fixed-point weights.
///
/// Integer weights precomputed per pixel keep the per-frame loop to four multiply-adds per channel
/// with no float conversions.
#[derive(Debug, Clone, Copy)]
struct Tap {
    /// Row-major pixel index of the top-left neighbour, or [`INVALID`].
    offset: u32,
    /// Weights of the top-left, top-right, bottom-left and bottom-right neighbours, summing to
    /// `1 << WEIGHT_BITS`.
    weights: [u16; 4],
}

/// A remap table from the rectified image of a distorted [`PinholeCamera`] to its raw image.
///
/// Build it once per session with [`Undistorter::new`], then apply it to every frame with
/// [`Undistorter::undistort_rgb`] and [`Undistorter::undistort_depth`].
#[derive(Debug, Clone)]
pub struct Undistorter {
    /// The raw (distorted) camera the table was built for.
    camera: PinholeCamera,
    /// Per rectified pixel, the raw-image position it samples; NaN where it has none.
    source: Vec<[f32; 2]>,
    /// Per rectified pixel, the bilinear tap into the raw image (colour).
    taps: Vec<Tap>,
    /// Per rectified pixel, the nearest raw pixel index, or [`INVALID`] (depth).
    nearest: Vec<u32>,
}

impl Undistorter {
    /// Builds the remap table for `camera`.
    ///
    /// Returns `Ok(None)` when the camera has no distortion or all its coefficients are zero,
    /// so callers can skip rectification entirely. Fails with [`CoreError::InvalidCamera`]
    /// when the camera does not validate.
    pub fn new(camera: &PinholeCamera) -> Result<Option<Self>, CoreError> {
        camera.validate()?;
        let distortion = match camera.distortion {
            Some(d) if !d.is_zero() => d,
            _ => return Ok(None),
        };
        let width = camera.width as usize;
        let height = camera.height as usize;
        let fold_r2 = radial_fold_r2(&distortion, max_normalized_r2(camera));
        if fold_r2.is_finite() {
            // A calibration that folds inside the field of view is suspect; the pixels past the
            // fold have no physical source and are left black rather than sampled twice.
            tracing::warn!(
                "distortion model folds over at normalized radius {:.3} inside the image; pixels beyond stay black",
                fold_r2.sqrt()
            );
        }

        let mut source = Vec::with_capacity(width * height);
        for v in 0..height {
            let yn = (v as f64 - camera.cy) / camera.fy;
            for u in 0..width {
                let ideal = Point2::new((u as f64 - camera.cx) / camera.fx, yn);
                let r2 = ideal.coords.norm_squared();
                // Past the radial fold, or where tangential terms flip the map's orientation,
                // the forward model lands on raw pixels that already belong to smaller radii.
                let unfolded = r2 < fold_r2 && distortion.distort_jacobian(&ideal).determinant() > 0.0;
                if unfolded {
                    let d = distortion.distort_normalized(&ideal);
                    source.push([(camera.fx * d.x + camera.cx) as f32, (camera.fy * d.y + camera.cy) as f32]);
                } else {
                    source.push([f32::NAN; 2]);
                }
            }
        }

        let taps = source.iter().map(|&[x, y]| bilinear_tap(x, y, width, height)).collect();
        let nearest = source.iter().map(|&[x, y]| nearest_index(x, y, width, height)).collect();
        Ok(Some(Self { camera: *camera, source, taps, nearest }))
    }

    /// The camera of the rectified images: the raw camera's size and intrinsics, no distortion.
    pub fn rectified_camera(&self) -> PinholeCamera {
        PinholeCamera { distortion: None, ..self.camera }
    }

    /// The raw-image position that rectified pixel `(u, v)` samples; `None` outside the rectified
    /// image or where the pixel has no nearest raw pixel (source outside `[-0.5, size - 0.5)`, or
    /// past the fold of the model). Colour needs its source inside `[0, size - 1]`, so the
    /// outermost half-pixel ring has a depth but is black in colour.
    pub fn source_position(&self, u: u32, v: u32) -> Option<Point2<f32>> {
        if u >= self.camera.width || v >= self.camera.height {
            return None;
        }
        let [x, y] = self.source[v as usize * self.camera.width as usize + u as usize];
        let inside =
            x >= -0.5 && y >= -0.5 && x < self.camera.width as f32 - 0.5 && y < self.camera.height as f32 - 0.5;
        inside.then(|| Point2::new(x, y))
    }

    /// Rectifies a raw colour image: bilinear interpolation per channel; pixels whose source
    /// falls outside the raw image are black.
    ///
    /// Fails with [`CoreError::InvalidInput`] when the image's size is not the camera's.
    pub fn undistort_rgb(&self, image: &RgbImage) -> Result<RgbImage, CoreError> {
        let pixels = self.check_size(image.width, image.height, image.data.len(), 3, "colour")?;
        let mut data = vec![0u8; pixels * 3];
        let src = image.data.as_slice();
        // Neighbour steps in bytes; zero along a one-pixel dimension so the taps stay in range.
        let right = if image.width > 1 { 3 } else { 0 };
        let down = if image.height > 1 { 3 * image.width as usize } else { 0 };
        for (tap, out) in self.taps.iter().zip(data.chunks_exact_mut(3)) {
            if tap.offset == INVALID {
                continue;
            }
            let i00 = tap.offset as usize * 3;
            let i01 = i00 + right;
            let i10 = i00 + down;
            let i11 = i10 + right;
            let [w00, w01, w10, w11] = tap.weights.map(u32::from);
            for c in 0..3 {
                let value = w00 * u32::from(src[i00 + c])
                    + w01 * u32::from(src[i01 + c])
                    + w10 * u32::from(src[i10 + c])
                    + w11 * u32::from(src[i11 + c]);
                // The weights sum to 2^WEIGHT_BITS, so the rounded quotient is at most 255.
                out[c] = ((value + (1 << (WEIGHT_BITS - 1))) >> WEIGHT_BITS) as u8;
            }
        }
        Ok(RgbImage { width: image.width, height: image.height, data })
    }

    /// Rectifies a raw depth image with nearest-neighbour lookup, so depths are never blended
    /// across object edges; every output value is a raw value or `0.0`. Pixels whose source falls
    /// outside the raw image, or whose nearest raw depth is missing (zero, negative or not
    /// finite), are `0.0`.
    ///
    /// Fails with [`CoreError::InvalidInput`] when the image's size is not the camera's.
    pub fn undistort_depth(&self, depth: &DepthImage) -> Result<DepthImage, CoreError> {
        let pixels = self.check_size(depth.width, depth.height, depth.data.len(), 1, "depth")?;
        let mut data = vec![0.0f32; pixels];
        for (&index, out) in self.nearest.iter().zip(data.iter_mut()) {
            if index == INVALID {
                continue;
            }
            let value = depth.data[index as usize];
            if value.is_finite() && value > 0.0 {
                *out = value;
            }
        }
        Ok(DepthImage { width: depth.width, height: depth.height, data })
    }

    /// Checks an image's size and buffer length against the camera; returns the pixel count.
    fn check_size(&self, width: u32, height: u32, len: usize, channels: usize, what: &str) -> Result<usize, CoreError> {
        if width != self.camera.width || height != self.camera.height {
            return Err(CoreError::InvalidInput(format!(
                "{what} image is {width}x{height}, the undistorter's camera is {}x{}",
                self.camera.width, self.camera.height
            )));
        }
        let pixels = width as usize * height as usize;
        if len != pixels * channels {
            return Err(CoreError::InvalidInput(format!(
                "{what} image {width}x{height} has {len} values, expected {}",
                pixels * channels
            )));
        }
        Ok(pixels)
    }
}

/// The largest squared normalized radius of any pixel of the rectified image (at a corner).
fn max_normalized_r2(camera: &PinholeCamera) -> f64 {
    let xs = [-camera.cx / camera.fx, (f64::from(camera.width) - 1.0 - camera.cx) / camera.fx];
    let ys = [-camera.cy / camera.fy, (f64::from(camera.height) - 1.0 - camera.cy) / camera.fy];
    xs.iter().flat_map(|x| ys.iter().map(move |y| x * x + y * y)).fold(0.0, f64::max)
}

/// The smallest squared radius up to `max_r2` at which the radial map `r ↦ r (1 + k1 r² + k2 r⁴ +
/// k3 r⁶)` stops increasing, or infinity if it increases throughout.
///
/// The per-pixel Jacobian test alone is not enough: a cubic in r² can fold and then rise again,
/// and past the second turn the Jacobian is positive once more although the map is not injective.
fn radial_fold_r2(d: &Distortion, max_r2: f64) -> f64 {
    const STEPS: usize = 10_000;
    // d/dr [r (1 + k1 s + k2 s² + k3 s³)] with s = r².
    let slope = |s: f64| 1.0 + s * (3.0 * d.k1 + s * (5.0 * d.k2 + s * 7.0 * d.k3));
    // A little past the corner so the last pixels are covered by the scan.
    let end = max_r2 * 1.01 + 1e-9;
    (0..=STEPS)
        .map(|i| end * i as f64 / STEPS as f64)
        .find(|&s| {
            // NaN (overflow for absurd intrinsics) counts as folded: nothing past it is trusted.
            let g = slope(s);
            g.is_nan() || g <= 0.0
        })
        .unwrap_or(f64::INFINITY)
}

/// The bilinear tap for raw position `(x, y)`, with the same domain as [`crate::image::ImageF32::sample`]:
/// inside `[0, width-1] × [0, height-1]`, else [`INVALID`].
fn bilinear_tap(x: f32, y: f32, width: usize, height: usize) -> Tap {
    // Written so that NaN fails the test.
    let inside = x >= 0.0 && y >= 0.0 && x <= (width - 1) as f32 && y <= (height - 1) as f32;
    if !inside {
        return Tap { offset: INVALID, weights: [0; 4] };
    }
    // Clamping to the second-last column keeps the right neighbour inside; the weight is then 1.
    let x0 = (x.floor() as usize).min(width.saturating_sub(2));
    let y0 = (y.floor() as usize).min(height.saturating_sub(2));
    let one = 1u32 << WEIGHT_BITS;
    let ax = ((x - x0 as f32).clamp(0.0, 1.0) * one as f32).round() as u32;
    let ay = ((y - y0 as f32).clamp(0.0, 1.0) * one as f32).round() as u32;
    // Derived by subtraction so the four weights sum to exactly `one`.
    let w11 = (ax * ay + one / 2) >> WEIGHT_BITS;
    let w01 = ax - w11;
    let w10 = ay - w11;
    let w00 = one - ax - w10;
    // Each weight is at most `one` = 2^14, so it fits a u16.
    Tap { offset: (y0 * width + x0) as u32, weights: [w00 as u16, w01 as u16, w10 as u16, w11 as u16] }
}

/// The index of the raw pixel nearest to `(x, y)`, or [`INVALID`] outside the raw image.
fn nearest_index(x: f32, y: f32, width: usize, height: usize) -> u32 {
    let (xr, yr) = ((x + 0.5).floor(), (y + 0.5).floor());
    // Written so that NaN fails the test.
    let inside = xr >= 0.0 && yr >= 0.0 && xr < width as f32 && yr < height as f32;
    if inside { (yr as usize * width + xr as usize) as u32 } else { INVALID }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::test_rng::SplitMix64;
    use std::collections::HashMap;

    fn tum_fr1() -> PinholeCamera {
        PinholeCamera {
            distortion: Some(Distortion { k1: 0.2624, k2: -0.9531, p1: -0.0054, p2: 0.0026, k3: 1.1633 }),
            ..PinholeCamera::new(517.3, 516.5, 318.6, 255.3, 640, 480).unwrap()
        }
    }

    /// A smooth pattern over normalized coordinates, one phase per channel; periods of a couple
    /// of hundred pixels, so bilinear interpolation error stays far below one grey level.
    fn pattern(xn: f64, yn: f64, channel: usize) -> f64 {
        const A: [f64; 3] = [12.0, 9.0, 15.0];
        const B: [f64; 3] = [10.0, 14.0, 8.0];
        const PHASE: [f64; 3] = [0.3, 1.1, -0.7];
        127.5 + 110.0 * (A[channel] * xn + PHASE[channel]).sin() * (B[channel] * yn - PHASE[channel]).cos()
    }

    fn to_byte(value: f64) -> u8 {
        value.round().clamp(0.0, 255.0) as u8
    }

    /// The raw image a distorted camera would record of `pattern` laid over the ideal image plane.
    fn distorted_pattern(camera: &PinholeCamera) -> RgbImage {
        let mut data = Vec::with_capacity(camera.width as usize * camera.height as usize * 3);
        for v in 0..camera.height {
            for u in 0..camera.width {
                let ideal = camera.undistort_pixel(f64::from(u), f64::from(v)).unwrap();
                let (xn, yn) = ((ideal.x - camera.cx) / camera.fx, (ideal.y - camera.cy) / camera.fy);
                data.extend((0..3).map(|c| to_byte(pattern(xn, yn, c))));
            }
        }
        RgbImage { width: camera.width, height: camera.height, data }
    }

    #[test]
    fn undistort_rgb_recovers_the_pattern_on_the_rectified_grid() {
        let camera = tum_fr1();
        let undistorter = Undistorter::new(&camera).unwrap().unwrap();
        let rectified_camera = undistorter.rectified_camera();
        assert_eq!(rectified_camera, PinholeCamera { distortion: None, ..camera });

        let raw = distorted_pattern(&camera);
        let rectified = undistorter.undistort_rgb(&raw).unwrap();
        assert_eq!((rectified.width, rectified.height), (640, 480));

        let (mut compared, mut max_error, mut sum_error, mut max_error_raw) = (0usize, 0.0f64, 0.0f64, 0.0f64);
        let margin = 4;
        for v in margin..camera.height - margin {
            for u in margin..camera.width - margin {
                // Away from the borders: the source must lie a pixel inside the raw image, so the
                // comparison is not about the black fill or edge clamping.
                let Some(s) = undistorter.source_position(u, v) else { continue };
                if s.x < 1.0 || s.y < 1.0 || s.x > 638.0 || s.y > 478.0 {
                    continue;
                }
                compared += 1;
                let (xn, yn) = (
                    (f64::from(u) - rectified_camera.cx) / rectified_camera.fx,
                    (f64::from(v) - rectified_camera.cy) / rectified_camera.fy,
                );
                let i = (v as usize * 640 + u as usize) * 3;
                for c in 0..3 {
                    let expected = pattern(xn, yn, c);
                    let error = (f64::from(rectified.data[i + c]) - expected).abs();
                    max_error = max_error.max(error);
                    sum_error += error;
                    max_error_raw = max_error_raw.max((f64::from(raw.data[i + c]) - expected).abs());
                }
            }
        }
        let mean_error = sum_error / (compared * 3) as f64;
        // Two roundings to bytes (0.5 each) plus sub-0.1 interpolation error.
        assert!(max_error <= 1.5, "max error {max_error}");
        assert!(mean_error < 0.5, "mean error {mean_error}");
        // Most of the image has a source: the black band is the few pixels the lens pulls in.
        assert!(compared > 640 * 480 * 85 / 100, "only {compared} pixels compared");
        // The raw image itself is far off, so the test does exercise the distortion.
        assert!(max_error_raw > 20.0, "raw image error only {max_error_raw}");
    }

    #[test]
    fn table_positions_undistort_back_to_their_rectified_pixels() {
        let camera = tum_fr1();
        let undistorter = Undistorter::new(&camera).unwrap().unwrap();
        let mut with_source = 0;
        for v in (0..480).step_by(7) {
            for u in (0..640).step_by(7) {
                let Some(s) = undistorter.source_position(u, v) else { continue };
                with_source += 1;
                let back = camera.undistort_pixel(f64::from(s.x), f64::from(s.y)).unwrap();
                // f32 storage limits the position to about 1e-4 px at this size.
                assert!((back - Point2::new(f64::from(u), f64::from(v))).norm() < 1e-3, "({u}, {v}) -> {s:?}");
            }
        }
        assert!(with_source > 5000);
        // The corners of the rectified image look past the raw image's edge with this lens.
        assert!(undistorter.source_position(0, 0).is_none());
        assert!(undistorter.source_position(640, 0).is_none());
    }

    #[test]
    fn zero_distortion_needs_no_undistorter() {
        let plain = PinholeCamera::new(517.3, 516.5, 318.6, 255.3, 640, 480).unwrap();
        assert!(Undistorter::new(&plain).unwrap().is_none());
        let zero = PinholeCamera { distortion: Some(Distortion::default()), ..plain };
        assert!(Undistorter::new(&zero).unwrap().is_none());
        let invalid = PinholeCamera { fx: f64::NAN, ..tum_fr1() };
        assert!(matches!(Undistorter::new(&invalid), Err(CoreError::InvalidCamera(_))));
    }

    #[test]
    fn undistort_depth_only_copies_raw_values() {
        let camera = tum_fr1();
        let undistorter = Undistorter::new(&camera).unwrap().unwrap();
        let mut rng = SplitMix64::new(0x5eed_0501);
        // Every raw pixel gets a distinct depth (or is missing), so each output value names the
        // raw pixel it came from.
        let data: Vec<f32> =
            (0..640 * 480).map(|i| if rng.next_f64() < 0.1 { 0.0 } else { 0.5 + i as f32 * 1e-5 }).collect();
        let origin: HashMap<u32, usize> = data.iter().enumerate().map(|(i, d)| (d.to_bits(), i)).collect();
        let raw = DepthImage { width: 640, height: 480, data };
        let rectified = undistorter.undistort_depth(&raw).unwrap();

        let mut copied = 0;
        for v in 0..480u32 {
            for u in 0..640u32 {
                let value = rectified.at(u as usize, v as usize);
                let source = undistorter.source_position(u, v);
                if value == 0.0 {
                    // Zero only where there is no source or the source depth is missing.
                    if let Some(s) = source {
                        let (x, y) = ((s.x + 0.5).floor() as usize, (s.y + 0.5).floor() as usize);
                        assert_eq!(raw.at(x, y), 0.0, "({u}, {v}) lost a depth");
                    }
                    continue;
                }
                copied += 1;
                let index = *origin.get(&value.to_bits()).unwrap_or_else(|| panic!("({u}, {v}): invented {value}"));
                let s = source.unwrap();
                let (x, y) = ((index % 640) as f32, (index / 640) as f32);
                assert!((x - s.x).abs() <= 0.5 && (y - s.y).abs() <= 0.5, "({u}, {v}): {s:?} took ({x}, {y})");
            }
        }
        assert!(copied > 640 * 480 * 3 / 4);

        // A depth step stays a step: no value between the two sides appears.
        let step = DepthImage {
            width: 640,
            height: 480,
            data: (0..640 * 480).map(|i| if i % 640 < 320 { 1.0 } else { 3.0 }).collect(),
        };
        let out = undistorter.undistort_depth(&step).unwrap();
        assert!(out.data.iter().all(|&d| d == 0.0 || d == 1.0 || d == 3.0));
    }

    #[test]
    fn size_mismatch_is_invalid_input() {
        let undistorter = Undistorter::new(&tum_fr1()).unwrap().unwrap();
        let small = RgbImage { width: 320, height: 240, data: vec![0; 320 * 240 * 3] };
        assert!(matches!(undistorter.undistort_rgb(&small), Err(CoreError::InvalidInput(_))));
        let short = RgbImage { width: 640, height: 480, data: vec![0; 640 * 480] };
        assert!(matches!(undistorter.undistort_rgb(&short), Err(CoreError::InvalidInput(_))));
        let depth = DepthImage::zeros(480, 640);
        assert!(matches!(undistorter.undistort_depth(&depth), Err(CoreError::InvalidInput(_))));
        let short_depth = DepthImage { width: 640, height: 480, data: vec![1.0; 10] };
        assert!(matches!(undistorter.undistort_depth(&short_depth), Err(CoreError::InvalidInput(_))));
        assert!(undistorter.undistort_rgb(&RgbImage { width: 640, height: 480, data: vec![7; 640 * 480 * 3] }).is_ok());
    }

    #[test]
    fn a_model_that_folds_inside_the_image_leaves_the_far_pixels_black() {
        // k1 = -0.5 folds at r² = 1/(3·0.5) ≈ 0.667; a short focal length puts the corners at r² ≈ 1.4.
        let camera = PinholeCamera {
            distortion: Some(Distortion { k1: -0.5, ..Distortion::default() }),
            ..PinholeCamera::new(330.0, 330.0, 319.5, 239.5, 640, 480).unwrap()
        };
        let undistorter = Undistorter::new(&camera).unwrap().unwrap();
        let fold_r2 = 1.0 / 1.5;
        for v in (0..480).step_by(5) {
            for u in (0..640).step_by(5) {
                let (xn, yn) = ((f64::from(u) - 319.5) / 330.0, (f64::from(v) - 239.5) / 330.0);
                if xn * xn + yn * yn > fold_r2 + 1e-3 {
                    assert!(undistorter.source_position(u, v).is_none(), "({u}, {v}) past the fold has a source");
                }
            }
        }
        // Pixels inside the fold still have sources.
        assert!(undistorter.source_position(320, 240).is_some());
    }

    /// Timing of the per-frame remap; run with
    /// `cargo test --release -p scout-slam undistort_timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn undistort_timing() {
        let camera = tum_fr1();
        let start = std::time::Instant::now();
        let undistorter = Undistorter::new(&camera).unwrap().unwrap();
        let build = start.elapsed();
        let mut rng = SplitMix64::new(7);
        let image =
            RgbImage { width: 640, height: 480, data: (0..640 * 480 * 3).map(|_| rng.next_u64() as u8).collect() };
        let depth =
            DepthImage { width: 640, height: 480, data: (0..640 * 480).map(|_| rng.next_f64() as f32).collect() };
        let runs = 200;
        let mut checksum = 0u64;
        let start = std::time::Instant::now();
        for _ in 0..runs {
            checksum += u64::from(undistorter.undistort_rgb(&image).unwrap().data[(640 * 240 + 320) * 3]);
        }
        let rgb = start.elapsed() / runs;
        let start = std::time::Instant::now();
        for _ in 0..runs {
            checksum += undistorter.undistort_depth(&depth).unwrap().data[640 * 240 + 320].to_bits() as u64 & 1;
        }
        let depth_time = start.elapsed() / runs;
        println!(
            "table build {build:?}, undistort_rgb {rgb:?}, undistort_depth {depth_time:?} per 640x480 frame ({checksum})"
        );
    }
}
