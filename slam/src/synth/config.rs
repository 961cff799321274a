//! What to synthesise: image size, length, camera motion, moving people, noise, and the presets.

use crate::EngineError;

/// Hand-held camera paths modelled on the TUM RGB-D sequences of the same names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraMotion {
    /// Translation back and forth along the camera's own axes (about ±0.3 m) with small rotations.
    Xyz,
    /// Moving over part of a sphere of 1.2 m radius around the table, always looking at it.
    Halfsphere,
    /// Mostly rotation in place: yaw, pitch and roll of 10–16°.
    Rpy,
    /// Held still: only hand tremor.
    Static,
}

/// Configuration of a [`super::Synthesizer`].
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Image width in pixels; intrinsics scale with it (262.5 px focal length at 320).
    pub width: u32,
    /// Image height in pixels; intrinsics scale with it (262.5 px focal length at 240).
    pub height: u32,
    /// Number of frames.
    pub frames: usize,
    /// Frame rate in Hz; frame `i` is taken at `i / fps` seconds after the epoch.
    pub fps: f64,
    /// The camera path.
    pub motion: CameraMotion,
    /// Whether people walk through the room. Which people depends on `motion`: each path has a
    /// set chosen to cross its view (two for `Xyz`, `Rpy` and `Static`, four for `Halfsphere`,
    /// one of them passing right in front of the camera).
    pub dynamic: bool,
    /// Seed of everything random: sensor noise, dropouts and hand jitter. The room and its
    /// textures are the same for every seed.
    pub seed: u64,
    /// Kinect-like depth noise (σ = 1.5 mm · z²) and random / edge / grazing-angle dropouts.
    /// Without it depth is exact apart from the range limits and the 1/5000 m quantisation.
    pub depth_noise: bool,
    /// Standard deviation of the colour noise, in units of full scale (2/255 by default); 0 = none.
    pub color_noise_sigma: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            frames: 120,
            fps: 30.0,
            motion: CameraMotion::Xyz,
            dynamic: false,
            seed: 7,
            depth_noise: true,
            color_noise_sigma: 2.0 / 255.0,
        }
    }
}

/// Names accepted by [`SynthConfig::preset`].
pub const PRESETS: &[&str] = &[
    "static_xyz",
    "static_halfsphere",
    "static_rpy",
    "static_static",
    "dynamic_walk",
    "dynamic_crowd",
    "dynamic_static_cam",
    "dynamic_rpy",
];

/// Frames in a preset: ten seconds at 30 Hz, long enough for people to cross the view.
const PRESET_FRAMES: usize = 300;

impl SynthConfig {
    /// A named scenario (see [`PRESETS`]), at the default size and seed; `None` for an unknown name.
    ///
    /// - `static_xyz`, `static_halfsphere`, `static_rpy`, `static_static`: the empty room.
    /// - `dynamic_walk`: `Xyz` camera, two people walking.
    /// - `dynamic_crowd`: `Halfsphere` camera, four people, one passing close enough to fill
    ///   most of the view for a few frames.
    /// - `dynamic_static_cam`: `Static` camera, two people walking.
    /// - `dynamic_rpy`: `Rpy` camera, two people walking.
    pub fn preset(name: &str) -> Option<SynthConfig> {
        let (motion, dynamic) = match name {
            "static_xyz" => (CameraMotion::Xyz, false),
            "static_halfsphere" => (CameraMotion::Halfsphere, false),
            "static_rpy" => (CameraMotion::Rpy, false),
            "static_static" => (CameraMotion::Static, false),
            "dynamic_walk" => (CameraMotion::Xyz, true),
            "dynamic_crowd" => (CameraMotion::Halfsphere, true),
            "dynamic_static_cam" => (CameraMotion::Static, true),
            "dynamic_rpy" => (CameraMotion::Rpy, true),
            _ => return None,
        };
        Some(SynthConfig { frames: PRESET_FRAMES, motion, dynamic, ..SynthConfig::default() })
    }

    /// Checks that the configuration can be rendered.
    pub fn validate(&self) -> Result<(), EngineError> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(EngineError::InvalidInput(format!(
                "synthetic image size {}x{} must be between 1x1 and 4096x4096",
                self.width, self.height
            )));
        }
        if self.frames == 0 || self.frames > 1_000_000 {
            return Err(EngineError::InvalidInput(format!(
                "synthetic sequence length {} must be between 1 and 1000000 frames",
                self.frames
            )));
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1000.0) {
            return Err(EngineError::InvalidInput(format!("frame rate {} Hz must be in (0, 1000]", self.fps)));
        }
        if !(self.color_noise_sigma.is_finite() && (0.0..=0.5).contains(&self.color_noise_sigma)) {
            return Err(EngineError::InvalidInput(format!(
                "colour noise sigma {} must be in [0, 0.5]",
                self.color_noise_sigma
            )));
        }
        Ok(())
    }
}
