//! Dense direct RGB-D odometry, frame to keyframe.
//!
//! The relative pose `camera_from_keyframe` minimises, over the keyframe's selected pixels with
//! valid depth (see [`Keyframe`]), a photometric residual `I_cur(π(T·X)) − I_kf(p)` and a
//! geometric residual `(Z_cur(π(T·X)) − (T·X).z) / z_kf²` (the division makes Kinect-like depth
//! noise, which grows with z², roughly uniform). Each kind of residual is scaled by its own
//! robust scale (from the lower quartile of `|r|`) and weighted by a Tukey biweight; the pose is
//! refined by damped Gauss–Newton (Levenberg–Marquardt) on SE(3), coarse to fine over the
//! pyramid. Moving objects are kept out of keyframes: a new keyframe only selects pixels that
//! agree with the previous keyframe under the tracked pose
//! ([`DirectOdometry::set_keyframe_tracked`]).
//!
//! This module is the tracker behind [`crate::pipeline::Pipeline`]; it knows nothing about world
//! poses, only the keyframe it tracks against.

use nalgebra::{Isometry3, Matrix6, Vector6};

use super::jacobian::{depth_jacobian, photometric_jacobian};
use super::keyframe::{Keyframe, KeyframeLevel};
use super::robust::{quantile_scale, tukey_weight};
use crate::EngineError;
use crate::geom::{PinholeCamera, se3};
use crate::image::pyramid::{PyramidLevel, RgbdPyramid, clean_depth};
use crate::image::{DepthImage, RgbImage};

/// Smallest robust scale of photometric residuals: one grey level, the quantisation of 8-bit
/// input (a noise-free synthetic frame would otherwise get a zero scale).
const MIN_PHOTOMETRIC_SCALE: f64 = 1.0 / 255.0;

/// Smallest robust scale of the normalised depth residual (1/m): about 1 mm of error at 1 m.
const MIN_DEPTH_SCALE: f64 = 1e-3;

/// A level with fewer valid residuals than this is skipped: too few to pin down six degrees of
/// freedom against noise.
const MIN_RESIDUALS: usize = 30;

/// Quantile of `|r|` the robust scales are read from (see [`quantile_scale`]). The median (MAD)
/// is inflated as soon as a moving object covers a large part of the view (45 % in the synthetic
/// `dynamic_walk`): then the scale, and with it the kernel's cut-off, grows until the object's
/// residuals count as inliers. The lower quartile only sees the best-fitting quarter.
const SCALE_QUANTILE: f64 = 0.25;

/// Cut-off of the Tukey biweight, in robust scales. Residuals beyond it have no influence at
/// all; with Student-t weights a coherent moving region kept a pull that, summed over thousands
/// of points, dragged the pose along with it (measured on the synthetic dynamic sequences:
/// 2.5 gave the lowest ATE there without loss on the static ones).
const TUKEY_C: f64 = 2.5;

/// Tracking is retried with a wide kernel first when the inlier ratio ends below this.
const RETRY_INLIER_RATIO: f64 = 0.8;

/// Cut-off of the wide Tukey pass of a retry, in [`SCALE_QUANTILE`] scales.
const WIDE_TUKEY_C: f64 = 6.0;

/// A pixel of a new keyframe whose residual against the old keyframe exceeds this many robust
/// scales is left out of the new keyframe (see [`DirectOdometry::set_keyframe_tracked`]).
const STATIC_CHECK_SCALES: f64 = 3.0;

/// Levenberg–Marquardt damping (relative to the diagonal of the normal matrix): start small, since
/// Gauss–Newton is usually right for this problem, and adapt by these factors on success/failure.
const LM_INITIAL_LAMBDA: f64 = 1e-4;
const LM_DECREASE: f64 = 0.3;
const LM_INCREASE: f64 = 10.0;
/// A level stops after this many rejected steps in a row: it is at the noise floor, where
/// interpolation and quantisation, not the pose, decide the cost.
const MAX_CONSECUTIVE_REJECTIONS: u32 = 3;

/// Tuning of the dense odometry. Every field has a default (see [`OdometryConfig::default`]).
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryConfig {
    /// A frame becomes the new keyframe when the mean optical flow its pose induces on the
    /// keyframe's pixels exceeds this many full-resolution pixels. Default 3.0.
    pub keyframe_flow_px: f64,
    /// Depth below this is treated as missing, metres. Default 0.1.
    pub min_depth_m: f64,
    /// Depth above this is treated as missing, metres. Default 6.0.
    pub max_depth_m: f64,
    /// Pyramid levels for coarse-to-fine alignment (fewer when the image is too small). Default 4.
    pub pyramid_levels: u32,
    /// Cap on residual evaluations per pyramid level. Default 12.
    pub iterations_per_level: u32,
    /// Cap on the keyframe pixels used per level (selected by gradient in spread-out blocks);
    /// bounds the cost of the finest levels. Default 6000.
    pub max_points_per_level: u32,
    /// Weight of the geometric (depth) residuals relative to the photometric ones, after each is
    /// divided by its robust scale; 0 gives pure photometric alignment. Default 1.0.
    pub depth_weight: f64,
    /// A photometric residual below this (intensity in `[0, 1]`) counts as an inlier. Default 0.1.
    pub inlier_threshold: f64,
    /// A frame also becomes a keyframe when its inlier ratio (inliers over the keyframe's
    /// finest-level points) drops below this. Default 0.4.
    pub min_inlier_ratio: f64,
    /// A level stops once an update step is shorter than this (metres and radians together).
    /// Default 5e-5 (0.05 mm): below that, real-data steps are noise.
    pub convergence_step: f64,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            keyframe_flow_px: 3.0,
            min_depth_m: 0.1,
            max_depth_m: 6.0,
            pyramid_levels: 4,
            iterations_per_level: 12,
            max_points_per_level: 6000,
            depth_weight: 3.0,
            inlier_threshold: 0.1,
            min_inlier_ratio: 0.4,
            convergence_step: 5e-5,
        }
    }
}

impl OdometryConfig {
    /// Checks every field is finite and in its range.
    pub fn validate(&self) -> Result<(), EngineError> {
        let bad = |what: String| Err(EngineError::InvalidInput(format!("odometry config: {what}")));
        let positive = [
            ("keyframe_flow_px", self.keyframe_flow_px),
            ("min_depth_m", self.min_depth_m),
            ("max_depth_m", self.max_depth_m),
            ("inlier_threshold", self.inlier_threshold),
            ("convergence_step", self.convergence_step),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return bad(format!("{name} must be finite and positive, got {value}"));
            }
        }
        if self.min_depth_m >= self.max_depth_m {
            return bad(format!("min_depth_m {} must be below max_depth_m {}", self.min_depth_m, self.max_depth_m));
        }
        if !(self.depth_weight.is_finite() && self.depth_weight >= 0.0) {
            return bad(format!("depth_weight must be finite and non-negative, got {}", self.depth_weight));
        }
        if !(0.0..=1.0).contains(&self.min_inlier_ratio) {
            return bad(format!("min_inlier_ratio must be in [0, 1], got {}", self.min_inlier_ratio));
        }
        if !(1..=8).contains(&self.pyramid_levels) {
            return bad(format!("pyramid_levels must be 1..=8, got {}", self.pyramid_levels));
        }
        if self.iterations_per_level == 0 || self.max_points_per_level < MIN_RESIDUALS as u32 {
            return bad(format!(
                "iterations_per_level must be >= 1 and max_points_per_level >= {MIN_RESIDUALS}, got {} and {}",
                self.iterations_per_level, self.max_points_per_level
            ));
        }
        Ok(())
    }
}

/// The outcome of tracking one frame against the keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingResult {
    /// Estimated pose of the keyframe in the current camera (maps keyframe points into it).
    pub camera_from_keyframe: Isometry3<f64>,
    /// Residual evaluations over all levels.
    pub iterations: u32,
    /// Photometric inliers at the finest level over the keyframe's finest-level points.
    pub inlier_ratio: f64,
    /// Mean induced optical flow (full-resolution pixels); infinite if no keyframe point lands
    /// in front of the camera.
    pub mean_flow_px: f64,
    /// Whether the keyframe policy asks for this frame to become the new keyframe.
    pub wants_keyframe: bool,
    /// Gauss–Newton information `Σ w JᵀJ` of the finest level at the returned pose (residuals
    /// over their robust scales, in the left perturbation of `camera_from_keyframe`); `None`
    /// when that level had too few residuals.
    pub information: Option<Matrix6<f64>>,
}

/// Residuals and Jacobians of one evaluation, one slot per keyframe point (`NaN` where the
/// point gave no residual), kept between calls to avoid reallocation. Per-point slots let two
/// evaluations be compared over the points valid in both: otherwise points entering or leaving
/// the valid set make the cost jump and hide the small decreases near convergence.
#[derive(Debug, Default)]
struct Residuals {
    photometric: Vec<f64>,
    photometric_jacobians: Vec<Vector6<f64>>,
    depth: Vec<f64>,
    depth_jacobians: Vec<Vector6<f64>>,
    /// IRLS weights (robust weight over variance, times the kind's weight) from [`linearise`].
    photometric_weights: Vec<f64>,
    depth_weights: Vec<f64>,
    valid: usize,
    inliers: usize,
}

impl Residuals {
    fn reset(&mut self, points: usize) {
        for values in [&mut self.photometric, &mut self.depth] {
            values.clear();
            values.resize(points, f64::NAN);
        }
        for weights in [&mut self.photometric_weights, &mut self.depth_weights] {
            weights.clear();
            weights.resize(points, 0.0);
        }
        for jacobians in [&mut self.photometric_jacobians, &mut self.depth_jacobians] {
            jacobians.clear();
            jacobians.resize(points, Vector6::zeros());
        }
        self.valid = 0;
        self.inliers = 0;
    }
}

/// Robust weighting of one alignment pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    /// Tukey with [`WIDE_TUKEY_C`]: a wider basin of convergence, but a coherent moving region
    /// keeps a pull on the pose.
    Wide,
    /// Tukey biweight with [`TUKEY_C`] and the [`SCALE_QUANTILE`] scale: moving regions lose
    /// all influence once the pose is near the static scene's.
    Narrow,
}

/// Normal equations of one linearisation.
struct Linearisation {
    hessian: Matrix6<f64>,
    gradient: Vector6<f64>,
    /// Robust scales (photometric, depth) the weights were made with.
    scales: (f64, f64),
}

/// What aligning one pyramid level gave.
struct LevelFit {
    pose: Isometry3<f64>,
    /// Residual evaluations spent.
    iterations: u32,
    /// Photometric inliers at `pose`.
    inliers: usize,
    /// Robust scales (photometric, depth) at `pose`; `None` with too few residuals.
    scales: Option<(f64, f64)>,
    /// Gauss–Newton information at `pose`; `None` with too few residuals.
    information: Option<Matrix6<f64>>,
}

/// Dense RGB-D odometry against one reference keyframe.
#[derive(Debug)]
pub struct DirectOdometry {
    config: OdometryConfig,
    keyframe: Option<Keyframe>,
    /// Residuals at the accepted pose, and at the candidate being tried.
    residuals: Residuals,
    candidate: Residuals,
    scratch: Vec<f64>,
    /// The pyramid the keyframe was made from, to test the next keyframe's pixels against.
    reference: Option<RgbdPyramid>,
    /// Per level, the robust scales (photometric, depth) at the end of the last tracking.
    level_scales: Vec<Option<(f64, f64)>>,
}

impl DirectOdometry {
    /// A tracker with no keyframe yet; validates the config.
    pub fn new(config: OdometryConfig) -> Result<Self, EngineError> {
        config.validate()?;
        Ok(Self {
            config,
            keyframe: None,
            residuals: Residuals::default(),
            candidate: Residuals::default(),
            scratch: Vec::new(),
            reference: None,
            level_scales: Vec::new(),
        })
    }

    /// The config this tracker runs with.
    pub fn config(&self) -> &OdometryConfig {
        &self.config
    }

    /// The current reference keyframe, if one was set.
    pub fn keyframe(&self) -> Option<&Keyframe> {
        self.keyframe.as_ref()
    }

    /// Converts a frame to the tracker's pyramid: grayscale, depth outside
    /// `[min_depth_m, max_depth_m]` dropped, `pyramid_levels` levels. Sizes must match `camera`.
    pub fn build_pyramid(
        &self,
        camera: &PinholeCamera,
        color: &RgbImage,
        depth: &DepthImage,
    ) -> Result<RgbdPyramid, EngineError> {
        let depth = clean_depth(depth, self.config.min_depth_m as f32, self.config.max_depth_m as f32);
        RgbdPyramid::new(camera, color.to_gray(), depth, self.config.pyramid_levels).map_err(EngineError::from)
    }

    /// The current keyframe's pyramid, as it was set (what a checkpoint keeps).
    pub fn reference(&self) -> Option<&RgbdPyramid> {
        self.reference.as_ref()
    }

    /// Makes `pyramid` the reference keyframe.
    pub fn set_keyframe(&mut self, pyramid: &RgbdPyramid) {
        self.keyframe = Some(Keyframe::from_pyramid(pyramid, self.config.max_points_per_level as usize));
        self.reference = Some(pyramid.clone());
        self.level_scales.clear();
    }

    /// Makes `pyramid`, a frame just tracked to `camera_from_keyframe` against the current
    /// keyframe, the new keyframe, leaving out pixels that disagree with the old keyframe: each
    /// candidate pixel is moved into the old keyframe's view with the tracked pose, and one whose
    /// intensity or depth there differs by more than [`STATIC_CHECK_SCALES`] robust scales of the
    /// last tracking is taken to be on a moving object (or newly uncovered) and is not selected.
    /// Points of a moving object in the keyframe would otherwise pull every later frame along
    /// with the object. Pixels that fall outside the old view, or where it has no depth, stay.
    pub fn set_keyframe_tracked(&mut self, pyramid: &RgbdPyramid, camera_from_keyframe: &Isometry3<f64>) {
        let max_points = self.config.max_points_per_level as usize;
        let keyframe = match (&self.reference, self.level_scales.is_empty()) {
            (Some(reference), false) => {
                let keyframe_from_camera = camera_from_keyframe.inverse();
                let rotation = keyframe_from_camera.rotation.to_rotation_matrix().into_inner();
                let translation = keyframe_from_camera.translation.vector;
                let scales = &self.level_scales;
                let keep = |l: usize, index: usize, point: &nalgebra::Vector3<f64>| {
                    let (Some(old), Some(new), Some(Some((sp, sd)))) =
                        (reference.levels.get(l), pyramid.levels.get(l), scales.get(l))
                    else {
                        return true;
                    };
                    let q = rotation * point + translation;
                    if q.z <= 0.0 {
                        return true;
                    }
                    let camera = &old.camera;
                    let u = camera.fx * q.x / q.z + camera.cx;
                    let v = camera.fy * q.y / q.z + camera.cy;
                    if let Some(sample) = old.sample_intensity(u, v) {
                        let r = f64::from(sample.value) - f64::from(new.gray.data[index]);
                        if r.abs() > STATIC_CHECK_SCALES * sp {
                            return false;
                        }
                    }
                    if let Some(depth) = old.sample_depth(u, v) {
                        let r = (f64::from(depth.depth_m) - q.z) / (point.z * point.z);
                        if r.abs() > STATIC_CHECK_SCALES * sd {
                            return false;
                        }
                    }
                    true
                };
                Keyframe::from_pyramid_where(pyramid, max_points, &keep)
            }
            _ => Keyframe::from_pyramid(pyramid, max_points),
        };
        self.keyframe = Some(keyframe);
        self.reference = Some(pyramid.clone());
        self.level_scales.clear();
    }

    /// Estimates `camera_from_keyframe` for `frame`, starting from `initial`, and applies the
    /// keyframe policy. Errors only when no keyframe was set; a frame that cannot be tracked
    /// (no overlap, no depth) gives a low inlier ratio, the initial pose, and `wants_keyframe`.
    pub fn track(&mut self, frame: &RgbdPyramid, initial: &Isometry3<f64>) -> Result<TrackingResult, EngineError> {
        let keyframe = self.keyframe.take().ok_or_else(|| EngineError::Numerical("no reference keyframe".into()))?;
        let mut result = self.track_against(&keyframe, frame, initial, false);
        // A poor fit may be the narrow kernel stuck far from the optimum (a large motion, a bad
        // prediction): retry with a wide pass first at every level and keep the better fit.
        if result.inlier_ratio < RETRY_INLIER_RATIO {
            let scales = self.level_scales.clone();
            let retry = self.track_against(&keyframe, frame, initial, true);
            if retry.inlier_ratio > result.inlier_ratio {
                result = TrackingResult { iterations: result.iterations + retry.iterations, ..retry };
            } else {
                result.iterations += retry.iterations;
                self.level_scales = scales;
            }
        }
        self.keyframe = Some(keyframe);
        Ok(result)
    }

    fn track_against(
        &mut self,
        keyframe: &Keyframe,
        frame: &RgbdPyramid,
        initial: &Isometry3<f64>,
        wide_first: bool,
    ) -> TrackingResult {
        let mut pose = *initial;
        let mut iterations = 0;
        let mut finest_inliers = 0;
        let mut information = None;
        let levels = keyframe.levels.len().min(frame.levels.len());
        self.level_scales.clear();
        self.level_scales.resize(levels, None);
        for l in (0..levels).rev() {
            // The narrow kernel has a narrow basin: on a retry each level first converges with
            // the wide one, then refines with the narrow one.
            if wide_first {
                let wide = self.align_level(&keyframe.levels[l], &frame.levels[l], pose, Kernel::Wide);
                iterations += wide.iterations;
                pose = wide.pose;
            }
            let fit = self.align_level(&keyframe.levels[l], &frame.levels[l], pose, Kernel::Narrow);
            self.level_scales[l] = fit.scales;
            iterations += fit.iterations;
            pose = fit.pose;
            if l == 0 {
                finest_inliers = fit.inliers;
                information = fit.information;
            }
        }
        let finest_points = keyframe.point_count();
        let inlier_ratio = if finest_points == 0 { 0.0 } else { finest_inliers as f64 / finest_points as f64 };
        let mean_flow_px = keyframe.mean_flow_px(&pose).unwrap_or(f64::INFINITY);
        // NaN flow (a non-finite pose) counts as too much flow: start afresh from this frame.
        let too_much_flow = mean_flow_px.is_nan() || mean_flow_px > self.config.keyframe_flow_px;
        let wants_keyframe = too_much_flow || inlier_ratio < self.config.min_inlier_ratio;
        TrackingResult {
            camera_from_keyframe: pose,
            iterations,
            inlier_ratio,
            mean_flow_px,
            wants_keyframe,
            information,
        }
    }

    /// Levenberg–Marquardt on one level.
    fn align_level(
        &mut self,
        keyframe: &KeyframeLevel,
        level: &PyramidLevel,
        start: Isometry3<f64>,
        kernel: Kernel,
    ) -> LevelFit {
        let mut pose = start;
        evaluate(&self.config, keyframe, level, &pose, &mut self.residuals);
        let mut iterations = 1;
        if self.residuals.valid < MIN_RESIDUALS {
            return LevelFit { pose, iterations, inliers: self.residuals.inliers, scales: None, information: None };
        }
        let mut current = linearise(&self.config, kernel, &mut self.residuals, &mut self.scratch);
        let mut lambda = LM_INITIAL_LAMBDA;
        let mut rejections = 0;
        while iterations < self.config.iterations_per_level {
            let Some(step) = solve_damped(&current.hessian, &current.gradient, lambda) else {
                break;
            };
            let candidate = se3::exp(&step) * pose;
            evaluate(&self.config, keyframe, level, &candidate, &mut self.candidate);
            iterations += 1;
            let small = step.norm() < self.config.convergence_step;
            if self.candidate.valid >= MIN_RESIDUALS && self.candidate_improves() {
                pose = candidate;
                std::mem::swap(&mut self.residuals, &mut self.candidate);
                current = linearise(&self.config, kernel, &mut self.residuals, &mut self.scratch);
                lambda = (lambda * LM_DECREASE).max(f64::EPSILON);
                rejections = 0;
            } else {
                lambda *= LM_INCREASE;
                rejections += 1;
                if rejections >= MAX_CONSECUTIVE_REJECTIONS {
                    break;
                }
            }
            if small {
                break;
            }
        }
        LevelFit {
            pose,
            iterations,
            inliers: self.residuals.inliers,
            scales: Some(current.scales),
            information: Some(current.hessian),
        }
    }

    /// Whether the candidate lowers the IRLS surrogate `Σ wᵢ rᵢ²` with the accepted pose's
    /// weights, over the residuals valid in both evaluations. For a kernel whose weight does not
    /// grow with |r| (Tukey's does not) this quadratic majorises the robust cost, so a decrease of it is a decrease of the cost, and it
    /// needs no logarithms.
    fn candidate_improves(&self) -> bool {
        let (old, new) = (&self.residuals, &self.candidate);
        let mut delta = 0.0;
        let mut common = 0usize;
        let kinds = [
            (&old.photometric, &old.photometric_weights, &new.photometric),
            (&old.depth, &old.depth_weights, &new.depth),
        ];
        for (before, weights, after) in kinds {
            for ((b, w), a) in before.iter().zip(weights).zip(after) {
                if b.is_finite() && a.is_finite() {
                    delta += w * (a * a - b * b);
                    common += 1;
                }
            }
        }
        common >= MIN_RESIDUALS && delta <= 0.0
    }
}

/// Fills `out` with residuals and Jacobians of `keyframe`'s points at `pose`.
fn evaluate(
    config: &OdometryConfig,
    keyframe: &KeyframeLevel,
    level: &PyramidLevel,
    pose: &Isometry3<f64>,
    out: &mut Residuals,
) {
    out.reset(keyframe.points.len());
    let rotation = pose.rotation.to_rotation_matrix().into_inner();
    let translation = pose.translation.vector;
    let camera = &level.camera;
    let use_depth = config.depth_weight > 0.0;
    for (i, (point, kf_intensity)) in keyframe.points.iter().zip(&keyframe.intensity).enumerate() {
        let warped = rotation * point + translation;
        if warped.z < config.min_depth_m {
            continue;
        }
        let inv_z = 1.0 / warped.z;
        let u = camera.fx * warped.x * inv_z + camera.cx;
        let v = camera.fy * warped.y * inv_z + camera.cy;
        let Some(sample) = level.sample_intensity(u, v) else {
            continue;
        };
        let r = f64::from(sample.value) - kf_intensity;
        out.valid += 1;
        if r.abs() < config.inlier_threshold {
            out.inliers += 1;
        }
        out.photometric[i] = r;
        out.photometric_jacobians[i] =
            photometric_jacobian(camera, &warped, f64::from(sample.grad_x), f64::from(sample.grad_y));
        if use_depth && let Some(depth) = level.sample_depth(u, v) {
            // Kinect-like noise grows as z²: dividing by the keyframe depth squared evens it out.
            let normaliser = 1.0 / (point.z * point.z);
            out.depth[i] = (f64::from(depth.depth_m) - warped.z) * normaliser;
            out.depth_jacobians[i] =
                depth_jacobian(camera, &warped, f64::from(depth.grad_x), f64::from(depth.grad_y)) * normaliser;
        }
    }
}

/// Robust scales from the residuals, the IRLS weights (stored in `r`), then the weighted
/// normal equations.
fn linearise(config: &OdometryConfig, kernel: Kernel, r: &mut Residuals, scratch: &mut Vec<f64>) -> Linearisation {
    let photometric_scale = quantile_scale(&r.photometric, scratch, SCALE_QUANTILE, MIN_PHOTOMETRIC_SCALE);
    let depth_scale = quantile_scale(&r.depth, scratch, SCALE_QUANTILE, MIN_DEPTH_SCALE);
    let mut hessian = Matrix6::zeros();
    let mut gradient = Vector6::zeros();
    let kinds = [
        (&r.photometric, &r.photometric_jacobians, &mut r.photometric_weights, photometric_scale, 1.0),
        (&r.depth, &r.depth_jacobians, &mut r.depth_weights, depth_scale, config.depth_weight),
    ];
    for (residuals, jacobians, weights, scale, kind_weight) in kinds {
        let inv_var = kind_weight / (scale * scale);
        for ((residual, jacobian), weight) in residuals.iter().zip(jacobians).zip(weights.iter_mut()) {
            if residual.is_finite() {
                let w = match kernel {
                    Kernel::Wide => tukey_weight(residual / scale, WIDE_TUKEY_C),
                    Kernel::Narrow => tukey_weight(residual / scale, TUKEY_C),
                } * inv_var;
                *weight = w;
                hessian.ger(w, jacobian, jacobian, 1.0);
                gradient.axpy(w * residual, jacobian, 1.0);
            }
        }
    }
    Linearisation { hessian, gradient, scales: (photometric_scale, depth_scale) }
}

/// Solves `(H + λ·diag(H)) δ = −g`; `None` when the system is singular or the step not finite.
fn solve_damped(hessian: &Matrix6<f64>, gradient: &Vector6<f64>, lambda: f64) -> Option<Vector6<f64>> {
    // A zero diagonal entry means a direction no residual constrains (e.g. a textureless,
    // depthless level): no step along it is meaningful.
    if (0..6).any(|k| hessian[(k, k)].is_nan() || hessian[(k, k)] <= 0.0) {
        return None;
    }
    let mut damped = *hessian;
    for k in 0..6 {
        damped[(k, k)] += lambda * hessian[(k, k)];
    }
    let step = damped.cholesky()?.solve(&(-gradient));
    step.iter().all(|x| x.is_finite()).then_some(step)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_is_valid_and_bad_values_are_rejected() {
        assert!(OdometryConfig::default().validate().is_ok());
        let bad = [
            OdometryConfig { keyframe_flow_px: f64::NAN, ..Default::default() },
            OdometryConfig { min_depth_m: 7.0, ..Default::default() },
            OdometryConfig { max_depth_m: -1.0, ..Default::default() },
            OdometryConfig { pyramid_levels: 0, ..Default::default() },
            OdometryConfig { iterations_per_level: 0, ..Default::default() },
            OdometryConfig { max_points_per_level: 3, ..Default::default() },
            OdometryConfig { depth_weight: -1.0, ..Default::default() },
            OdometryConfig { min_inlier_ratio: 1.5, ..Default::default() },
        ];
        for config in bad {
            assert!(matches!(config.validate(), Err(EngineError::InvalidInput(_))), "{config:?}");
        }
    }

    #[test]
    fn solve_damped_refuses_singular_systems() {
        assert!(solve_damped(&Matrix6::zeros(), &Vector6::repeat(1.0), 1e-4).is_none());
        let step = solve_damped(&Matrix6::identity(), &Vector6::repeat(1.0), 0.0);
        assert_eq!(step, Some(Vector6::repeat(-1.0)));
    }
}
