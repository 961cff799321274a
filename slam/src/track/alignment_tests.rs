//! End-to-end tests of the tracker on analytically rendered scenes with known poses.

use nalgebra::Isometry3;

use super::odometry::{DirectOdometry, OdometryConfig, TrackingResult};
use super::test_scene::{Scene, pose, pose_error, small_camera};
use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::image::{DepthImage, RgbImage};

/// Required accuracy on noise-free synthetic frames.
const MAX_TRANSLATION_M: f64 = 1e-3;
const MAX_ROTATION_DEG: f64 = 0.05;

/// Tracks a frame rendered at `world_from_second` (after `corrupt`) against a keyframe rendered
/// at the identity, from an identity initial guess; returns the translation (m) and rotation
/// (degrees) error of the recovered `camera_from_keyframe`.
fn track(
    camera: &PinholeCamera,
    config: OdometryConfig,
    world_from_second: &Isometry3<f64>,
    corrupt: impl Fn(&mut RgbImage, &mut DepthImage),
) -> Result<(f64, f64, TrackingResult), EngineError> {
    let mut odometry = DirectOdometry::new(config)?;
    let scene = Scene::room();
    let (color, depth) = scene.render(camera, &Isometry3::identity());
    let first = odometry.build_pyramid(camera, &color, &depth)?;
    let (mut color, mut depth) = scene.render(camera, world_from_second);
    corrupt(&mut color, &mut depth);
    let second = odometry.build_pyramid(camera, &color, &depth)?;
    odometry.set_keyframe(&first);
    let result = odometry.track(&second, &Isometry3::identity())?;
    let (dt, dr) = pose_error(&world_from_second.inverse(), &result.camera_from_keyframe);
    println!(
        "error {:.3} mm {:.4} deg, {} iterations, inliers {:.3}, flow {:.2} px",
        dt * 1e3,
        dr,
        result.iterations,
        result.inlier_ratio,
        result.mean_flow_px
    );
    Ok((dt, dr, result))
}

#[test]
fn recovers_a_known_relative_pose() -> Result<(), EngineError> {
    let world_from_second = pose([0.03, -0.02, 0.04], [1.0, -1.5, 0.5]);
    let (dt, dr, result) = track(&small_camera()?, OdometryConfig::default(), &world_from_second, |_, _| {})?;
    assert!(dt < MAX_TRANSLATION_M && dr < MAX_ROTATION_DEG, "error {dt} m {dr} deg");
    assert!(result.inlier_ratio > 0.8, "{}", result.inlier_ratio);
    assert!(result.mean_flow_px > 1.0 && !result.wants_keyframe || result.mean_flow_px > 3.0);
    Ok(())
}

#[test]
fn recovers_the_pose_with_photometric_residuals_only() -> Result<(), EngineError> {
    let world_from_second = pose([0.03, -0.02, 0.04], [1.0, -1.5, 0.5]);
    let config = OdometryConfig { depth_weight: 0.0, ..Default::default() };
    let (dt, dr, _) = track(&small_camera()?, config, &world_from_second, |_, _| {})?;
    // Without the geometric term, 80×60 pixels pin the pose down a little less tightly.
    assert!(dt < 2.0 * MAX_TRANSLATION_M && dr < 2.0 * MAX_ROTATION_DEG, "error {dt} m {dr} deg");
    Ok(())
}

#[test]
fn coarse_to_fine_recovers_a_large_motion() -> Result<(), EngineError> {
    // About 9 px of flow at 80×60 (36 px at full TUM resolution): beyond a single level's basin.
    let world_from_second = pose([0.08, 0.03, -0.06], [-3.0, 4.0, 2.0]);
    let (dt, dr, result) = track(&small_camera()?, OdometryConfig::default(), &world_from_second, |_, _| {})?;
    assert!(dt < MAX_TRANSLATION_M && dr < MAX_ROTATION_DEG, "error {dt} m {dr} deg");
    assert!(result.wants_keyframe, "flow {} px is past the keyframe threshold", result.mean_flow_px);
    Ok(())
}

#[test]
fn a_garbage_patch_does_not_drag_the_pose() -> Result<(), EngineError> {
    let camera = small_camera()?;
    let world_from_second = pose([0.03, -0.02, 0.04], [1.0, -1.5, 0.5]);
    // A 24×18 patch (9 % of the pixels) of random colour and random depth, like a moving object
    // or a sensor glitch that no pose explains.
    let corrupt = |color: &mut RgbImage, depth: &mut DepthImage| {
        let mut state = 0x2545_f491_u32;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state
        };
        for y in 20..38 {
            for x in 30..54 {
                let i = y * 80 + x;
                color.data[i * 3..i * 3 + 3].fill((next() % 256) as u8);
                depth.data[i] = 0.3 + (next() % 1000) as f32 * 0.005;
            }
        }
    };
    let (dt, dr, result) = track(&camera, OdometryConfig::default(), &world_from_second, corrupt)?;
    assert!(dt < 2.0 * MAX_TRANSLATION_M && dr < 2.0 * MAX_ROTATION_DEG, "error {dt} m {dr} deg");
    assert!(result.inlier_ratio < 0.95, "the patch's pixels are not inliers");
    Ok(())
}

#[test]
fn a_frame_without_overlap_asks_for_a_keyframe_without_failing() -> Result<(), EngineError> {
    let camera = small_camera()?;
    let mut odometry = DirectOdometry::new(OdometryConfig::default())?;
    let (color, depth) = Scene::room().render(&camera, &Isometry3::identity());
    odometry.set_keyframe(&odometry.build_pyramid(&camera, &color, &depth)?);
    let blank = odometry.build_pyramid(&camera, &color, &DepthImage::zeros(80, 60))?;
    // Looking the other way: no keyframe point projects into the frame.
    let away = pose([0.0, 0.0, 0.0], [0.0, 180.0, 0.0]);
    let result = odometry.track(&blank, &away)?;
    assert!(result.wants_keyframe);
    assert_eq!(result.inlier_ratio, 0.0);
    assert!(result.camera_from_keyframe.translation.vector.iter().all(|x| x.is_finite()));
    Ok(())
}

#[test]
fn tracking_without_a_keyframe_is_an_error() -> Result<(), EngineError> {
    let camera = small_camera()?;
    let mut odometry = DirectOdometry::new(OdometryConfig::default())?;
    let (color, depth) = Scene::room().render(&camera, &Isometry3::identity());
    let frame = odometry.build_pyramid(&camera, &color, &depth)?;
    assert!(odometry.track(&frame, &Isometry3::identity()).is_err());
    Ok(())
}
