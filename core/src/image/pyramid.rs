//! Image pyramids for coarse-to-fine alignment.
//!
//! A [`RgbdPyramid`] holds, per level, the grayscale intensity, its gradients, the depth and its
//! gradients, and the pinhole camera of that level. Level 0 is the input resolution; level `l+1`
//! halves level `l` with a 2×2 box filter (intensity) or a 2×2 foreground-preferring mean (depth),
//! so pixel `(x, y)` of level `l+1` is centred on `(2x + 0.5, 2y + 0.5)` of level `l`, which is
//! what [`PinholeCamera::scaled`] assumes.

use super::{DepthImage, ImageF32};
use crate::CoreError;
use crate::geom::PinholeCamera;

/// In a 2×2 depth block, valid values within this fraction of the nearest one are averaged; the
/// farther ones are dropped. Averaging across a depth edge would invent points floating between
/// the foreground and the background, which no surface explains.
pub const DEPTH_MERGE_RELATIVE: f32 = 0.05;

/// A depth gradient is undefined where the two neighbours differ by more than this fraction of
/// the centre depth: that is a depth edge, and a derivative across it would be meaningless.
pub const DEPTH_EDGE_RELATIVE: f32 = 0.1;

/// The smallest level the pyramid builds: below this, a level has too few pixels to constrain
/// six degrees of freedom reliably.
pub const MIN_LEVEL_SIZE: u32 = 8;

/// Halves an image: output pixel `(ox, oy)` is `reduce` of the 2×2 block at `(2 ox, 2 oy)`. An
/// odd last row or column is clamped (paired with itself), so the output is
/// `ceil(w/2) × ceil(h/2)`.
fn downsample_2x2(image: &ImageF32, reduce: impl Fn([f32; 4]) -> f32) -> ImageF32 {
    let (w, h) = (image.width as usize, image.height as usize);
    let (ow, oh) = (w.div_ceil(2), h.div_ceil(2));
    let mut out = ImageF32::zeros(ow as u32, oh as u32);
    for oy in 0..oh {
        let y0 = 2 * oy;
        let y1 = (y0 + 1).min(h - 1);
        for ox in 0..ow {
            let x0 = 2 * ox;
            let x1 = (x0 + 1).min(w - 1);
            out.data[oy * ow + ox] = reduce([image.at(x0, y0), image.at(x1, y0), image.at(x0, y1), image.at(x1, y1)]);
        }
    }
    out
}

/// Downsamples an intensity image by 2 with a 2×2 box filter (see [`downsample_2x2`] for the
/// border).
pub fn downsample_gray(image: &ImageF32) -> ImageF32 {
    downsample_2x2(image, |[a, b, c, d]| 0.25 * (a + b + c + d))
}

/// Downsamples a depth image by 2, ignoring missing (`0`) values: each output pixel is the mean
/// of the valid values of its 2×2 block that lie within [`DEPTH_MERGE_RELATIVE`] of the block's
/// nearest depth, or `0` when the block has no valid value.
pub fn downsample_depth(depth: &DepthImage) -> DepthImage {
    downsample_2x2(depth, |block| {
        let nearest = block.iter().copied().filter(|d| *d > 0.0).fold(f32::INFINITY, f32::min);
        if !nearest.is_finite() {
            return 0.0;
        }
        let limit = nearest * (1.0 + DEPTH_MERGE_RELATIVE);
        let (sum, count) =
            block.iter().filter(|d| **d > 0.0 && **d <= limit).fold((0.0f32, 0u32), |(s, c), d| (s + d, c + 1));
        sum / count as f32
    })
}

/// Central-difference gradients `(∂I/∂x, ∂I/∂y)` in intensity per pixel; zero on the border,
/// where a central difference is undefined.
pub fn gradients(image: &ImageF32) -> (ImageF32, ImageF32) {
    let (w, h) = (image.width as usize, image.height as usize);
    let mut gx = ImageF32::zeros(image.width, image.height);
    let mut gy = ImageF32::zeros(image.width, image.height);
    if w < 3 || h < 3 {
        return (gx, gy);
    }
    let d = &image.data;
    for y in 1..h - 1 {
        let row = y * w;
        for x in 1..w - 1 {
            let i = row + x;
            gx.data[i] = 0.5 * (d[i + 1] - d[i - 1]);
            gy.data[i] = 0.5 * (d[i + w] - d[i - w]);
        }
    }
    (gx, gy)
}

/// Central-difference depth gradients in metres per pixel. `NaN` where undefined: on the border,
/// where the centre or a neighbour is missing, or across a depth edge ([`DEPTH_EDGE_RELATIVE`]).
pub fn depth_gradients(depth: &DepthImage) -> (ImageF32, ImageF32) {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let n = w * h;
    let mut gx = ImageF32 { width: depth.width, height: depth.height, data: vec![f32::NAN; n] };
    let mut gy = gx.clone();
    if w < 3 || h < 3 {
        return (gx, gy);
    }
    let d = &depth.data;
    let derivative = |centre: f32, before: f32, after: f32| -> f32 {
        if centre > 0.0 && before > 0.0 && after > 0.0 && (after - before).abs() <= DEPTH_EDGE_RELATIVE * centre {
            0.5 * (after - before)
        } else {
            f32::NAN
        }
    };
    for y in 1..h - 1 {
        let row = y * w;
        for x in 1..w - 1 {
            let i = row + x;
            gx.data[i] = derivative(d[i], d[i - 1], d[i + 1]);
            gy.data[i] = derivative(d[i], d[i - w], d[i + w]);
        }
    }
    (gx, gy)
}

/// Copies a depth image with every value outside `[min_depth_m, max_depth_m]` (or not finite)
/// set to `0` (missing), so later stages only test `> 0`.
pub fn clean_depth(depth: &DepthImage, min_depth_m: f32, max_depth_m: f32) -> DepthImage {
    let data = depth
        .data
        .iter()
        .map(|d| if d.is_finite() && *d >= min_depth_m && *d <= max_depth_m { *d } else { 0.0 })
        .collect();
    ImageF32 { width: depth.width, height: depth.height, data }
}

/// Intensity and its gradients, bilinearly interpolated at one sub-pixel position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntensitySample {
    /// Intensity.
    pub value: f32,
    /// ∂I/∂x, intensity per pixel.
    pub grad_x: f32,
    /// ∂I/∂y, intensity per pixel.
    pub grad_y: f32,
}

/// Depth and its gradients, bilinearly interpolated at one sub-pixel position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthSample {
    /// Depth, metres.
    pub depth_m: f32,
    /// ∂z/∂x, metres per pixel.
    pub grad_x: f32,
    /// ∂z/∂y, metres per pixel.
    pub grad_y: f32,
}

/// One pyramid level: camera, intensity, depth and their gradients, all the same size.
#[derive(Debug, Clone)]
pub struct PyramidLevel {
    /// The camera of this level (its `width`/`height` equal the images').
    pub camera: PinholeCamera,
    /// Grayscale intensity in `[0, 1]`.
    pub gray: ImageF32,
    /// ∂I/∂x (see [`gradients`]).
    pub gray_grad_x: ImageF32,
    /// ∂I/∂y.
    pub gray_grad_y: ImageF32,
    /// Depth in metres, `0` = missing.
    pub depth: DepthImage,
    /// ∂z/∂x, `NaN` where undefined (see [`depth_gradients`]).
    pub depth_grad_x: ImageF32,
    /// ∂z/∂y, `NaN` where undefined.
    pub depth_grad_y: ImageF32,
}

/// Bilinear corner indices and weights at `(u, v)`, or `None` unless `1 ≤ u, v` and the 2×2
/// neighbourhood stays one pixel inside the border (where gradients are defined).
#[inline]
fn bilinear(width: usize, height: usize, u: f64, v: f64) -> Option<(usize, f32, f32)> {
    if !(u >= 1.0 && v >= 1.0 && u < (width - 2) as f64 && v < (height - 2) as f64) {
        return None;
    }
    let x0 = u.floor();
    let y0 = v.floor();
    let index = y0 as usize * width + x0 as usize;
    Some((index, (u - x0) as f32, (v - y0) as f32))
}

#[inline]
fn mix(d: &[f32], i: usize, w: usize, ax: f32, ay: f32) -> f32 {
    let top = d[i] + ax * (d[i + 1] - d[i]);
    let bottom = d[i + w] + ax * (d[i + w + 1] - d[i + w]);
    top + ay * (bottom - top)
}

impl PyramidLevel {
    /// Builds a level from intensity and (already cleaned) depth of the camera's size.
    pub fn new(camera: PinholeCamera, gray: ImageF32, depth: DepthImage) -> Result<Self, CoreError> {
        for (name, image) in [("intensity", &gray), ("depth", &depth)] {
            let expected = camera.width as usize * camera.height as usize;
            if image.width != camera.width || image.height != camera.height || image.data.len() != expected {
                return Err(CoreError::InvalidInput(format!(
                    "{name} image is {}x{} ({} values), camera is {}x{}",
                    image.width,
                    image.height,
                    image.data.len(),
                    camera.width,
                    camera.height
                )));
            }
        }
        let (gray_grad_x, gray_grad_y) = gradients(&gray);
        let (depth_grad_x, depth_grad_y) = depth_gradients(&depth);
        Ok(Self { camera, gray, gray_grad_x, gray_grad_y, depth, depth_grad_x, depth_grad_y })
    }

    /// Intensity and gradient at sub-pixel `(u, v)`; `None` within one pixel of the border.
    #[inline]
    pub fn sample_intensity(&self, u: f64, v: f64) -> Option<IntensitySample> {
        let w = self.gray.width as usize;
        let (i, ax, ay) = bilinear(w, self.gray.height as usize, u, v)?;
        Some(IntensitySample {
            value: mix(&self.gray.data, i, w, ax, ay),
            grad_x: mix(&self.gray_grad_x.data, i, w, ax, ay),
            grad_y: mix(&self.gray_grad_y.data, i, w, ax, ay),
        })
    }

    /// Depth and gradient at sub-pixel `(u, v)`; `None` within one pixel of the border, or when
    /// any of the four neighbours is missing or on a depth edge (interpolating across a hole or
    /// an edge would invent a surface).
    #[inline]
    pub fn sample_depth(&self, u: f64, v: f64) -> Option<DepthSample> {
        let w = self.depth.width as usize;
        let (i, ax, ay) = bilinear(w, self.depth.height as usize, u, v)?;
        let d = &self.depth.data;
        let gx = &self.depth_grad_x.data;
        let gy = &self.depth_grad_y.data;
        for j in [i, i + 1, i + w, i + w + 1] {
            // NaN gradients also mark missing depth, so one finiteness test covers both.
            if !(gx[j].is_finite() && gy[j].is_finite()) {
                return None;
            }
        }
        Some(DepthSample {
            depth_m: mix(d, i, w, ax, ay),
            grad_x: mix(gx, i, w, ax, ay),
            grad_y: mix(gy, i, w, ax, ay),
        })
    }
}

/// A coarse-to-fine RGB-D pyramid: `levels[0]` is full resolution.
#[derive(Debug, Clone)]
pub struct RgbdPyramid {
    /// Levels from fine (0) to coarse.
    pub levels: Vec<PyramidLevel>,
}

impl RgbdPyramid {
    /// Builds up to `levels` levels from full-resolution intensity and cleaned depth (see
    /// [`clean_depth`]). Stops early when a level would be smaller than [`MIN_LEVEL_SIZE`];
    /// level `l`'s camera is level `l−1`'s `scaled(0.5)`, i.e. `scaled(0.5^l)` of the input.
    pub fn new(camera: &PinholeCamera, gray: ImageF32, depth: DepthImage, levels: u32) -> Result<Self, CoreError> {
        if levels == 0 {
            return Err(CoreError::InvalidInput("a pyramid needs at least one level".into()));
        }
        let mut out = Vec::with_capacity(levels as usize);
        let mut level = PyramidLevel::new(*camera, gray, depth)?;
        for _ in 1..levels {
            let next_camera = level.camera.scaled(0.5);
            if next_camera.width < MIN_LEVEL_SIZE || next_camera.height < MIN_LEVEL_SIZE {
                break;
            }
            let next_gray = downsample_gray(&level.gray);
            let next_depth = downsample_depth(&level.depth);
            let next = PyramidLevel::new(next_camera, next_gray, next_depth)?;
            out.push(std::mem::replace(&mut level, next));
        }
        out.push(level);
        Ok(Self { levels: out })
    }
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;

    fn image(width: u32, height: u32, f: impl Fn(usize, usize) -> f32) -> ImageF32 {
        let data =
            (0..height as usize).flat_map(|y| (0..width as usize).map(move |x| (x, y))).map(|(x, y)| f(x, y)).collect();
        ImageF32 { width, height, data }
    }

    #[test]
    fn box_downsample_averages_blocks_and_clamps_odd_edges() {
        let img = image(5, 3, |x, y| (x + 10 * y) as f32);
        let half = downsample_gray(&img);
        assert_eq!((half.width, half.height), (3, 2));
        assert_relative_eq!(half.at(0, 0), (0.0 + 1.0 + 10.0 + 11.0) / 4.0);
        assert_relative_eq!(half.at(1, 0), (2.0 + 3.0 + 12.0 + 13.0) / 4.0);
        // Last column is x = 4 clamped with itself; last row y = 2 with itself.
        assert_relative_eq!(half.at(2, 0), (4.0 + 4.0 + 14.0 + 14.0) / 4.0);
        assert_relative_eq!(half.at(0, 1), (20.0 + 21.0 + 20.0 + 21.0) / 4.0);
    }

    #[test]
    fn box_downsample_of_a_linear_ramp_follows_the_camera_centre_convention() {
        // I(x) = x at level 0; level 1 pixel x' is centred at 2x' + 0.5 of level 0.
        let img = image(8, 4, |x, _| x as f32);
        let half = downsample_gray(&img);
        for x in 0..4 {
            assert_relative_eq!(half.at(x, 0), 2.0 * x as f32 + 0.5);
        }
    }

    #[test]
    fn depth_downsample_ignores_missing_and_far_values() {
        let depth = ImageF32 { width: 4, height: 2, data: vec![0.0, 1.0, 2.0, 2.0, 0.0, 1.02, 4.0, 0.0] };
        let half = downsample_depth(&depth);
        assert_eq!((half.width, half.height), (2, 1));
        assert_relative_eq!(half.at(0, 0), 1.01, epsilon = 1e-6);
        // Block {2, 2, 4, missing}: 4 m is behind a depth edge, so only the 2 m values count.
        assert_relative_eq!(half.at(1, 0), 2.0);
        let empty = downsample_depth(&ImageF32::zeros(2, 2));
        assert_eq!(empty.at(0, 0), 0.0);
    }

    #[test]
    fn gradients_of_a_plane_are_exact_inside_and_zero_on_the_border() {
        let img = image(6, 5, |x, y| 0.1 * x as f32 - 0.05 * y as f32);
        let (gx, gy) = gradients(&img);
        assert_relative_eq!(gx.at(2, 2), 0.1, epsilon = 1e-6);
        assert_relative_eq!(gy.at(3, 1), -0.05, epsilon = 1e-6);
        assert_eq!(gx.at(0, 2), 0.0);
        assert_eq!(gy.at(2, 4), 0.0);
    }

    #[test]
    fn depth_gradients_are_undefined_at_holes_and_edges() {
        let mut depth = image(6, 3, |x, _| 1.0 + 0.01 * x as f32);
        let (gx, _) = depth_gradients(&depth);
        assert_relative_eq!(gx.at(2, 1), 0.01, epsilon = 1e-6);
        assert!(gx.at(0, 1).is_nan());
        depth.data[6 + 3] = 0.0;
        depth.data[6 + 5] = 3.0;
        let (gx, _) = depth_gradients(&depth);
        assert!(gx.at(2, 1).is_nan(), "neighbour missing");
        assert!(gx.at(3, 1).is_nan(), "centre missing");
        assert!(gx.at(4, 1).is_nan(), "edge to 3 m");
    }

    #[test]
    fn clean_depth_drops_out_of_range_and_non_finite_values() {
        let depth = ImageF32 { width: 5, height: 1, data: vec![0.05, 1.0, 7.0, f32::NAN, f32::INFINITY] };
        assert_eq!(clean_depth(&depth, 0.1, 6.0).data, vec![0.0, 1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn pyramid_levels_match_scaled_cameras_including_odd_sizes() -> Result<(), CoreError> {
        let camera = PinholeCamera::new(80.0, 80.0, 40.0, 30.0, 81, 61)?;
        let gray = image(81, 61, |x, y| (x * y) as f32 / 5000.0);
        let depth = image(81, 61, |_, _| 2.0);
        let pyramid = RgbdPyramid::new(&camera, gray, depth, 4)?;
        assert_eq!(pyramid.levels.len(), 4);
        let mut expected = camera;
        for level in &pyramid.levels {
            assert_eq!(level.camera, expected);
            assert_eq!((level.gray.width, level.gray.height), (expected.width, expected.height));
            assert_eq!((level.depth.width, level.depth.height), (expected.width, expected.height));
            expected = expected.scaled(0.5);
        }
        // Stops before a level would drop below MIN_LEVEL_SIZE.
        assert_eq!(RgbdPyramid::new(&camera, image(81, 61, |_, _| 0.0), image(81, 61, |_, _| 1.0), 9)?.levels.len(), 4);
        Ok(())
    }

    #[test]
    fn samplers_interpolate_and_reject_holes() -> Result<(), CoreError> {
        let camera = PinholeCamera::new(10.0, 10.0, 5.0, 5.0, 10, 10)?;
        let gray = image(10, 10, |x, y| 0.02 * x as f32 + 0.03 * y as f32);
        let mut depth = image(10, 10, |x, _| 1.0 + 0.01 * x as f32);
        depth.data[5 * 10 + 6] = 0.0;
        let level = PyramidLevel::new(camera, gray, depth)?;
        let s = level.sample_intensity(2.25, 3.5).ok_or(CoreError::Numerical("no sample".into()))?;
        assert_relative_eq!(s.value, 0.02 * 2.25 + 0.03 * 3.5, epsilon = 1e-6);
        assert_relative_eq!(s.grad_x, 0.02, epsilon = 1e-6);
        assert_relative_eq!(s.grad_y, 0.03, epsilon = 1e-6);
        assert!(level.sample_intensity(0.5, 3.0).is_none());
        let d = level.sample_depth(2.5, 2.5).ok_or(CoreError::Numerical("no sample".into()))?;
        assert_relative_eq!(d.depth_m, 1.025, epsilon = 1e-6);
        assert_relative_eq!(d.grad_x, 0.01, epsilon = 1e-5);
        assert!(level.sample_depth(5.5, 5.5).is_none(), "touches the hole's neighbourhood");
        Ok(())
    }
}
