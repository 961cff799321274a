//! One session's engine state: decoded frames in, poses out.
//!
//! [`Pipeline`] is the single entry point that the server's session actor and `scout run` call.
//! It validates each frame before touching any state, then tracks it with the configured
//! tracker ([`TrackerKind`]), one of two peers that own their bookkeeping: the dense direct
//! odometry ([`OdometryTracker`], frame to keyframe) or the bundle-adjustment tracker
//! ([`BundleTracker`], keyframe graph + dense BA, RGB-D or monocular), and records a [`FrameResult`] per frame. Memory stays bounded: the odometry keeps
//! one keyframe; the BA tracker keeps its window dense and a compact history; plus a small
//! result per frame.

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::Isometry3;

use crate::EngineError;
use crate::compute::{SharedGate, inline_gate};
use crate::features::dinov2::{Dinov2Config, Dinov2Extractor};
use crate::geom::PinholeCamera;
use crate::gpu::{Rasterizer, RasterizerChoice};
use crate::image::resize::resize_depth;
use crate::image::{DepthImage, ImageF32, RgbImage};
use crate::map::free_space::{DepthView, seen_through_fraction};
use crate::map::worker::{DEFAULT_UNIT_ITERATIONS, MapHandle, MapWorker};
use crate::map::{FreeSpaceView, KeyframeData, Mapper, MapperConfig};
use crate::onnx::OnnxRuntimeConfig;
use crate::onnx::depth::{MetricDepthConfig, MetricDepthModel};
use crate::track::OdometryConfig;
use crate::track::bundle::{BundleConfig, BundleTracker};
use crate::track::odometry_tracker::OdometryTracker;
use crate::track::tracked::TrackedFrame;
pub use crate::track::tracked::{StageTimes, TrackingStatus};

mod checkpoint;
pub use checkpoint::PipelineCheckpoint;

/// Which tracker a pipeline runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TrackerKind {
    /// Dense direct RGB-D odometry, frame to keyframe (needs depth).
    #[default]
    Odometry,
    /// Keyframe graph with dense bundle adjustment (RGB-D, or monocular without depth).
    Bundle,
}

/// Configuration of a [`Pipeline`].
#[derive(Debug, Clone, Default)]
pub struct PipelineConfig {
    /// The tracker to run; monocular input always uses [`TrackerKind::Bundle`].
    pub tracker: TrackerKind,
    /// Ignore depth: scale-free monocular tracking (bundle tracker).
    pub monocular: bool,
    /// The odometry's tuning.
    pub odometry: OdometryConfig,
    /// The bundle-adjustment tracker's tuning.
    pub bundle: BundleConfig,
    /// Learned models over ONNX Runtime; each one absent falls back (see [`ModelPaths`]).
    pub models: ModelPaths,
    /// The 3DGS mapper, when the session maps (`None`: tracking only).
    pub mapping: Option<MappingSettings>,
}

/// How a session maps.
#[derive(Debug, Clone, PartialEq)]
pub struct MappingSettings {
    /// The mapper's tuning; `None` picks the preset for the rasteriser found
    /// ([`MapperConfig::for_backend`]).
    pub config: Option<MapperConfig>,
    /// Keyframes and pose updates queued for the mapping thread, at most.
    pub inbox: usize,
    /// Block the tracker while the inbox is full (offline runs map every keyframe); otherwise a
    /// keyframe that finds it full is left out of the map (live sessions never stall).
    pub wait_for_mapper: bool,
    /// The rasteriser backend.
    pub rasterizer: RasterizerChoice,
    /// Tracked frames after which, without a keyframe of the tracker's, one becomes a keyframe
    /// of the map alone (with MUNet's input); `None`: the map takes the tracker's keyframes only.
    pub map_keyframe_every: Option<usize>,
}

impl Default for MappingSettings {
    fn default() -> Self {
        Self {
            config: None,
            inbox: 16,
            wait_for_mapper: false,
            rasterizer: RasterizerChoice::Auto,
            map_keyframe_every: Some(DEFAULT_MAP_KEYFRAME_EVERY),
        }
    }
}

/// Paths of the optional learned models. Without DINOv2 the BA tracker's uncertainty uses the
/// classical descriptor; without a metric depth model a monocular session is scale-free.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelPaths {
    /// `libonnxruntime.so`; when absent, `ORT_DYLIB_PATH` is used.
    pub onnxruntime_library: Option<PathBuf>,
    /// DINOv2 ViT-S/14 (with registers) exported by `tools/export_dinov2.py`.
    pub dinov2: Option<PathBuf>,
    /// A metric depth network (Metric3D v2 style, `tools/export_metric3d.py`) for monocular sessions.
    pub metric_depth: Option<PathBuf>,
}

/// One decoded input frame.
#[derive(Debug, Clone)]
pub struct InputFrame {
    /// Client sequence number; strictly increasing within a session.
    pub sequence: u64,
    /// Capture time, seconds (any epoch; must be finite).
    pub timestamp_s: f64,
    /// Colour image, the camera's size.
    pub color: RgbImage,
    /// Depth in metres (`0` = missing), the camera's size; required by the RGB-D tracker.
    pub depth: Option<DepthImage>,
}

/// The engine's answer for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameResult {
    /// The frame's sequence number.
    pub sequence: u64,
    /// The frame's timestamp, seconds.
    pub timestamp_s: f64,
    /// Camera-to-world pose; the first frame is the identity.
    pub world_from_camera: Isometry3<f64>,
    /// Whether this frame became a keyframe.
    pub is_keyframe: bool,
    /// Index of the keyframe this frame was tracked against, or its own index if it is one.
    pub keyframe_index: u32,
    /// Residual evaluations the tracker spent (0 for the first frame).
    pub iterations: u32,
    /// Tracking quality: photometric inliers over the keyframe's points (1 for the first frame).
    pub inlier_ratio: f64,
    /// Mean optical flow between the keyframe and this frame, full-resolution pixels.
    pub mean_flow_px: f64,
    /// Wall time spent in [`Pipeline::process`] for this frame, milliseconds.
    pub compute_ms: f64,
    /// `u_track` (patch resolution) of the frame when it was a keyframe candidate and the
    /// tracker computes uncertainty: every keyframe's, and a removed candidate's; not kept in
    /// [`Pipeline::trajectory`].
    pub u_track: Option<ImageF32>,
    /// `u_map` of the keyframe this frame became (patch resolution): the mapper's current MUNet
    /// (trained online from render residuals) on the keyframe's patch features. The mapper runs
    /// on its own thread and has not mapped this keyframe yet, so this is the network as it last
    /// published it. Present only when the session maps with the BA tracker's uncertainty on
    /// (the features the mapper trains MUNet on are extracted only then) and once MUNet has
    /// passed its warm-up (`munet.warmup_steps` training steps, at least one; `None` before);
    /// not kept in [`Pipeline::trajectory`].
    pub u_map: Option<ImageF32>,
    /// Whether the frame was tracked reliably (the BA tracker's judgement; the odometry always
    /// reports [`TrackingStatus::Ok`]). Not checkpointed: restored frames read `Ok`.
    pub tracking: TrackingStatus,
    /// Where the BA tracker's time went ([`StageTimes`]; the rest of `compute_ms` is the
    /// pipeline's own, e.g. handing a keyframe to the mapper). `None` from the odometry; not
    /// kept in [`Pipeline::trajectory`].
    pub stages: Option<StageTimes>,
}

impl FrameResult {
    /// The frame as [`Pipeline::trajectory`] keeps it: without its maps and stage times, which
    /// only the caller of [`Pipeline::process`] sees.
    pub fn trajectory_record(&self) -> Self {
        Self {
            sequence: self.sequence,
            timestamp_s: self.timestamp_s,
            world_from_camera: self.world_from_camera,
            is_keyframe: self.is_keyframe,
            keyframe_index: self.keyframe_index,
            iterations: self.iterations,
            inlier_ratio: self.inlier_ratio,
            mean_flow_px: self.mean_flow_px,
            compute_ms: self.compute_ms,
            u_track: None,
            u_map: None,
            tracking: self.tracking,
            stages: None,
        }
    }

    /// A frame known only by its pose and keyframe link (a journal record, a restored frame):
    /// no tracking statistics, no uncertainty maps.
    pub fn pose_only(
        sequence: u64,
        timestamp_s: f64,
        world_from_camera: Isometry3<f64>,
        is_keyframe: bool,
        keyframe_index: u32,
    ) -> Self {
        Self {
            sequence,
            timestamp_s,
            world_from_camera,
            is_keyframe,
            keyframe_index,
            iterations: 0,
            inlier_ratio: 0.0,
            mean_flow_px: 0.0,
            compute_ms: 0.0,
            u_track: None,
            u_map: None,
            tracking: TrackingStatus::Ok,
            stages: None,
        }
    }

    /// The result of a frame a tracker gave `tracked` for, in `compute_ms`.
    fn tracked(frame: &InputFrame, tracked: TrackedFrame, compute_ms: f64) -> Self {
        Self {
            sequence: frame.sequence,
            timestamp_s: frame.timestamp_s,
            world_from_camera: tracked.world_from_camera,
            is_keyframe: tracked.keyframe.is_some(),
            keyframe_index: tracked.reference_keyframe as u32,
            iterations: tracked.iterations,
            inlier_ratio: tracked.inlier_ratio,
            mean_flow_px: tracked.mean_flow_px,
            compute_ms,
            u_track: tracked.u_track,
            u_map: None,
            tracking: tracked.tracking,
            stages: tracked.stages,
        }
    }
}

impl From<&FrameResult> for crate::io::TrajectoryEntry {
    fn from(result: &FrameResult) -> Self {
        Self { timestamp_s: result.timestamp_s, world_from_camera: result.world_from_camera }
    }
}

/// The session's tracker: one of two peers that each take a validated frame and give its pose.
enum Tracker {
    /// SCOUT-SLAM's bundle-adjustment tracker (RGB-D or monocular).
    Bundle(Box<BundleTracker>),
    /// The dense odometry (the `fast` profile, RGB-D only).
    Odometry(Box<OdometryTracker>),
}

/// One session's tracking state.
pub struct Pipeline {
    camera: PinholeCamera,
    config: PipelineConfig,
    tracker: Tracker,
    keyframe_count: usize,
    trajectory: Vec<FrameResult>,
    /// The metric depth network of a monocular session, when configured.
    depth_model: Option<MetricDepthModel>,
    /// The mapping thread, when the session maps.
    mapper: Option<MapWorker>,
    /// Final refinement iterations at [`Self::finish`].
    final_refine_iterations: usize,
    /// Whether keyframe submission blocks on a full mapper inbox.
    wait_for_mapper: bool,
    /// The mapper's MUNet version last handed to the tracker.
    munet_version: u64,
    /// MUNet training steps the mapper takes before its network gives keyframes a `u_map`.
    munet_warmup_steps: u64,
    /// Frames tracked since the last keyframe for the mapper's free-space test: at most
    /// [`FREE_SPACE_VIEWS`], spread evenly over the interval ([`FreeSpaceViews`]).
    free_space_views: FreeSpaceViews,
    /// Frames tracked since the last keyframe handed to the mapper (the tracker's or the map's).
    frames_since_map_keyframe: usize,
    /// The keyframes of the map alone: index, the tracker keyframe each was tracked against and
    /// its pose relative to it, so they move with it when bundle adjustment moves it.
    map_only_keyframes: Vec<MapOnlyKeyframe>,
    /// The last keyframe handed to the mapper: its pose and its depth at the BA grid's size, to
    /// tell whether anything moved since ([`MAP_KEYFRAME_MIN_SEEN_THROUGH`]).
    last_map_keyframe_depth: Option<(Isometry3<f64>, DepthImage)>,
}

/// The fraction of the map's last keyframe that a frame must see through before it becomes a
/// keyframe of the map alone: only where something moved does the map need more views (on
/// real static frames extra keyframes at tracked, not bundle-adjusted, poses cost 0.5–1.1 dB;
/// BENCHMARKS.md session 20).
const MAP_KEYFRAME_MIN_SEEN_THROUGH: f64 = 0.01;

/// A keyframe of the map alone, tied to the tracker keyframe it was tracked against.
#[derive(Debug, Clone, Copy)]
struct MapOnlyKeyframe {
    index: u32,
    reference: u32,
    camera_from_reference: Isometry3<f64>,
}

/// `poses` (tracker keyframes, camera from world) and, for every keyframe of the map alone
/// whose reference is among them, its pose moved with its reference.
fn with_map_only_poses(
    mut poses: Vec<(u32, Isometry3<f64>)>,
    map_only: &[MapOnlyKeyframe],
) -> Vec<(u32, Isometry3<f64>)> {
    let Some(first) = poses.first().map(|(k, _)| *k) else { return poses };
    let moved: Vec<(u32, Isometry3<f64>)> = map_only
        .iter()
        .filter_map(|m| {
            let (_, reference) =
                poses.get(m.reference.checked_sub(first)? as usize).filter(|(k, _)| *k == m.reference)?;
            Some((m.index, m.camera_from_reference * reference))
        })
        .collect();
    poses.extend(moved);
    poses
}

/// Default [`MappingSettings::map_keyframe_every`]: the map sees behind movers from more
/// places than the tracker needs (measured on big_movers, BENCHMARKS.md session 20).
pub const DEFAULT_MAP_KEYFRAME_EVERY: usize = 8;
/// Keyframes of the map alone are named from here up, by frame index (the tracker's count
/// from 0, so the two never meet).
const MAP_ONLY_KEYFRAME_BASE: u32 = 1 << 31;

/// Tracked frames between two keyframes that go to the mapper as free-space evidence: enough to
/// see behind a person who stood still through the keyframes, a bounded cost per keyframe.
const FREE_SPACE_VIEWS: usize = 6;
/// One frame in this many becomes a free-space view while the interval is short (neighbours
/// see nearly the same free space).
const FREE_SPACE_VIEW_EVERY: usize = 3;

/// The free-space views of one keyframe interval, spread evenly however long it is: one frame
/// every `stride`, and when [`FREE_SPACE_VIEWS`] are held every second one goes and the stride
/// doubles.
#[derive(Debug, Default)]
struct FreeSpaceViews {
    views: Vec<FreeSpaceView>,
    stride: usize,
    frames_since_view: usize,
}

impl FreeSpaceViews {
    /// Whether the next frame is one to keep.
    fn wants_next(&mut self) -> bool {
        self.frames_since_view += 1;
        self.frames_since_view >= self.stride.max(FREE_SPACE_VIEW_EVERY)
    }

    fn push(&mut self, view: FreeSpaceView) {
        self.frames_since_view = 0;
        if self.views.len() >= FREE_SPACE_VIEWS {
            let mut index = 0;
            self.views.retain(|_| {
                index += 1;
                index % 2 == 0
            });
            self.stride = 2 * self.stride.max(FREE_SPACE_VIEW_EVERY);
        }
        self.views.push(view);
    }

    /// The interval's views; the next interval starts afresh.
    fn take(&mut self) -> Vec<FreeSpaceView> {
        std::mem::take(self).views
    }
}

impl Pipeline {
    /// A pipeline for frames from `camera`; validates the camera and the config. Frames of a
    /// camera with lens distortion are undistorted by either tracker. Mapping work runs as it
    /// comes (the inline gate).
    pub fn new(camera: PinholeCamera, config: PipelineConfig) -> Result<Self, EngineError> {
        Self::with_gate(camera, config, inline_gate())
    }

    /// [`Self::new`] whose mapping thread runs each unit of work under a permit of `gate`.
    pub fn with_gate(camera: PinholeCamera, config: PipelineConfig, gate: SharedGate) -> Result<Self, EngineError> {
        Self::with_map(camera, config, gate, None)
    }

    /// [`Self::with_gate`], with the mapper restored from `map_checkpoint` when the session
    /// maps and the file is given (see [`Self::resume`]).
    fn with_map(
        camera: PinholeCamera,
        config: PipelineConfig,
        gate: SharedGate,
        map_checkpoint: Option<&std::path::Path>,
    ) -> Result<Self, EngineError> {
        camera.validate()?;
        // Checked whichever tracker runs: a config is valid or not on its own.
        config.odometry.validate()?;
        let runtime = OnnxRuntimeConfig { library_path: config.models.onnxruntime_library.clone(), intra_threads: 0 };
        let depth_model = match (&config.models.metric_depth, config.monocular) {
            (Some(path), true) => {
                let model = MetricDepthModel::load(&MetricDepthConfig {
                    runtime: runtime.clone(),
                    ..MetricDepthConfig::metric3d(path)
                })?;
                tracing::info!(path = %path.display(), "monocular depth prior: metric depth network");
                Some(model)
            }
            (None, true) => {
                tracing::info!(
                    "monocular depth prior: none (no metric_depth model configured); scale-free, evaluate with Sim(3)"
                );
                None
            }
            _ => None,
        };
        let tracker = if config.tracker == TrackerKind::Bundle || config.monocular {
            // With a depth network the tracker gets metric depth priors: it runs as RGB-D.
            let scale_free = config.monocular && depth_model.is_none();
            let mut bundle_config = config.bundle.clone();
            if let Some(consistency) = bundle_config.consistency.as_mut() {
                // Semantic features tell surfaces apart; the classical descriptor does not.
                consistency.use_features = config.models.dinov2.is_some();
            }
            let mut bundle = BundleTracker::new(&camera, bundle_config, scale_free)?;
            if config.bundle.uncertainty.is_some() {
                match &config.models.dinov2 {
                    Some(path) => {
                        let extractor = Dinov2Extractor::load(&Dinov2Config {
                            runtime: runtime.clone(),
                            ..Dinov2Config::new(path)
                        })?;
                        bundle.set_feature_extractor(Box::new(extractor))?;
                        tracing::info!(path = %path.display(), "keyframe features: DINOv2 over ONNX Runtime");
                    }
                    None => tracing::info!("keyframe features: classical descriptor (no DINOv2 model configured)"),
                }
            }
            Tracker::Bundle(Box::new(bundle))
        } else {
            Tracker::Odometry(Box::new(OdometryTracker::new(&camera, config.odometry.clone())?))
        };
        let (mut mapper, mut final_refine_iterations, mut wait_for_mapper, mut munet_warmup_steps) =
            (None, 0, false, 0);
        if let Some(settings) = &config.mapping {
            let rasterizer = Rasterizer::from_choice(settings.rasterizer)?;
            let map_config = settings.config.clone().unwrap_or_else(|| MapperConfig::for_backend(&rasterizer));
            final_refine_iterations = map_config.final_refine_iterations;
            munet_warmup_steps = map_config.munet.warmup_steps;
            wait_for_mapper = settings.wait_for_mapper;
            let map_camera = match &tracker {
                Tracker::Bundle(bundle) => bundle.processing_camera(),
                Tracker::Odometry(odometry) => odometry.tracking_camera(),
            };
            // Undistorted either way: the odometry's keyframes are rectified like the BA's.
            let map_camera = PinholeCamera { distortion: None, ..map_camera };
            let map = match map_checkpoint {
                Some(path) => {
                    let map = Mapper::load_checkpoint(path, map_config, rasterizer)?;
                    let saved = map.camera();
                    if (saved.width, saved.height) != (map_camera.width, map_camera.height) {
                        return Err(EngineError::Dataset(format!(
                            "{}: the map was made at {}x{}, this session maps at {}x{}",
                            path.display(),
                            saved.width,
                            saved.height,
                            map_camera.width,
                            map_camera.height
                        )));
                    }
                    map
                }
                None => Mapper::new(map_camera, map_config, rasterizer)?,
            };
            mapper = Some(MapWorker::spawn_gated(map, settings.inbox, gate, DEFAULT_UNIT_ITERATIONS)?);
        }
        Ok(Self {
            camera,
            config,
            tracker,
            keyframe_count: 0,
            trajectory: Vec::new(),
            depth_model,
            mapper,
            final_refine_iterations,
            wait_for_mapper,
            munet_version: 0,
            munet_warmup_steps,
            free_space_views: FreeSpaceViews::default(),
            frames_since_map_keyframe: 0,
            map_only_keyframes: Vec::new(),
            last_map_keyframe_depth: None,
        })
    }

    /// The camera frames must match.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The configuration this pipeline runs with.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Validates the frame (colour and depth sizes equal the camera's, depth present, sequence
    /// strictly greater than the last one, finite timestamp) BEFORE touching state, so a bad frame
    /// never corrupts the session; then tracks it.
    pub fn process(&mut self, frame: InputFrame) -> Result<FrameResult, EngineError> {
        match self.tracker {
            Tracker::Bundle(_) => self.process_bundle(frame),
            Tracker::Odometry(_) => self.process_odometry(frame),
        }
    }

    fn process_odometry(&mut self, frame: InputFrame) -> Result<FrameResult, EngineError> {
        let depth = self
            .validate(&frame)?
            .ok_or_else(|| EngineError::InvalidInput("frame has no depth; the RGB-D tracker needs it".into()))?;
        let started = Instant::now();
        let Tracker::Odometry(odometry) = &mut self.tracker else {
            return Err(EngineError::InvalidInput("the session's tracker is not the odometry".into()));
        };
        let (tracked, keyframe_images) = odometry.track(&frame.color, depth, self.mapper.is_some())?;
        self.keyframe_count = odometry.keyframe_count();
        if let Some((color, depth_m)) = keyframe_images {
            let data = KeyframeData {
                index: tracked.reference_keyframe as u32,
                timestamp_s: frame.timestamp_s,
                camera_from_world: tracked.world_from_camera.inverse(),
                color,
                depth_m: Some(depth_m),
                patch_features: None,
                tua_confidence: None,
                free_space_views: Vec::new(),
            };
            self.submit_keyframe(data)?;
        }
        let result = FrameResult::tracked(&frame, tracked, started.elapsed().as_secs_f64() * 1e3);
        tracing::debug!(
            sequence = result.sequence,
            keyframe = result.is_keyframe,
            iterations = result.iterations,
            inlier_ratio = result.inlier_ratio,
            mean_flow_px = result.mean_flow_px,
            compute_ms = result.compute_ms,
            "tracked frame"
        );
        self.trajectory.push(result.trajectory_record());
        Ok(result)
    }

    fn process_bundle(&mut self, frame: InputFrame) -> Result<FrameResult, EngineError> {
        let depth = self.validate(&frame)?;
        let started = Instant::now();
        let Tracker::Bundle(bundle) = &mut self.tracker else {
            return Err(EngineError::InvalidInput("the session's tracker is not the BA tracker".into()));
        };
        let predicted;
        // A monocular session with a depth network ignores any sensor depth and uses the network's.
        let depth = match &mut self.depth_model {
            Some(model) => {
                predicted = model.predict(&frame.color, self.camera.fx)?;
                Some(&predicted)
            }
            None => depth,
        };
        let tracked = bundle.track(frame.timestamp_s, &frame.color, depth)?;
        self.keyframe_count = bundle.keyframe_count();
        let mut keyframe_data = None;
        let mut map_only_keyframe = None;
        if let (Some(k), Some(_)) = (tracked.keyframe, &self.mapper) {
            let (color, depth_m) = bundle.prepare_for_map(&frame.color, depth)?;
            let (patch_features, tua_confidence) = bundle.keyframe_uncertainty_inputs(k);
            keyframe_data = Some(KeyframeData {
                index: k as u32,
                timestamp_s: frame.timestamp_s,
                camera_from_world: tracked.world_from_camera.inverse(),
                color,
                depth_m,
                patch_features,
                tua_confidence,
                free_space_views: self.free_space_views.take(),
            });
            self.frames_since_map_keyframe = 0;
        } else if let (Some(_), TrackingStatus::Ok) = (&self.mapper, tracked.tracking) {
            self.frames_since_map_keyframe += 1;
            let every = self.config.mapping.as_ref().and_then(|m| m.map_keyframe_every);
            let features = every
                .is_some_and(|every| self.frames_since_map_keyframe >= every.max(1))
                .then(|| bundle.take_newest_patch_features())
                .flatten();
            let camera_from_world = tracked.world_from_camera.inverse();
            let movers_seen = match (features.is_some(), depth, &self.last_map_keyframe_depth) {
                (true, Some(depth), Some((keyframe_pose, keyframe_depth))) => {
                    match bundle.prepare_depth_for_map(depth)? {
                        Some(frame_depth) => {
                            let grid = bundle.grid_camera();
                            let frame_depth = resize_depth(&frame_depth, grid.width, grid.height);
                            let fraction = seen_through_fraction(
                                &grid,
                                DepthView { camera_from_world: keyframe_pose, depth_m: &keyframe_depth.data },
                                DepthView { camera_from_world: &camera_from_world, depth_m: &frame_depth.data },
                            );
                            tracing::debug!(fraction, "free space since the map's last keyframe");
                            fraction >= MAP_KEYFRAME_MIN_SEEN_THROUGH
                        }
                        None => false,
                    }
                }
                _ => false,
            };
            if features.is_some() && !movers_seen {
                // Nothing moved: look again a few frames on.
                self.frames_since_map_keyframe = self.frames_since_map_keyframe.saturating_sub(FREE_SPACE_VIEW_EVERY);
            }
            if let Some(features) = features.filter(|_| movers_seen) {
                // A keyframe of the map alone, with MUNet's input so its movers are weighted
                // down like the tracker's keyframes'; the tracker's bundle adjustment never moves it.
                let (color, depth_m) = bundle.prepare_for_map(&frame.color, depth)?;
                let frame_index = u32::try_from(self.trajectory.len()).unwrap_or(u32::MAX) & !MAP_ONLY_KEYFRAME_BASE;
                let index = MAP_ONLY_KEYFRAME_BASE | frame_index;
                let reference = tracked.reference_keyframe;
                if let Some(reference_pose) = bundle.keyframe_pose(reference) {
                    self.map_only_keyframes.push(MapOnlyKeyframe {
                        index,
                        reference: reference as u32,
                        camera_from_reference: camera_from_world * reference_pose.inverse(),
                    });
                }
                map_only_keyframe = Some(KeyframeData {
                    index,
                    timestamp_s: frame.timestamp_s,
                    camera_from_world,
                    color,
                    depth_m,
                    patch_features: Some(features),
                    tua_confidence: None,
                    free_space_views: self.free_space_views.take(),
                });
                self.frames_since_map_keyframe = 0;
            } else if let Some(depth) = depth
                && self.free_space_views.wants_next()
                && let Some(depth_m) = bundle.prepare_depth_for_map(depth)?
            {
                self.free_space_views.push(FreeSpaceView { camera_from_world, depth_m });
            }
        }
        let window_poses = keyframe_data.is_some().then(|| bundle.keyframe_poses(false));
        // The pose as the trajectory computes it, to the last bit, so an update and a later
        // GetTrajectory agree exactly.
        let newest_pose = bundle.newest_pose();
        let mut result = FrameResult::tracked(&frame, tracked, started.elapsed().as_secs_f64() * 1e3);
        if let Some(pose) = newest_pose {
            result.world_from_camera = pose;
        }
        if let Some(data) = keyframe_data {
            result.u_map = self.u_map(&data);
            // BA moved the window: the mapper deforms their Gaussians first, then maps the new one.
            if let (Some(handle), Some(poses)) = (self.map_handle(), window_poses) {
                let poses = poses.into_iter().filter(|(k, _)| *k != data.index).collect();
                handle.update_poses(with_map_only_poses(poses, &self.map_only_keyframes));
            }
            self.submit_keyframe(data)?;
            self.share_munet()?;
        }
        if let Some(data) = map_only_keyframe {
            self.submit_keyframe(data)?;
        }
        self.trajectory.push(result.trajectory_record());
        Ok(result)
    }

    /// A new keyframe's `u_map`: the mapper's current MUNet on its patch features, once MUNet
    /// has passed its warm-up; `None` without features or before. A network that cannot run on
    /// the features (never, as the mapper validates their channels) is logged and skipped.
    fn u_map(&self, data: &KeyframeData) -> Option<ImageF32> {
        let features = data.patch_features.as_ref()?;
        let status = self.map_handle()?.status();
        let munet = status.munet?;
        if status.stats.munet_steps < self.munet_warmup_steps.max(1) {
            return None;
        }
        match munet.predict(features) {
            Ok(u) => Some(u),
            Err(error) => {
                tracing::warn!(%error, keyframe = data.index, "u_map could not be computed");
                None
            }
        }
    }

    /// Runs the final optimisation: the BA tracker's final global BA, then (when mapping) the
    /// map follows the final poses and runs its final refinement. Call once when the session
    /// ends; later frames are still accepted.
    pub fn finish(&mut self) -> Result<(), EngineError> {
        self.finish_tracking()?;
        if let Some(handle) = self.map_handle() {
            handle.refine(self.final_refine_iterations)?;
        }
        Ok(())
    }

    /// The first half of [`Self::finish`]: the tracker's final optimisation, and the map told
    /// the final poses. The second half is [`MapHandle::refine`] with
    /// [`Self::final_refine_iterations`], which a host with a compute gate must wait for outside
    /// its own jobs (the refinement's units need permits of their own).
    pub fn finish_tracking(&mut self) -> Result<(), EngineError> {
        if let Tracker::Bundle(bundle) = &mut self.tracker {
            bundle.finish()?;
        }
        if let (Some(handle), Some(bundle)) = (self.map_handle(), self.bundle()) {
            handle.update_poses(with_map_only_poses(bundle.keyframe_poses(true), &self.map_only_keyframes));
        }
        Ok(())
    }

    /// Iterations of the map's final refinement at close.
    pub fn final_refine_iterations(&self) -> usize {
        self.final_refine_iterations
    }

    /// The mapping thread's handle (renders, export, status), when the session maps.
    pub fn map_handle(&self) -> Option<MapHandle> {
        self.mapper.as_ref().and_then(MapWorker::handle)
    }

    fn submit_keyframe(&mut self, data: KeyframeData) -> Result<(), EngineError> {
        if let (Some(depth), Some(bundle)) = (&data.depth_m, self.bundle()) {
            let grid = bundle.grid_camera();
            self.last_map_keyframe_depth = Some((data.camera_from_world, resize_depth(depth, grid.width, grid.height)));
        }
        if let Some(handle) = self.map_handle() {
            handle.submit_keyframe(data, self.wait_for_mapper)?;
        }
        Ok(())
    }

    /// Hands the tracker's adapter the MUNet the mapper trained (when it trained a newer one).
    fn share_munet(&mut self) -> Result<(), EngineError> {
        let handle = self.map_handle();
        let (Some(handle), Tracker::Bundle(bundle)) = (handle, &mut self.tracker) else { return Ok(()) };
        let status = handle.status();
        if let Some(munet) = status.munet
            && status.version != self.munet_version
            && status.stats.iterations > 0
        {
            self.munet_version = status.version;
            bundle.set_munet(&munet)?;
        }
        Ok(())
    }

    /// Every processed frame, in order, with its current best pose (the BA tracker refines poses
    /// of earlier frames as its keyframes move).
    pub fn trajectory(&self) -> Vec<FrameResult> {
        self.trajectory_from(0)
    }

    /// [`Self::trajectory`] of frames `first..` only (empty past the end).
    pub fn trajectory_from(&self, first: usize) -> Vec<FrameResult> {
        let first = first.min(self.trajectory.len());
        let Some(bundle) = self.bundle() else {
            return self.trajectory[first..].to_vec();
        };
        self.trajectory[first..]
            .iter()
            .zip(bundle.trajectory_from(first))
            .map(|(result, (_, world_from_camera, keyframe))| FrameResult {
                world_from_camera,
                is_keyframe: keyframe.is_some(),
                ..result.clone()
            })
            .collect()
    }

    /// The first frame whose pose changed since the last call (the BA tracker moves earlier
    /// poses when it refines its keyframes), `None` when frames were only added: a host that
    /// mirrors the trajectory replaces [`Self::trajectory_from`] that frame on, and otherwise
    /// appends the new frames.
    pub fn take_moved_from(&mut self) -> Option<usize> {
        match &mut self.tracker {
            Tracker::Bundle(bundle) => bundle.take_moved_from(),
            Tracker::Odometry(_) => None,
        }
    }

    /// Number of frames processed successfully.
    pub fn frames_tracked(&self) -> u64 {
        self.trajectory.len() as u64
    }

    /// Number of keyframes made so far (the first frame is one).
    pub fn keyframe_count(&self) -> usize {
        self.keyframe_count
    }

    /// Sequence number of the last processed frame.
    pub fn last_sequence(&self) -> Option<u64> {
        self.trajectory.last().map(|r| r.sequence)
    }

    /// Checks a frame against the camera and the session; returns its depth (`None` for a
    /// monocular pipeline, which ignores depth).
    fn validate<'a>(&self, frame: &'a InputFrame) -> Result<Option<&'a DepthImage>, EngineError> {
        if let Some(last) = self.last_sequence()
            && frame.sequence <= last
        {
            return Err(EngineError::InvalidInput(format!(
                "sequence {} is not after the last sequence {last}",
                frame.sequence
            )));
        }
        if !frame.timestamp_s.is_finite() {
            return Err(EngineError::InvalidInput(format!("timestamp {} is not finite", frame.timestamp_s)));
        }
        let (w, h) = (self.camera.width, self.camera.height);
        let pixels = w as usize * h as usize;
        let color = &frame.color;
        if color.width != w || color.height != h || color.data.len() != pixels * 3 {
            return Err(EngineError::InvalidInput(format!(
                "colour is {}x{} ({} bytes), expected {w}x{h} ({} bytes)",
                color.width,
                color.height,
                color.data.len(),
                pixels * 3
            )));
        }
        if self.config.monocular {
            return Ok(None);
        }
        let depth = frame
            .depth
            .as_ref()
            .ok_or_else(|| EngineError::InvalidInput("frame has no depth; the RGB-D tracker needs it".into()))?;
        if depth.width != w || depth.height != h || depth.data.len() != pixels {
            return Err(EngineError::InvalidInput(format!(
                "depth is {}x{} ({} values), expected {w}x{h}",
                depth.width,
                depth.height,
                depth.data.len()
            )));
        }
        Ok(Some(depth))
    }

    /// The BA tracker, when the session runs it.
    fn bundle(&self) -> Option<&BundleTracker> {
        match &self.tracker {
            Tracker::Bundle(bundle) => Some(bundle),
            Tracker::Odometry(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::test_scene::{Scene, pose, pose_error, small_camera};
    use std::path::Path;

    fn frame(sequence: u64, world_from_camera: &Isometry3<f64>) -> Result<InputFrame, EngineError> {
        let (color, depth) = Scene::room().render(&small_camera()?, world_from_camera);
        Ok(InputFrame { sequence, timestamp_s: sequence as f64 / 30.0, color, depth: Some(depth) })
    }

    /// However long the interval, at most [`FREE_SPACE_VIEWS`] views, spread over it.
    #[test]
    fn free_space_views_spread_over_the_interval() -> Result<(), EngineError> {
        let mut views = FreeSpaceViews::default();
        let mut kept_frames = Vec::new();
        for frame in 0..200 {
            if views.wants_next() {
                let camera_from_world = Isometry3::translation(f64::from(frame), 0.0, 0.0);
                views.push(FreeSpaceView { camera_from_world, depth_m: DepthImage::zeros(1, 1) });
                kept_frames.push(frame);
            }
        }
        assert_eq!(kept_frames[..3], [2, 5, 8], "every third frame at first");
        let held: Vec<f64> = views.take().iter().map(|v| v.camera_from_world.translation.x).collect();
        assert!(held.len() <= FREE_SPACE_VIEWS && held.len() >= FREE_SPACE_VIEWS / 2, "{held:?}");
        assert!(held[0] < 60.0 && held[held.len() - 1] > 150.0, "spread over the interval: {held:?}");
        assert!(views.take().is_empty() && !views.wants_next(), "taken views start afresh");
        Ok(())
    }

    fn is_invalid_input(result: Result<FrameResult, EngineError>, needle: &str) -> bool {
        matches!(result, Err(EngineError::InvalidInput(message)) if message.contains(needle))
    }

    #[test]
    fn new_validates_camera_and_config() -> Result<(), EngineError> {
        let camera = small_camera()?;
        let bad_camera = PinholeCamera { fx: f64::NAN, ..camera };
        assert!(matches!(Pipeline::new(bad_camera, PipelineConfig::default()), Err(EngineError::InvalidCamera(_))));
        let mut config = PipelineConfig::default();
        config.odometry.max_depth_m = 0.05;
        assert!(matches!(Pipeline::new(camera, config), Err(EngineError::InvalidInput(_))));
        let pipeline = Pipeline::new(camera, PipelineConfig::default())?;
        assert_eq!(pipeline.camera(), &camera);
        assert_eq!(pipeline.config().odometry, OdometryConfig::default());
        assert_eq!((pipeline.frames_tracked(), pipeline.keyframe_count(), pipeline.last_sequence()), (0, 0, None));
        Ok(())
    }

    #[test]
    fn first_frame_is_keyframe_zero_at_the_identity() -> Result<(), EngineError> {
        let mut pipeline = Pipeline::new(small_camera()?, PipelineConfig::default())?;
        let result = pipeline.process(frame(7, &Isometry3::identity())?)?;
        assert_eq!(result.world_from_camera, Isometry3::identity());
        assert!(result.is_keyframe);
        assert_eq!((result.sequence, result.keyframe_index, result.iterations), (7, 0, 0));
        assert_eq!((pipeline.frames_tracked(), pipeline.keyframe_count(), pipeline.last_sequence()), (1, 1, Some(7)));
        Ok(())
    }

    #[test]
    fn bad_frames_are_rejected_and_leave_the_state_unchanged() -> Result<(), EngineError> {
        let mut pipeline = Pipeline::new(small_camera()?, PipelineConfig::default())?;
        pipeline.process(frame(1, &Isometry3::identity())?)?;
        let before = pipeline.trajectory().to_vec();
        let good = frame(2, &pose([0.01, 0.0, 0.0], [0.0, 0.0, 0.0]))?;

        let mut wrong_color = good.clone();
        wrong_color.color = RgbImage { width: 40, height: 30, data: vec![0; 40 * 30 * 3] };
        assert!(is_invalid_input(pipeline.process(wrong_color), "colour is 40x30"));
        let mut short_color = good.clone();
        short_color.color.data.pop();
        assert!(is_invalid_input(pipeline.process(short_color), "colour"));
        let mut wrong_depth = good.clone();
        wrong_depth.depth = Some(DepthImage::zeros(80, 59));
        assert!(is_invalid_input(pipeline.process(wrong_depth), "depth is 80x59"));
        let no_depth = InputFrame { depth: None, ..good.clone() };
        assert!(is_invalid_input(pipeline.process(no_depth), "no depth"));
        let repeated = InputFrame { sequence: 1, ..good.clone() };
        assert!(is_invalid_input(pipeline.process(repeated), "sequence 1 is not after the last sequence 1"));
        let older = InputFrame { sequence: 0, ..good.clone() };
        assert!(is_invalid_input(pipeline.process(older), "sequence 0 is not after the last sequence 1"));
        let nan_time = InputFrame { timestamp_s: f64::NAN, ..good.clone() };
        assert!(is_invalid_input(pipeline.process(nan_time), "timestamp"));

        assert_eq!(pipeline.trajectory(), before.as_slice());
        assert_eq!((pipeline.frames_tracked(), pipeline.keyframe_count(), pipeline.last_sequence()), (1, 1, Some(1)));
        // The session goes on normally after the rejections.
        let result = pipeline.process(good)?;
        assert_eq!(result.sequence, 2);
        let (dt, dr) = pose_error(&pose([0.01, 0.0, 0.0], [0.0, 0.0, 0.0]), &result.world_from_camera);
        assert!(dt < 1e-3 && dr < 0.05, "error {dt} m {dr} deg");
        Ok(())
    }

    #[test]
    fn tracks_a_synthetic_path_and_makes_keyframes_by_flow() -> Result<(), EngineError> {
        let mut pipeline = Pipeline::new(small_camera()?, PipelineConfig::default())?;
        // Sideways at 1 cm and 0.3° a frame: about 0.5 px of flow a frame at 80×60, so a new
        // keyframe every several frames; constant velocity makes each initial guess close.
        let truth: Vec<Isometry3<f64>> = (0..16)
            .map(|i| pose([0.01 * i as f64, -0.002 * i as f64, 0.004 * i as f64], [0.0, 0.3 * i as f64, 0.0]))
            .collect();
        for (i, world_from_camera) in truth.iter().enumerate() {
            pipeline.process(frame(i as u64, world_from_camera)?)?;
        }
        let trajectory = pipeline.trajectory();
        assert_eq!(trajectory.len(), truth.len());
        for (result, world_from_camera) in trajectory.iter().zip(&truth) {
            let (dt, dr) = pose_error(world_from_camera, &result.world_from_camera);
            assert!(dt < 3e-3 && dr < 0.1, "frame {}: error {dt} m {dr} deg", result.sequence);
            assert!(result.compute_ms >= 0.0 && result.inlier_ratio > 0.5);
        }
        let keyframes: Vec<u32> = trajectory.iter().filter(|r| r.is_keyframe).map(|r| r.keyframe_index).collect();
        assert!(keyframes.len() >= 2 && keyframes.len() < truth.len(), "{keyframes:?}");
        assert_eq!(keyframes, (0..keyframes.len() as u32).collect::<Vec<_>>());
        assert_eq!(pipeline.keyframe_count(), keyframes.len());
        for pair in trajectory.windows(2) {
            let expected = if pair[1].is_keyframe { pair[0].keyframe_index + 1 } else { pair[0].keyframe_index };
            assert_eq!(pair[1].keyframe_index, expected);
            // Non-keyframes stay within the flow threshold of their keyframe.
            assert!(pair[1].is_keyframe || pair[1].mean_flow_px <= 3.0);
        }
        Ok(())
    }

    fn onnx_model(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/onnx").join(name)
    }

    fn bundle_config() -> PipelineConfig {
        let mut config = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
        config.bundle.uncertainty = Some(Default::default());
        config.bundle.input = crate::track::input::InputConfig { height: 96, width: 128, crop_px: 0 };
        // These slow test cameras make keyframes only by forcing them; keep those.
        config.bundle.redundant_forced = false;
        config
    }

    fn moved(i: u64) -> Isometry3<f64> {
        pose([0.004 * i as f64, 0.0, 0.0], [0.0, 0.0, 0.0])
    }

    #[test]
    fn keyframes_carry_u_track_when_uncertainty_is_on() -> Result<(), EngineError> {
        let mut pipeline = Pipeline::new(small_camera()?, bundle_config())?;
        let mut keyframe_maps = 0;
        for i in 0..12u64 {
            let result = pipeline.process(frame(i, &moved(i))?)?;
            if let Some(u) = &result.u_track {
                assert!(u.data.iter().all(|v| v.is_finite() && *v > 0.0));
                keyframe_maps += 1;
            }
        }
        assert!(keyframe_maps >= 1, "no keyframe carried u_track");
        assert!(pipeline.trajectory().iter().all(|r| r.u_track.is_none()), "the trajectory keeps no maps");
        Ok(())
    }

    #[test]
    fn ba_frames_say_where_their_time_went_and_the_trajectory_does_not_keep_it() -> Result<(), EngineError> {
        let mut pipeline = Pipeline::new(small_camera()?, bundle_config())?;
        for i in 0..8u64 {
            let result = pipeline.process(frame(i, &moved(i))?)?;
            let stages = result.stages.expect("the BA tracker times its stages");
            let each = [stages.prepare_ms, stages.uncertainty_ms, stages.motion_ms, stages.refinement_ms];
            assert!(each.iter().chain([&stages.keyframe_ms]).all(|ms| ms.is_finite() && *ms >= 0.0), "{stages:?}");
            // The stages are laps of one clock inside the pipeline's own measurement.
            assert!(stages.total_ms() <= result.compute_ms, "{stages:?} vs {} ms", result.compute_ms);
            if i == 0 {
                // The first frame is prepared and made a keyframe, nothing else.
                assert_eq!((stages.uncertainty_ms, stages.motion_ms, stages.refinement_ms), (0.0, 0.0, 0.0));
            }
        }
        assert!(pipeline.trajectory().iter().all(|r| r.stages.is_none()));
        let mut odometry = Pipeline::new(small_camera()?, PipelineConfig::default())?;
        assert_eq!(odometry.process(frame(0, &moved(0))?)?.stages, None, "the odometry is one stage");
        Ok(())
    }

    #[test]
    fn a_mirror_kept_by_moved_tails_equals_the_trajectory_after_every_frame() -> Result<(), EngineError> {
        // A short window, so local BA soon solves slices that start after the first keyframe.
        let mut config = bundle_config();
        (config.bundle.window, config.bundle.max_frames_between_keyframes) = (3, 4);
        let mut pipeline = Pipeline::new(small_camera()?, config)?;
        let mut mirror: Vec<FrameResult> = Vec::new();
        let mut earlier_moves = 0;
        for i in 0..30u64 {
            let result = pipeline.process(frame(i, &moved(i))?)?;
            let newest = i as usize;
            match pipeline.take_moved_from() {
                Some(first) => {
                    let first = first.min(newest);
                    earlier_moves += usize::from(first < newest);
                    mirror.truncate(first);
                    mirror.extend(pipeline.trajectory_from(first));
                }
                None => mirror.push(result.trajectory_record()),
            }
            assert_eq!(mirror, pipeline.trajectory(), "frame {i}");
        }
        assert!(earlier_moves > 0, "bundle adjustment never moved an earlier pose");
        assert!(pipeline.keyframe_count() > 4, "the window never slid ({} keyframes)", pipeline.keyframe_count());
        assert_eq!(pipeline.take_moved_from(), None, "taking resets it");
        assert!(pipeline.trajectory_from(100).is_empty());
        Ok(())
    }

    /// A BA session that maps with uncertainty on, over a tiny synthetic sequence; the mapper
    /// warms MUNet up after 2 training steps and the tracker waits for it.
    fn mapped_session_with(
        preset: &str,
        frames: usize,
        map_keyframe_every: Option<usize>,
    ) -> Result<(crate::synth::Synthesizer, Pipeline), EngineError> {
        let mut synth_config = crate::synth::SynthConfig::preset(preset)
            .ok_or_else(|| EngineError::InvalidInput(format!("no {preset} preset")))?;
        (synth_config.width, synth_config.height, synth_config.frames) = (80, 60, frames);
        let synth = crate::synth::Synthesizer::new(synth_config)?;
        let cpu = MapperConfig::cpu();
        let map_config = MapperConfig {
            warmup_keyframes: 1,
            init_iterations: 4,
            iterations_per_keyframe: 2,
            // Every cell trains MUNet, however thin the young map still is.
            munet: crate::map::config::MunetTrainingConfig { warmup_steps: 2, min_opacity: 0.0, ..cpu.munet },
            ..cpu
        };
        let mut config = bundle_config();
        config.mapping = Some(MappingSettings {
            config: Some(map_config),
            inbox: 4,
            wait_for_mapper: true,
            map_keyframe_every,
            ..MappingSettings::default()
        });
        let pipeline = Pipeline::new(synth.camera(), config)?;
        Ok((synth, pipeline))
    }

    /// Where people walk, a tracked frame [`DEFAULT_MAP_KEYFRAME_EVERY`] or more frames after
    /// the map's last keyframe that sees through part of it goes to the map alone, with MUNet's
    /// input; in the empty room none does. The trajectory's keyframes stay the tracker's.
    #[test]
    fn the_map_gets_keyframes_of_its_own_where_something_moved() -> Result<(), EngineError> {
        for (preset, dynamic) in [("static_xyz", false), ("dynamic_walk", true)] {
            let (synth, mut pipeline) = mapped_session_with(preset, 60, Some(DEFAULT_MAP_KEYFRAME_EVERY))?;
            for index in 0..synth.len() {
                pipeline.process(synth_frame(&synth, index))?;
            }
            let tracker_keyframes = pipeline.trajectory().iter().filter(|r| r.is_keyframe).count();
            let handle = pipeline.map_handle().ok_or_else(|| EngineError::InvalidInput("no mapper".into()))?;
            handle.refine(0)?;
            let map_only = handle.status().keyframes - tracker_keyframes;
            if !dynamic {
                assert_eq!(map_only, 0, "nothing moved in the empty room");
                continue;
            }
            assert!(map_only >= 1, "{preset}: {tracker_keyframes} tracker keyframes and no keyframe of the map's own");
            let mut rendered = 0;
            for index in 0..synth.len() as u32 {
                if let Ok(view) = handle.render_keyframe(MAP_ONLY_KEYFRAME_BASE | index) {
                    assert!(view.u_map.is_some(), "a keyframe of the map alone carries MUNet's input");
                    rendered += 1;
                }
            }
            assert_eq!(rendered, map_only);
        }
        Ok(())
    }

    fn synth_frame(synth: &crate::synth::Synthesizer, index: usize) -> InputFrame {
        let frame = synth.frame(index);
        InputFrame {
            sequence: index as u64,
            timestamp_s: frame.timestamp_s,
            color: frame.color,
            depth: Some(frame.depth),
        }
    }

    #[test]
    fn keyframes_after_the_mapper_warm_up_carry_u_map_from_its_munet() -> Result<(), EngineError> {
        // Without keyframes of the map alone, whose training would change MUNet in between.
        let (synth, mut pipeline) = mapped_session_with("static_xyz", 30, None)?;
        let handle = pipeline.map_handle().ok_or_else(|| EngineError::InvalidInput("no mapper".into()))?;
        let first = pipeline.process(synth_frame(&synth, 0))?;
        assert!(first.is_keyframe);
        assert!(first.u_map.is_none(), "MUNet is untrained before the mapper saw a keyframe");
        // An ordered request: the mapper has mapped keyframe 0 (and trained MUNet) and is idle,
        // so the MUNet it publishes stays the same until the next keyframe is submitted.
        handle.refine(0)?;
        let status = handle.status();
        assert!(status.stats.munet_steps >= 2, "{} MUNet steps", status.stats.munet_steps);
        let munet = status.munet.ok_or_else(|| EngineError::InvalidInput("no MUNet published".into()))?;
        let mut keyframe = None;
        for index in 1..synth.len() {
            let result = pipeline.process(synth_frame(&synth, index))?;
            assert!(result.is_keyframe || result.u_map.is_none(), "only keyframes carry u_map");
            if result.is_keyframe {
                keyframe = Some(result);
                break;
            }
        }
        let keyframe = keyframe.ok_or_else(|| EngineError::InvalidInput("no second keyframe".into()))?;
        let u_map = keyframe.u_map.as_ref().ok_or_else(|| EngineError::InvalidInput("no u_map".into()))?;
        let bundle = pipeline.bundle().ok_or_else(|| EngineError::InvalidInput("no tracker".into()))?;
        let (features, _) = bundle.keyframe_uncertainty_inputs(keyframe.keyframe_index as usize);
        let features = features.ok_or_else(|| EngineError::InvalidInput("no features".into()))?;
        assert_eq!((u_map.width as usize, u_map.height as usize), (features.width, features.height), "patch size");
        if let Some(u_track) = &keyframe.u_track {
            assert_eq!((u_map.width, u_map.height), (u_track.width, u_track.height));
        }
        assert!(u_map.data.iter().all(|v| v.is_finite() && *v > 0.0));
        assert_eq!(u_map, &munet.predict(&features)?, "the mapper's MUNet on the keyframe's features");
        assert!(pipeline.trajectory().iter().all(|r| r.u_map.is_none()), "the trajectory keeps no maps");
        Ok(())
    }

    #[test]
    fn a_session_without_mapping_has_no_u_map() -> Result<(), EngineError> {
        let mut pipeline = Pipeline::new(small_camera()?, bundle_config())?;
        for i in 0..6u64 {
            assert!(pipeline.process(frame(i, &moved(i))?)?.u_map.is_none());
        }
        Ok(())
    }

    #[test]
    fn a_feature_model_must_match_munet_channels() -> Result<(), EngineError> {
        let Some(runtime) = crate::onnx::tests::ort_config("a_feature_model_must_match_munet_channels") else {
            return Ok(());
        };
        let mut config = bundle_config();
        config.models.dinov2 = Some(onnx_model("tiny_vit_tokens.onnx"));
        config.models.onnxruntime_library = runtime.library_path;
        match Pipeline::new(small_camera()?, config) {
            Err(EngineError::InvalidInput(message)) => assert!(message.contains("MUNet takes 384"), "{message}"),
            other => panic!("expected a channel mismatch, got {:?}", other.map(|_| ())),
        }
        Ok(())
    }

    #[test]
    fn a_monocular_session_with_a_depth_network_tracks_with_its_depth() -> Result<(), EngineError> {
        let Some(runtime) = crate::onnx::tests::ort_config("a_monocular_session_with_a_depth_network") else {
            return Ok(());
        };
        let mut config = PipelineConfig { monocular: true, ..bundle_config() };
        config.models.metric_depth = Some(onnx_model("tiny_depth.onnx"));
        config.models.onnxruntime_library = runtime.library_path;
        let mut pipeline = Pipeline::new(small_camera()?, config)?;
        assert!(pipeline.depth_model.is_some());
        for i in 0..3u64 {
            let mut input = frame(i, &moved(i))?;
            input.depth = None;
            let result = pipeline.process(input)?;
            assert!(result.world_from_camera.translation.vector.iter().all(|v| v.is_finite()));
        }
        assert_eq!(pipeline.frames_tracked(), 3);
        Ok(())
    }
}
