//! `scout-synth`: deterministic synthetic RGB-D scenes with exact ground truth, for tests,
//! benchmarks and `scout synth`. Two generators share the engine's one random generator
//! (`scout_core::rng`): the preset scenes below, and the tiny test scenes of [`test_scene`].
//!
//! A furnished, richly textured 6 × 5 × 3 m room, optionally with box-shaped people walking
//! through it, seen by a hand-held pinhole camera moving along a TUM-like path (`xyz`,
//! `halfsphere`, `rpy`, `static`) at 30 Hz. Every frame is ray cast on demand and comes with the
//! exact camera pose, the mask of pixels showing a moving object, and the same view without the
//! moving objects, so trackers, dynamic-object masking and map renders can all be scored.
//!
//! Realism where trackers fail: Kinect-like depth noise (σ ≈ 1.5 mm · z²), quantised depth,
//! missing depth beyond 4.5 m, at edges and at random; colour noise; hand jitter; people that
//! cover 10–40 % of the view and sometimes nearly all of it. Variants for evaluation (see
//! [`SynthConfig`] and [`PRESETS`]): noise or flat textures, people who stop, turn and walk up to
//! the camera, faster camera paths, auto-exposure, motion blur, depth holes on dark and glossy
//! surfaces; with their defaults every frame is the same as without them. Everything is a pure function of the
//! [`SynthConfig`] and the frame index: the same configuration gives the same bytes every time,
//! on every machine (the random numbers are our own, see `rng`).
//!
//! ```
//! use scout_synth::{SynthConfig, Synthesizer};
//! let config = SynthConfig { width: 32, height: 24, frames: 3, ..SynthConfig::default() };
//! let synth = Synthesizer::new(config).unwrap();
//! let frame = synth.frame(1);
//! assert_eq!(frame.color.data.len(), 32 * 24 * 3);
//! assert_eq!(synth.ground_truth().len(), 3);
//! ```

mod config;
mod error;
mod motion;
mod noise;
mod render;
mod rng;
mod scene;
mod sensor;
mod texture;
mod tum;

pub mod test_scene;

#[cfg(test)]
mod tests;

pub use config::{CameraMotion, MoverPaths, PRESETS, SynthConfig, TextureStyle, preset_description};
pub use error::SynthError;
pub use tum::write_tum;

use nalgebra::Isometry3;

use scene::Scene;
use scout_core::geom::PinholeCamera;
use scout_core::image::{DepthImage, ImageF32, RgbImage};

/// Depth PNG units per metre (TUM convention): a stored value of 5000 is one metre.
pub const DEPTH_SCALE: f64 = 5000.0;

/// Timestamp of frame 0, seconds (a TUM-like epoch, May 2011).
pub const EPOCH_S: f64 = 1_305_031_453.0;

/// Spacing of the auto-exposure knots, seconds.
const EXPOSURE_KNOT_S: f64 = 2.0;
/// Stream tag of the auto-exposure knots.
const TAG_EXPOSURE: u64 = 0x4558_504f;

/// One rendered frame with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthFrame {
    /// Frame index in the sequence.
    pub index: usize,
    /// Capture time, seconds: [`EPOCH_S`] + index / fps.
    pub timestamp_s: f64,
    /// Exact camera pose (camera to world; camera looks down +z, x right, y down).
    pub world_from_camera: Isometry3<f64>,
    /// The colour image as the sensor gives it (with colour noise, and the exposure gain and
    /// motion blur of the variants that have them).
    pub color: RgbImage,
    /// Sensor depth in metres, 0 where missing (noisy, quantised, range-limited, with dropouts).
    pub depth: DepthImage,
    /// Row-major, true where a moving object is the first surface hit at the pixel centre.
    pub dynamic_mask: Vec<bool>,
    /// The same view without the moving objects, noise-free colour (with the exposure gain, if
    /// any, but never blurred: the sharp mid-exposure view).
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
    pub fn new(config: SynthConfig) -> Result<Synthesizer, SynthError> {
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
        let scene = Scene::new(&config);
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
        self.pose_at_time(index as f64 / self.config.fps)
    }

    /// The camera pose `t_s` seconds after the first frame (sub-frame times for motion blur).
    fn pose_at_time(&self, t_s: f64) -> Isometry3<f64> {
        motion::world_from_camera(self.config.motion, self.config.motion_speed, self.config.seed, t_s)
    }

    /// The auto-exposure gain of frame `index`: 1 without [`SynthConfig::auto_exposure`];
    /// with it a smooth curve through seeded knots every 2 s that alternate between dark
    /// (×0.60–×0.85, even knots, frame 0 included) and bright (×1.20–×1.50, odd knots),
    /// eased in and out (so the gain rests briefly at each knot and changes by at most about
    /// 3 % per frame at 30 Hz). Pure arithmetic: the same bits on every platform.
    pub fn exposure_gain(&self, index: usize) -> f32 {
        if !self.config.auto_exposure {
            return 1.0;
        }
        let x = index as f64 / self.config.fps / EXPOSURE_KNOT_S;
        let k = x.floor();
        let f = x - k;
        let knot = |k: u64| {
            let u = rng::SplitMix64::new(rng::stream_seed(self.config.seed, TAG_EXPOSURE, k)).next_f64();
            if k.is_multiple_of(2) { 0.60 + 0.25 * u } else { 1.20 + 0.30 * u }
        };
        let k = k as u64;
        let ease = f * f * (3.0 - 2.0 * f);
        let (a, b) = (knot(k), knot(k + 1));
        (a + (b - a) * ease) as f32
    }

    /// Renders frame `index` (the same result on every call). Indices past the end continue the
    /// motion, as [`Synthesizer::world_from_camera`] does.
    pub fn frame(&self, index: usize) -> SynthFrame {
        let config = &self.config;
        let t_s = index as f64 / config.fps;
        let world_from_camera = self.world_from_camera(index);
        let people = self.scene.people_at(t_s);
        let mut view = render::render_view(&self.scene, &people, &self.camera, &world_from_camera);
        let (w, h) = (config.width, config.height);
        let frame = index as u64;
        if config.motion_blur_samples >= 2 {
            // Sub-frames evenly over one frame interval centred on t_s: the mid-exposure pose is
            // the frame's ground truth. Only the colour is blurred.
            let n = config.motion_blur_samples;
            let weight = 1.0 / n as f32;
            let mut sum = vec![[0.0f32; 3]; view.color.len()];
            for k in 0..n {
                let sub_t_s = t_s + ((f64::from(k) + 0.5) / f64::from(n) - 0.5) / config.fps;
                let sub_people = self.scene.people_at(sub_t_s);
                let sub = render::render_view(&self.scene, &sub_people, &self.camera, &self.pose_at_time(sub_t_s));
                for (acc, c) in sum.iter_mut().zip(&sub.color) {
                    for channel in 0..3 {
                        acc[channel] += weight * c[channel];
                    }
                }
            }
            view.color = sum;
        }
        if config.auto_exposure {
            let gain = self.exposure_gain(index);
            for c in view.color.iter_mut().chain(view.static_color.iter_mut()) {
                *c = [c[0] * gain, c[1] * gain, c[2] * gain];
            }
        }
        let color = sensor::to_rgb8(&view.color, w, h, config.color_noise_sigma, config.seed, frame);
        let holes =
            config.depth_holes.then_some(sensor::HoleSurfaces { albedo_luma: &view.albedo_luma, glossy: &view.glossy });
        let depth = sensor::to_sensor_depth(
            &view.depth_m,
            &view.cos_incidence,
            w,
            h,
            config.depth_noise,
            holes,
            config.seed,
            frame,
        );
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
