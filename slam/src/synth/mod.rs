//! Deterministic synthetic RGB-D scenes with exact ground truth.
//!
//! A furnished, richly textured 6 × 5 × 3 m room, optionally with box-shaped people walking
//! through it, seen by a hand-held pinhole camera moving along a TUM-like path (`xyz`,
//! `halfsphere`, `rpy`, `static`) at 30 Hz. Every frame is ray cast on demand and comes with the
//! exact camera pose, the mask of pixels showing a moving object, and the same view without the
//! moving objects, so trackers, dynamic-object masking and map renders can all be scored.
//!
//! Realism where trackers fail: Kinect-like depth noise (σ ≈ 1.5 mm · z²), quantised depth,
//! missing depth beyond 4.5 m, at edges and at random; colour noise; hand jitter; people that
//! cover 10–40 % of the view and sometimes nearly all of it. Everything is a pure function of the
//! [`SynthConfig`] and the frame index: the same configuration gives the same bytes every time,
//! on every machine (the random numbers are our own, see `rng`).
//!
//! ```
//! use scout_slam::synth::{SynthConfig, Synthesizer};
//! let config = SynthConfig { width: 32, height: 24, frames: 3, ..SynthConfig::default() };
//! let synth = Synthesizer::new(config).unwrap();
//! let frame = synth.frame(1);
//! assert_eq!(frame.color.data.len(), 32 * 24 * 3);
//! assert_eq!(synth.ground_truth().len(), 3);
//! ```

mod config;
mod motion;
mod noise;
mod render;
mod rng;
mod scene;
mod sensor;
mod texture;
mod tum;

#[cfg(test)]
mod tests;

pub use config::{CameraMotion, PRESETS, SynthConfig};
pub use tum::write_tum;

use nalgebra::Isometry3;

use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::image::{DepthImage, ImageF32, RgbImage};
use scene::Scene;

/// Depth PNG units per metre (TUM convention): a stored value of 5000 is one metre.
pub const DEPTH_SCALE: f64 = 5000.0;

/// Timestamp of frame 0, seconds (a TUM-like epoch, May 2011).
pub const EPOCH_S: f64 = 1_305_031_453.0;

/// One rendered frame with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthFrame {
    /// Frame index in the sequence.
    pub index: usize,
    /// Capture time, seconds: [`EPOCH_S`] + index / fps.
    pub timestamp_s: f64,
    /// Exact camera pose (camera to world; camera looks down +z, x right, y down).
    pub world_from_camera: Isometry3<f64>,
    /// The colour image as the sensor gives it (with colour noise).
    pub color: RgbImage,
    /// Sensor depth in metres, 0 where missing (noisy, quantised, range-limited, with dropouts).
    pub depth: DepthImage,
    /// Row-major, true where a moving object is the first surface hit at the pixel centre.
    pub dynamic_mask: Vec<bool>,
    /// The same view without the moving objects, noise-free colour.
    pub static_color: RgbImage,
    /// The same view without the moving objects: exact depth in metres along the optical axis,
    /// not quantised and not range-limited (every pixel sees the room).
    pub static_depth: DepthImage,
}

/// Renders frames of one synthetic sequence on demand.
#[derive(Debug, Clone)]
pub struct Synthesizer {
    config: SynthConfig,
    camera: PinholeCamera,
    scene: Scene,
}

impl Synthesizer {
    /// A synthesizer for `config`, after validating it.
    pub fn new(config: SynthConfig) -> Result<Synthesizer, EngineError> {
        config.validate()?;
        // TUM-like field of view at any size: 262.5 px focal length at 320×240, scaled per axis,
        // with the principal point at the image centre (pixel centres at integer coordinates).
        let sx = f64::from(config.width) / 320.0;
        let sy = f64::from(config.height) / 240.0;
        let camera = PinholeCamera::new(
            262.5 * sx,
            262.5 * sy,
            0.5 * f64::from(config.width) - 0.5,
            0.5 * f64::from(config.height) - 0.5,
            config.width,
            config.height,
        )?;
        let scene = Scene::new(config.motion, config.dynamic);
        Ok(Synthesizer { config, camera, scene })
    }

    /// The configuration this synthesizer renders.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The camera intrinsics (no distortion).
    pub fn camera(&self) -> PinholeCamera {
        self.camera
    }

    /// Number of frames in the sequence.
    pub fn len(&self) -> usize {
        self.config.frames
    }

    /// Whether the sequence has no frames (never, for a validated configuration).
    pub fn is_empty(&self) -> bool {
        self.config.frames == 0
    }

    /// Timestamp of frame `index`, seconds.
    pub fn timestamp_s(&self, index: usize) -> f64 {
        EPOCH_S + index as f64 / self.config.fps
    }

    /// Exact pose of frame `index`. Poses are defined for any index; past the end the motion
    /// simply continues.
    pub fn world_from_camera(&self, index: usize) -> Isometry3<f64> {
        motion::world_from_camera(self.config.motion, self.config.seed, index as f64 / self.config.fps)
    }

    /// Renders frame `index` (the same result on every call). Indices past the end continue the
    /// motion, as [`Synthesizer::world_from_camera`] does.
    pub fn frame(&self, index: usize) -> SynthFrame {
        let config = &self.config;
        let t_s = index as f64 / config.fps;
        let world_from_camera = self.world_from_camera(index);
        let people = self.scene.people_at(t_s);
        let view = render::render_view(&self.scene, &people, &self.camera, &world_from_camera);
        let (w, h) = (config.width, config.height);
        let frame = index as u64;
        let color = sensor::to_rgb8(&view.color, w, h, config.color_noise_sigma, config.seed, frame);
        let depth =
            sensor::to_sensor_depth(&view.depth_m, &view.cos_incidence, w, h, config.depth_noise, config.seed, frame);
        let static_color = sensor::to_rgb8(&view.static_color, w, h, 0.0, config.seed, frame);
        SynthFrame {
            index,
            timestamp_s: self.timestamp_s(index),
            world_from_camera,
            color,
            depth,
            dynamic_mask: view.dynamic,
            static_color,
            static_depth: ImageF32 { width: w, height: h, data: view.static_depth_m },
        }
    }

    /// `(timestamp, world_from_camera)` of every frame.
    pub fn ground_truth(&self) -> Vec<(f64, Isometry3<f64>)> {
        (0..self.len()).map(|i| (self.timestamp_s(i), self.world_from_camera(i))).collect()
    }
}
