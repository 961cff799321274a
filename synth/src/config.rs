//! What to synthesise: image size, length, camera motion, moving people, noise, and the presets.

use crate::SynthError;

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

/// How the room and its furniture are textured (people always wear their clothes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TextureStyle {
    /// The furnished look: multi-scale detail plus planks, tiles, posters, books, panels.
    #[default]
    Rich,
    /// Fine-grained high-frequency noise on every room and furniture surface (8–512 cycles per
    /// metre, weighted to the finest octaves a pixel resolves: grain of a few pixels and a
    /// brightness standard deviation of about a third at any distance), over one plain colour
    /// per surface: no structure but geometry edges and the noise itself.
    Noise,
    /// Large uniform colour patches (about 1 m square, brightness ±20 % between patches) with
    /// almost no detail (3 % low-frequency shading): wide textureless areas.
    Flat,
}

/// How the people move, when [`SynthConfig::dynamic`] is set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MoverPaths {
    /// Closed loops walked at constant speed, a set per camera path (see [`SynthConfig::dynamic`]).
    #[default]
    Loops,
    /// Two people with a script of stop / turn / approach segments, laid out in front of the
    /// `Xyz` / `Rpy` / `Static` home position: each walks in from the side, stops, turns to face
    /// the camera, walks toward it and stops about a metre away (filling up to about 45 % of
    /// the view), turns around, walks away, turns and leaves, then is out of the room for a
    /// while. The second mirrors the first from the other side, half a period (7 s) later.
    Approach,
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
    /// Whether people walk through the room. With the default [`MoverPaths::Loops`] which people
    /// depends on `motion`: each path has a set chosen to cross its view (two for `Xyz`, `Rpy`
    /// and `Static`, four for `Halfsphere`, one of them passing right in front of the camera).
    pub dynamic: bool,
    /// Seed of everything random: sensor noise, dropouts and hand jitter. The room and its
    /// textures are the same for every seed.
    pub seed: u64,
    /// Kinect-like depth noise (σ = 1.5 mm · z²) and random / edge / grazing-angle dropouts.
    /// Without it depth is exact apart from the range limits and the 1/5000 m quantisation.
    pub depth_noise: bool,
    /// Standard deviation of the colour noise, in units of full scale (2/255 by default); 0 = none.
    pub color_noise_sigma: f32,
    /// How the room's surfaces are textured.
    pub texture: TextureStyle,
    /// How the people move (used only with `dynamic`).
    pub movers: MoverPaths,
    /// Speed factor of the camera path: the same path swept `motion_speed` times as fast (1 =
    /// the TUM-like default). Hand jitter keeps its own pace.
    pub motion_speed: f64,
    /// Auto-exposure: the colour of each frame is multiplied by a smooth gain between 0.6 and 1.5
    /// (see [`super::Synthesizer::exposure_gain`]) before noise and 8-bit clipping; the static
    /// view gets the same gain, so it stays comparable with the colour image.
    pub auto_exposure: bool,
    /// Motion blur: with `n ≥ 2` the colour image is the average of `n` sub-frame renders (camera
    /// and people moved) spread evenly over an exposure of one frame interval centred on the
    /// frame's time, so the ground-truth pose is the mid-exposure pose. Depth, the dynamic mask
    /// and the static views stay sharp at that mid-exposure instant. 0 or 1 = no blur.
    pub motion_blur_samples: u32,
    /// Depth holes on dark and glossy surfaces: no depth where the surface's albedo is dark
    /// (always below a luma of 0.10, increasingly often up to 0.25), and on glossy surfaces (the
    /// floor, the table top, the wardrobe and the sideboard) at grazing angles (`|cos| < 0.5`,
    /// always below 0.3) or seen nearly head-on (`|cos| > 0.985`, the projector's specular spot).
    pub depth_holes: bool,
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
            texture: TextureStyle::Rich,
            movers: MoverPaths::Loops,
            motion_speed: 1.0,
            auto_exposure: false,
            motion_blur_samples: 0,
            depth_holes: false,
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
    "noise_texture_walk",
    "flat_texture_halfsphere",
    "big_movers",
    "halfsphere_fast",
    "rpy_fast",
    "exposure_walk",
    "blur_walk",
    "depth_holes_walk",
];

/// Speed factor of `halfsphere_fast`: about 0.30 m/s and 15°/s on average (TUM fr3
/// halfsphere: 0.18–0.22 m/s, 18–19°/s; our sphere is larger, so at the same turn rate the
/// camera would travel faster: the factor meets the two ranges at their ends).
pub(crate) const HALFSPHERE_FAST_SPEED: f64 = 1.4;
/// Speed factor of `rpy_fast`: about 45°/s on average (TUM fr1 rpy: 50°/s).
pub(crate) const RPY_FAST_SPEED: f64 = 2.2;
/// Sub-frame renders of `blur_walk`.
pub(crate) const BLUR_WALK_SAMPLES: u32 = 5;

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
    ///
    /// Variants for evaluation, all with people (see [`preset_description`]):
    ///
    /// - `noise_texture_walk`: `dynamic_walk` with [`TextureStyle::Noise`].
    /// - `flat_texture_halfsphere`: `dynamic_crowd` with [`TextureStyle::Flat`].
    /// - `big_movers`: `Xyz` camera, [`MoverPaths::Approach`] people.
    /// - `halfsphere_fast`, `rpy_fast`: `dynamic_crowd` and `dynamic_rpy` at TUM speeds
    ///   ([`SynthConfig::motion_speed`] 1.4 and 2.2).
    /// - `exposure_walk`: `dynamic_walk` with [`SynthConfig::auto_exposure`].
    /// - `blur_walk`: `dynamic_walk` with 5-sample [`SynthConfig::motion_blur_samples`].
    /// - `depth_holes_walk`: `dynamic_walk` with [`SynthConfig::depth_holes`].
    pub fn preset(name: &str) -> Option<SynthConfig> {
        let base = |motion, dynamic| SynthConfig { frames: PRESET_FRAMES, motion, dynamic, ..SynthConfig::default() };
        let walk = base(CameraMotion::Xyz, true);
        Some(match name {
            "static_xyz" => base(CameraMotion::Xyz, false),
            "static_halfsphere" => base(CameraMotion::Halfsphere, false),
            "static_rpy" => base(CameraMotion::Rpy, false),
            "static_static" => base(CameraMotion::Static, false),
            "dynamic_walk" => walk,
            "dynamic_crowd" => base(CameraMotion::Halfsphere, true),
            "dynamic_static_cam" => base(CameraMotion::Static, true),
            "dynamic_rpy" => base(CameraMotion::Rpy, true),
            "noise_texture_walk" => SynthConfig { texture: TextureStyle::Noise, ..walk },
            "flat_texture_halfsphere" => {
                SynthConfig { texture: TextureStyle::Flat, ..base(CameraMotion::Halfsphere, true) }
            }
            "big_movers" => SynthConfig { movers: MoverPaths::Approach, ..walk },
            "halfsphere_fast" => {
                SynthConfig { motion_speed: HALFSPHERE_FAST_SPEED, ..base(CameraMotion::Halfsphere, true) }
            }
            "rpy_fast" => SynthConfig { motion_speed: RPY_FAST_SPEED, ..base(CameraMotion::Rpy, true) },
            "exposure_walk" => SynthConfig { auto_exposure: true, ..walk },
            "blur_walk" => SynthConfig { motion_blur_samples: BLUR_WALK_SAMPLES, ..walk },
            "depth_holes_walk" => SynthConfig { depth_holes: true, ..walk },
            _ => return None,
        })
    }

    /// What differs from the plain room with constant-speed walkers, for file headers: empty
    /// for the original presets, otherwise e.g. `", texture Noise, blur 5"`.
    pub fn variant_summary(&self) -> String {
        let mut out = String::new();
        if self.texture != TextureStyle::Rich {
            out += &format!(", texture {:?}", self.texture);
        }
        if self.dynamic && self.movers != MoverPaths::Loops {
            out += &format!(", movers {:?}", self.movers);
        }
        if self.motion_speed != 1.0 {
            out += &format!(", speed x{}", self.motion_speed);
        }
        if self.auto_exposure {
            out += ", auto-exposure";
        }
        if self.motion_blur_samples >= 2 {
            out += &format!(", blur {}", self.motion_blur_samples);
        }
        if self.depth_holes {
            out += ", depth holes";
        }
        out
    }

    /// Checks that the configuration can be rendered.
    pub fn validate(&self) -> Result<(), SynthError> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(SynthError::InvalidInput(format!(
                "synthetic image size {}x{} must be between 1x1 and 4096x4096",
                self.width, self.height
            )));
        }
        if self.frames == 0 || self.frames > 1_000_000 {
            return Err(SynthError::InvalidInput(format!(
                "synthetic sequence length {} must be between 1 and 1000000 frames",
                self.frames
            )));
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1000.0) {
            return Err(SynthError::InvalidInput(format!("frame rate {} Hz must be in (0, 1000]", self.fps)));
        }
        if !(self.motion_speed.is_finite() && self.motion_speed > 0.0 && self.motion_speed <= 10.0) {
            return Err(SynthError::InvalidInput(format!(
                "camera path speed factor {} must be in (0, 10]",
                self.motion_speed
            )));
        }
        if self.motion_blur_samples > 16 {
            return Err(SynthError::InvalidInput(format!(
                "{} motion blur samples: at most 16",
                self.motion_blur_samples
            )));
        }
        if !(self.color_noise_sigma.is_finite() && (0.0..=0.5).contains(&self.color_noise_sigma)) {
            return Err(SynthError::InvalidInput(format!(
                "colour noise sigma {} must be in [0, 0.5]",
                self.color_noise_sigma
            )));
        }
        Ok(())
    }
}

/// A one-line description of a preset (see [`PRESETS`]); `None` for an unknown name.
pub fn preset_description(name: &str) -> Option<&'static str> {
    Some(match name {
        "static_xyz" => "empty room, xyz camera (translation along its own axes)",
        "static_halfsphere" => "empty room, halfsphere camera circling the table",
        "static_rpy" => "empty room, rpy camera (rotation in place)",
        "static_static" => "empty room, camera held still (hand tremor only)",
        "dynamic_walk" => "xyz camera, two people walking loops",
        "dynamic_crowd" => "halfsphere camera, four people, one passing close enough to fill most of the view",
        "dynamic_static_cam" => "camera held still, two people walking loops",
        "dynamic_rpy" => "rpy camera, two people walking loops",
        "noise_texture_walk" => "dynamic_walk with fine high-frequency noise textures on every room surface",
        "flat_texture_halfsphere" => "dynamic_crowd with large flat, weakly textured colour patches",
        "big_movers" => "xyz camera, people who stop, turn, walk toward the camera and cover up to ~45 % of the view",
        "halfsphere_fast" => "dynamic_crowd at TUM fr3 halfsphere speed (x1.4: ~0.3 m/s, ~15 deg/s)",
        "rpy_fast" => "dynamic_rpy at TUM fr1 rpy speed (x2.2: ~45 deg/s)",
        "exposure_walk" => "dynamic_walk with auto-exposure: smooth colour gain x0.6-x1.5 per frame",
        "blur_walk" => "dynamic_walk with motion blur (5 sub-frames over one frame interval, mid-exposure pose)",
        "depth_holes_walk" => {
            "dynamic_walk with depth holes on dark surfaces and glossy ones at grazing/specular angles"
        }
        _ => return None,
    })
}
