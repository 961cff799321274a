//! The data of a dense bundle adjustment: configuration, edges, depth priors, the problem view
//! over the caller's poses and inverse depths, and the report; plus the input validation the
//! solver runs before touching anything.

use nalgebra::Isometry3;

use super::pose_factor::PoseFactor;
use crate::EngineError;
use crate::geom::PinholeCamera;

/// Default number of Gauss–Newton iterations per call (DROID's local BA runs 4 per `update`).
pub const DEFAULT_ITERATIONS: u32 = 4;
/// Default Levenberg–Marquardt λ, relative to the diagonal of the reduced pose system (DROID `lm`).
pub const DEFAULT_LM_LAMBDA: f64 = 1e-4;
/// Default absolute damping added to the diagonal of the reduced pose system (DROID `ep`).
pub const DEFAULT_POSE_DAMPING: f64 = 0.1;
/// Default damping added to every inverse-depth diagonal entry (DROID's constant `1e-7`; the
/// learned `0.2·η` part of DROID's depth damping has no counterpart here).
pub const DEFAULT_DEPTH_DAMPING: f64 = 1e-7;
/// Default weight μ of the inverse-depth prior (WildGS-SLAM: `C += 0.05`, residual `-0.05 (d - d̃)`).
pub const DEFAULT_PRIOR_WEIGHT: f64 = 0.05;
/// Default smallest depth (metres) of a point in the target camera for its residual to count
/// (WildGS-SLAM zeroes edges with `Z < 0.25`).
pub const DEFAULT_MIN_DEPTH_M: f64 = 0.25;

/// Tuning of [`super::solve()`]. [`BaConfig::default`] gives the DROID / WildGS-SLAM constants.
#[derive(Debug, Clone, PartialEq)]
pub struct BaConfig {
    /// Gauss–Newton iterations (each one linearisation, one solve, one update). Default 4.
    pub iterations: u32,
    /// Levenberg–Marquardt λ: the reduced pose system's diagonal is scaled by `1 + λ`. Default 1e-4.
    pub lm_lambda: f64,
    /// Absolute damping `ep` added to the reduced pose system's diagonal. Default 0.1.
    pub pose_damping: f64,
    /// Damping added to every inverse-depth diagonal entry `C`. Default 1e-7.
    pub depth_damping: f64,
    /// Weight μ of the inverse-depth prior term `μ Σ m (d − d̃)²`; 0 disables it. Default 0.05.
    pub prior_weight: f64,
    /// A residual counts only where the point lies at least this far (metres) in front of the
    /// target camera; `None` only requires it to be in front (monocular: the scale is arbitrary,
    /// so a metric threshold means nothing). Default `Some(0.25)`.
    pub min_depth_m: Option<f64>,
    /// Optimise inverse depths with the poses (full BA); `false` is the motion-only mode, which
    /// refines the non-fixed poses and leaves every inverse depth untouched. Default `true`.
    pub optimize_depths: bool,
}

impl Default for BaConfig {
    fn default() -> Self {
        Self {
            iterations: DEFAULT_ITERATIONS,
            lm_lambda: DEFAULT_LM_LAMBDA,
            pose_damping: DEFAULT_POSE_DAMPING,
            depth_damping: DEFAULT_DEPTH_DAMPING,
            prior_weight: DEFAULT_PRIOR_WEIGHT,
            min_depth_m: Some(DEFAULT_MIN_DEPTH_M),
            optimize_depths: true,
        }
    }
}

/// One edge `(source, target)` of the keyframe graph: for every pixel of the source keyframe's
/// grid (row-major, `width × height` of [`BaProblem::camera`]), where it should land in the target
/// keyframe's grid and how much to trust that.
#[derive(Debug, Clone, PartialEq)]
pub struct BaEdge {
    /// Index of the source keyframe (whose inverse depths the edge constrains).
    pub source: usize,
    /// Index of the target keyframe, different from `source`.
    pub target: usize,
    /// Flow target `f̃(p)`: pixel coordinates `[u, v]` in the target grid. A non-finite target
    /// marks the pixel as unused (as [`super::reproject()`] marks invalid pixels).
    pub target_px: Vec<[f32; 2]>,
    /// Confidence `[w_u, w_v] ≥ 0` of each coordinate; 0 ignores it.
    pub weight: Vec<[f32; 2]>,
}

/// An inverse-depth prior of one keyframe (from sensor depth: `d̃ = 1/D̃`).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthPrior {
    /// Prior inverse depth `d̃` per grid pixel (1/m); pixels with `d̃ ≤ 0` (or non-finite) have no prior.
    pub inverse_depth: Vec<f32>,
    /// Per-pixel mask / weight `m ≥ 0` multiplying [`BaConfig::prior_weight`]; 0 disables the pixel.
    pub weight: Vec<f32>,
}

/// A bundle-adjustment problem over the caller's state, which [`super::solve()`] updates in place.
#[derive(Debug)]
pub struct BaProblem<'a> {
    /// Intrinsics at the BA grid resolution; `width × height` is the grid size (distortion is ignored).
    pub camera: PinholeCamera,
    /// Keyframe poses `T_i`, camera from world.
    pub camera_from_world: &'a mut [Isometry3<f64>],
    /// Per keyframe, the inverse depth `d_i` (1/m) of every grid pixel, row-major.
    pub inverse_depth: &'a mut [Vec<f32>],
    /// Per keyframe, an optional inverse-depth prior; either empty (no priors) or one per keyframe.
    pub depth_prior: &'a [Option<DepthPrior>],
    /// The edges of the graph.
    pub edges: &'a [BaEdge],
    /// Measured relative motions between keyframes (none: flow alone).
    pub pose_factors: &'a [PoseFactor],
    /// The first `fixed_poses` keyframes keep their poses (the gauge).
    pub fixed_poses: usize,
}

/// What [`super::solve()`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaReport {
    /// Gauss–Newton iterations run.
    pub iterations: u32,
    /// Cost `Σ w r² + μ Σ m (d − d̃)² + Σ rᵀ Λ r` at the start.
    pub initial_cost: f64,
    /// The same cost after the last update.
    pub final_cost: f64,
    /// Edge pixels (each two scalar residuals) with positive weight and valid geometry at the end.
    pub valid_residuals: usize,
}

/// Checks sizes, indices and values so the solver's loops can index without checks failing.
pub(crate) fn validate(problem: &BaProblem<'_>, config: &BaConfig) -> Result<(), EngineError> {
    problem.camera.validate()?;
    let pixels = grid_pixels(&problem.camera);
    let keyframes = problem.camera_from_world.len();
    if problem.inverse_depth.len() != keyframes {
        return Err(EngineError::InvalidInput(format!(
            "{} inverse-depth maps for {keyframes} keyframes",
            problem.inverse_depth.len()
        )));
    }
    if let Some((k, map)) = problem.inverse_depth.iter().enumerate().find(|(_, m)| m.len() != pixels) {
        return Err(EngineError::InvalidInput(format!(
            "inverse-depth map {k} has {} pixels, the grid has {pixels}",
            map.len()
        )));
    }
    if !problem.depth_prior.is_empty() && problem.depth_prior.len() != keyframes {
        return Err(EngineError::InvalidInput(format!(
            "{} depth priors for {keyframes} keyframes",
            problem.depth_prior.len()
        )));
    }
    for (k, prior) in problem.depth_prior.iter().enumerate() {
        if let Some(prior) = prior {
            if prior.inverse_depth.len() != pixels || prior.weight.len() != pixels {
                return Err(EngineError::InvalidInput(format!("depth prior {k} does not have {pixels} pixels")));
            }
            if prior.weight.iter().any(|w| !w.is_finite() || *w < 0.0) {
                return Err(EngineError::InvalidInput(format!("depth prior {k} has a negative or non-finite weight")));
            }
        }
    }
    for (e, edge) in problem.edges.iter().enumerate() {
        if edge.source >= keyframes || edge.target >= keyframes || edge.source == edge.target {
            return Err(EngineError::InvalidInput(format!(
                "edge {e} ({} -> {}) is not between two distinct of {keyframes} keyframes",
                edge.source, edge.target
            )));
        }
        if edge.target_px.len() != pixels || edge.weight.len() != pixels {
            return Err(EngineError::InvalidInput(format!("edge {e} does not have {pixels} pixels")));
        }
        if edge.weight.iter().flatten().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(EngineError::InvalidInput(format!("edge {e} has a negative or non-finite weight")));
        }
    }
    for (f, factor) in problem.pose_factors.iter().enumerate() {
        if factor.source >= keyframes || factor.target >= keyframes || factor.source == factor.target {
            return Err(EngineError::InvalidInput(format!(
                "pose factor {f} ({} -> {}) is not between two distinct of {keyframes} keyframes",
                factor.source, factor.target
            )));
        }
        if !factor.has_valid_information() {
            return Err(EngineError::InvalidInput(format!(
                "pose factor {f} has a non-finite or asymmetric information"
            )));
        }
    }
    let finite_non_negative = [
        ("lm_lambda", config.lm_lambda),
        ("pose_damping", config.pose_damping),
        ("depth_damping", config.depth_damping),
        ("prior_weight", config.prior_weight),
        ("min_depth_m", config.min_depth_m.unwrap_or(0.0)),
    ];
    for (name, value) in finite_non_negative {
        if !value.is_finite() || value < 0.0 {
            return Err(EngineError::InvalidInput(format!("BA config {name} is {value}, must be finite and >= 0")));
        }
    }
    let finite_pose =
        |t: &Isometry3<f64>| t.translation.vector.iter().chain(t.rotation.coords.iter()).all(|x| x.is_finite());
    if !problem.camera_from_world.iter().all(finite_pose) {
        return Err(EngineError::InvalidInput("a keyframe pose is not finite".into()));
    }
    Ok(())
}

/// Number of pixels of the BA grid.
pub(crate) fn grid_pixels(camera: &PinholeCamera) -> usize {
    camera.width as usize * camera.height as usize
}
