//! The bundle-adjustment tracker's settings and their defaults (the constants of docs/DESIGN.md §4.4).

use super::weights::DEFAULT_TUKEY_SIGMAS;
use crate::track::consensus::ConsensusConfig;
use crate::track::consistency::ConsistencyConfig;
use crate::track::dba::BaConfig;
use crate::track::flow::ClassicalOperatorConfig;
use crate::track::input::InputConfig;
use crate::track::odometry::OdometryConfig;
use crate::track::uncertainty::TrackUncertaintyConfig;

/// Tuning of the tracker; the defaults are the constants of docs/DESIGN.md §4.4.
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
    /// keyframes with no baseline between them (docs/DESIGN.md §4.4: any candidate within 3 px is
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
    /// Drop the depth prior in the second final stage (docs/DESIGN.md: "depth prior off at the end").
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
    ///
    /// [`MIN_ROBUST_SIGMA_PX`]: super::MIN_ROBUST_SIGMA_PX
    pub tukey_sigmas: Option<f32>,
    /// Motion-only tracking first finds the rigid motion that most of the measured flow agrees
    /// on ([`crate::track::consensus`]; RGB-D only: hypotheses need the current frame's depth), starts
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

/// Default [`PhotometricRefinement::keyframe_factor_weight`]. The aligner divides its residuals
/// by their robust scales and counts each of its 1500 points as an independent measurement, so
/// its information is about 10⁷ times the flow term's for the same motion (the flow's confidences
/// carry DROID's 0.001 scale); this weight brings it to the flow's scale, so that the flow
/// decides where it measures texture and the factor holds the poses where it does not (large
/// flat surfaces, where the flow's confident fraction falls to 0.1–1 %). Measured in
/// BENCHMARKS.md (session 21): weights 1e-8 to 1e-4 on nine sequences, 1e-7 better or equal on
/// every one; from 1e-6 up the factors override good flow on fast rotations.
pub const DEFAULT_KEYFRAME_FACTOR_WEIGHT: f64 = 1e-7;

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
    /// A kept keyframe whose refined pose was accepted also gets a relative-pose factor to the
    /// aligner's keyframe in every later BA ([`crate::track::dba::PoseFactor`]): the aligner's
    /// information at its solution times this weight. 0 adds no factors. See
    /// [`DEFAULT_KEYFRAME_FACTOR_WEIGHT`].
    pub keyframe_factor_weight: f64,
}

impl Default for PhotometricRefinement {
    fn default() -> Self {
        Self {
            // One level at the processing size, starting from BA's pose: the flow has already
            // found the frame, so coarse levels only cost time. 1500 points and 6 iterations keep
            // most of the full aligner's gain (BENCHMARKS.md, session 14: suite geometric-mean
            // ATE ratio 0.85 against 0.72 for 3 levels × 6000 points × 12 iterations) at about a
            // sixth of its cost (6 against 32 ms per frame at 640×480).
            odometry: OdometryConfig {
                pyramid_levels: 1,
                iterations_per_level: 6,
                max_points_per_level: 1500,
                ..OdometryConfig::default()
            },
            min_inlier_ratio: 0.5,
            max_correction_m: 0.03,
            max_correction_rad: 0.03,
            keyframe_factor_weight: DEFAULT_KEYFRAME_FACTOR_WEIGHT,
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
            photometric_refinement: Some(PhotometricRefinement::default()),
            consistency: Some(ConsistencyConfig::default()),
            uncertainty: None,
        }
    }
}
