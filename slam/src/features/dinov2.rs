//! DINOv2 ViT-S/14 (with registers, optionally FiT3D fine-tuned) features through ONNX Runtime.
//!
//! The recipe is WildGS-SLAM's (docs/DESIGN.md §4.2): the image is resized bilinearly so each side is a
//! multiple of the 14-pixel patch, rounding down (384×512 → 378×504 → 27×36 patches; 360×640 →
//! 350×630 → 25×45), normalised with the ImageNet mean and standard deviation, run through the
//! network, and the last layer's patch tokens are L2-normalised into a [`FeatureMap`] (27×36×384
//! for ViT-S/14).
//!
//! The model is an ONNX file that users export once where they have the weights
//! (`tools/export_dinov2.py`). Exports differ in what they return, so two output layouts are
//! accepted and told apart by rank:
//! - `[1, N, C]` tokens. With `h × w` patches, `N − h·w` tokens come first and are skipped:
//!   0 (patch tokens only, what `tools/export_dinov2.py` writes), 1 (a CLS token), 4 (registers
//!   only) or 5 (CLS and four registers, DINOv2-reg's full `x_norm`). DINOv2 puts these prefix
//!   tokens before the patch tokens, so skipping the first `N − h·w` is right for all of them.
//!   Any other count means the export is not what we think, and is an error.
//! - `[1, C, h, w]` feature maps (a convolutional view of the same tokens).
//!
//! The channel count is read from the model (one probe run at load), not assumed to be 384.

use std::path::PathBuf;

use super::{FeatureExtractor, FeatureMap};
use crate::EngineError;
use crate::image::RgbImage;
use crate::onnx::preprocess::{Placement, rgb_to_nchw};
use crate::onnx::{OnnxModel, OnnxRuntimeConfig, TensorF32};

/// The ViT patch size of DINOv2 ViT-S/14.
pub const DINOV2_PATCH: u32 = 14;

/// Prefix-token counts accepted in the `[1, N, C]` layout: none, CLS, registers, CLS + registers.
const PREFIX_TOKEN_COUNTS: [usize; 4] = [0, 1, 4, 5];

/// Where the DINOv2 model is and how to run it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Dinov2Config {
    /// The exported ONNX model (`tools/export_dinov2.py --out dinov2_vits14_reg.onnx`).
    pub model_path: PathBuf,
    /// The output holding the last-layer tokens; `None` takes the model's first output.
    pub output_name: Option<String>,
    /// Patch size in pixels (14 for every DINOv2 model).
    pub patch_size: u32,
    /// Which ONNX Runtime library to use and how many threads it may take.
    pub runtime: OnnxRuntimeConfig,
}

impl Dinov2Config {
    /// Defaults for the model at `model_path`: first output, 14-pixel patches, runtime from
    /// `ORT_DYLIB_PATH`.
    pub fn new(model_path: impl Into<PathBuf>) -> Self {
        Self {
            model_path: model_path.into(),
            output_name: None,
            patch_size: DINOV2_PATCH,
            runtime: OnnxRuntimeConfig::default(),
        }
    }
}

/// DINOv2 patch features of a keyframe, computed by an ONNX model.
#[derive(Debug)]
pub struct Dinov2Extractor {
    model: OnnxModel,
    output: usize,
    patch: u32,
    /// The input size the model fixes, `(width, height)`, when it was exported without dynamic axes.
    fixed_input: Option<(u32, u32)>,
    channels: usize,
}

impl Dinov2Extractor {
    /// Loads the model and checks its contract with one probe run on a mid-grey image: one
    /// `[1, 3, H, W]` input and an output in one of the documented layouts.
    pub fn load(config: &Dinov2Config) -> Result<Self, EngineError> {
        if config.patch_size == 0 {
            return Err(EngineError::Model("DINOv2 patch size must be positive".into()));
        }
        let model = OnnxModel::load(&config.model_path, &config.runtime)?;
        let (height, width) = model.require_image_input()?;
        let fixed_input = match (width, height) {
            (Some(w), Some(h)) => {
                let (w, h) = (to_u32(w)?, to_u32(h)?);
                if w % config.patch_size != 0 || h % config.patch_size != 0 {
                    return Err(EngineError::Model(format!(
                        "DINOv2 model {} has a fixed input {w}x{h} that is not a multiple of the {}-pixel patch",
                        config.model_path.display(),
                        config.patch_size
                    )));
                }
                Some((w, h))
            }
            // One fixed side and one dynamic side is not an export our script makes; treat the
            // model as dynamic and let the probe (and ONNX Runtime) say whether that works.
            _ => None,
        };
        let output = model.output_index(config.output_name.as_deref())?;
        let mut extractor = Self { model, output, patch: config.patch_size, fixed_input, channels: 0 };
        // Two patches per side is the smallest probe that still tells a token grid from a CLS token.
        let (probe_w, probe_h) = extractor.fixed_input.unwrap_or((2 * config.patch_size, 2 * config.patch_size));
        let probe =
            RgbImage { width: probe_w, height: probe_h, data: vec![128; probe_w as usize * probe_h as usize * 3] };
        let map = extractor.run(&probe)?;
        extractor.channels = map.channels;
        Ok(extractor)
    }

    /// The network input size `(width, height)` for an image of `width × height`: the model's fixed
    /// size, or each side rounded down to a multiple of the patch (at least one patch).
    pub fn input_size(&self, width: u32, height: u32) -> (u32, u32) {
        self.fixed_input.unwrap_or_else(|| {
            let round = |side: u32| (side / self.patch).max(1) * self.patch;
            (round(width), round(height))
        })
    }

    /// Runs the model and converts its output; `channels` is not checked here (the probe sets it).
    fn run(&mut self, image: &RgbImage) -> Result<FeatureMap, EngineError> {
        let (width, height) = self.input_size(image.width, image.height);
        let input = rgb_to_nchw(image, width, height, Placement::full(width, height))?;
        let mut outputs = self.model.run(&input)?;
        let tokens = outputs.get_mut(self.output).and_then(Option::take).ok_or_else(|| {
            EngineError::Model(format!("DINOv2 model {} returned no f32 output", self.model.path().display()))
        })?;
        let grid = ((height / self.patch) as usize, (width / self.patch) as usize);
        tokens_to_feature_map(&tokens, grid)
            .map_err(|why| EngineError::Model(format!("DINOv2 model {}: {why}", self.model.path().display())))
    }
}

fn to_u32(value: usize) -> Result<u32, EngineError> {
    u32::try_from(value).map_err(|_| EngineError::Model(format!("model input side {value} is too large")))
}

/// Converts a DINOv2 output for a `grid = (h, w)` patch grid into an L2-normalised map, detecting
/// the layout as the module documentation describes. The error says what shape was seen.
pub(crate) fn tokens_to_feature_map(tokens: &TensorF32, grid: (usize, usize)) -> Result<FeatureMap, String> {
    let (h, w) = grid;
    let patches = h * w;
    let mut map = match *tokens.shape.as_slice() {
        [1, n, channels] if channels > 0 && n >= patches && PREFIX_TOKEN_COUNTS.contains(&(n - patches)) => {
            let skip = (n - patches) * channels;
            FeatureMap::new(w, h, channels, tokens.data[skip..].to_vec())
        }
        [1, channels, fh, fw] if channels > 0 && (fh, fw) == (h, w) => {
            // CHW → HWC.
            let mut data = vec![0.0; patches * channels];
            for (c, plane) in tokens.data.chunks_exact(patches).enumerate() {
                for (p, &value) in plane.iter().enumerate() {
                    data[p * channels + c] = value;
                }
            }
            FeatureMap::new(w, h, channels, data)
        }
        _ => {
            return Err(format!(
                "output shape {:?} is neither [1, {patches} + 0/1/4/5 prefix tokens, C] nor [1, C, {h}, {w}] \
                 for a {h}x{w} patch grid",
                tokens.shape
            ));
        }
    };
    map.normalize();
    Ok(map)
}

impl FeatureExtractor for Dinov2Extractor {
    fn name(&self) -> &str {
        "dinov2-onnx"
    }

    fn channels(&self) -> usize {
        self.channels
    }

    fn extract(&mut self, image: &RgbImage) -> Result<FeatureMap, EngineError> {
        let map = self.run(image)?;
        if map.channels != self.channels {
            return Err(EngineError::Model(format!(
                "DINOv2 model {} returned {} channels, {} at load",
                self.model.path().display(),
                map.channels,
                self.channels
            )));
        }
        Ok(map)
    }
}
