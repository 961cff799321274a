//! One session's engine state: decoded frames in, poses out.
//!
//! [`Pipeline`] is the single entry point that the server's session actor and `scout run` call.
//! It validates each frame before touching any state, tracks it against the current keyframe
//! with [`DirectOdometry`], applies the keyframe policy, and records a [`FrameResult`] per frame.
//! Memory stays bounded: only the current keyframe's selected points are kept, plus a small
//! result per frame.

use std::time::Instant;

use nalgebra::Isometry3;

use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::image::{DepthImage, RgbImage};
use crate::track::{DirectOdometry, OdometryConfig};

/// Configuration of a [`Pipeline`].
#[derive(Debug, Clone, Default)]
pub struct PipelineConfig {
    /// The tracker's tuning.
    pub odometry: OdometryConfig,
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
}

/// One session's tracking state.
#[derive(Debug)]
pub struct Pipeline {
    camera: PinholeCamera,
    config: PipelineConfig,
    odometry: DirectOdometry,
    world_from_keyframe: Isometry3<f64>,
    keyframe_count: usize,
    trajectory: Vec<FrameResult>,
}

impl Pipeline {
    /// A pipeline for frames from `camera`; validates the camera and the config. Lens distortion
    /// on the camera is not applied: frames must already be undistorted.
    pub fn new(camera: PinholeCamera, config: PipelineConfig) -> Result<Self, EngineError> {
        camera.validate()?;
        let odometry = DirectOdometry::new(config.odometry.clone())?;
        if camera.distortion.is_some_and(|d| !d.is_zero()) {
            tracing::warn!("camera has lens distortion; the tracker assumes undistorted frames");
        }
        Ok(Self {
            camera,
            config,
            odometry,
            world_from_keyframe: Isometry3::identity(),
            keyframe_count: 0,
            trajectory: Vec::new(),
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
        let depth = self.validate(&frame)?;
        let started = Instant::now();
        // Everything fallible happens before the first mutation below.
        let pyramid = self.odometry.build_pyramid(&self.camera, &frame.color, depth)?;
        let result = if self.trajectory.is_empty() {
            self.odometry.set_keyframe(&pyramid);
            self.world_from_keyframe = Isometry3::identity();
            self.keyframe_count = 1;
            FrameResult {
                sequence: frame.sequence,
                timestamp_s: frame.timestamp_s,
                world_from_camera: Isometry3::identity(),
                is_keyframe: true,
                keyframe_index: 0,
                iterations: 0,
                inlier_ratio: 1.0,
                mean_flow_px: 0.0,
                compute_ms: 0.0,
            }
        } else {
            let world_from_predicted = self.predict();
            let initial = world_from_predicted.inverse() * self.world_from_keyframe;
            let tracked = self.odometry.track(&pyramid, &initial)?;
            let world_from_camera = self.world_from_keyframe * tracked.camera_from_keyframe.inverse();
            let mut keyframe_index = self.keyframe_count as u32 - 1;
            if tracked.wants_keyframe {
                self.odometry.set_keyframe(&pyramid);
                self.world_from_keyframe = world_from_camera;
                keyframe_index = self.keyframe_count as u32;
                self.keyframe_count += 1;
            }
            FrameResult {
                sequence: frame.sequence,
                timestamp_s: frame.timestamp_s,
                world_from_camera,
                is_keyframe: tracked.wants_keyframe,
                keyframe_index,
                iterations: tracked.iterations,
                inlier_ratio: tracked.inlier_ratio,
                mean_flow_px: tracked.mean_flow_px,
                compute_ms: 0.0,
            }
        };
        let result = FrameResult { compute_ms: started.elapsed().as_secs_f64() * 1e3, ..result };
        tracing::debug!(
            sequence = result.sequence,
            keyframe = result.is_keyframe,
            iterations = result.iterations,
            inlier_ratio = result.inlier_ratio,
            mean_flow_px = result.mean_flow_px,
            compute_ms = result.compute_ms,
            "tracked frame"
        );
        self.trajectory.push(result.clone());
        Ok(result)
    }

    /// Every processed frame, in order.
    pub fn trajectory(&self) -> &[FrameResult] {
        &self.trajectory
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

    /// Checks a frame against the camera and the session; returns its depth.
    fn validate<'a>(&self, frame: &'a InputFrame) -> Result<&'a DepthImage, EngineError> {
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
        Ok(depth)
    }

    /// Constant-velocity prediction of the new frame's `world_from_camera`: the last relative
    /// motion applied once more (identity motion after a single frame).
    fn predict(&self) -> Isometry3<f64> {
        match self.trajectory.as_slice() {
            [.., before, last] => {
                let last_from_before = last.world_from_camera.inverse() * before.world_from_camera;
                last.world_from_camera * last_from_before.inverse()
            }
            [last] => last.world_from_camera,
            [] => Isometry3::identity(),
        }
    }
}
