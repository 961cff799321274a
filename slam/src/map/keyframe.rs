//! Keyframes as the mapper receives them ([`KeyframeData`], processing resolution) and as it
//! keeps them ([`MapKeyframe`], mapping resolution, with the trained exposure).
//!
//! Colour is brought to the mapping size by area-weighted resampling per channel
//! ([`resize_f32`]), depth by the nearest sample (depths are never blended across edges). Patch
//! features and the TUA confidence stay at the extractor's patch resolution, where MUNet runs.

use nalgebra::Isometry3;

use super::loss::Exposure;
use super::optim::ExposureAdam;
use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::PinholeCamera;
use crate::image::resize::{resize_depth, resize_f32};
use crate::image::{DepthImage, ImageF32, RgbImage};
use crate::uncertainty::mlp::MUNET_INPUT;

/// One keyframe handed to [`super::Mapper::add_keyframe`], at the processing resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeData {
    /// The tracker's keyframe index; unique within a session, used by
    /// [`super::Mapper::update_poses`] to name it.
    pub index: u32,
    /// Capture time, seconds.
    pub timestamp_s: f64,
    /// The keyframe's pose (world to camera).
    pub camera_from_world: Isometry3<f64>,
    /// Colour at the processing size (the mapper's camera).
    pub color: RgbImage,
    /// Depth in metres at the processing size, 0 where missing: the sensor's (RGB-D) or a
    /// metric prior (monocular). Without it new Gaussians are placed at the rendered depth and
    /// the depth term is off for this keyframe.
    pub depth_m: Option<DepthImage>,
    /// The keyframe's L2-normalised patch features (384 channels) for MUNet; without them the
    /// keyframe has `u = 1` and does not train MUNet.
    pub patch_features: Option<FeatureMap>,
    /// The TUA's BA confidence `w` at patch resolution (the features' size), for MUNet's
    /// adaptive prior; `None` gives `λ = λ0`.
    pub tua_confidence: Option<ImageF32>,
    /// A few frames tracked since the previous keyframe, as free-space evidence
    /// ([`super::free_space`]) applied before this keyframe is mapped; may be empty.
    pub free_space_views: Vec<FreeSpaceView>,
}

/// A tracked frame's depth and pose, handed to the mapper as free-space evidence: what its
/// depth sees through did not stand there when it was taken.
#[derive(Debug, Clone, PartialEq)]
pub struct FreeSpaceView {
    /// The frame's pose (world to camera).
    pub camera_from_world: Isometry3<f64>,
    /// Depth in metres at the processing size (the mapper's camera), 0 where missing.
    pub depth_m: DepthImage,
}

impl FreeSpaceView {
    /// The view's depth at the mapping resolution (0 where missing), after checking its size
    /// against the mapper's `camera` and its pose.
    pub(crate) fn depth_at(&self, camera: &PinholeCamera, mapping: &PinholeCamera) -> Result<Vec<f32>, EngineError> {
        let d = &self.depth_m;
        if d.width != camera.width || d.height != camera.height || d.data.len() != d.width as usize * d.height as usize
        {
            return Err(EngineError::InvalidInput(format!(
                "free-space view depth is {}x{}, the mapper's camera is {}x{}",
                d.width, d.height, camera.width, camera.height
            )));
        }
        check_pose(&self.camera_from_world)?;
        Ok(depth_at_mapping(d, mapping))
    }
}

/// `depth` resized to the mapping camera, 0 where missing or not finite.
fn depth_at_mapping(depth: &DepthImage, mapping: &PinholeCamera) -> Vec<f32> {
    let resized;
    let small = if (depth.width, depth.height) == (mapping.width, mapping.height) {
        depth
    } else {
        resized = resize_depth(depth, mapping.width, mapping.height);
        &resized
    };
    small.data.iter().map(|v| if v.is_finite() && *v > 0.0 { *v } else { 0.0 }).collect()
}

/// A keyframe as the mapper keeps it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct MapKeyframe {
    pub(crate) index: u32,
    pub(crate) timestamp_s: f64,
    pub(crate) camera_from_world: Isometry3<f64>,
    /// Colour at the mapping resolution, interleaved RGB in `[0, 1]`.
    pub(crate) color: Vec<f32>,
    /// Depth at the mapping resolution, metres, 0 where missing.
    pub(crate) depth: Option<Vec<f32>>,
    pub(crate) features: Option<FeatureMap>,
    /// The TUA confidence per patch cell.
    pub(crate) confidence: Option<Vec<f32>>,
    pub(crate) exposure: Exposure,
    pub(crate) exposure_adam: ExposureAdam,
    /// MUNet's `u` per patch cell from the last forward pass on this keyframe, which the render
    /// loss reuses between training steps where [`super::MapperConfig::munet_weights_on_training`]
    /// says so (not checkpointed: a restored keyframe computes it again).
    pub(crate) last_u: Option<Vec<f32>>,
    /// Per mapping pixel: another keyframe sees through its surface ([`super::free_space`]), so
    /// the render loss skips it; empty without depth. Derived from the keyframes' depths and
    /// poses, so not checkpointed: a restored map marks its keyframes again.
    pub(crate) moved: Vec<bool>,
}

fn check_pose(pose: &Isometry3<f64>) -> Result<(), EngineError> {
    let finite = pose.translation.vector.iter().chain(pose.rotation.coords.iter()).all(|v| v.is_finite());
    if finite { Ok(()) } else { Err(EngineError::InvalidInput("keyframe pose is not finite".into())) }
}

impl MapKeyframe {
    /// Validates `data` against the processing camera and brings it to the mapping camera.
    pub(crate) fn from_data(
        data: KeyframeData,
        processing: &PinholeCamera,
        mapping: &PinholeCamera,
    ) -> Result<Self, EngineError> {
        let (w, h) = (processing.width, processing.height);
        if data.color.width != w || data.color.height != h || data.color.data.len() != 3 * (w * h) as usize {
            return Err(EngineError::InvalidInput(format!(
                "keyframe {} colour is {}x{} ({} bytes), the mapper's camera is {w}x{h}",
                data.index,
                data.color.width,
                data.color.height,
                data.color.data.len()
            )));
        }
        check_pose(&data.camera_from_world)?;
        if !data.timestamp_s.is_finite() {
            return Err(EngineError::InvalidInput(format!("keyframe {} timestamp is not finite", data.index)));
        }
        if let Some(d) = &data.depth_m
            && (d.width != w || d.height != h || d.data.len() != (w * h) as usize)
        {
            return Err(EngineError::InvalidInput(format!(
                "keyframe {} depth is {}x{}, the mapper's camera is {w}x{h}",
                data.index, d.width, d.height
            )));
        }
        if let Some(f) = &data.patch_features
            && (f.channels != MUNET_INPUT
                || f.width == 0
                || f.height == 0
                || f.data.len() != f.width * f.height * f.channels)
        {
            return Err(EngineError::InvalidInput(format!(
                "keyframe {} patch features are {}x{}x{}, MUNet takes {MUNET_INPUT} channels",
                data.index, f.width, f.height, f.channels
            )));
        }
        let confidence = match (&data.tua_confidence, &data.patch_features) {
            (None, _) => None,
            (Some(c), Some(f)) if c.width as usize == f.width && c.height as usize == f.height => {
                Some(c.data.iter().map(|v| if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 }).collect())
            }
            (Some(c), _) => {
                return Err(EngineError::InvalidInput(format!(
                    "keyframe {} TUA confidence is {}x{}, it must match the patch features",
                    data.index, c.width, c.height
                )));
            }
        };
        let color = resize_color(&data.color, mapping.width, mapping.height);
        let depth = data.depth_m.as_ref().map(|d| depth_at_mapping(d, mapping));
        Ok(Self {
            index: data.index,
            timestamp_s: data.timestamp_s,
            camera_from_world: data.camera_from_world,
            color,
            depth,
            features: data.patch_features,
            confidence,
            exposure: Exposure::default(),
            exposure_adam: ExposureAdam::default(),
            last_u: None,
            moved: Vec::new(),
        }
        .with_free_space_marks_cleared())
    }
}

impl MapKeyframe {
    /// No pixel marked moved yet: one mark per mapping pixel where there is depth, none without.
    pub(crate) fn with_free_space_marks_cleared(mut self) -> Self {
        self.moved = match &self.depth {
            Some(depth) => vec![false; depth.len()],
            None => Vec::new(),
        };
        self
    }
}

/// `image` resampled to `width × height` as interleaved RGB in `[0, 1]`.
pub(crate) fn resize_color(image: &RgbImage, width: u32, height: u32) -> Vec<f32> {
    let n = (image.width * image.height) as usize;
    let planes: Vec<ImageF32> = (0..3)
        .map(|c| {
            let data = (0..n).map(|p| f32::from(image.data[3 * p + c]) / 255.0).collect();
            let plane = ImageF32 { width: image.width, height: image.height, data };
            if (image.width, image.height) == (width, height) { plane } else { resize_f32(&plane, width, height) }
        })
        .collect();
    let m = (width * height) as usize;
    let mut out = Vec::with_capacity(3 * m);
    for p in 0..m {
        out.extend(planes.iter().map(|plane| plane.data[p]));
    }
    out
}

/// Interleaved RGB in `[0, 1]` (any range; clamped) as an 8-bit image.
pub(crate) fn to_rgb8(rgb: &[f32], width: u32, height: u32) -> RgbImage {
    let data = rgb.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    RgbImage { width, height, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keyframes_are_validated_and_downsampled() {
        let processing = PinholeCamera::new(40.0, 40.0, 15.5, 11.5, 32, 24).unwrap();
        let mapping = processing.scaled(0.5);
        let color = RgbImage { width: 32, height: 24, data: vec![128; 32 * 24 * 3] };
        let depth = DepthImage { width: 32, height: 24, data: vec![2.0; 32 * 24] };
        let data = KeyframeData {
            index: 3,
            timestamp_s: 1.0,
            camera_from_world: Isometry3::identity(),
            color: color.clone(),
            depth_m: Some(depth),
            patch_features: None,
            tua_confidence: None,
            free_space_views: Vec::new(),
        };
        let kf = MapKeyframe::from_data(data.clone(), &processing, &mapping).unwrap();
        assert_eq!(kf.color.len(), 16 * 12 * 3);
        assert!(kf.color.iter().all(|v| (v - 128.0 / 255.0).abs() < 1e-6));
        assert!(kf.depth.as_ref().unwrap().iter().all(|v| *v == 2.0));
        let wrong =
            KeyframeData { color: RgbImage { width: 16, height: 24, data: vec![0; 16 * 24 * 3] }, ..data.clone() };
        assert!(MapKeyframe::from_data(wrong, &processing, &mapping).is_err());
        let features = FeatureMap::zeros(2, 1, 10);
        let wrong = KeyframeData { patch_features: Some(features), ..data.clone() };
        assert!(MapKeyframe::from_data(wrong, &processing, &mapping).is_err());
        let confidence = ImageF32::zeros(2, 2);
        let wrong = KeyframeData {
            patch_features: Some(FeatureMap::zeros(2, 1, MUNET_INPUT)),
            tua_confidence: Some(confidence),
            ..data
        };
        assert!(MapKeyframe::from_data(wrong, &processing, &mapping).is_err());
        assert_eq!(to_rgb8(&[1.5, -0.2, 0.5], 1, 1).data, vec![255, 0, 128]);
    }
}
