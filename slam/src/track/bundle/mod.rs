//! The bundle-adjustment tracker (docs/DESIGN.md §4.4): every frame is tracked by motion-only BA
//! against the newest keyframes; keyframes join a graph whose 25-keyframe window is optimised
//! by dense BA (poses and per-pixel inverse depths) after each new keyframe; a global BA runs
//! every 20 keyframes and at the end.
//!
//! Flow targets come from an [`UpdateOperator`] (the classical patch aligner by default);
//! keyframes are made when the mean flow to the last keyframe exceeds `keyframe_flow_px`
//! (pixels of the 1/8 grid, as DROID's motion filter measures it) or every
//! `max_frames_between_keyframes` frames, and a candidate that BA finds within
//! `redundant_flow_px` of the previous keyframe is removed again (a forced one too, unless
//! `redundant_forced` is off, or the previous keyframe is `max_keyframe_age` frames old).
//!
//! Non-keyframe poses are kept relative to the keyframe they were tracked against; when BA
//! moves keyframes, the correction of the keyframes before and after a frame is interpolated on
//! SE(3) by timestamp and applied to it, so every frame's pose follows the refined graph
//! without keeping its image.

mod checkpoint;
mod config;
mod depth;
mod learning;
mod motion;
mod prepare;
mod trajectory;
mod weights;
mod window;

use super::tracked::Laps;
pub use super::tracked::{StageTimes, TrackedFrame, TrackingStatus};
pub use config::{BundleConfig, DEFAULT_KEYFRAME_FACTOR_WEIGHT, PhotometricRefinement};
pub use weights::{DEFAULT_TUKEY_SIGMAS, MIN_ROBUST_SIGMA_PX};

use nalgebra::Isometry3;

use self::depth::grid_inverse_depth;
use self::prepare::Prepared;
use self::trajectory::FrameRecord;
use self::window::CandidateOutcome;
use super::dba;
use super::flow::{ClassicalOperator, FlowImage, UpdateOperator};
use super::graph::{FrameGraph, KeyframeNode};
use super::input::{PreparedFrame, Preprocessor};
use super::motion_model::ConstantVelocity;
use super::odometry::DirectOdometry;
use super::uncertainty::TrackUncertainty;
use crate::EngineError;
use crate::features::classical::ClassicalExtractor;
use crate::features::{FeatureExtractor, FeatureMap};
use crate::geom::PinholeCamera;
use crate::geom::se3::renormalized;
use crate::image::{DepthImage, ImageF32, RgbImage};

/// Consecutive frames an occluded view may coast on the constant-velocity prediction
/// ([`TrackUncertaintyConfig::occluded_below`]) before tracking solves again whatever the
/// confidence says: a person who stays in front of the lens must not leave the camera
/// extrapolating for ever (a third of a second at 30 Hz). The next measured frame replaces the
/// coasted poses by the geodesic between it and the last frame measured before them.
///
/// [`TrackUncertaintyConfig::occluded_below`]: super::uncertainty::TrackUncertaintyConfig::occluded_below
const MAX_OCCLUDED_FRAMES: usize = 10;

/// An occlusion ends when the occlusion test's confidence is back above this multiple of
/// [`TrackUncertaintyConfig::occluded_below`].
///
/// [`TrackUncertaintyConfig::occluded_below`]: super::uncertainty::TrackUncertaintyConfig::occluded_below
const OCCLUSION_CLEARS: f32 = 2.5;

/// BA confidences from outside the networks, by frame index (grid resolution, one per grid
/// pixel; `None` for a frame it does not know): ground-truth masks in a benchmark, which bound
/// what any uncertainty estimate can give. A research hook: only in test builds and with the
/// `research` feature (the benchmark programs), never in the server.
#[cfg(any(test, feature = "research"))]
pub type ConfidenceOverride = Box<dyn Fn(usize) -> Option<Vec<f32>> + Send>;

/// Fraction of confident flow targets (both directions above 0.5) below which a measured frame
/// counts as lost: its pose rests on almost nothing of the view. The fraction is small on
/// real and synthetic frames even when tracking is fine (median about 3 %; 0.7 % at the 1st
/// percentile on dynamic_walk, 0.2 % on a semi-real 7-Scenes sequence), so only a near-total
/// loss counts; a failed solve reports 0.
pub const LOST_INLIER_RATIO: f64 = 0.002;

/// The tracker's state for one session.
pub struct BundleTracker {
    config: BundleConfig,
    prep: Preprocessor,
    grid: PinholeCamera,
    graph: FrameGraph,
    operator: Box<dyn UpdateOperator>,
    frames: Vec<FrameRecord>,
    /// `camera_from_world` of the last two frames, for the constant-velocity prediction.
    motion: ConstantVelocity,
    frames_since_keyframe: usize,
    keyframes_since_global: usize,
    monocular: bool,
    /// The dense aligner of the photometric refinement, holding the newest keyframe (RGB-D only).
    refiner: Option<DirectOdometry>,
    /// The keyframe the refiner aligns to (the newest kept keyframe that had depth).
    refiner_keyframe: Option<usize>,
    /// Keyframe features (DINOv2 or the classical descriptor), when configured.
    extractor: Option<Box<dyn FeatureExtractor>>,
    /// MUNet and the TUA, when uncertainty weighting is on.
    uncertainty: Option<TrackUncertainty>,
    /// Confidences that replace the networks' ([`BundleTracker::set_confidence_override`]).
    #[cfg(any(test, feature = "research"))]
    confidence_override: Option<ConfidenceOverride>,
    /// Frames in a row whose view was occluded (coasting stops after [`MAX_OCCLUDED_FRAMES`]).
    occluded_frames: usize,
    /// The previous frame's tracking status.
    last_status: TrackingStatus,
    /// The newest records that coasted on the prediction, re-interpolated by the next measured
    /// frame. Not checkpointed: a session resumed mid-occlusion keeps those predictions.
    coasted_run: usize,
    /// The first frame whose pose may have changed since the host last asked
    /// ([`BundleTracker::take_moved_from`]).
    moved_from: Option<usize>,
    /// The newest frame's patch features when it did not become a keyframe, for a keyframe
    /// of the map alone ([`BundleTracker::take_newest_patch_features`]). Not checkpointed.
    newest_patch_features: Option<FeatureMap>,
}

impl BundleTracker {
    /// A tracker for frames from `camera`; `monocular` ignores depth (scale-free).
    pub fn new(camera: &PinholeCamera, config: BundleConfig, monocular: bool) -> Result<Self, EngineError> {
        let prep = Preprocessor::new(camera, config.input)?;
        let grid = prep.grid_camera();
        let operator = Box::new(ClassicalOperator::new(config.operator));
        let refiner = match (&config.photometric_refinement, monocular) {
            (Some(refinement), false) => Some(DirectOdometry::new(refinement.odometry.clone())?),
            _ => None,
        };
        let uncertainty = config.uncertainty.map(TrackUncertainty::new).transpose()?;
        // Uncertainty needs features; without a configured model the classical descriptor is
        // the documented fallback (`set_feature_extractor` replaces it).
        let extractor: Option<Box<dyn FeatureExtractor>> = match &uncertainty {
            Some(_) => Some(Box::new(ClassicalExtractor::with_defaults())),
            None => None,
        };
        Ok(Self {
            refiner,
            refiner_keyframe: None,
            extractor,
            uncertainty,
            #[cfg(any(test, feature = "research"))]
            confidence_override: None,
            occluded_frames: 0,
            last_status: TrackingStatus::Ok,
            coasted_run: 0,
            moved_from: None,
            newest_patch_features: None,
            config,
            prep,
            grid,
            graph: FrameGraph::default(),
            operator,
            frames: Vec::new(),
            motion: ConstantVelocity::default(),
            frames_since_keyframe: 0,
            keyframes_since_global: 0,
            monocular,
        })
    }

    /// Replaces the update operator (e.g. with a learned one).
    pub fn set_operator(&mut self, operator: Box<dyn UpdateOperator>) {
        self.operator = operator;
    }

    /// Sets the keyframe feature extractor (used by the depth-consistency mask and the tracking
    /// adapter); keyframes made before keep none.
    pub fn set_feature_extractor(&mut self, extractor: Box<dyn FeatureExtractor>) -> Result<(), EngineError> {
        if let Some(uncertainty) = &self.uncertainty
            && extractor.channels() != uncertainty.channels()
        {
            return Err(EngineError::InvalidInput(format!(
                "feature extractor {} gives {} channels; MUNet takes {}",
                extractor.name(),
                extractor.channels(),
                uncertainty.channels()
            )));
        }
        self.extractor = Some(extractor);
        Ok(())
    }

    /// MUNet as the mapper trained it: the TUA adapts it from now on (the tracker's own
    /// bootstrap training stops).
    pub fn set_munet(&mut self, munet: &crate::uncertainty::mlp::Mlp) -> Result<(), EngineError> {
        match &mut self.uncertainty {
            Some(uncertainty) => uncertainty.set_munet(munet),
            None => Ok(()),
        }
    }

    /// Takes BA confidences from `source` instead of the networks' `u_track` (the networks
    /// still train and `u_track` is still reported); `None` returns to the networks. Only an
    /// uncertainty-weighted tracker applies confidences at all.
    #[cfg(any(test, feature = "research"))]
    pub fn set_confidence_override(&mut self, source: Option<ConfidenceOverride>) {
        self.confidence_override = source;
    }

    /// The override's confidences of frame `frame_index`, when one is set and knows the frame.
    #[cfg(any(test, feature = "research"))]
    pub(super) fn external_confidence(&self, frame_index: usize) -> Option<Vec<f32>> {
        self.confidence_override.as_ref().and_then(|source| source(frame_index))
    }

    /// Without the research hook there is never an override.
    #[cfg(not(any(test, feature = "research")))]
    pub(super) fn external_confidence(&self, _frame_index: usize) -> Option<Vec<f32>> {
        None
    }

    /// The MUNet the tracker's adapter currently adapts, when uncertainty is on.
    pub fn munet(&self) -> Option<&crate::uncertainty::mlp::Mlp> {
        self.uncertainty.as_ref().map(TrackUncertainty::munet)
    }

    /// `u_track` (patch resolution) of keyframe `index`, while it is in the window.
    pub fn u_track(&self, index: usize) -> Option<&ImageF32> {
        self.graph.keyframes.get(index).and_then(|k| k.u_track.as_ref())
    }

    /// The camera of frames at the processing size (what the mapper of a BA session maps).
    pub fn processing_camera(&self) -> PinholeCamera {
        self.prep.processing_camera()
    }

    /// A frame's colour and depth at the processing size, for the mapper.
    pub fn prepare_for_map(
        &self,
        color: &RgbImage,
        depth: Option<&DepthImage>,
    ) -> Result<(RgbImage, Option<DepthImage>), EngineError> {
        let depth = if self.monocular { None } else { depth };
        let prepared = self.prep.prepare(color, depth, true)?;
        let color = prepared.color.ok_or_else(|| EngineError::Numerical("prepared frame without colour".into()))?;
        Ok((color, prepared.depth))
    }

    /// The newest frame's patch features (MUNet's input), when features are extracted for
    /// every frame and it did not become a keyframe; taken once.
    pub fn take_newest_patch_features(&mut self) -> Option<FeatureMap> {
        self.newest_patch_features.take()
    }

    /// A frame's depth at the processing size, for the mapper's free-space test; `None` in
    /// monocular mode (the tracker uses no sensor depth there).
    pub fn prepare_depth_for_map(&self, depth: &DepthImage) -> Result<Option<DepthImage>, EngineError> {
        if self.monocular {
            return Ok(None);
        }
        self.prep.prepare_depth(depth).map(Some)
    }

    /// `camera_from_world` of the window's keyframes (those bundle adjustment still moves), or
    /// of every keyframe with `all`.
    pub fn keyframe_poses(&self, all: bool) -> Vec<(u32, Isometry3<f64>)> {
        let start = if all { 0 } else { self.graph.window_start };
        (start..self.graph.len()).map(|k| (k as u32, self.graph.keyframes[k].camera_from_world)).collect()
    }

    /// `camera_from_world` of keyframe `index`, if there is one.
    pub fn keyframe_pose(&self, index: usize) -> Option<Isometry3<f64>> {
        self.graph.keyframes.get(index).map(|k| k.camera_from_world)
    }

    /// Keyframe `index`'s patch features and the TUA's confidence per patch cell, while it is in
    /// the window and features are extracted.
    pub fn keyframe_uncertainty_inputs(&self, index: usize) -> (Option<FeatureMap>, Option<ImageF32>) {
        let Some(keyframe) = self.graph.keyframes.get(index) else { return (None, None) };
        let confidence = match (&self.uncertainty, &keyframe.u_track) {
            (Some(uncertainty), Some(u)) => {
                Some(crate::uncertainty::confidence::confidence_map(u, &uncertainty.config().confidence))
            }
            _ => None,
        };
        (keyframe.patch_features.clone(), confidence)
    }

    /// `(source, target)` keyframes of every relative-pose factor the graph holds.
    pub fn pose_factor_links(&self) -> Vec<(usize, usize)> {
        self.graph.pose_factors.iter().map(|f| (f.source, f.target)).collect()
    }

    /// The camera of the BA grid.
    pub fn grid_camera(&self) -> PinholeCamera {
        self.grid
    }

    /// Keyframes made so far.
    pub fn keyframe_count(&self) -> usize {
        self.graph.len()
    }

    /// Heap bytes held by the graph (images of the window, compact history).
    pub fn graph_bytes(&self) -> usize {
        self.graph.heap_bytes()
    }

    /// Tracks one frame. The caller has validated sizes; `depth` is ignored in monocular mode.
    pub fn track(
        &mut self,
        timestamp_s: f64,
        color: &RgbImage,
        depth: Option<&DepthImage>,
    ) -> Result<TrackedFrame, EngineError> {
        let depth = if self.monocular { None } else { depth };
        let mut laps = Laps::start();
        let mut stages = StageTimes::default();
        self.newest_patch_features = None;
        let first = self.graph.is_empty();
        let with_current = !first && self.wants_frame_uncertainty();
        let Prepared { prepared, image, dense, mut current, uncertainty_ms } =
            self.prepare_frame(color, depth, with_current)?;
        // The uncertainty ran beside the preparation: its own time is its stage, the rest of the
        // section's wall time is the preparation's.
        stages.uncertainty_ms = uncertainty_ms;
        stages.prepare_ms = (laps.lap() - uncertainty_ms).max(0.0);
        if first {
            if let (Some(refiner), Some(pyramid)) = (&mut self.refiner, &dense) {
                refiner.set_keyframe(pyramid);
                self.refiner_keyframe = Some(0);
            }
            let first = self.first_keyframe(timestamp_s, &prepared, image)?;
            stages.keyframe_ms = laps.lap();
            return Ok(TrackedFrame { stages: Some(stages), ..first });
        }
        let predicted = self.motion.predict();
        let target_confidence = current.as_ref().and_then(|c| c.confidence.as_deref());
        let current_depth = match (&self.config.consensus, &prepared.depth) {
            (Some(_), Some(depth)) => Some(grid_inverse_depth(
                depth,
                self.grid.width as usize,
                self.grid.height as usize,
                self.config.max_depth_m,
            )),
            _ => None,
        };
        let (camera_from_world, inlier_ratio, motion_iterations, occluded) =
            self.track_motion(&image, predicted, target_confidence, current_depth.as_deref())?;
        stages.motion_ms = laps.lap();
        let motion::Refined { camera_from_world, camera_from_reference, factor } =
            self.refine(dense.as_ref(), camera_from_world);
        stages.refinement_ms = laps.lap();
        if occluded {
            self.coasted_run += 1;
        } else {
            self.reinterpolate_coasted(timestamp_s, &camera_from_world);
        }
        tracing::debug!(timestamp_s, inlier_ratio, occluded, "motion-only BA");
        let tracking = if occluded || inlier_ratio < LOST_INLIER_RATIO {
            TrackingStatus::Lost
        } else if self.last_status == TrackingStatus::Lost {
            TrackingStatus::Relocalized
        } else {
            TrackingStatus::Ok
        };
        if tracking == TrackingStatus::Lost && self.last_status != TrackingStatus::Lost {
            tracing::warn!(timestamp_s, inlier_ratio, occluded, "tracking lost; the pose is a prediction");
        } else if tracking == TrackingStatus::Relocalized {
            tracing::info!(timestamp_s, inlier_ratio, "tracking recovered");
        }
        self.last_status = tracking;
        let last = self.graph.len() - 1;
        let last_keyframe = &self.graph.keyframes[last];
        let mean_flow_px = dba::mean_flow(
            &self.grid,
            &last_keyframe.camera_from_world,
            &camera_from_world,
            &last_keyframe.inverse_depth,
        )
        .unwrap_or(f64::INFINITY);
        self.frames_since_keyframe += 1;
        let forced = self.frames_since_keyframe >= self.config.max_frames_between_keyframes;
        let mut iterations = motion_iterations;
        let mut keyframe = None;
        let mut u_track = None;
        let mut pose = camera_from_world;
        // An occluded frame's pose is a prediction, not a measurement: no keyframe from it.
        if !occluded && (mean_flow_px > self.config.keyframe_flow_px || forced) {
            let features = current.take().map(|c| c.patch_features);
            let CandidateOutcome { kept, camera_from_world: refined, iterations: local_iterations, u_track: map } =
                self.add_keyframe(timestamp_s, &prepared, image, camera_from_world, forced, features, factor)?;
            iterations += local_iterations;
            pose = refined;
            u_track = map;
            // A forced candidate removed as redundant has done its work (BA, training): the
            // next one waits a whole interval, as after a kept keyframe.
            if forced || kept.is_some() {
                self.frames_since_keyframe = 0;
            }
            if kept.is_some() {
                keyframe = kept;
                if let (Some(refiner), Some(pyramid), Some(index)) = (&mut self.refiner, &dense, kept) {
                    match camera_from_reference {
                        Some(tracked) => refiner.set_keyframe_tracked(pyramid, &tracked),
                        None => refiner.set_keyframe(pyramid),
                    }
                    self.refiner_keyframe = Some(index);
                }
            }
        }
        self.newest_patch_features = current.and_then(|c| c.patch_features);
        stages.keyframe_ms = laps.lap();
        let reference = keyframe.unwrap_or(self.graph.len() - 1);
        let reference_pose = self.graph.keyframes[reference].camera_from_world;
        self.frames.push(FrameRecord {
            timestamp_s,
            reference,
            reference_from_camera: reference_pose * pose.inverse(),
            reference_at_tracking: reference_pose,
            keyframe,
        });
        self.motion.push(pose);
        Ok(TrackedFrame {
            world_from_camera: renormalized(pose.inverse()),
            keyframe,
            reference_keyframe: reference,
            mean_flow_px,
            inlier_ratio,
            iterations,
            u_track,
            tracking,
            stages: Some(stages),
        })
    }

    fn first_keyframe(
        &mut self,
        timestamp_s: f64,
        prepared: &PreparedFrame,
        image: FlowImage,
    ) -> Result<TrackedFrame, EngineError> {
        let (features, patch_features) = self.extract_features(prepared)?;
        let (inverse_depth, depth_prior) = self.initial_depth(prepared, None, &Isometry3::identity());
        self.graph.keyframes.push(KeyframeNode {
            frame_index: self.frames.len(),
            timestamp_s,
            camera_from_world: Isometry3::identity(),
            inverse_depth,
            depth_prior,
            image: Some(image),
            forced: true,
            features,
            patch_features,
            confidence: None,
            u_track: None,
        });
        self.frames.push(FrameRecord {
            timestamp_s,
            reference: 0,
            reference_from_camera: Isometry3::identity(),
            reference_at_tracking: Isometry3::identity(),
            keyframe: Some(0),
        });
        self.motion.restart_at(Isometry3::identity());
        Ok(TrackedFrame::first())
    }

    /// The final optimisation at session close: global BA with, then without, the depth prior.
    pub fn finish(&mut self) -> Result<(), EngineError> {
        let (with, without) = self.config.final_iterations;
        self.refresh_confidences(self.graph.history_start..self.graph.len());
        self.sweep_ba(with, true)?;
        self.sweep_ba(without, !self.config.final_without_prior)?;
        Ok(())
    }
}
