//! Hand-held camera paths like TUM's `xyz`, `halfsphere`, `rpy` and `static`, plus jitter.
//!
//! Each path is a smooth function of time, so the pose of frame `i` needs no earlier frames.
//! At the default speed factor of 1 speeds stay TUM-like (at most about 0.35 m/s and 30°/s);
//! a factor `k` sweeps the same path `k` times as fast (the jitter keeps its pace). Jitter is smooth low-frequency noise
//! (Catmull–Rom through random knots), seeded, in two layers: a slow sway and a faster tremor.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

use super::config::CameraMotion;
use super::rng::{SplitMix64, stream_seed};
use scout_core::geom::se3;

/// Where the `Xyz`, `Rpy` and `Static` camera stands (world, metres).
pub(crate) const HOME_EYE: [f64; 3] = [-0.8, -1.6, 1.45];
/// What it looks at: past the table towards the far wall.
pub(crate) const HOME_TARGET: [f64; 3] = [0.5, 1.5, 0.85];
/// Centre and radius of the `Halfsphere` path: the table.
const SPHERE_CENTRE: [f64; 3] = [0.0, 1.2, 0.8];
const SPHERE_RADIUS_M: f64 = 1.2;

/// Stream tag for jitter knots.
const TAG_JITTER: u64 = 0x4a49_5454;

/// Rotation whose camera looks from `eye` at `target` with the image's "up" towards world +z
/// (camera x right, y down, z forward).
fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Rotation3<f64> {
    let forward = (target - eye).normalize();
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]))
}

/// A rotation about a camera axis by `angle` radians.
fn about(axis: Vector3<f64>, angle: f64) -> Rotation3<f64> {
    Rotation3::from_scaled_axis(axis * angle)
}

/// `amplitude · sin(2π t / period + phase)`.
fn wave(amplitude: f64, period_s: f64, phase: f64, t_s: f64) -> f64 {
    amplitude * (std::f64::consts::TAU * t_s / period_s + phase).sin()
}

/// Smooth noise in about `[-1, 1]`: Catmull–Rom through random knots every `knot_s` seconds.
fn smooth_noise(seed: u64, channel: u64, knot_s: f64, t_s: f64) -> f64 {
    let x = t_s / knot_s;
    let k = x.floor();
    let f = x - k;
    let knot = |offset: f64| {
        let index = (k + offset) as i64 as u64;
        2.0 * SplitMix64::new(stream_seed(seed, TAG_JITTER + channel, index)).next_f64() - 1.0
    };
    let (p0, p1, p2, p3) = (knot(-1.0), knot(0.0), knot(1.0), knot(2.0));
    let f2 = f * f;
    0.5 * (2.0 * p1
        + (p2 - p0) * f
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * f2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * f2 * f)
}

/// Hand jitter as a camera-frame tangent `[ρ; ω]`: `translation_m` and `rotation_rad` amplitudes
/// of a slow sway (0.6 s knots), plus a fifth of that as tremor (0.12 s knots).
fn jitter(seed: u64, translation_m: f64, rotation_rad: f64, t_s: f64) -> Vector6<f64> {
    Vector6::from_fn(|i, _| {
        let amplitude = if i < 3 { translation_m } else { rotation_rad };
        let slow = smooth_noise(seed, i as u64, 0.6, t_s);
        let fast = smooth_noise(seed, 6 + i as u64, 0.12, t_s);
        amplitude * (slow + 0.2 * fast)
    })
}

/// The camera pose (`world_from_camera`) of `motion` at `t_s` seconds after the first frame,
/// the path swept at `speed` times its normal rate (jitter at its own rate).
pub(crate) fn world_from_camera(motion: CameraMotion, speed: f64, seed: u64, t_s: f64) -> Isometry3<f64> {
    let jitter_t_s = t_s;
    // From here on `t_s` is path time. Exact for speed 1: the default paths are bit-for-bit
    // those without a speed factor.
    let t_s = t_s * speed;
    let home_eye = Vector3::from(HOME_EYE);
    let home = look_at(&home_eye, &Vector3::from(HOME_TARGET));
    let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
    let deg = std::f64::consts::PI / 180.0;
    let (eye, rotation, shake) = match motion {
        CameraMotion::Xyz => {
            // Along the camera's own axes, as a person sliding the camera sideways, up and in.
            let offset_in_camera =
                Vector3::new(wave(0.28, 6.3, 0.0, t_s), wave(0.12, 5.3, 2.0, t_s), wave(0.16, 7.9, 1.0, t_s));
            let wobble = about(y, wave(2.5 * deg, 8.1, 0.5, t_s))
                * about(x, wave(2.0 * deg, 6.7, 1.3, t_s))
                * about(z, wave(1.5 * deg, 9.3, 2.2, t_s));
            (home_eye + home * offset_in_camera, home * wobble, jitter(seed, 0.006, 0.4 * deg, jitter_t_s))
        }
        CameraMotion::Halfsphere => {
            let azimuth = wave(40.0 * deg, 16.0, 0.0, t_s);
            let elevation = 25.0 * deg + wave(12.0 * deg, 11.0, 0.7, t_s);
            let centre = Vector3::from(SPHERE_CENTRE);
            let direction =
                Vector3::new(azimuth.sin() * elevation.cos(), -azimuth.cos() * elevation.cos(), elevation.sin());
            let eye = centre + direction * SPHERE_RADIUS_M;
            (eye, look_at(&eye, &centre), jitter(seed, 0.008, 0.5 * deg, jitter_t_s))
        }
        CameraMotion::Rpy => {
            let turn = about(y, wave(16.0 * deg, 4.6, 0.0, t_s))
                * about(x, wave(10.0 * deg, 3.9, 1.2, t_s))
                * about(z, wave(12.0 * deg, 6.2, 2.1, t_s));
            (home_eye, home * turn, jitter(seed, 0.01, 0.3 * deg, jitter_t_s))
        }
        CameraMotion::Static => (home_eye, home, jitter(seed, 0.003, 0.25 * deg, jitter_t_s)),
    };
    let base = Isometry3::from_parts(Translation3::from(eye), UnitQuaternion::from_rotation_matrix(&rotation));
    base * se3::exp(&shake)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_smooth_and_tum_like_in_speed() {
        let dt = 1.0 / 30.0;
        for motion in [CameraMotion::Xyz, CameraMotion::Halfsphere, CameraMotion::Rpy, CameraMotion::Static] {
            let (mut max_mps, mut max_dps) = (0.0f64, 0.0f64);
            for i in 0..600 {
                let a = world_from_camera(motion, 1.0, 7, i as f64 * dt);
                let b = world_from_camera(motion, 1.0, 7, (i + 1) as f64 * dt);
                let step = a.inverse() * b;
                max_mps = max_mps.max(step.translation.vector.norm() / dt);
                max_dps = max_dps.max(step.rotation.angle().to_degrees() / dt);
            }
            assert!(max_mps < 0.4, "{motion:?}: {max_mps} m/s");
            assert!(max_dps < 32.0, "{motion:?}: {max_dps} deg/s");
            assert!(max_mps > 0.002, "{motion:?} should move at least by tremor");
        }
    }

    #[test]
    fn jitter_depends_on_seed_and_is_continuous() {
        let a = jitter(1, 0.01, 0.01, 0.5);
        let b = jitter(2, 0.01, 0.01, 0.5);
        assert_ne!(a, b);
        let c = jitter(1, 0.01, 0.01, 0.5 + 1e-6);
        assert!((a - c).norm() < 1e-6);
        assert!(a.iter().all(|v| v.abs() <= 0.016));
    }
}
