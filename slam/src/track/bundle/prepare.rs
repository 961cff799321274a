//! A frame's preparation in two halves that run beside each other: the colour at the
//! processing size and the frame's own uncertainty from it (features, MUNet and the adapter)
//! on a second thread, the intensity, its flow and dense pyramids and the depth on the caller's.
//! Neither half reads what the other writes, so the frame is the same as prepared in sequence.

use super::BundleConfig;
use super::BundleTracker;
use super::learning::{CurrentFrame, frame_uncertainty};
use crate::EngineError;
use crate::image::pyramid::{RgbdPyramid, clean_depth};
use crate::image::{DepthImage, ImageF32, RgbImage};
use crate::track::flow::FlowImage;
use crate::track::input::{PreparedFrame, Preprocessor};

/// What [`BundleTracker::prepare_frame`] gives.
pub(super) struct Prepared {
    pub(super) prepared: PreparedFrame,
    /// The intensity pyramid the flow aligns.
    pub(super) image: FlowImage,
    /// The dense aligner's pyramid, when the refinement is on and the frame has depth.
    pub(super) dense: Option<RgbdPyramid>,
    /// The frame's own features and confidence, when asked for.
    pub(super) current: Option<CurrentFrame>,
    /// The wall time of the frame's own uncertainty (0 when not asked for).
    pub(super) uncertainty_ms: f64,
}

impl BundleTracker {
    /// Prepares a frame (`depth` already `None` in monocular mode); with `with_current`, also
    /// its own uncertainty.
    pub(super) fn prepare_frame(
        &mut self,
        color: &RgbImage,
        depth: Option<&DepthImage>,
        with_current: bool,
    ) -> Result<Prepared, EngineError> {
        let mut external = if with_current { self.external_confidence(self.frames.len()) } else { None };
        // Without an extractor the frame's own uncertainty has no features (only an override).
        let featureless = (with_current && self.extractor.is_none())
            .then(|| CurrentFrame { patch_features: None, confidence: external.take() });
        let rectified = self.prep.rectify(color)?;
        let Self { prep, extractor, uncertainty, grid, config, refiner, .. } = &mut *self;
        let (prep, uncertainty, grid, config, refiner) = (&*prep, &*uncertainty, &*grid, &*config, &*refiner);
        let colour_half = extractor.is_some().then(|| {
            let rectified = &*rectified;
            move || -> Result<(RgbImage, Option<CurrentFrame>, f64), EngineError> {
                let color = prep.color(rectified);
                if !with_current {
                    return Ok((color, None, 0.0));
                }
                let started = std::time::Instant::now();
                let current = frame_uncertainty(extractor, uncertainty.as_ref(), grid, Some(&color), external)?;
                Ok((color, Some(current), started.elapsed().as_secs_f64() * 1e3))
            }
        });
        let (colour_half, gray_half) = crate::parallel::beside(colour_half, || -> Result<_, EngineError> {
            let gray = prep.gray(&rectified);
            let depth = depth.map(|depth| prep.prepare_depth(depth)).transpose()?;
            let image = FlowImage::new(&gray, config.pyramid_levels);
            let dense = match refiner {
                Some(_) => dense_pyramid(config, prep, &gray, depth.as_ref())?,
                None => None,
            };
            Ok((gray, depth, image, dense))
        });
        let (gray, depth, image, dense) = gray_half?;
        let (color, current, uncertainty_ms) = match colour_half.transpose()? {
            Some((color, current, ms)) => (Some(color), current, ms),
            None => (None, featureless, 0.0),
        };
        Ok(Prepared { prepared: PreparedFrame { gray, depth, color }, image, dense, current, uncertainty_ms })
    }
}

/// The frame as the dense aligner needs it, when the photometric refinement is on and the
/// frame has depth.
fn dense_pyramid(
    config: &BundleConfig,
    prep: &Preprocessor,
    gray: &ImageF32,
    depth: Option<&DepthImage>,
) -> Result<Option<RgbdPyramid>, EngineError> {
    let (Some(refinement), Some(depth)) = (&config.photometric_refinement, depth) else {
        return Ok(None);
    };
    let o = &refinement.odometry;
    let depth = clean_depth(depth, o.min_depth_m as f32, o.max_depth_m as f32);
    RgbdPyramid::new(&prep.processing_camera(), gray.clone(), depth, o.pyramid_levels)
        .map(Some)
        .map_err(EngineError::from)
}
