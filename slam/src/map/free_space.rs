//! Free-space evidence between the map's keyframes, and from the frames tracked between them:
//! a pixel of one keyframe whose surface another keyframe (or frame) sees through was not there
//! when the other was taken, so it belongs to something that moved, and the mapper neither fits
//! nor seeds Gaussians on it; a Gaussian whose centre a frame sees through is removed (the
//! person who stood by the table while every keyframe was taken, and left between two).
//!
//! MUNet's `u` learns movers from render residuals, and a person who stops long enough to be
//! fitted leaves residuals as low as the wall's: the map keeps them (measured on the
//! `big_movers` preset, issue 14). Depth says more. Back-project pixel `p` of source keyframe
//! `s` with its depth, `X = T_t T_s⁻¹ Π⁻¹(p, d_s(p))` (`T` = camera from world), and look at
//! target keyframe `t` around `Π(X)`: where even the nearest surface of `t`'s 3 × 3 depth
//! samples there lies behind `X` by more than a fraction of `X`'s depth, `t`'s rays passed
//! through the place `s` saw a surface. A static opaque surface cannot do that, whatever
//! occludes what. The test is one-sided on purpose: where `t` sees something *in front of*
//! `X` (a person walking in front of the wall) nothing is said about `p`.
//!
//! The 3 × 3 minimum keeps depth edges and a pixel of pose error from counting (a foreground
//! edge projects next to the background behind it); a hole (depth 0) anywhere in the
//! neighbourhood leaves the pixel unknown, so dark and glossy surfaces without depth never
//! count as free space. The same idea as MFC's free-space test
//! ([`crate::uncertainty::mfc::MfcConfig::free_space_margin`]), here per pixel between all of
//! the map's keyframes rather than between the tracker's window neighbours.

use nalgebra::{Isometry3, Point3};

use crate::geom::PinholeCamera;

/// Default [`super::MapperConfig::free_space_margin`]: the target's surface must be 10 %
/// farther than the source's point (25 cm at 2.5 m, far beyond Kinect noise).
pub(crate) const DEFAULT_FREE_SPACE_MARGIN: f32 = 0.1;

/// A point closer than this to the target camera says nothing (metres).
const MIN_TARGET_DEPTH_M: f64 = 0.1;

/// A keyframe's depth at the mapping camera, with its pose.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DepthView<'a> {
    pub(crate) camera_from_world: &'a Isometry3<f64>,
    /// Metres, 0 where missing; `width × height` of the mapping camera.
    pub(crate) depth_m: &'a [f32],
}

/// Sets `moved[p]` for every pixel `p` of `source` whose surface `target` sees through by
/// more than `margin` (a fraction of the point's depth in `target`); returns how many pixels
/// were newly set. `camera` is both keyframes' (undistorted) mapping camera.
pub(crate) fn mark_seen_through(
    camera: &PinholeCamera,
    source: DepthView<'_>,
    target: DepthView<'_>,
    margin: f32,
    moved: &mut [bool],
) -> usize {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if source.depth_m.len() != w * h || moved.len() != w * h {
        return 0;
    }
    let target_from_source = target.camera_from_world * source.camera_from_world.inverse();
    let mut newly = 0;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let d = source.depth_m[i];
            if moved[i] || !(d > 0.0 && d.is_finite()) {
                continue;
            }
            let point = target_from_source * camera.unproject(x as f64, y as f64, f64::from(d));
            if sees_through(camera, target, &point, margin) {
                moved[i] = true;
                newly += 1;
            }
        }
    }
    newly
}

/// The fraction of `source`'s pixels with depth that `target` sees through, at the default
/// margin: how much of a keyframe moved by the time of a frame.
pub(crate) fn seen_through_fraction(camera: &PinholeCamera, source: DepthView<'_>, target: DepthView<'_>) -> f64 {
    let mut moved = vec![false; source.depth_m.len()];
    let seen_through = mark_seen_through(camera, source, target, DEFAULT_FREE_SPACE_MARGIN, &mut moved);
    let valid = source.depth_m.iter().filter(|d| **d > 0.0 && d.is_finite()).count();
    if valid == 0 { 0.0 } else { seen_through as f64 / valid as f64 }
}

/// Whether `target`'s rays pass more than `margin` (a fraction of its depth) behind `point`
/// (in `target`'s camera frame): even the nearest of its 3 × 3 depth samples around the
/// point's pixel lies farther, and none of them is a hole.
pub(crate) fn sees_through(camera: &PinholeCamera, target: DepthView<'_>, point: &Point3<f64>, margin: f32) -> bool {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if w < 3 || h < 3 || target.depth_m.len() != w * h || point.z < MIN_TARGET_DEPTH_M {
        return false;
    }
    let Some(pixel) = camera.project(point) else { return false };
    let (tx, ty) = (pixel.x.round(), pixel.y.round());
    if !(tx >= 1.0 && ty >= 1.0 && tx <= (w - 2) as f64 && ty <= (h - 2) as f64) {
        return false;
    }
    let (tx, ty) = (tx as usize, ty as usize);
    let mut nearest = f32::INFINITY;
    for row in ty - 1..=ty + 1 {
        for v in &target.depth_m[row * w + tx - 1..=row * w + tx + 1] {
            if !(*v > 0.0 && v.is_finite()) {
                return false;
            }
            nearest = nearest.min(*v);
        }
    }
    f64::from(nearest) > point.z * (1.0 + f64::from(margin))
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion};

    use super::*;

    const W: usize = 40;
    const H: usize = 30;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(40.0, 40.0, 19.5, 14.5, W as u32, H as u32).unwrap()
    }

    /// A wall at 3 m seen from `camera_from_world`, with a box at `box_depth_m` over the
    /// world-space columns `x ∈ [-0.3, 0.3]` m when given; depth per pixel by ray casting.
    fn depth_of(camera_from_world: &Isometry3<f64>, box_depth_m: Option<f64>) -> Vec<f32> {
        let cam = camera();
        let world_from_camera = camera_from_world.inverse();
        let eye = world_from_camera.translation.vector;
        let mut depth = vec![0.0f32; W * H];
        for y in 0..H {
            for x in 0..W {
                let ray_camera = cam.unproject(x as f64, y as f64, 1.0).coords;
                let ray = world_from_camera.rotation * ray_camera;
                let mut t = (3.0 - eye.z) / ray.z;
                if let Some(z_box) = box_depth_m {
                    let t_box = (z_box - eye.z) / ray.z;
                    let hit = eye + ray * t_box;
                    if t_box > 0.0 && hit.x.abs() <= 0.3 && hit.y.abs() <= 0.3 {
                        t = t_box;
                    }
                }
                // Depth along the camera's axis: the ray's camera-frame z is 1.
                depth[y * W + x] = t as f32;
            }
        }
        depth
    }

    fn pose(x_m: f64, yaw_rad: f64) -> Isometry3<f64> {
        let world_from_camera = Isometry3::from_parts(
            Translation3::new(x_m, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, yaw_rad, 0.0),
        );
        world_from_camera.inverse()
    }

    #[test]
    fn a_box_that_left_is_marked_and_the_wall_behind_it_is_not() {
        let (a, b) = (pose(0.0, 0.0), pose(0.1, 0.03));
        let with_box = depth_of(&a, Some(1.5));
        let without = depth_of(&b, None);
        let mut moved = vec![false; W * H];
        let marked = mark_seen_through(
            &camera(),
            DepthView { camera_from_world: &a, depth_m: &with_box },
            DepthView { camera_from_world: &b, depth_m: &without },
            DEFAULT_FREE_SPACE_MARGIN,
            &mut moved,
        );
        let box_pixels: Vec<usize> = (0..W * H).filter(|i| with_box[*i] < 2.0).collect();
        assert!(box_pixels.len() > 50, "{}", box_pixels.len());
        // Every box pixel that lands inside the other view with room for its neighbourhood.
        let inside = box_pixels.iter().filter(|i| moved[**i]).count();
        assert_eq!(marked, inside);
        assert!(inside as f64 > 0.8 * box_pixels.len() as f64, "{inside} of {}", box_pixels.len());
        assert!((0..W * H).filter(|i| with_box[*i] > 2.0).all(|i| !moved[i]), "a wall pixel was marked");

        // The other way round the box stands in front of the wall the second view saw: an
        // occlusion, not free space, so nothing is marked.
        let mut moved = vec![false; W * H];
        let marked = mark_seen_through(
            &camera(),
            DepthView { camera_from_world: &b, depth_m: &without },
            DepthView { camera_from_world: &a, depth_m: &with_box },
            DEFAULT_FREE_SPACE_MARGIN,
            &mut moved,
        );
        assert_eq!(marked, 0);
    }

    #[test]
    fn a_static_box_seen_from_two_poses_is_never_marked_not_even_at_its_edges() {
        let (a, b) = (pose(0.0, 0.0), pose(0.15, -0.04));
        let (da, db) = (depth_of(&a, Some(1.5)), depth_of(&b, Some(1.5)));
        for (source, target, ds, dt) in [(&a, &b, &da, &db), (&b, &a, &db, &da)] {
            let mut moved = vec![false; W * H];
            let marked = mark_seen_through(
                &camera(),
                DepthView { camera_from_world: source, depth_m: ds },
                DepthView { camera_from_world: target, depth_m: dt },
                DEFAULT_FREE_SPACE_MARGIN,
                &mut moved,
            );
            assert_eq!(marked, 0);
        }
    }

    #[test]
    fn holes_in_the_target_and_pixels_already_marked_say_nothing_new() {
        let (a, b) = (pose(0.0, 0.0), pose(0.05, 0.0));
        let with_box = depth_of(&a, Some(1.5));
        let holes = vec![0.0f32; W * H];
        let mut moved = vec![false; W * H];
        let source = DepthView { camera_from_world: &a, depth_m: &with_box };
        let target = DepthView { camera_from_world: &b, depth_m: &holes };
        assert_eq!(mark_seen_through(&camera(), source, target, 0.1, &mut moved), 0);
        let without = depth_of(&b, None);
        let target = DepthView { camera_from_world: &b, depth_m: &without };
        let first = mark_seen_through(&camera(), source, target, 0.1, &mut moved);
        assert!(first > 0);
        assert_eq!(mark_seen_through(&camera(), source, target, 0.1, &mut moved), 0);
        // Mismatched sizes are no evidence, not a panic.
        assert_eq!(
            mark_seen_through(&camera(), source, DepthView { depth_m: &without[1..], ..target }, 0.1, &mut moved),
            0
        );
    }
}
