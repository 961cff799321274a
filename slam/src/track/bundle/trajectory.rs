//! Every frame's pose under the current keyframe estimates: frames are kept relative to the
//! keyframe they were tracked against, and follow BA's corrections of the keyframes around them.

use nalgebra::Isometry3;

use super::BundleTracker;
use crate::geom::se3;
use crate::geom::se3::renormalized;

/// One tracked frame as the tracker remembers it (small: no image).
#[derive(Debug, Clone)]
pub(super) struct FrameRecord {
    pub(super) timestamp_s: f64,
    /// Keyframe the frame was tracked against.
    pub(super) reference: usize,
    /// Its pose relative to that keyframe at tracking time.
    pub(super) reference_from_camera: Isometry3<f64>,
    /// The reference keyframe's `camera_from_world` when the frame was tracked.
    pub(super) reference_at_tracking: Isometry3<f64>,
    /// The keyframe this frame is, if any.
    pub(super) keyframe: Option<usize>,
}

impl BundleTracker {
    /// Replaces the poses of the frames that coasted through an occlusion, extrapolations of
    /// the motion before it, by the geodesic between the last frame measured before the
    /// occlusion and the first one after (`camera_from_world` at `timestamp_s`), by time. No
    /// keyframe was added while coasting, so both ends are in the same world frame.
    pub(super) fn reinterpolate_coasted(&mut self, timestamp_s: f64, camera_from_world: &Isometry3<f64>) {
        let run = std::mem::take(&mut self.coasted_run);
        if run == 0 {
            return;
        }
        let Some(before) = self.frames.len().checked_sub(run + 1) else { return };
        self.poses_moved_from(before + 1);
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

    /// Notes that the poses of frames `first..` may have changed (a solve, a re-interpolation).
    pub(super) fn poses_moved_from(&mut self, first: usize) {
        self.moved_from = Some(self.moved_from.map_or(first, |moved| moved.min(first)));
    }

    /// The first frame whose pose may have changed since the last call, if any did; a host that
    /// mirrors the trajectory refreshes [`Self::trajectory_from`] that frame on.
    pub fn take_moved_from(&mut self) -> Option<usize> {
        self.moved_from.take()
    }

    /// `world_from_camera` of every frame under the current keyframe estimates: keyframes
    /// directly; other frames through their reference keyframe, with the BA corrections of the
    /// keyframes before and after them interpolated on SE(3) by time.
    pub fn trajectory(&self) -> Vec<(f64, Isometry3<f64>, Option<usize>)> {
        self.trajectory_from(0)
    }

    /// The newest frame's pose as [`Self::trajectory`] gives it.
    pub fn newest_pose(&self) -> Option<Isometry3<f64>> {
        let newest = self.frames.len().checked_sub(1)?;
        self.trajectory_from(newest).first().map(|(_, pose, _)| *pose)
    }

    /// [`Self::trajectory`] of frames `first..` only (empty past the end).
    pub fn trajectory_from(&self, first: usize) -> Vec<(f64, Isometry3<f64>, Option<usize>)> {
        // World-frame correction of keyframe k since `at_tracking`: now · then⁻¹ (world from world).
        let correction = |k: usize, then: &Isometry3<f64>| -> Isometry3<f64> {
            self.graph.keyframes[k].camera_from_world.inverse() * *then
        };
        let first = first.min(self.frames.len());
        // The next keyframe of each frame from `first` on (it lies after the frame).
        let mut next_keyframe: Vec<Option<usize>> = vec![None; self.frames.len() - first];
        let mut upcoming = None;
        for (i, frame) in self.frames.iter().enumerate().skip(first).rev() {
            next_keyframe[i - first] = upcoming;
            if frame.keyframe.is_some() {
                upcoming = Some(i);
            }
        }
        self.frames
            .iter()
            .enumerate()
            .skip(first)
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
                let corrected = match next_keyframe[i - first].and_then(|n| self.frames[n].keyframe.map(|k| (n, k))) {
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
