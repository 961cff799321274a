//! TUM RGB-D layout: `rgb.txt`, `depth.txt`, `groundtruth.txt`, timestamp association, and the
//! TUM trajectory format (`timestamp tx ty tz qx qy qz qw`).

use nalgebra::Isometry3;

/// One pose of a trajectory: a timestamp in seconds and the camera-to-world transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryEntry {
    /// Timestamp, seconds (TUM files use Unix time with sub-millisecond digits).
    pub timestamp_s: f64,
    /// Pose of the camera in the world frame.
    pub world_from_camera: Isometry3<f64>,
}
