//! Test support: a small textured scene of planes rendered by analytic ray casting, so tests
//! know the exact depth and pose of every frame.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use scout_core::CoreError;
use scout_core::geom::PinholeCamera;
use scout_core::image::{DepthImage, ImageF32, RgbImage};

/// A plane `normal · X = offset` in world coordinates, optionally bounded to a box.
struct Plane {
    normal: Vector3<f64>,
    offset: f64,
    /// Centre and half extents of the axis-aligned box the hit point must lie in.
    bounds: Option<(Vector3<f64>, Vector3<f64>)>,
}

/// A room corner (back wall, floor, left wall) with a box face in front of the back wall, all
/// with a smooth solid texture of a few sinusoids (wavelengths from 40 cm to 3 m: several
/// pixels even at coarse pyramid levels of the test resolutions, like the broad spectrum of real images).
pub struct Scene {
    planes: Vec<Plane>,
}

impl Scene {
    /// The room corner with its box.
    pub fn room() -> Self {
        let plane = |normal: Vector3<f64>, offset| Plane { normal, offset, bounds: None };
        Self {
            planes: vec![
                plane(Vector3::z(), 3.0),
                plane(Vector3::y(), 0.8),
                plane(Vector3::x(), -1.6),
                Plane {
                    normal: Vector3::z(),
                    offset: 1.9,
                    bounds: Some((Vector3::new(0.45, 0.05, 1.9), Vector3::new(0.35, 0.3, 0.01))),
                },
            ],
        }
    }

    fn texture(point: &Vector3<f64>) -> f64 {
        const WAVES: [([f64; 3], f64, f64); 6] = [
            ([3.0, 2.0, 2.5], 0.4, 0.12),
            ([-2.0, 4.0, 1.5], 1.9, 0.1),
            ([11.0, 6.0, 8.0], 0.0, 0.08),
            ([-5.0, 13.0, 7.0], 1.3, 0.07),
            ([9.0, -10.0, 12.0], 2.1, 0.05),
            ([14.0, 3.0, -5.0], 0.7, 0.04),
        ];
        0.5 + WAVES.iter().map(|(k, phase, a)| a * (Vector3::from(*k).dot(point) + phase).sin()).sum::<f64>()
    }

    /// Renders colour (gray replicated in RGB, 8-bit) and depth (camera z, metres; 0 where no
    /// plane is hit) from `world_from_camera`.
    pub fn render(&self, camera: &PinholeCamera, world_from_camera: &Isometry3<f64>) -> (RgbImage, DepthImage) {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut color = RgbImage { width: camera.width, height: camera.height, data: vec![0; w * h * 3] };
        let mut depth = ImageF32::zeros(camera.width, camera.height);
        let origin = world_from_camera.translation.vector;
        for y in 0..h {
            for x in 0..w {
                let ray = Vector3::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy, 1.0);
                let direction = world_from_camera.rotation * ray;
                let mut nearest: Option<(f64, Vector3<f64>)> = None;
                for plane in &self.planes {
                    let denominator = plane.normal.dot(&direction);
                    if denominator.abs() < 1e-9 {
                        continue;
                    }
                    let s = (plane.offset - plane.normal.dot(&origin)) / denominator;
                    let hit = origin + direction * s;
                    let inside = plane.bounds.is_none_or(|(centre, half)| {
                        (hit - centre).iter().zip(half.iter()).all(|(d, e)| d.abs() <= *e)
                    });
                    if s > 0.0 && inside && nearest.is_none_or(|(best, _)| s < best) {
                        nearest = Some((s, hit));
                    }
                }
                if let Some((s, hit)) = nearest {
                    // The ray has camera z = 1, so its parameter is the depth.
                    depth.data[y * w + x] = s as f32;
                    let value = (Self::texture(&hit).clamp(0.0, 1.0) * 255.0).round() as u8;
                    color.data[(y * w + x) * 3..(y * w + x) * 3 + 3].fill(value);
                }
            }
        }
        (color, depth)
    }
}

/// The 80×60 test camera (about 60° horizontal field of view).
pub fn small_camera() -> Result<PinholeCamera, CoreError> {
    camera(80, 60)
}

/// A test camera of the given size with the same field of view as [`small_camera`].
pub fn camera(width: u32, height: u32) -> Result<PinholeCamera, CoreError> {
    let f = 70.0 * f64::from(width) / 80.0;
    PinholeCamera::new(f, f, (f64::from(width) - 1.0) / 2.0, (f64::from(height) - 1.0) / 2.0, width, height)
}

/// A pose from a translation (metres) and roll/pitch/yaw (degrees).
pub fn pose(t: [f64; 3], degrees: [f64; 3]) -> Isometry3<f64> {
    let [r, p, y] = degrees.map(f64::to_radians);
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_euler_angles(r, p, y))
}

/// Translation (metres) and rotation (degrees) of `a⁻¹·b`.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle().to_degrees())
}
