//! A metric monocular depth network over ONNX Runtime: the depth prior D̃ of monocular sessions
//! (docs/DESIGN.md §4.3; Metric3D v2 in the paper).
//!
//! Contract of the ONNX file (`tools/export_metric3d.py` writes one): one input, an RGB batch
//! `[1, 3, H, W]` normalised with the ImageNet mean/std; its first output (or the configured one)
//! is depth `[1, 1, h, w]`, `[1, h, w]` or `[h, w]`, at the input resolution or any other (it is
//! resampled). Pre-processing follows Metric3D's: the image is resized keeping its aspect ratio
//! to fit `H × W` and centred, the border padded with the mean colour (zero after normalisation);
//! `keep_aspect = false` stretches it instead.
//!
//! Canonical focal length: Metric3D predicts depth for a canonical camera of focal length 1000 px,
//! so the metric depth is `depth_m = prediction · fx_input / 1000`, where `fx_input` is the focal
//! length in pixels at the network input (the image's `fx` times the resize factor). Networks that
//! output metres directly set [`MetricDepthConfig::canonical_focal_px`] to `None`.
//!
//! The result is a [`DepthImage`] at the input image's size (bilinear back, ignoring invalid
//! samples), with `0` wherever the network gave a non-finite or non-positive value.

use std::path::PathBuf;

use super::preprocess::{Placement, check_rgb, rgb_to_nchw, sample_valid, valid_depth};
use super::{OnnxModel, OnnxRuntimeConfig, TensorF32};
use crate::EngineError;
use crate::image::{DepthImage, RgbImage};

/// Metric3D's canonical focal length in pixels.
pub const METRIC3D_CANONICAL_FOCAL_PX: f64 = 1000.0;

/// Where the depth model is and how to feed it.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricDepthConfig {
    /// The exported ONNX model.
    pub model_path: PathBuf,
    /// Network input `(width, height)`; `None` takes it from the model, which must then fix it.
    /// Metric3D v2 ViT models were trained at 1064×616.
    pub input_size: Option<(u32, u32)>,
    /// Resize keeping the aspect ratio and pad (Metric3D), or stretch to the input size.
    pub keep_aspect: bool,
    /// The focal length (pixels) the network's depth refers to: `Some(1000.0)` for Metric3D,
    /// `None` for a network that outputs metres for any camera.
    pub canonical_focal_px: Option<f64>,
    /// The output holding depth; `None` takes the model's first output.
    pub output_name: Option<String>,
    /// Which ONNX Runtime library to use and how many threads it may take.
    pub runtime: OnnxRuntimeConfig,
}

impl MetricDepthConfig {
    /// Metric3D v2 defaults for the model at `model_path`: input size from the model, aspect kept,
    /// canonical focal 1000 px, first output.
    pub fn metric3d(model_path: impl Into<PathBuf>) -> Self {
        Self {
            model_path: model_path.into(),
            input_size: None,
            keep_aspect: true,
            canonical_focal_px: Some(METRIC3D_CANONICAL_FOCAL_PX),
            output_name: None,
            runtime: OnnxRuntimeConfig::default(),
        }
    }
}

/// A monocular metric depth network.
#[derive(Debug)]
pub struct MetricDepthModel {
    model: OnnxModel,
    output: usize,
    input_width: u32,
    input_height: u32,
    keep_aspect: bool,
    canonical_focal_px: Option<f64>,
}

impl MetricDepthModel {
    /// Loads the model and checks its input against the configured size.
    pub fn load(config: &MetricDepthConfig) -> Result<Self, EngineError> {
        let model = OnnxModel::load(&config.model_path, &config.runtime)?;
        let (model_h, model_w) = model.require_image_input()?;
        let path = config.model_path.display();
        let (input_width, input_height) = match (config.input_size, model_w, model_h) {
            (Some((w, h)), _, _) if w == 0 || h == 0 => {
                return Err(EngineError::Model(format!("depth model input size {w}x{h} must be positive")));
            }
            (Some((w, h)), Some(mw), _) if mw != w as usize => {
                return Err(EngineError::Model(format!("depth model {path} takes width {mw}, configured {w} (x{h})")));
            }
            (Some((w, h)), _, Some(mh)) if mh != h as usize => {
                return Err(EngineError::Model(format!("depth model {path} takes height {mh}, configured {h} ({w}x)")));
            }
            (Some(size), _, _) => size,
            (None, Some(w), Some(h)) => (to_u32(w)?, to_u32(h)?),
            (None, _, _) => {
                return Err(EngineError::Model(format!(
                    "depth model {path} has a dynamic input size: configure the input size it was trained at"
                )));
            }
        };
        if let Some(focal) = config.canonical_focal_px
            && !(focal.is_finite() && focal > 0.0)
        {
            return Err(EngineError::Model(format!("canonical focal length {focal} px must be positive")));
        }
        let output = model.output_index(config.output_name.as_deref())?;
        Ok(Self {
            model,
            output,
            input_width,
            input_height,
            keep_aspect: config.keep_aspect,
            canonical_focal_px: config.canonical_focal_px,
        })
    }

    /// The network input `(width, height)`.
    pub fn input_size(&self) -> (u32, u32) {
        (self.input_width, self.input_height)
    }

    /// Predicts metric depth (metres) for `image`, whose horizontal focal length is `fx_px` pixels
    /// at the image's own resolution (only used with a canonical focal length).
    pub fn predict(&mut self, image: &RgbImage, fx_px: f64) -> Result<DepthImage, EngineError> {
        if self.canonical_focal_px.is_some() && !(fx_px.is_finite() && fx_px > 0.0) {
            return Err(EngineError::InvalidCamera(format!("focal length {fx_px} px must be positive")));
        }
        check_rgb(image)?;
        let placement = letterbox((image.width, image.height), self.input_size(), self.keep_aspect);
        let input = rgb_to_nchw(image, self.input_width, self.input_height, placement)?;
        let mut outputs = self.model.run(&input)?;
        let path = self.model.path().display();
        let prediction = outputs
            .get_mut(self.output)
            .and_then(Option::take)
            .ok_or_else(|| EngineError::Model(format!("depth model {path} returned no f32 output")))?;
        let (out_w, out_h) = depth_plane(&prediction).ok_or_else(|| {
            EngineError::Model(format!(
                "depth model {path} returned shape {:?}; expected [1, 1, h, w], [1, h, w] or [h, w]",
                prediction.shape
            ))
        })?;
        // Metric3D's depth refers to a camera of the canonical focal length at the network input.
        let scale = match self.canonical_focal_px {
            Some(canonical) => (fx_px * placement.width as f64 / image.width as f64 / canonical) as f32,
            None => 1.0,
        };
        Ok(resample_to_image(&prediction.data, (out_w, out_h), self.input_size(), placement, image, scale))
    }
}

fn to_u32(value: usize) -> Result<u32, EngineError> {
    u32::try_from(value).map_err(|_| EngineError::Model(format!("model input side {value} is too large")))
}

/// Where an image of `(width, height)` goes inside a network input of `(input_w, input_h)`: scaled
/// to fit and centred when `keep_aspect`, else stretched over the whole input.
pub(crate) fn letterbox((width, height): (u32, u32), (input_w, input_h): (u32, u32), keep_aspect: bool) -> Placement {
    if !keep_aspect {
        return Placement::full(input_w, input_h);
    }
    let scale = (input_w as f64 / width as f64).min(input_h as f64 / height as f64);
    let fit = |side: u32, limit: u32| ((side as f64 * scale).round() as u32).clamp(1, limit);
    let (w, h) = (fit(width, input_w), fit(height, input_h));
    Placement { left: (input_w - w) / 2, top: (input_h - h) / 2, width: w, height: h }
}

/// `(width, height)` of a depth output in one of the accepted layouts.
fn depth_plane(tensor: &TensorF32) -> Option<(usize, usize)> {
    let (h, w) = match *tensor.shape.as_slice() {
        [1, 1, h, w] | [1, h, w] | [h, w] => (h, w),
        _ => return None,
    };
    (h > 0 && w > 0).then_some((w, h))
}

/// Maps every pixel of `image` through the placement to the network output, samples it there
/// (bilinear over valid samples) and scales it; invalid results are `0`.
fn resample_to_image(
    plane: &[f32],
    (out_w, out_h): (usize, usize),
    (in_w, in_h): (u32, u32),
    placement: Placement,
    image: &RgbImage,
    scale: f32,
) -> DepthImage {
    let mut depth = DepthImage::zeros(image.width, image.height);
    // Image pixel centre → network-input coordinate → output coordinate, all half-pixel.
    let axis = |i: usize, image_side: u32, placed: u32, offset: u32, input_side: u32, output_side: usize| {
        let input = (i as f32 + 0.5) * placed as f32 / image_side as f32 + offset as f32;
        input * output_side as f32 / input_side as f32 - 0.5
    };
    let xs: Vec<f32> =
        (0..image.width as usize).map(|x| axis(x, image.width, placement.width, placement.left, in_w, out_w)).collect();
    for y in 0..image.height as usize {
        let oy = axis(y, image.height, placement.height, placement.top, in_h, out_h);
        for (x, &ox) in xs.iter().enumerate() {
            let value = sample_valid(plane, out_w, out_h, ox, oy) * scale;
            depth.data[y * image.width as usize + x] = if valid_depth(value) { value } else { 0.0 };
        }
    }
    depth
}
