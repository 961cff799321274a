//! The dense odometry run as a session's tracker (the `fast` profile): each frame rectified as
//! the BA tracker's input preparation does, started from the constant-velocity prediction,
//! tracked frame to keyframe by [`DirectOdometry`], and the keyframe's world pose kept. The
//! pipeline only hands it validated frames.

use nalgebra::Isometry3;

use super::motion_model::ConstantVelocity;
use super::odometry::{DirectOdometry, OdometryConfig};
use super::tracked::{TrackedFrame, TrackingStatus};
use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::geom::se3::renormalized;
use crate::image::pyramid::RgbdPyramid;
use crate::image::undistort::Undistorter;
use crate::image::{DepthImage, RgbImage};

/// A new keyframe's colour and depth as the odometry tracked them (rectified).
pub type KeyframeImages = (RgbImage, DepthImage);

/// The odometry's state for one session.
pub struct OdometryTracker {
    odometry: DirectOdometry,
    /// The camera frames come from, and the remap of a distorted one to its rectified camera.
    camera: PinholeCamera,
    undistorter: Option<Undistorter>,
    world_from_keyframe: Isometry3<f64>,
    keyframe_count: usize,
    /// `world_from_camera` of the last two frames.
    motion: ConstantVelocity,
}

impl OdometryTracker {
    /// A tracker for frames from `camera`; validates the config.
    pub fn new(camera: &PinholeCamera, config: OdometryConfig) -> Result<Self, EngineError> {
        Ok(Self {
            odometry: DirectOdometry::new(config)?,
            camera: *camera,
            undistorter: Undistorter::new(camera)?,
            world_from_keyframe: Isometry3::identity(),
            keyframe_count: 0,
            motion: ConstantVelocity::default(),
        })
    }

    /// Keyframes so far.
    pub fn keyframe_count(&self) -> usize {
        self.keyframe_count
    }

    /// The camera the odometry tracks in (the rectified one for a distorted camera).
    pub fn tracking_camera(&self) -> PinholeCamera {
        self.undistorter.as_ref().map_or(self.camera, Undistorter::rectified_camera)
    }

    /// Tracks a frame whose sizes the caller has checked against the camera. With
    /// `keep_keyframe_images`, a new keyframe's rectified colour and depth come back (for the
    /// mapper). Nothing changes when it fails.
    pub fn track(
        &mut self,
        color: &RgbImage,
        depth: &DepthImage,
        keep_keyframe_images: bool,
    ) -> Result<(TrackedFrame, Option<KeyframeImages>), EngineError> {
        let rectified;
        let (camera, color, depth) = match &self.undistorter {
            Some(undistorter) => {
                rectified = (undistorter.undistort_rgb(color)?, undistorter.undistort_depth(depth)?);
                (undistorter.rectified_camera(), &rectified.0, &rectified.1)
            }
            None => (self.camera, color, depth),
        };
        let pyramid = self.odometry.build_pyramid(&camera, color, depth)?;
        let images = || keep_keyframe_images.then(|| (color.clone(), depth.clone()));
        if self.keyframe_count == 0 {
            self.odometry.set_keyframe(&pyramid);
            self.world_from_keyframe = Isometry3::identity();
            self.keyframe_count = 1;
            self.motion.restart_at(Isometry3::identity());
            return Ok((TrackedFrame::first(), images()));
        }
        let initial = self.motion.predict().inverse() * self.world_from_keyframe;
        let tracked = self.odometry.track(&pyramid, &initial)?;
        let world_from_camera = renormalized(self.world_from_keyframe * tracked.camera_from_keyframe.inverse());
        let mut reference_keyframe = self.keyframe_count - 1;
        if tracked.wants_keyframe {
            self.odometry.set_keyframe_tracked(&pyramid, &tracked.camera_from_keyframe);
            self.world_from_keyframe = world_from_camera;
            reference_keyframe = self.keyframe_count;
            self.keyframe_count += 1;
        }
        self.motion.push(world_from_camera);
        let result = TrackedFrame {
            world_from_camera,
            keyframe: tracked.wants_keyframe.then_some(reference_keyframe),
            reference_keyframe,
            mean_flow_px: tracked.mean_flow_px,
            inlier_ratio: tracked.inlier_ratio,
            iterations: tracked.iterations,
            u_track: None,
            // The odometry has no lost test of its own: its pose is always its best estimate.
            tracking: TrackingStatus::Ok,
            stages: None,
        };
        Ok((result, if tracked.wants_keyframe { images() } else { None }))
    }

    /// Takes a frame tracked before a restart (a journal record) as the newest pose of the
    /// motion model.
    pub fn append_restored_frame(&mut self, world_from_camera: &Isometry3<f64>) {
        self.motion.push(*world_from_camera);
    }

    /// What a checkpoint keeps beyond the trajectory: the keyframe's world pose and its pyramid.
    pub fn checkpoint_state(&self) -> (Isometry3<f64>, Option<&RgbdPyramid>) {
        (self.world_from_keyframe, self.odometry.reference())
    }

    /// Pyramid levels of the keyframes the odometry makes.
    pub fn pyramid_levels(&self) -> u32 {
        self.odometry.config().pyramid_levels
    }

    /// Continues from a checkpoint: `keyframe_count` keyframes, the newest at
    /// `world_from_keyframe` with `reference` as its pyramid, and the last two frame poses.
    pub fn restore(
        &mut self,
        world_from_keyframe: Isometry3<f64>,
        keyframe_count: usize,
        reference: Option<&RgbdPyramid>,
        last_poses: [Option<Isometry3<f64>>; 2],
    ) {
        self.world_from_keyframe = world_from_keyframe;
        self.keyframe_count = keyframe_count;
        if let Some(pyramid) = reference {
            self.odometry.set_keyframe(pyramid);
        }
        self.motion = ConstantVelocity::from_poses(last_poses);
    }
}
