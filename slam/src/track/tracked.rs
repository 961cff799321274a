//! What either tracker gives for one frame: its pose, whether it became a keyframe, the
//! support behind the pose, whether it counts as a measurement, and where the time went.

use std::time::Instant;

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
    /// Where the BA tracker's time for this frame went; `None` from the odometry, which is one
    /// stage.
    pub stages: Option<StageTimes>,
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
            stages: None,
        }
    }
}

/// Where the BA tracker's time for one frame went, milliseconds of wall time per stage.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageTimes {
    /// Preparing the frame: undistortion and resizing, grey levels, the flow and dense
    /// pyramids. The frame's own uncertainty runs on a second thread beside it; this is the
    /// section's wall time less [`Self::uncertainty_ms`], so the stages still add up to the
    /// frame's time.
    pub prepare_ms: f64,
    /// The frame's own tracking uncertainty (features, MUNet and the adapter), for the
    /// occlusion test: its own time, beside the preparation.
    pub uncertainty_ms: f64,
    /// Motion-only BA against the newest keyframes: flow, consensus, robust solves.
    pub motion_ms: f64,
    /// The dense photometric refinement of the pose.
    pub refinement_ms: f64,
    /// A keyframe candidate's work: features, local BA, training the uncertainty, the window's
    /// upkeep; for a frame that was no candidate only the keyframe decision (microseconds).
    pub keyframe_ms: f64,
}

impl StageTimes {
    /// Each stage by the name reports and metrics give it: `prepare`, `uncertainty`, `motion`,
    /// `refinement`, `keyframe`.
    pub fn named(&self) -> [(&'static str, f64); 5] {
        [
            ("prepare", self.prepare_ms),
            ("uncertainty", self.uncertainty_ms),
            ("motion", self.motion_ms),
            ("refinement", self.refinement_ms),
            ("keyframe", self.keyframe_ms),
        ]
    }

    /// The sum of the stages.
    pub fn total_ms(&self) -> f64 {
        self.named().iter().map(|(_, ms)| ms).sum()
    }

    /// Adds `other` stage by stage (summing a run's frames).
    pub fn accumulate(&mut self, other: &Self) {
        self.prepare_ms += other.prepare_ms;
        self.uncertainty_ms += other.uncertainty_ms;
        self.motion_ms += other.motion_ms;
        self.refinement_ms += other.refinement_ms;
        self.keyframe_ms += other.keyframe_ms;
    }

    /// Every stage divided by `count` (a run's mean per frame); unchanged for 0.
    pub fn per(&self, count: usize) -> Self {
        let n = count.max(1) as f64;
        Self {
            prepare_ms: self.prepare_ms / n,
            uncertainty_ms: self.uncertainty_ms / n,
            motion_ms: self.motion_ms / n,
            refinement_ms: self.refinement_ms / n,
            keyframe_ms: self.keyframe_ms / n,
        }
    }
}

/// A stopwatch that hands out the time since its last lap, milliseconds.
#[derive(Debug)]
pub(crate) struct Laps(Instant);

impl Laps {
    pub(crate) fn start() -> Self {
        Self(Instant::now())
    }

    /// Milliseconds since the start or the previous lap.
    pub(crate) fn lap(&mut self) -> f64 {
        let now = Instant::now();
        let ms = (now - self.0).as_secs_f64() * 1e3;
        self.0 = now;
        ms
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_times_sum_accumulate_and_average_stage_by_stage() {
        let frame =
            StageTimes { prepare_ms: 1.0, uncertainty_ms: 2.0, motion_ms: 3.0, refinement_ms: 4.0, keyframe_ms: 5.0 };
        assert_eq!(frame.total_ms(), 15.0);
        assert_eq!(frame.named().map(|(_, ms)| ms), [1.0, 2.0, 3.0, 4.0, 5.0]);
        let mut run = StageTimes::default();
        run.accumulate(&frame);
        run.accumulate(&StageTimes { keyframe_ms: 1.0, ..frame });
        assert_eq!(run.per(2), StageTimes { keyframe_ms: 3.0, ..frame });
        assert_eq!(run.per(0), run);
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
