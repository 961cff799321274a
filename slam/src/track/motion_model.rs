//! The constant-velocity motion model both trackers start a frame from: the last relative
//! motion applied once more.
//!
//! Poses may be `camera_from_world` or `world_from_camera`, as long as one model holds one kind:
//! the prediction `last · before⁻¹ · last` is the same motion either way (inverting it gives the
//! other convention's formula).

use nalgebra::Isometry3;

use crate::geom::se3::renormalized;

/// The last two poses of a session's frames.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConstantVelocity {
    /// The pose before the last, and the last.
    poses: [Option<Isometry3<f64>>; 2],
}

impl ConstantVelocity {
    /// A model that has seen `before` and `last` (either may be missing).
    pub fn from_poses(poses: [Option<Isometry3<f64>>; 2]) -> Self {
        Self { poses }
    }

    /// The pose before the last, and the last.
    pub fn poses(&self) -> [Option<Isometry3<f64>>; 2] {
        self.poses
    }

    /// Records the newest frame's pose.
    pub fn push(&mut self, pose: Isometry3<f64>) {
        self.poses = [self.poses[1], Some(pose)];
    }

    /// Forgets the motion and starts again at `pose` (the first frame of a session).
    pub fn restart_at(&mut self, pose: Isometry3<f64>) {
        self.poses = [None, Some(pose)];
    }

    /// The next frame's predicted pose: the last motion once more; the last pose after a single
    /// frame; the identity before any.
    pub fn predict(&self) -> Isometry3<f64> {
        match self.poses {
            [Some(before), Some(last)] => renormalized(last * before.inverse() * last),
            [_, Some(last)] => last,
            _ => Isometry3::identity(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn pose(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 0.1 * x, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
    }

    #[test]
    fn predicts_the_last_motion_once_more() {
        let mut model = ConstantVelocity::default();
        assert_eq!(model.predict(), Isometry3::identity());
        model.push(pose(0.0, 0.0));
        assert_eq!(model.predict(), pose(0.0, 0.0));
        model.push(pose(0.1, 0.05));
        let predicted = model.predict();
        // The motion from the last pose to the prediction equals the motion from before to last.
        let step = pose(0.0, 0.0).inverse() * pose(0.1, 0.05);
        let predicted_step = pose(0.1, 0.05).inverse() * predicted;
        let (a, b) = (step.to_homogeneous(), predicted_step.to_homogeneous());
        assert!((a - b).abs().max() < 1e-12, "{a} vs {b}");
    }

    #[test]
    fn the_prediction_is_the_same_motion_in_either_pose_convention() {
        let mut world_from_camera = ConstantVelocity::default();
        let mut camera_from_world = ConstantVelocity::default();
        for p in [pose(0.2, 0.1), pose(0.25, 0.18)] {
            world_from_camera.push(p);
            camera_from_world.push(p.inverse());
        }
        let difference = world_from_camera.predict() * camera_from_world.predict();
        assert!(difference.to_homogeneous().abs().max() - 1.0 < 1e-12);
        assert!(difference.translation.vector.norm() < 1e-12 && difference.rotation.angle() < 1e-12);
    }

    #[test]
    fn restarting_forgets_the_motion() {
        let mut model = ConstantVelocity::from_poses([Some(pose(0.0, 0.0)), Some(pose(1.0, 0.3))]);
        model.restart_at(Isometry3::identity());
        assert_eq!(model.predict(), Isometry3::identity());
        assert_eq!(model.poses(), [None, Some(Isometry3::identity())]);
    }
}
