//! The bundle-adjustment tracker (DESIGN §4.4): every frame is tracked by motion-only BA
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

use std::borrow::Cow;

use nalgebra::Isometry3;

use super::consensus::{ConsensusConfig, Correspondence, find_consensus};
use super::consistency::{ConsistencyConfig, PriorView, consistency_mask};
use super::dba::{self, BaConfig, BaProblem, DepthPrior};
use super::flow::{ClassicalOperator, ClassicalOperatorConfig, FlowImage, UpdateOperator};
use super::graph::{FrameGraph, KeyframeNode};
use super::input::{InputConfig, PreparedFrame, Preprocessor};
use super::odometry::{DirectOdometry, OdometryConfig};
use super::uncertainty::{TrackUncertainty, TrackUncertaintyConfig, has_features};
use crate::EngineError;
use crate::features::classical::ClassicalExtractor;
use crate::features::{FeatureExtractor, FeatureMap};
use crate::geom::se3::renormalized;
use crate::geom::{PinholeCamera, se3};
use crate::image::pyramid::{RgbdPyramid, clean_depth};
use crate::image::{DepthImage, ImageF32, RgbImage};
use crate::uncertainty::tua::TuaInputs;

/// The smallest mean confidence an edge is rescaled from (see `apply_confidence`): the code
/// rule's floor is 0.01, so a view whose every pixel is at the floor keeps uniform weights.
const MIN_MEAN_CONFIDENCE: f32 = 0.01;
mod checkpoint;

/// Consecutive frames an occluded view may coast on the constant-velocity prediction
/// ([`TrackUncertaintyConfig::occluded_below`]) before tracking solves again whatever the
/// confidence says: a person who stays in front of the lens must not leave the camera
/// extrapolating for ever (a third of a second at 30 Hz). The next measured frame replaces the
/// coasted poses by the geodesic between it and the last frame measured before them.
const MAX_OCCLUDED_FRAMES: usize = 10;

/// An occlusion ends when the occlusion test's confidence is back above this multiple of
/// [`TrackUncertaintyConfig::occluded_below`].
const OCCLUSION_CLEARS: f32 = 2.5;

/// BA confidences from outside the networks, by frame index (grid resolution, one per grid
/// pixel; `None` for a frame it does not know): ground-truth masks in a benchmark, which bound
/// what any uncertainty estimate can give, or a segmentation model's masks.
pub type ConfidenceOverride = Box<dyn Fn(usize) -> Option<Vec<f32>> + Send>;

/// Motion-only tracking measures flow a second time when its pose correction moves pixels by
/// more than this (grid pixels).
const REMEASURE_PX: f64 = 0.5;

/// Tuning of the tracker; the defaults are the constants of DESIGN §4.4.
#[derive(Debug, Clone)]
pub struct BundleConfig {
    /// Processing size.
    pub input: InputConfig,
    /// Mean flow (grid pixels) to the last keyframe above which a frame becomes a keyframe.
    pub keyframe_flow_px: f64,
    /// A keyframe is forced after this many frames without one.
    pub max_frames_between_keyframes: usize,
    /// A keyframe candidate closer than this (grid pixels, after BA) to the previous one is removed.
    pub redundant_flow_px: f64,
    /// Forced keyframes face the redundancy test too: one that BA finds within
    /// `redundant_flow_px` of the previous keyframe has still run its local BA (and trained the
    /// uncertainty), but is removed again, and the next is forced `max_frames_between_keyframes`
    /// frames later. A camera standing still then keeps the keyframe it has instead of chaining
    /// keyframes with no baseline between them (DESIGN §4.4: any candidate within 3 px is
    /// removed). On (default), with [`Self::max_keyframe_age`] 30, uniform weights: the still
    /// synthetic camera's ATE went from 12.8 to 6.3 mm, dynamic_static_cam's from 17.3 to 8.2,
    /// dynamic_walk's from 30.4 to 13.9 (BENCHMARKS.md, session 6). Off keeps every forced
    /// keyframe, as before.
    pub redundant_forced: bool,
    /// A forced candidate is kept, redundant or not, once the previous keyframe is this many
    /// frames old (0: never): a still camera's reference is renewed as people move in front of
    /// it, and its last two keyframes are tracked against together. Default 30: a still camera
    /// keeping only its first keyframe gave 7.5 mm on the empty room and 9.0 on
    /// dynamic_static_cam, against 6.3 and 8.2 with a keyframe at least every 30 frames.
    pub max_keyframe_age: usize,
    /// Keyframes in the local BA window.
    pub window: usize,
    /// Edges in the window at most.
    pub max_edges: usize,
    /// Keyframes this close in index are always connected (both directions).
    pub edge_radius: usize,
    /// Other window keyframes within this mean flow (grid pixels) are connected too.
    pub proximity_flow_px: f64,
    /// Local BA iterations per new keyframe: before and after the redundancy check.
    pub local_iterations: (u32, u32),
    /// A global BA over all keyframes runs every this many keyframes (0: never).
    pub global_every: usize,
    /// Iterations of the periodic global BA.
    pub global_iterations: u32,
    /// Keyframes a global BA optimises at once, at most: the periodic one takes the newest this
    /// many (the oldest of them holds the gauge, older ones stay put); the final one sweeps the
    /// whole graph in half-overlapping spans of this size. The solver's memory grows with the
    /// keyframes and edges it holds (about 150 KB per edge at the 48×64 grid, plus the dense
    /// 6K × 6K pose system), so this bounds the peak on long sessions. 0: no bound.
    pub global_window: usize,
    /// Keyframes that keep their BA data (grid inverse depth, prior, edges) for global BA; older
    /// ones keep only their pose, so memory stops growing with the session's length. 0: all.
    pub history_keyframes: usize,
    /// Iterations of the final global BA: with the depth prior, then (if `final_without_prior`) without.
    pub final_iterations: (u32, u32),
    /// Drop the depth prior in the second final stage (DESIGN: "depth prior off at the end").
    pub final_without_prior: bool,
    /// Keyframes each frame is tracked against (motion-only BA).
    pub motion_sources: usize,
    /// Motion-only BA iterations per frame.
    pub motion_iterations: u32,
    /// Image pyramid levels for flow measurement.
    pub pyramid_levels: usize,
    /// An edge's flow is measured again when its prediction moved this much (grid pixels).
    pub refresh_px: f32,
    /// Solver settings (damping, prior weight μ, minimum depth).
    pub ba: BaConfig,
    /// The classical update operator's settings.
    pub operator: ClassicalOperatorConfig,
    /// Depth beyond this range (metres) is not used as a prior.
    pub max_depth_m: f32,
    /// Flow targets farther than this (grid pixels) from the current reprojection are
    /// down-weighted (Huber).
    pub huber_px: f32,
    /// Redescending outlier rejection after the Huber stage: a correspondence farther than
    /// this many robust standard deviations (1.4826 × the median distance over the problem's
    /// weighted correspondences, at least [`MIN_ROBUST_SIGMA_PX`]) from the reprojection gets
    /// weight 0, nearer ones Tukey's biweight. Movers that cover a large part of the view are
    /// consistent among themselves, which Huber only down-weights; `None` keeps Huber alone.
    pub tukey_sigmas: Option<f32>,
    /// Motion-only tracking first finds the rigid motion that most of the measured flow agrees
    /// on ([`super::consensus`]; RGB-D only: hypotheses need the current frame's depth), starts
    /// its solve there and drops the correspondences that motion does not explain. `None`
    /// trusts the constant-velocity prediction and the robust stages alone.
    pub consensus: Option<ConsensusConfig>,
    /// Scale of flow confidences in the BA cost relative to the depth prior (DROID's BA kernel
    /// multiplies its confidences by 0.001, which is what makes μ = 0.05 a strong prior).
    pub flow_weight_scale: f32,
    /// RGB-D: after motion-only BA, refine each frame's pose against the newest keyframe by dense
    /// photometric + depth alignment at the processing size (WildGS-SLAM's photometric pose
    /// refinement of non-keyframes). The 1/8-grid flow decides where the frame is; the full
    /// resolution decides the last millimetres.
    pub photometric_refinement: Option<PhotometricRefinement>,
    /// The multi-view depth-consistency mask `M_i` of the depth prior; `None` uses every prior pixel.
    pub consistency: Option<ConsistencyConfig>,
    /// Uncertainty-weighted BA (MUNet + TUA on keyframe features); `None`: uniform weights 1.
    /// Off by default. It lowers the ATE on all four of the project's dynamic sequences in all
    /// 12 runs over three MUNet seeds, and its dynamic mask reaches IoU 0.66–0.72 with classical
    /// features (BENCHMARKS.md, the ablation, session 7), but it costs about 9 ms per frame and
    /// 0.6–1.4 s per keyframe on a 2-core CPU, so it stays opt-in.
    pub uncertainty: Option<TrackUncertaintyConfig>,
}

/// Settings of the dense pose refinement (see [`BundleConfig::photometric_refinement`]).
#[derive(Debug, Clone)]
pub struct PhotometricRefinement {
    /// The dense aligner's tuning (its keyframe policy is not used: keyframes are the graph's).
    pub odometry: OdometryConfig,
    /// The refined pose is kept only if the aligner's inlier ratio is at least this.
    pub min_inlier_ratio: f64,
    /// ... and it moved the motion-only BA pose by less than this (metres); a larger move means
    /// one of the two diverged, and the flow-based estimate is the safer one.
    pub max_correction_m: f64,
    /// ... and by less than this rotation (radians).
    pub max_correction_rad: f64,
}

impl Default for PhotometricRefinement {
    fn default() -> Self {
        Self {
            odometry: OdometryConfig { pyramid_levels: 3, ..OdometryConfig::default() },
            min_inlier_ratio: 0.5,
            max_correction_m: 0.03,
            max_correction_rad: 0.03,
        }
    }
}

impl Default for BundleConfig {
    fn default() -> Self {
        Self {
            input: InputConfig::default(),
            keyframe_flow_px: 3.0,
            max_frames_between_keyframes: 9,
            redundant_flow_px: 3.0,
            redundant_forced: true,
            max_keyframe_age: 30,
            window: 25,
            max_edges: 75,
            edge_radius: 2,
            proximity_flow_px: 16.0,
            local_iterations: (8, 4),
            global_every: 20,
            global_iterations: 2,
            global_window: 100,
            history_keyframes: 200,
            final_iterations: (7, 12),
            final_without_prior: true,
            motion_sources: 2,
            motion_iterations: 6,
            pyramid_levels: 3,
            refresh_px: 0.25,
            ba: BaConfig::default(),
            operator: ClassicalOperatorConfig::default(),
            max_depth_m: 6.0,
            flow_weight_scale: 0.001,
            huber_px: 0.05,
            tukey_sigmas: Some(DEFAULT_TUKEY_SIGMAS),
            consensus: Some(ConsensusConfig::default()),
            photometric_refinement: None,
            consistency: Some(ConsistencyConfig::default()),
            uncertainty: None,
        }
    }
}

/// The occlusion test of motion-only tracking: per edge, the mean confidence of its measured
/// correspondences taken at both ends (the source pixel's own times the current frame's where
/// it lands); the least of them over the edges. One source whose view is mostly hidden is
/// enough: the window's sources are the newest keyframes, which see about the same scene.
#[derive(Debug, Default)]
struct VisibleConfidence {
    least: Option<f32>,
}

impl VisibleConfidence {
    /// Adds one edge's measured pixels (those with a flow weight).
    fn add(&mut self, own: Option<&[f32]>, current: &[f32], targets: &super::flow::FlowTargets, grid: &PinholeCamera) {
        let (width, height) = (grid.width as usize, grid.height as usize);
        let (mut sum, mut count) = (0.0f32, 0usize);
        for (index, (w, p)) in targets.weight.iter().zip(&targets.target_px).enumerate() {
            if w[0] > 0.0 || w[1] > 0.0 {
                sum += own.map_or(1.0, |c| c[index]) * sample_grid(current, width, height, p[0], p[1]);
                count += 1;
            }
        }
        if count > 0 {
            let mean = sum / count as f32;
            self.least = Some(self.least.map_or(mean, |least| least.min(mean)));
        }
    }

    /// The least edge mean; `None` before any measured pixel.
    fn mean(&self) -> Option<f32> {
        self.least
    }
}

/// The current frame's features and BA confidence (both ends weighted).
struct CurrentFrame {
    features: Option<FeatureMap>,
    patch_features: Option<FeatureMap>,
    confidence: Option<Vec<f32>>,
}

/// One tracked frame as the tracker remembers it (small: no image).
#[derive(Debug, Clone)]
struct FrameRecord {
    timestamp_s: f64,
    /// Keyframe the frame was tracked against.
    reference: usize,
    /// Its pose relative to that keyframe at tracking time.
    reference_from_camera: Isometry3<f64>,
    /// The reference keyframe's `camera_from_world` when the frame was tracked.
    reference_at_tracking: Isometry3<f64>,
    /// The keyframe this frame is, if any.
    keyframe: Option<usize>,
}

/// What tracking one frame produced.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleResult {
    /// The frame's pose now.
    pub world_from_camera: Isometry3<f64>,
    /// Index of the keyframe the frame became, if it did.
    pub keyframe: Option<usize>,
    /// Index of the keyframe it was tracked against (or is).
    pub reference_keyframe: usize,
    /// Mean flow to the last keyframe, grid pixels.
    pub mean_flow_px: f64,
    /// Fraction of the reference keyframe's grid pixels with a confident flow target.
    pub inlier_ratio: f64,
    /// BA iterations run for this frame (motion-only plus local BA).
    pub iterations: u32,
    /// The frame's `u_track` (patch resolution) when it was a keyframe candidate that trained
    /// the uncertainty: a new keyframe's, or a removed candidate's (a still camera's map of
    /// people keeps updating though its keyframe does not change). `None` otherwise.
    pub u_track: Option<ImageF32>,
    /// Whether the frame was measured with enough support.
    pub tracking: TrackingStatus,
}

/// Fraction of confident flow targets (both directions above 0.5) below which a measured frame
/// counts as lost: its pose rests on almost nothing of the view. The fraction is small on
/// real and synthetic frames even when tracking is fine (median about 3 %; 0.7 % at the 1st
/// percentile on dynamic_walk, 0.2 % on a semi-real 7-Scenes sequence), so only a near-total
/// loss counts; a failed solve reports 0.
pub const LOST_INLIER_RATIO: f64 = 0.002;

/// Whether a frame's pose is a measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TrackingStatus {
    /// Measured with enough support.
    #[default]
    Ok,
    /// Not measured reliably (too few confident correspondences, the solve failed, or the view
    /// was occluded): the pose is the constant-velocity prediction or a weak estimate.
    Lost,
    /// Measured again after lost frames.
    Relocalized,
}

/// What adding a keyframe candidate did.
struct CandidateOutcome {
    /// The keyframe's index, or `None` when it was removed as redundant.
    kept: Option<usize>,
    /// The frame's pose after local BA.
    camera_from_world: Isometry3<f64>,
    /// Local BA iterations run.
    iterations: u32,
    /// The candidate's newest `u_track`, when the uncertainty trained on it.
    u_track: Option<ImageF32>,
}

/// The tracker's state for one session.
pub struct BundleTracker {
    config: BundleConfig,
    prep: Preprocessor,
    grid: PinholeCamera,
    graph: FrameGraph,
    operator: Box<dyn UpdateOperator>,
    frames: Vec<FrameRecord>,
    /// `camera_from_world` of the last two frames, for the constant-velocity prediction.
    last_poses: [Option<Isometry3<f64>>; 2],
    frames_since_keyframe: usize,
    keyframes_since_global: usize,
    monocular: bool,
    /// The dense aligner of the photometric refinement, holding the newest keyframe (RGB-D only).
    refiner: Option<DirectOdometry>,
    /// Keyframe features (DINOv2 or the classical descriptor), when configured.
    extractor: Option<Box<dyn FeatureExtractor>>,
    /// MUNet and the TUA, when uncertainty weighting is on.
    uncertainty: Option<TrackUncertainty>,
    /// Confidences that replace the networks' ([`BundleTracker::set_confidence_override`]).
    confidence_override: Option<ConfidenceOverride>,
    /// Frames in a row whose view was occluded (coasting stops after [`MAX_OCCLUDED_FRAMES`]).
    occluded_frames: usize,
    /// The previous frame's tracking status.
    last_status: TrackingStatus,
    /// The newest records that coasted on the prediction, re-interpolated by the next measured
    /// frame. Not checkpointed: a session resumed mid-occlusion keeps those predictions.
    coasted_run: usize,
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
            extractor,
            uncertainty,
            confidence_override: None,
            occluded_frames: 0,
            last_status: TrackingStatus::Ok,
            coasted_run: 0,
            config,
            prep,
            grid,
            graph: FrameGraph::default(),
            operator,
            frames: Vec::new(),
            last_poses: [None, None],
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
    pub fn set_confidence_override(&mut self, source: Option<ConfidenceOverride>) {
        self.confidence_override = source;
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

    /// `camera_from_world` of the window's keyframes (those bundle adjustment still moves), or
    /// of every keyframe with `all`.
    pub fn keyframe_poses(&self, all: bool) -> Vec<(u32, Isometry3<f64>)> {
        let start = if all { 0 } else { self.graph.window_start };
        (start..self.graph.len()).map(|k| (k as u32, self.graph.keyframes[k].camera_from_world)).collect()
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
    ) -> Result<BundleResult, EngineError> {
        let depth = if self.monocular { None } else { depth };
        let prepared = self.prep.prepare(color, depth, self.extractor.is_some())?;
        let image = FlowImage::new(&prepared.gray, self.config.pyramid_levels);
        let dense = self.dense_pyramid(&prepared)?;
        if self.graph.is_empty() {
            if let (Some(refiner), Some(pyramid)) = (&mut self.refiner, &dense) {
                refiner.set_keyframe(pyramid);
            }
            return self.first_keyframe(timestamp_s, &prepared, image);
        }
        let predicted = self.predict();
        let current = self.current_frame_uncertainty(&prepared)?;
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
        let (camera_from_world, camera_from_reference) = self.refine(dense.as_ref(), camera_from_world);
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
            let features = current.map(|c| (c.features, c.patch_features));
            let CandidateOutcome { kept, camera_from_world: refined, iterations: local_iterations, u_track: map } =
                self.add_keyframe(timestamp_s, &prepared, image, camera_from_world, forced, features)?;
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
                if let (Some(refiner), Some(pyramid)) = (&mut self.refiner, &dense) {
                    match camera_from_reference {
                        Some(tracked) => refiner.set_keyframe_tracked(pyramid, &tracked),
                        None => refiner.set_keyframe(pyramid),
                    }
                }
            }
        }
        let reference = keyframe.unwrap_or(self.graph.len() - 1);
        let reference_pose = self.graph.keyframes[reference].camera_from_world;
        self.frames.push(FrameRecord {
            timestamp_s,
            reference,
            reference_from_camera: reference_pose * pose.inverse(),
            reference_at_tracking: reference_pose,
            keyframe,
        });
        self.last_poses = [self.last_poses[1], Some(pose)];
        Ok(BundleResult {
            world_from_camera: renormalized(pose.inverse()),
            keyframe,
            reference_keyframe: reference,
            mean_flow_px,
            inlier_ratio,
            iterations,
            u_track,
            tracking,
        })
    }

    /// Replaces the poses of the frames that coasted through an occlusion, extrapolations of
    /// the motion before it, by the geodesic between the last frame measured before the
    /// occlusion and the first one after (`camera_from_world` at `timestamp_s`), by time. No
    /// keyframe was added while coasting, so both ends are in the same world frame.
    fn reinterpolate_coasted(&mut self, timestamp_s: f64, camera_from_world: &Isometry3<f64>) {
        let run = std::mem::take(&mut self.coasted_run);
        if run == 0 {
            return;
        }
        let Some(before) = self.frames.len().checked_sub(run + 1) else { return };
        let world_from = |record: &FrameRecord| record.reference_at_tracking.inverse() * record.reference_from_camera;
        let start = &self.frames[before];
        let (t0, start_pose) = (start.timestamp_s, world_from(start));
        let end_pose = camera_from_world.inverse();
        let span = timestamp_s - t0;
        for record in &mut self.frames[before + 1..] {
            let t = if span > 0.0 { ((record.timestamp_s - t0) / span).clamp(0.0, 1.0) } else { 1.0 };
            let world_from_camera = se3::interpolate(&start_pose, &end_pose, t);
            record.reference_from_camera = record.reference_at_tracking * world_from_camera;
        }
    }

    fn first_keyframe(
        &mut self,
        timestamp_s: f64,
        prepared: &PreparedFrame,
        image: FlowImage,
    ) -> Result<BundleResult, EngineError> {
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
        self.last_poses = [None, Some(Isometry3::identity())];
        Ok(BundleResult {
            world_from_camera: Isometry3::identity(),
            keyframe: Some(0),
            reference_keyframe: 0,
            mean_flow_px: 0.0,
            inlier_ratio: 1.0,
            iterations: 0,
            u_track: None,
            tracking: TrackingStatus::Ok,
        })
    }

    /// A keyframe's features, at the grid and at the extractor's resolution, when an extractor
    /// is set.
    fn extract_features(
        &mut self,
        prepared: &PreparedFrame,
    ) -> Result<(Option<FeatureMap>, Option<FeatureMap>), EngineError> {
        let (Some(extractor), Some(color)) = (&mut self.extractor, &prepared.color) else {
            return Ok((None, None));
        };
        let patch = extractor.extract(color)?;
        let grid = patch.resized(self.grid.width as usize, self.grid.height as usize);
        Ok((Some(grid), Some(patch)))
    }

    /// The current frame's features and BA confidence, when edges are weighted at both ends
    /// ([`TrackUncertaintyConfig::target_confidence`]) or occlusions are detected
    /// ([`TrackUncertaintyConfig::occluded_below`]); the features are kept for the keyframe
    /// the frame may become. A confidence that fails to compute leaves the frame unweighted.
    fn current_frame_uncertainty(&mut self, prepared: &PreparedFrame) -> Result<Option<CurrentFrame>, EngineError> {
        match &self.uncertainty {
            Some(u) if u.config().target_confidence || u.config().occluded_below.is_some() => {}
            _ => return Ok(None),
        }
        let (features, patch_features) = self.extract_features(prepared)?;
        let external = self.confidence_override.as_ref().and_then(|source| source(self.frames.len()));
        let confidence = match (external, &self.uncertainty, &patch_features) {
            (Some(external), _, _) => Some(external),
            (None, Some(uncertainty), Some(patch)) => match uncertainty.u_track_and_confidence(patch, &self.grid) {
                Ok((_, w)) => Some(w),
                Err(error) => {
                    tracing::warn!(%error, "u_track of the current frame failed; its pixels stay unweighted");
                    None
                }
            },
            _ => None,
        };
        Ok(Some(CurrentFrame { features, patch_features, confidence }))
    }

    /// The frame as the dense aligner needs it, when the photometric refinement is on and the
    /// frame has depth.
    fn dense_pyramid(&self, prepared: &PreparedFrame) -> Result<Option<RgbdPyramid>, EngineError> {
        let (Some(refinement), Some(depth), Some(_)) =
            (&self.config.photometric_refinement, &prepared.depth, &self.refiner)
        else {
            return Ok(None);
        };
        let o = &refinement.odometry;
        let depth = clean_depth(depth, o.min_depth_m as f32, o.max_depth_m as f32);
        RgbdPyramid::new(&self.prep.processing_camera(), prepared.gray.clone(), depth, o.pyramid_levels).map(Some)
    }

    /// Dense refinement of a motion-only BA pose against the newest keyframe. Returns the pose to
    /// use and, when the aligner ran, its `camera_from_keyframe` (for the next keyframe's
    /// static-pixel check).
    fn refine(
        &mut self,
        dense: Option<&RgbdPyramid>,
        camera_from_world: Isometry3<f64>,
    ) -> (Isometry3<f64>, Option<Isometry3<f64>>) {
        let (Some(refiner), Some(pyramid), Some(refinement), Some(newest)) =
            (&mut self.refiner, dense, &self.config.photometric_refinement, self.graph.keyframes.last())
        else {
            return (camera_from_world, None);
        };
        let keyframe_pose = newest.camera_from_world;
        let initial = camera_from_world * keyframe_pose.inverse();
        let Ok(tracked) = refiner.track(pyramid, &initial) else {
            return (camera_from_world, None);
        };
        let correction = tracked.camera_from_keyframe * initial.inverse();
        let accepted = tracked.inlier_ratio >= refinement.min_inlier_ratio
            && correction.translation.vector.norm() < refinement.max_correction_m
            && correction.rotation.angle() < refinement.max_correction_rad;
        if accepted {
            (renormalized(tracked.camera_from_keyframe * keyframe_pose), Some(tracked.camera_from_keyframe))
        } else {
            (camera_from_world, Some(initial))
        }
    }

    /// Constant-velocity prediction of the new frame's `camera_from_world`.
    fn predict(&self) -> Isometry3<f64> {
        match self.last_poses {
            [Some(before), Some(last)] => renormalized(last * before.inverse() * last),
            [_, Some(last)] => last,
            _ => Isometry3::identity(),
        }
    }

    /// Grid inverse depth and prior of a new keyframe at `camera_from_world`: from depth where
    /// measured (RGB-D); elsewhere (monocular, or holes) the reference keyframe's inverse depth
    /// moved into the new view, and where that sees nothing, its median.
    fn initial_depth(
        &self,
        prepared: &PreparedFrame,
        reference: Option<&KeyframeNode>,
        camera_from_world: &Isometry3<f64>,
    ) -> (Vec<f32>, Option<DepthPrior>) {
        let (gw, gh) = (self.grid.width as usize, self.grid.height as usize);
        let fallback = reference.and_then(|k| median_positive(&k.inverse_depth)).unwrap_or(1.0);
        let warped = reference
            .map(|k| warp_inverse_depth(&self.grid, &k.camera_from_world, &k.inverse_depth, camera_from_world));
        let guess = |i: usize, fill: f32| warped.as_ref().map_or(fill, |w| if w[i] > 0.0 { w[i] } else { fill });
        let Some(depth) = &prepared.depth else {
            return ((0..gw * gh).map(|i| guess(i, fallback)).collect(), None);
        };
        let prior = grid_inverse_depth(depth, gw, gh, self.config.max_depth_m);
        let fill = median_positive(&prior).unwrap_or(fallback);
        let inverse_depth = prior.iter().enumerate().map(|(i, &d)| if d > 0.0 { d } else { guess(i, fill) }).collect();
        let weight = prior.iter().map(|&d| if d > 0.0 { 1.0 } else { 0.0 }).collect();
        (inverse_depth, Some(DepthPrior { inverse_depth: prior, weight }))
    }

    /// Motion-only BA of the frame against the newest keyframes of the window.
    fn track_motion(
        &mut self,
        image: &FlowImage,
        predicted: Isometry3<f64>,
        current_confidence: Option<&[f32]>,
        current_inverse_depth: Option<&[f32]>,
    ) -> Result<(Isometry3<f64>, f64, u32, bool), EngineError> {
        let newest = self.graph.len();
        let first = newest.saturating_sub(self.config.motion_sources).max(self.graph.window_start);
        let sources: Vec<usize> = (first..newest).filter(|&k| self.graph.keyframes[k].image.is_some()).collect();
        let mut pose = predicted;
        let mut inlier_ratio = 0.0;
        let mut iterations = 0;
        let (both_ends, occluded_below) = match &self.uncertainty {
            Some(u) => (u.config().target_confidence, u.config().occluded_below),
            None => (false, None),
        };
        // Two rounds: the second measures flow from the refined pose, which matters when the
        // prediction was poor (sudden motion).
        for _round in 0..2 {
            let mut edges = Vec::with_capacity(sources.len());
            let mut poses = Vec::with_capacity(sources.len() + 1);
            let mut depths = Vec::with_capacity(sources.len() + 1);
            let mut confident = 0usize;
            let mut total = 0usize;
            let mut visible = VisibleConfidence::default();
            for (local, &k) in sources.iter().enumerate() {
                let keyframe = &self.graph.keyframes[k];
                let Some(source_image) = &keyframe.image else { continue };
                let initial = dba::reproject(&self.grid, &keyframe.camera_from_world, &pose, &keyframe.inverse_depth);
                let targets = self.operator.update(source_image, image, self.grid.width, self.grid.height, &initial);
                confident += targets.weight.iter().filter(|w| w[0] > 0.5 && w[1] > 0.5).count();
                total += targets.weight.len();
                let scale = self.config.flow_weight_scale;
                let mut weight: Vec<[f32; 2]> = targets.weight.iter().map(|w| [w[0] * scale, w[1] * scale]).collect();
                let own = self.own_confidence(k);
                if let (Some(current), true) = (current_confidence, occluded_below.is_some()) {
                    visible.add(own.as_deref(), current, &targets, &self.grid);
                }
                let target = if both_ends { current_confidence } else { None };
                self.apply_confidence(own.as_deref(), target, &targets.target_px, &mut weight);
                edges.push(dba::BaEdge { source: local, target: sources.len(), target_px: targets.target_px, weight });
                poses.push(keyframe.camera_from_world);
                depths.push(keyframe.inverse_depth.clone());
            }
            if edges.is_empty() {
                return Ok((pose, 0.0, iterations, false));
            }
            // The first round's measurement decides: the view is occluded when few of the
            // correspondences the window measures are confident at both ends.
            if let (Some(limit), Some(mean), 0) = (occluded_below, visible.mean(), iterations) {
                // Hysteresis: an occlusion ends only once the view is clearly visible again; a
                // half-hidden frame in the middle of one is measured on the person.
                let threshold = if self.occluded_frames > 0 { (OCCLUSION_CLEARS * limit).min(1.0) } else { limit };
                if mean >= threshold {
                    self.occluded_frames = 0;
                } else if self.occluded_frames < MAX_OCCLUDED_FRAMES {
                    self.occluded_frames += 1;
                    tracing::debug!(mean, frames = self.occluded_frames, "view occluded; keeping the predicted pose");
                    return Ok((pose, 0.0, iterations, true));
                }
                // Occluded for longer than coasting may last: measure what is visible.
            }
            if let (Some(config), Some(current_depth)) = (&self.config.consensus, current_inverse_depth) {
                let correspondences = correspondences(&self.grid, &edges, &poses, &depths, current_depth);
                let candidates = [pose, self.last_poses[1].unwrap_or(pose)];
                let seed = self.frames.len() as u64 ^ (iterations as u64) << 32;
                if let Some(found) = find_consensus(&self.grid, &correspondences, &candidates, config, seed) {
                    pose = found.camera_from_world;
                    let cutoff = (CONSENSUS_MASK_FACTOR * config.threshold_px) as f32;
                    for edge in &mut edges {
                        keep_explained(&self.grid, edge, &poses[edge.source], &depths[edge.source], &pose, cutoff);
                    }
                }
            }
            poses.push(pose);
            depths.push(vec![1.0; self.grid.width as usize * self.grid.height as usize]);
            let fixed = poses.len() - 1;
            let config = BaConfig {
                iterations: self.config.motion_iterations,
                optimize_depths: false,
                min_depth_m: if self.monocular { None } else { self.config.ba.min_depth_m },
                ..self.config.ba.clone()
            };
            let mut problem = BaProblem {
                camera: self.grid,
                camera_from_world: &mut poses,
                inverse_depth: &mut depths,
                depth_prior: &[],
                edges: &edges,
                fixed_poses: fixed,
            };
            // A numerical failure must not fail the frame: keep the prediction and go on.
            let report = match dba::solve(&mut problem, &config) {
                Ok(report) => report,
                Err(error) => {
                    tracing::warn!(%error, "motion-only BA failed; keeping the predicted pose");
                    return Ok((pose, 0.0, iterations, false));
                }
            };
            iterations += report.iterations;
            let robust = reweight_edges(&self.grid, &edges, &poses, &depths, self.config.huber_px, self.tukey_sigmas());
            let mut problem = BaProblem {
                camera: self.grid,
                camera_from_world: &mut poses,
                inverse_depth: &mut depths,
                depth_prior: &[],
                edges: &robust,
                fixed_poses: fixed,
            };
            match dba::solve(&mut problem, &config) {
                Ok(report) => iterations += report.iterations,
                Err(error) => {
                    tracing::warn!(%error, "robust motion-only BA failed; keeping the predicted pose");
                    return Ok((pose, 0.0, iterations, false));
                }
            }
            let refined = renormalized(poses[fixed]);
            // How far the refined pose moves the newest keyframe's pixels from where the flow
            // was measured: the patch aligner converges from about a grid pixel off, so only a
            // larger correction is worth a second measurement.
            let newest = &self.graph.keyframes[newest - 1];
            let moved_px = dba::mean_flow(&self.grid, &pose, &refined, &newest.inverse_depth).unwrap_or(f64::INFINITY);
            pose = refined;
            inlier_ratio = if total == 0 { 0.0 } else { confident as f64 / total as f64 };
            if moved_px < REMEASURE_PX {
                break;
            }
        }
        Ok((pose, inlier_ratio, iterations, false))
    }

    /// Adds a keyframe candidate, connects it, runs local BA and removes it again if it is
    /// redundant.
    fn add_keyframe(
        &mut self,
        timestamp_s: f64,
        prepared: &PreparedFrame,
        image: FlowImage,
        camera_from_world: Isometry3<f64>,
        forced: bool,
        features: Option<(Option<FeatureMap>, Option<FeatureMap>)>,
    ) -> Result<CandidateOutcome, EngineError> {
        let previous = self.graph.len() - 1;
        let (features, patch_features) = match features {
            Some(features) => features,
            None => self.extract_features(prepared)?,
        };
        let (inverse_depth, depth_prior) =
            self.initial_depth(prepared, self.graph.keyframes.last(), &camera_from_world);
        let index = self.graph.len();
        self.graph.keyframes.push(KeyframeNode {
            frame_index: self.frames.len(),
            timestamp_s,
            camera_from_world,
            inverse_depth,
            depth_prior,
            image: Some(image),
            forced,
            features,
            patch_features,
            confidence: None,
            u_track: None,
        });
        self.mask_prior(index);
        self.connect(index);
        let mut iterations = self.local_ba(self.config.local_iterations.0)?;
        let age = self.frames.len() - self.graph.keyframes[previous].frame_index;
        let old = self.config.max_keyframe_age > 0 && age >= self.config.max_keyframe_age;
        if !forced || (self.config.redundant_forced && !old) {
            let prev = &self.graph.keyframes[previous];
            let new = &self.graph.keyframes[index];
            let flow = dba::mean_flow(&self.grid, &prev.camera_from_world, &new.camera_from_world, &prev.inverse_depth)
                .unwrap_or(f64::INFINITY);
            if flow < self.config.redundant_flow_px {
                let removed = self.graph.pop_keyframe();
                let u_track = removed.as_ref().and_then(|k| k.u_track.clone());
                let refined = removed.map_or(camera_from_world, |k| k.camera_from_world);
                return Ok(CandidateOutcome { kept: None, camera_from_world: refined, iterations, u_track });
            }
        }
        iterations += self.local_ba(self.config.local_iterations.1)?;
        self.graph.slide(self.config.window, self.config.max_edges, self.config.edge_radius);
        if self.config.history_keyframes > 0 {
            self.graph.forget_before(self.graph.len().saturating_sub(self.config.history_keyframes));
        }
        self.keyframes_since_global += 1;
        if self.config.global_every > 0 && self.keyframes_since_global >= self.config.global_every {
            self.keyframes_since_global = 0;
            iterations += self.global_ba(self.config.global_iterations, true)?;
        }
        let keyframe = &self.graph.keyframes[index];
        Ok(CandidateOutcome {
            kept: Some(index),
            camera_from_world: keyframe.camera_from_world,
            iterations,
            u_track: keyframe.u_track.clone(),
        })
    }

    /// Multiplies an outgoing edge's weights of keyframe `source` by its BA confidence,
    /// rescaled so that its mean over the edge's measured pixels is 1 (at most
    /// ×1/[`MIN_MEAN_CONFIDENCE`]): the confidence says which pixels to trust, not how much the
    /// whole edge counts. Without the rescaling a view mostly covered by a moving object shrinks
    /// the whole system until the solver's fixed damping freezes the pose; a cap of ×10 did
    /// exactly that when a person filled 96 % of the view (dynamic_crowd: 300 mm → 7.9 mm ATE
    /// with ×100).
    ///
    /// With a `target` confidence (both ends weighted) each pixel's confidence is the product
    /// of its own and the target's, sampled bilinearly where the pixel's flow target lies.
    fn apply_confidence(
        &self,
        own: Option<&[f32]>,
        target: Option<&[f32]>,
        target_px: &[[f32; 2]],
        weight: &mut [[f32; 2]],
    ) {
        let (width, height) = (self.grid.width as usize, self.grid.height as usize);
        let confidence: Cow<'_, [f32]> = match (own, target) {
            (None, None) => return,
            (Some(own), None) => Cow::Borrowed(own),
            (own, Some(target)) => target_px
                .iter()
                .enumerate()
                .map(|(i, p)| own.map_or(1.0, |c| c[i]) * sample_grid(target, width, height, p[0], p[1]))
                .collect(),
        };
        let (sum, count) = weight
            .iter()
            .zip(confidence.iter())
            .filter(|(w, _)| w[0] > 0.0 || w[1] > 0.0)
            .fold((0.0f32, 0usize), |(s, n), (_, c)| (s + c, n + 1));
        if count == 0 {
            return;
        }
        let scale = 1.0 / (sum / count as f32).max(MIN_MEAN_CONFIDENCE);
        for (w, c) in weight.iter_mut().zip(confidence.iter()) {
            let c = c * scale;
            *w = [w[0] * c, w[1] * c];
        }
    }

    /// The redescending stage's cut-off for this session: RGB-D only. A scale-free monocular
    /// session's reprojections are looser while its scale settles, and the cut-off took its
    /// static unit sequence from under 3 cm to 3.1 cm.
    fn tukey_sigmas(&self) -> Option<f32> {
        self.config.tukey_sigmas.filter(|_| !self.monocular)
    }

    /// Keyframe `index`'s BA confidence: the override's for its frame, else the networks'.
    fn own_confidence(&self, index: usize) -> Option<Cow<'_, [f32]>> {
        self.uncertainty.as_ref()?;
        let keyframe = self.graph.keyframes.get(index)?;
        if let Some(external) = self.confidence_override.as_ref().and_then(|source| source(keyframe.frame_index)) {
            return Some(Cow::Owned(external));
        }
        keyframe.confidence.as_deref().map(Cow::Borrowed)
    }

    /// One training call of the uncertainty networks on the window's edges from its newest
    /// keyframes, then fresh `u_track` and confidences for those keyframes. A failure is logged
    /// and leaves the previous confidences: uncertainty must never stop tracking.
    fn train_uncertainty(&mut self) {
        let Some(uncertainty) = &mut self.uncertainty else { return };
        let start = self.graph.window_start;
        let newest = self.graph.len();
        let first_source = newest.saturating_sub(uncertainty.config().train_sources).max(start);
        let keyframes = &self.graph.keyframes;
        // Local numbering over the window keyframes that have features.
        let members: Vec<usize> = (start..newest).filter(|&k| has_features(&keyframes[k])).collect();
        let local = |k: usize| members.binary_search(&k).ok();
        let edges: Vec<(usize, usize)> = self
            .graph
            .active
            .iter()
            .filter(|e| e.edge.source >= first_source)
            .filter_map(|e| Some((local(e.edge.source)?, local(e.edge.target)?)))
            .collect();
        let sources: Vec<usize> = (first_source..newest).filter(|&k| local(k).is_some()).collect();
        if !edges.is_empty() {
            let poses: Vec<Isometry3<f64>> = members.iter().map(|&k| keyframes[k].camera_from_world).collect();
            let depths: Vec<Vec<f32>> = members.iter().map(|&k| keyframes[k].inverse_depth.clone()).collect();
            let patch: Vec<&FeatureMap> =
                members.iter().filter_map(|&k| keyframes[k].patch_features.as_ref()).collect();
            let grid: Vec<&FeatureMap> = members.iter().filter_map(|&k| keyframes[k].features.as_ref()).collect();
            let inputs = TuaInputs {
                grid_camera: &self.grid,
                camera_from_world: &poses,
                inverse_depth: &depths,
                patch_features: &patch,
                grid_features: &grid,
                edges: &edges,
            };
            match uncertainty.train(&inputs) {
                Ok(report) => tracing::debug!(
                    loss = report.tua.loss,
                    bootstrap = report.bootstrap_loss,
                    sources = report.tua.sources,
                    "uncertainty training step"
                ),
                Err(error) => tracing::warn!(%error, "uncertainty training failed; keeping the previous confidences"),
            }
        }
        for k in sources {
            let Some(patch) = &self.graph.keyframes[k].patch_features else { continue };
            match uncertainty.u_track_and_confidence(patch, &self.grid) {
                Ok((u, w)) => {
                    let keyframe = &mut self.graph.keyframes[k];
                    keyframe.u_track = Some(u);
                    keyframe.confidence = Some(w);
                }
                Err(error) => tracing::warn!(%error, "u_track failed"),
            }
        }
    }

    /// Recomputes `u_track` and the BA confidence of keyframes `from..` with the current
    /// networks. A keyframe's confidence is otherwise frozen once it leaves the newest
    /// training sources, at whatever the networks knew then: the first keyframes of a session
    /// were weighted by networks that had seen one or two windows. The final optimisation
    /// refreshes them all, so every keyframe is weighted by the best estimate of what moves.
    fn refresh_confidences(&mut self, from: usize) {
        let Some(uncertainty) = &self.uncertainty else { return };
        for keyframe in &mut self.graph.keyframes[from..] {
            let Some(patch) = &keyframe.patch_features else { continue };
            match uncertainty.u_track_and_confidence(patch, &self.grid) {
                Ok((u, w)) => {
                    keyframe.u_track = Some(u);
                    keyframe.confidence = Some(w);
                }
                Err(error) => tracing::warn!(%error, "u_track failed"),
            }
        }
    }

    /// Applies the depth-consistency mask `M_i` to a new keyframe's prior, against the newest
    /// earlier keyframes that have one.
    fn mask_prior(&mut self, index: usize) {
        let Some(config) = self.config.consistency else { return };
        let Some(prior) = &self.graph.keyframes[index].depth_prior else { return };
        fn view(k: &KeyframeNode, use_features: bool) -> Option<PriorView<'_>> {
            k.depth_prior.as_ref().map(|p| PriorView {
                camera_from_world: &k.camera_from_world,
                prior_inverse_depth: &p.inverse_depth,
                features: k.features.as_ref().filter(|_| use_features),
            })
        }
        let neighbours: Vec<PriorView<'_>> = self.graph.keyframes[..index]
            .iter()
            .rev()
            .filter_map(|k| view(k, config.use_features))
            .take(config.neighbours)
            .collect();
        if neighbours.is_empty() {
            return;
        }
        let keyframe = &self.graph.keyframes[index];
        let own = PriorView {
            camera_from_world: &keyframe.camera_from_world,
            prior_inverse_depth: &prior.inverse_depth,
            features: keyframe.features.as_ref().filter(|_| config.use_features),
        };
        let (keep, stats) = consistency_mask(&self.grid, &own, &neighbours, &config);
        tracing::debug!(keyframe = index, dropped = stats.dropped, of = stats.prior_pixels, "depth-consistency mask");
        if let Some(prior) = &mut self.graph.keyframes[index].depth_prior {
            prior.weight.iter_mut().zip(keep).filter(|(_, k)| !k).for_each(|(w, _)| *w = 0.0);
        }
    }

    /// Edges of a new keyframe: to its `edge_radius` predecessors, and to other window
    /// keyframes it sees with little flow, both directions, measured by the update operator.
    fn connect(&mut self, new: usize) {
        let start = self.graph.window_start;
        let mut partners: Vec<(f64, usize)> = Vec::new();
        for k in start..new {
            if self.graph.keyframes[k].image.is_none() {
                continue;
            }
            if new - k <= self.config.edge_radius {
                partners.push((0.0, k));
                continue;
            }
            let (a, b) = (&self.graph.keyframes[new], &self.graph.keyframes[k]);
            if let Some(flow) = dba::mean_flow(&self.grid, &a.camera_from_world, &b.camera_from_world, &a.inverse_depth)
                && flow < self.config.proximity_flow_px
            {
                partners.push((flow, k));
            }
        }
        partners.sort_by(|a, b| a.0.total_cmp(&b.0));
        let budget = self.config.max_edges / 3;
        for (_, k) in partners.into_iter().take(budget.max(2)) {
            for (source, target) in [(new, k), (k, new)] {
                if !self.graph.has_edge(source, target) {
                    let (initial, targets) = self.measure(source, target);
                    self.graph.add_edge(source, target, targets, initial);
                }
            }
        }
    }

    /// Flow targets of `source → target` from the current estimate.
    fn measure(&mut self, source: usize, target: usize) -> (Vec<[f32; 2]>, super::flow::FlowTargets) {
        let (s, t) = (&self.graph.keyframes[source], &self.graph.keyframes[target]);
        let initial = dba::reproject(&self.grid, &s.camera_from_world, &t.camera_from_world, &s.inverse_depth);
        let mut targets = match (&s.image, &t.image) {
            (Some(si), Some(ti)) => self.operator.update(si, ti, self.grid.width, self.grid.height, &initial),
            _ => super::flow::FlowTargets { target_px: initial.clone(), weight: vec![[0.0; 2]; initial.len()] },
        };
        let scale = self.config.flow_weight_scale;
        for w in &mut targets.weight {
            *w = [w[0] * scale, w[1] * scale];
        }
        (initial, targets)
    }

    /// Re-measures edges whose prediction moved by more than `refresh_px` on average.
    fn refresh_edges(&mut self) {
        for e in 0..self.graph.active.len() {
            let (source, target) = (self.graph.active[e].edge.source, self.graph.active[e].edge.target);
            let (s, t) = (&self.graph.keyframes[source], &self.graph.keyframes[target]);
            let now = dba::reproject(&self.grid, &s.camera_from_world, &t.camera_from_world, &s.inverse_depth);
            let then = &self.graph.active[e].measured_from;
            let (sum, count) = now.iter().zip(then).fold((0.0f32, 0usize), |(sum, n), (a, b)| {
                let d = (a[0] - b[0]).hypot(a[1] - b[1]);
                if d.is_finite() { (sum + d, n + 1) } else { (sum, n) }
            });
            if count > 0 && sum / count as f32 > self.config.refresh_px {
                let (initial, targets) = self.measure(source, target);
                let active = &mut self.graph.active[e];
                active.edge.target_px = targets.target_px;
                active.edge.weight = targets.weight;
                active.measured_from = initial;
            }
        }
    }

    /// Dense BA over the window; the oldest window keyframe holds the gauge.
    fn local_ba(&mut self, iterations: u32) -> Result<u32, EngineError> {
        if iterations == 0 {
            return Ok(0);
        }
        let start = self.graph.window_start;
        let mut done = 0;
        // One uncertainty training step per BA call, on the estimate the call starts from.
        self.train_uncertainty();
        // Flow is re-measured between halves, as DROID re-runs its update operator between BA calls.
        for chunk in [iterations.div_ceil(2), iterations / 2] {
            if chunk == 0 {
                continue;
            }
            self.refresh_edges();
            done += self.solve_range(start, chunk, true, false)?;
        }
        Ok(done)
    }

    /// Periodic global BA: the newest [`BundleConfig::global_window`] keyframes with every kept
    /// edge between them.
    fn global_ba(&mut self, iterations: u32, with_prior: bool) -> Result<u32, EngineError> {
        if iterations == 0 || self.graph.len() < 2 {
            return Ok(0);
        }
        let span = self.global_span();
        let start = self.graph.len().saturating_sub(span).max(self.graph.history_start);
        self.solve_range(start, iterations, with_prior, true)
    }

    /// Final global BA: spans of [`BundleConfig::global_window`] keyframes, oldest first, each
    /// overlapping the previous by half and anchored on its refined keyframes.
    fn sweep_ba(&mut self, iterations: u32, with_prior: bool) -> Result<u32, EngineError> {
        let count = self.graph.len();
        if iterations == 0 || count < 2 {
            return Ok(0);
        }
        let span = self.global_span();
        let mut done = 0;
        let mut start = self.graph.history_start;
        loop {
            let end = (start + span).min(count);
            // Two anchors fix a monocular span's scale to its already-refined predecessor's.
            let fixed = if self.monocular { 2 } else { 1 };
            done += self.solve_slice(start, end, fixed, iterations, with_prior, true)?;
            if end == count {
                return Ok(done);
            }
            start += (span / 2).max(1);
        }
    }

    fn global_span(&self) -> usize {
        if self.config.global_window == 0 { usize::MAX } else { self.config.global_window.max(2) }
    }

    fn solve_range(
        &mut self,
        start: usize,
        iterations: u32,
        with_prior: bool,
        all_edges: bool,
    ) -> Result<u32, EngineError> {
        // Monocular BA has a scale gauge too: hold two poses until the window slides.
        let fixed = if self.monocular && start == 0 { 2 } else { 1 };
        self.solve_slice(start, self.graph.len(), fixed, iterations, with_prior, all_edges)
    }

    /// Dense BA over keyframes `start..end` and the edges between them; the first `fixed` of
    /// them hold the gauge.
    fn solve_slice(
        &mut self,
        start: usize,
        end: usize,
        fixed: usize,
        iterations: u32,
        with_prior: bool,
        all_edges: bool,
    ) -> Result<u32, EngineError> {
        let keyframes = &self.graph.keyframes[start..end];
        if keyframes.len() < 2 {
            return Ok(0);
        }
        let mut poses: Vec<Isometry3<f64>> = keyframes.iter().map(|k| k.camera_from_world).collect();
        let mut depths: Vec<Vec<f32>> = keyframes.iter().map(|k| k.inverse_depth.clone()).collect();
        let priors: Vec<Option<DepthPrior>> = if with_prior {
            keyframes.iter().map(|k| k.depth_prior.clone()).collect()
        } else {
            vec![None; keyframes.len()]
        };
        let source_edges =
            if all_edges { self.graph.all_edges() } else { self.graph.active.iter().map(|e| e.edge.clone()).collect() };
        let edges: Vec<dba::BaEdge> = source_edges
            .into_iter()
            .filter(|e| (start..end).contains(&e.source) && (start..end).contains(&e.target))
            .map(|mut e| {
                e.source -= start;
                e.target -= start;
                e
            })
            .collect();
        let mut edges = reweight_edges(&self.grid, &edges, &poses, &depths, self.config.huber_px, self.tukey_sigmas());
        let both_ends = self.uncertainty.as_ref().is_some_and(|u| u.config().target_confidence_in_ba);
        for edge in &mut edges {
            let own = self.own_confidence(start + edge.source);
            let target = if both_ends { self.own_confidence(start + edge.target) } else { None };
            self.apply_confidence(own.as_deref(), target.as_deref(), &edge.target_px, &mut edge.weight);
        }
        if edges.is_empty() {
            return Ok(0);
        }
        let config = BaConfig {
            iterations,
            min_depth_m: if self.monocular { None } else { self.config.ba.min_depth_m },
            ..self.config.ba.clone()
        };
        let fixed = fixed.clamp(1, poses.len() - 1);
        let mut problem = BaProblem {
            camera: self.grid,
            camera_from_world: &mut poses,
            inverse_depth: &mut depths,
            depth_prior: &priors,
            edges: &edges,
            fixed_poses: fixed,
        };
        // The estimate is written back only after a successful solve, so a failure leaves the
        // graph as it was and tracking goes on.
        let report = match dba::solve(&mut problem, &config) {
            Ok(report) => report,
            Err(error) => {
                tracing::warn!(%error, start, "bundle adjustment failed; keeping the current estimate");
                return Ok(0);
            }
        };
        for ((keyframe, pose), depth) in self.graph.keyframes[start..end].iter_mut().zip(poses).zip(depths) {
            keyframe.camera_from_world = renormalized(pose);
            keyframe.inverse_depth = depth;
        }
        Ok(report.iterations)
    }

    /// The final optimisation at session close: global BA with, then without, the depth prior.
    pub fn finish(&mut self) -> Result<(), EngineError> {
        let (with, without) = self.config.final_iterations;
        self.refresh_confidences(self.graph.history_start);
        self.sweep_ba(with, true)?;
        self.sweep_ba(without, !self.config.final_without_prior)?;
        Ok(())
    }

    /// `world_from_camera` of every frame under the current keyframe estimates: keyframes
    /// directly; other frames through their reference keyframe, with the BA corrections of the
    /// keyframes before and after them interpolated on SE(3) by time.
    pub fn trajectory(&self) -> Vec<(f64, Isometry3<f64>, Option<usize>)> {
        // World-frame correction of keyframe k since `at_tracking`: now · then⁻¹ (world from world).
        let correction = |k: usize, then: &Isometry3<f64>| -> Isometry3<f64> {
            self.graph.keyframes[k].camera_from_world.inverse() * *then
        };
        let mut next_keyframe: Vec<Option<usize>> = vec![None; self.frames.len()];
        let mut upcoming = None;
        for (i, frame) in self.frames.iter().enumerate().rev() {
            next_keyframe[i] = upcoming;
            if frame.keyframe.is_some() {
                upcoming = Some(i);
            }
        }
        self.frames
            .iter()
            .enumerate()
            .map(|(i, frame)| {
                if let Some(k) = frame.keyframe {
                    return (
                        frame.timestamp_s,
                        renormalized(self.graph.keyframes[k].camera_from_world.inverse()),
                        Some(k),
                    );
                }
                let tracked = frame.reference_at_tracking.inverse() * frame.reference_from_camera;
                let before = correction(frame.reference, &frame.reference_at_tracking);
                let corrected = match next_keyframe[i].and_then(|n| self.frames[n].keyframe.map(|k| (n, k))) {
                    Some((n, k)) if k != frame.reference => {
                        let next = &self.frames[n];
                        let after = correction(k, &next.reference_at_tracking);
                        let t0 = self.frames[self.graph.keyframes[frame.reference].frame_index].timestamp_s;
                        let span = next.timestamp_s - t0;
                        let t = if span > 0.0 { ((frame.timestamp_s - t0) / span).clamp(0.0, 1.0) } else { 0.0 };
                        se3::interpolate(&before, &after, t)
                    }
                    _ => before,
                };
                (frame.timestamp_s, renormalized(corrected * tracked), None)
            })
            .collect()
    }
}

/// Huber reweighting of flow targets against the current reprojection: a target more than
/// `threshold_px` (grid pixels) from where the estimate puts the pixel keeps weight
/// `threshold / distance`, so the patch aligner's occasional wrong matches (and pixels that
/// straddle depth edges) cannot pull the solution; DROID's learned confidence plays this role.
fn huber_reweighted(edge: &dba::BaEdge, predicted: &[[f32; 2]], threshold_px: f32) -> dba::BaEdge {
    let weight = edge
        .weight
        .iter()
        .zip(&edge.target_px)
        .zip(predicted)
        .map(|((w, t), p)| {
            let distance = (t[0] - p[0]).hypot(t[1] - p[1]);
            if distance.is_finite() && distance > threshold_px {
                let scale = threshold_px / distance;
                [w[0] * scale, w[1] * scale]
            } else if distance.is_finite() {
                *w
            } else {
                [0.0, 0.0]
            }
        })
        .collect();
    dba::BaEdge { source: edge.source, target: edge.target, target_px: edge.target_px.clone(), weight }
}

/// Bilinear sample of a `width × height` grid of values at grid pixel `(u, v)` (cell centres at
/// integer coordinates), clamped to the border; 0 for a non-finite position.
fn sample_grid(values: &[f32], width: usize, height: usize, u: f32, v: f32) -> f32 {
    if !u.is_finite() || !v.is_finite() || width == 0 || height == 0 {
        return 0.0;
    }
    let u = u.clamp(0.0, (width - 1) as f32);
    let v = v.clamp(0.0, (height - 1) as f32);
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (tx, ty) = (u - x0 as f32, v - y0 as f32);
    let at = |x: usize, y: usize| values[y * width + x];
    (1.0 - ty) * ((1.0 - tx) * at(x0, y0) + tx * at(x1, y0)) + ty * ((1.0 - tx) * at(x0, y1) + tx * at(x1, y1))
}

/// Reweights every edge of a problem against the reprojection under the given estimate: Huber
/// at `threshold_px`, then (with `tukey_sigmas`) Tukey's biweight at that many robust standard
/// deviations of the problem's distances.
fn reweight_edges(
    camera: &PinholeCamera,
    edges: &[dba::BaEdge],
    poses: &[Isometry3<f64>],
    depths: &[Vec<f32>],
    threshold_px: f32,
    tukey_sigmas: Option<f32>,
) -> Vec<dba::BaEdge> {
    let predicted: Vec<Vec<[f32; 2]>> = edges
        .iter()
        .map(|edge| dba::reproject(camera, &poses[edge.source], &poses[edge.target], &depths[edge.source]))
        .collect();
    let mut reweighted: Vec<dba::BaEdge> =
        edges.iter().zip(&predicted).map(|(edge, p)| huber_reweighted(edge, p, threshold_px)).collect();
    let Some(sigmas) = tukey_sigmas else { return reweighted };
    let distance = |t: &[f32; 2], p: &[f32; 2]| (t[0] - p[0]).hypot(t[1] - p[1]);
    let mut distances: Vec<f32> = edges
        .iter()
        .zip(&predicted)
        .flat_map(|(edge, p)| {
            edge.target_px
                .iter()
                .zip(p)
                .zip(&edge.weight)
                .filter(|(_, w)| w[0] > 0.0 || w[1] > 0.0)
                .map(|((t, p), _)| distance(t, p))
        })
        .filter(|d| d.is_finite())
        .collect();
    if distances.is_empty() {
        return reweighted;
    }
    let mid = distances.len() / 2;
    distances.select_nth_unstable_by(mid, f32::total_cmp);
    let sigma = (1.4826 * distances[mid]).max(MIN_ROBUST_SIGMA_PX);
    let cutoff = sigmas * sigma;
    for ((edge, p), out) in edges.iter().zip(&predicted).zip(&mut reweighted) {
        for ((t, p), w) in edge.target_px.iter().zip(p).zip(&mut out.weight) {
            let r = distance(t, p) / cutoff;
            let biweight = if r.is_finite() && r < 1.0 { (1.0 - r * r).powi(2) } else { 0.0 };
            *w = [w[0] * biweight, w[1] * biweight];
        }
    }
    reweighted
}

/// Motion-only tracking keeps a correspondence by Tukey's biweight of its distance to where the
/// consensus motion puts it, cut off at this multiple of the consensus threshold.
const CONSENSUS_MASK_FACTOR: f64 = 2.0;

/// Scales an edge's weights by Tukey's biweight of each pixel's distance to where the motion
/// `target_from_world` puts it (cut off at [`CONSENSUS_MASK_FACTOR`] × the consensus
/// threshold): what that motion does not explain stops counting.
fn keep_explained(
    grid: &PinholeCamera,
    edge: &mut dba::BaEdge,
    source_from_world: &Isometry3<f64>,
    source_inverse_depth: &[f32],
    target_from_world: &Isometry3<f64>,
    cutoff: f32,
) {
    let predicted = dba::reproject(grid, source_from_world, target_from_world, source_inverse_depth);
    for ((w, t), p) in edge.weight.iter_mut().zip(&edge.target_px).zip(&predicted) {
        let r = (t[0] - p[0]).hypot(t[1] - p[1]) / cutoff;
        let keep = if r.is_finite() && r < 1.0 { (1.0 - r * r).powi(2) } else { 0.0 };
        *w = [w[0] * keep, w[1] * keep];
    }
}

/// The consensus search's correspondences of a motion-only problem: every weighted pixel of
/// every source keyframe (`poses[i]`, `depths[i]` of edge source `i`), its point in the world,
/// where its flow lands, and the current frame's point there where its depth is measured
/// (`current_inverse_depth` at grid resolution, nearest cell).
fn correspondences(
    grid: &PinholeCamera,
    edges: &[dba::BaEdge],
    poses: &[Isometry3<f64>],
    depths: &[Vec<f32>],
    current_inverse_depth: &[f32],
) -> Vec<Correspondence> {
    let (width, height) = (grid.width as usize, grid.height as usize);
    let mut out = Vec::new();
    for edge in edges {
        let world_from_source = poses[edge.source].inverse();
        let depth = &depths[edge.source];
        for (index, (t, w)) in edge.target_px.iter().zip(&edge.weight).enumerate() {
            let weight = f64::from(w[0].max(0.0) * w[1].max(0.0)).sqrt();
            let d = depth[index];
            if !(weight > 0.0 && d > 0.0 && t[0].is_finite() && t[1].is_finite()) {
                continue;
            }
            let source = grid.unproject((index % width) as f64, (index / width) as f64, 1.0 / f64::from(d));
            let target_px = [f64::from(t[0]), f64::from(t[1])];
            let (x, y) = (target_px[0].round(), target_px[1].round());
            let target_camera = (x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height)
                .then(|| current_inverse_depth[y as usize * width + x as usize])
                .filter(|&d| d > 0.0)
                .map(|d| grid.unproject(target_px[0], target_px[1], 1.0 / f64::from(d)));
            out.push(Correspondence { world: world_from_source * source, target_px, target_camera, weight });
        }
    }
    out
}

/// The least robust standard deviation of flow residuals, grid pixels: below it the patch
/// aligner's own noise dominates, and a tighter cut-off would reject static pixels.
pub const MIN_ROBUST_SIGMA_PX: f32 = 0.1;

/// [`BundleConfig::tukey_sigmas`]' default, Tukey's 95 %-efficiency constant. With uniform
/// weights it took a semi-real 7-Scenes sequence with two walkers from 18.4 to 6.5 cm (the real
/// static one stays 3.1 cm) and dynamic_walk / dynamic_crowd from 13.9 / 5.9 to 11.9 / 6.8 mm
/// (BENCHMARKS.md, session 8).
pub const DEFAULT_TUKEY_SIGMAS: f32 = 4.685;

/// `source`'s inverse depth seen from `camera_from_world`: each grid pixel lifted, moved and
/// splatted to its nearest cell, the nearest surface winning; 0 where nothing lands.
fn warp_inverse_depth(
    grid: &PinholeCamera,
    source_from_world: &Isometry3<f64>,
    source_inverse_depth: &[f32],
    camera_from_world: &Isometry3<f64>,
) -> Vec<f32> {
    let (width, height) = (grid.width as usize, grid.height as usize);
    let camera_from_source = camera_from_world * source_from_world.inverse();
    let mut out = vec![0.0f32; width * height];
    for v in 0..height {
        for u in 0..width {
            let d = source_inverse_depth[v * width + u];
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let point = camera_from_source * grid.unproject(u as f64, v as f64, 1.0 / f64::from(d));
            let Some(pixel) = grid.project(&point) else { continue };
            let (x, y) = (pixel.x.round(), pixel.y.round());
            if x < 0.0 || y < 0.0 || x >= width as f64 || y >= height as f64 {
                continue;
            }
            let cell = &mut out[y as usize * width + x as usize];
            *cell = cell.max((1.0 / point.z) as f32);
        }
    }
    out
}

fn median_positive(values: &[f32]) -> Option<f32> {
    let mut positive: Vec<f32> = values.iter().copied().filter(|v| *v > 0.0 && v.is_finite()).collect();
    if positive.is_empty() {
        return None;
    }
    let mid = positive.len() / 2;
    positive.select_nth_unstable_by(mid, f32::total_cmp);
    Some(positive[mid])
}

/// Inverse depth on the grid: the median of the valid depths in each 8×8 cell (0 where fewer
/// than a quarter of the cell is measured).
fn grid_inverse_depth(depth: &DepthImage, grid_width: usize, grid_height: usize, max_depth_m: f32) -> Vec<f32> {
    let stride = depth.width as usize / grid_width;
    let mut out = vec![0.0; grid_width * grid_height];
    let mut cell = Vec::with_capacity(stride * stride);
    for gy in 0..grid_height {
        for gx in 0..grid_width {
            cell.clear();
            for y in gy * stride..(gy + 1) * stride {
                for x in gx * stride..(gx + 1) * stride {
                    let d = depth.at(x, y);
                    if d > 0.1 && d < max_depth_m {
                        cell.push(d);
                    }
                }
            }
            if cell.len() * 4 >= stride * stride {
                let mid = cell.len() / 2;
                cell.select_nth_unstable_by(mid, f32::total_cmp);
                out[gy * grid_width + gx] = 1.0 / cell[mid];
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_samples_are_bilinear_and_clamped() {
        // 3 × 2 grid: value = 10·y + x.
        let values = [0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        assert_eq!(sample_grid(&values, 3, 2, 1.0, 1.0), 11.0);
        assert!((sample_grid(&values, 3, 2, 0.5, 0.5) - 5.5).abs() < 1e-6);
        assert!((sample_grid(&values, 3, 2, 1.25, 0.0) - 1.25).abs() < 1e-6);
        // Outside the grid: the border value.
        assert_eq!(sample_grid(&values, 3, 2, 7.0, -3.0), 2.0);
        assert_eq!(sample_grid(&values, 3, 2, f32::NAN, 0.0), 0.0);
    }

    #[test]
    fn visible_confidence_is_the_least_edge_mean_over_both_ends_of_measured_pixels() {
        let grid = PinholeCamera::new(100.0, 100.0, 1.0, 0.5, 2, 1).expect("camera");
        // Both pixels measured, landing on cells 1 and 0 of the current frame.
        let targets =
            super::super::flow::FlowTargets { target_px: vec![[1.0, 0.0], [0.0, 0.0]], weight: vec![[1.0; 2]; 2] };
        let mut visible = VisibleConfidence::default();
        assert_eq!(visible.mean(), None);
        visible.add(Some(&[1.0, 0.5]), &[0.3, 0.1], &targets, &grid);
        // (1.0 · 0.1 + 0.5 · 0.3) / 2
        assert!((visible.mean().expect("measured") - 0.125).abs() < 1e-6);
        // A pixel without a flow weight does not count.
        let unmeasured = super::super::flow::FlowTargets { target_px: vec![[0.0, 0.0]; 2], weight: vec![[0.0; 2]; 2] };
        visible.add(None, &[0.0, 0.0], &unmeasured, &grid);
        assert!((visible.mean().expect("measured") - 0.125).abs() < 1e-6);
        // A better-seen source does not hide the occluded one.
        visible.add(None, &[0.9, 0.9], &targets, &grid);
        assert!((visible.mean().expect("measured") - 0.125).abs() < 1e-6);
    }
}
