//! Image ↔ tensor conversions shared by the ONNX models: an RGB image resampled into an
//! ImageNet-normalised NCHW tensor, and a dense network output sampled back.
//!
//! Resampling is half-pixel bilinear without antialiasing (PyTorch's `F.interpolate(...,
//! mode="bilinear", align_corners=False)`), the resize DINOv2 and Metric3D pre-processing use; the
//! models' inputs are within a few percent of the processing size, so no prefilter is needed.

use super::TensorF32;
use crate::EngineError;
use crate::image::RgbImage;

/// ImageNet channel means (RGB, in `[0, 1]` units), used by DINOv2 and Metric3D alike.
pub(crate) const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB, in `[0, 1]` units).
pub(crate) const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Where the resized image lies inside the network input; the rest of the input is padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Placement {
    /// Column of the image's left edge in the input.
    pub(crate) left: u32,
    /// Row of the image's top edge in the input.
    pub(crate) top: u32,
    /// Width the image is resized to.
    pub(crate) width: u32,
    /// Height the image is resized to.
    pub(crate) height: u32,
}

impl Placement {
    /// The whole `width × height` input, no padding.
    pub(crate) fn full(width: u32, height: u32) -> Self {
        Self { left: 0, top: 0, width, height }
    }
}

/// Rejects an image whose buffer does not match its size (the ONNX paths index it directly).
pub(crate) fn check_rgb(image: &RgbImage) -> Result<(), EngineError> {
    let expected = image.width as usize * image.height as usize * 3;
    if image.width == 0 || image.height == 0 || image.data.len() != expected {
        return Err(EngineError::InvalidInput(format!(
            "RGB image {}x{} needs {expected} bytes, got {}",
            image.width,
            image.height,
            image.data.len()
        )));
    }
    Ok(())
}

/// One output sample's two input neighbours and the weight of the second.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    t: f32,
}

/// Half-pixel bilinear taps mapping `output` samples onto `input` samples (both non-zero).
fn taps(input: u32, output: u32) -> Vec<Tap> {
    let scale = input as f32 / output as f32;
    let last = (input - 1) as f32;
    (0..output)
        .map(|o| {
            let src = ((o as f32 + 0.5) * scale - 0.5).clamp(0.0, last);
            let i0 = src.floor() as usize;
            Tap { i0, i1: (i0 + 1).min(input as usize - 1), t: src - i0 as f32 }
        })
        .collect()
}

/// Resizes `image` bilinearly into `placement` inside a `[1, 3, input_height, input_width]` tensor,
/// normalised with the ImageNet mean and standard deviation. Padding is `0`, which is the mean
/// colour after normalisation (what Metric3D pads with).
pub(crate) fn rgb_to_nchw(
    image: &RgbImage,
    input_width: u32,
    input_height: u32,
    placement: Placement,
) -> Result<TensorF32, EngineError> {
    check_rgb(image)?;
    let fits = placement.width > 0
        && placement.height > 0
        && placement.left + placement.width <= input_width
        && placement.top + placement.height <= input_height;
    if !fits {
        return Err(EngineError::InvalidInput(format!(
            "cannot place a {}x{} image at ({}, {}) in a {input_width}x{input_height} network input",
            placement.width, placement.height, placement.left, placement.top
        )));
    }
    let (w, h) = (input_width as usize, input_height as usize);
    let mut data = vec![0.0f32; 3 * w * h];
    let columns = taps(image.width, placement.width);
    let rows = taps(image.height, placement.height);
    let stride = image.width as usize * 3;
    let pixel = |x: usize, y: usize, c: usize| f32::from(image.data[y * stride + x * 3 + c]);
    for (ry, row) in rows.iter().enumerate() {
        let y = placement.top as usize + ry;
        for (rx, col) in columns.iter().enumerate() {
            let x = placement.left as usize + rx;
            for c in 0..3 {
                let top = pixel(col.i0, row.i0, c) * (1.0 - col.t) + pixel(col.i1, row.i0, c) * col.t;
                let bottom = pixel(col.i0, row.i1, c) * (1.0 - col.t) + pixel(col.i1, row.i1, c) * col.t;
                let value = top * (1.0 - row.t) + bottom * row.t;
                data[(c * h + y) * w + x] = (value / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
    }
    TensorF32::new(vec![1, 3, h, w], data)
}

/// Whether a depth value is a measurement (finite and positive).
#[inline]
pub(crate) fn valid_depth(value: f32) -> bool {
    value.is_finite() && value > 0.0
}

/// Bilinear sample of a `width × height` row-major map at `(x, y)` (clamped to the map) that
/// ignores invalid neighbours ([`valid_depth`]) and renormalises the remaining weights, so a hole
/// stays a hole instead of pulling its neighbours towards zero; `0` when no neighbour is valid.
pub(crate) fn sample_valid(map: &[f32], width: usize, height: usize, x: f32, y: f32) -> f32 {
    let x = x.clamp(0.0, (width - 1) as f32);
    let y = y.clamp(0.0, (height - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (tx, ty) = (x - x0 as f32, y - y0 as f32);
    let corners =
        [(x0, y0, (1.0 - tx) * (1.0 - ty)), (x1, y0, tx * (1.0 - ty)), (x0, y1, (1.0 - tx) * ty), (x1, y1, tx * ty)];
    let (mut sum, mut weight) = (0.0f32, 0.0f32);
    for (cx, cy, w) in corners {
        let value = map[cy * width + cx];
        if w > 0.0 && valid_depth(value) {
            sum += w * value;
            weight += w;
        }
    }
    if weight > 1e-6 { sum / weight } else { 0.0 }
}
