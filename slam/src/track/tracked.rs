//! What either tracker gives for one frame: its pose, whether it became a keyframe, the
//! support behind the pose, and whether it counts as a measurement.

use nalgebra::Isometry3;

use crate::image::ImageF32;

/// What tracking one frame produced.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackedFrame {
    /// The frame's pose now.
    pub world_from_camera: Isometry3<f64>,
    /// Index of the keyframe the frame became, if it did.
    pub keyframe: Option<usize>,
    /// Index of the keyframe it was tracked against (or is).
    pub reference_keyframe: usize,
    /// Mean flow to the last keyframe, pixels (of the BA grid for the BA tracker, full
    /// resolution for the odometry).
    pub mean_flow_px: f64,
    /// The tracker's support for the pose: the fraction of the reference keyframe's grid
    /// pixels with a confident flow target (BA), or of its points that are photometric
    /// inliers (odometry).
    pub inlier_ratio: f64,
    /// Solver iterations run for this frame (BA: motion-only plus local BA; odometry: residual
    /// evaluations).
    pub iterations: u32,
    /// The frame's `u_track` (patch resolution) when it was a BA keyframe candidate that trained
    /// the uncertainty: a new keyframe's, or a removed candidate's (a still camera's map of
    /// people keeps updating though its keyframe does not change). `None` otherwise.
    pub u_track: Option<ImageF32>,
    /// Whether the frame was measured with enough support.
    pub tracking: TrackingStatus,
}

impl TrackedFrame {
    /// A session's first frame: keyframe 0, at the identity (it defines the world frame).
    pub fn first() -> Self {
        Self {
            world_from_camera: Isometry3::identity(),
            keyframe: Some(0),
            reference_keyframe: 0,
            mean_flow_px: 0.0,
            inlier_ratio: 1.0,
            iterations: 0,
            u_track: None,
            tracking: TrackingStatus::Ok,
        }
    }
}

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
