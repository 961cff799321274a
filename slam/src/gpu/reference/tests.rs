//! The reference's gradients against central finite differences, in `f64`, with the smooth alpha
//! cut-off. Scenes are small (32×24 px, two tile rows with a partial one) and chosen so that no
//! other non-smooth rule (the 0.99 alpha clamp, the 1e-4 transmittance stop, the guard band) is
//! active.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3, Vector6};

use super::*;
use crate::geom::PinholeCamera;
use crate::geom::se3;
use crate::geom::test_rng::SplitMix64;
use crate::gpu::types::{AdamConfig, GAUSSIAN_PARAMS};

/// Central-difference step: the render is C¹ and its second derivatives are O(1), so the
/// truncation error is ~1e-12 and the rounding error ~1e-16 · |L| / h ~ 1e-9.
const STEP: f64 = 1e-6;

pub(crate) fn test_camera() -> PinholeCamera {
    PinholeCamera::new(36.0, 38.0, 15.5, 11.5, 32, 24).unwrap()
}

/// A pose that is not the identity, so that rotation and translation both matter.
pub(crate) fn test_pose(rng: &mut SplitMix64) -> Isometry3<f64> {
    let rotation = UnitQuaternion::from_scaled_axis(rng.vector3(0.2));
    Isometry3::from_parts(Translation3::from(rng.vector3(0.3)), rotation)
}

/// `n` Gaussians 2.5–4 m in front of the camera `pose`, inside the image, a few pixels across.
pub(crate) fn random_splats(
    rng: &mut SplitMix64,
    n: usize,
    camera: &PinholeCamera,
    pose: &Isometry3<f64>,
) -> Vec<Splat> {
    let world_from_camera = pose.inverse();
    (0..n)
        .map(|_| {
            let z = rng.uniform(2.5, 4.0);
            let u = rng.uniform(3.0, f64::from(camera.width) - 3.0);
            let v = rng.uniform(3.0, f64::from(camera.height) - 3.0);
            let in_camera = camera.unproject(u, v, z);
            let mean = (world_from_camera * in_camera).coords;
            let q = [rng.normal(), rng.normal(), rng.normal(), rng.normal()];
            Splat {
                mean,
                log_scale: Vector3::new(rng.uniform(-2.3, -1.2), rng.uniform(-2.3, -1.2), rng.uniform(-2.3, -1.2)),
                rotation: q,
                opacity_logit: rng.uniform(-0.8, 1.2),
                color: Vector3::new(rng.next_f64(), rng.next_f64(), rng.next_f64()),
            }
        })
        .collect()
}

pub(crate) fn random_image(rng: &mut SplitMix64, width: u32, height: u32) -> Image64 {
    let mut image = Image64::zeros(width, height);
    for v in image.rgb.iter_mut().chain(image.depth.iter_mut()).chain(image.alpha.iter_mut()) {
        *v = rng.uniform(-1.0, 1.0);
    }
    image
}

fn dot(a: &Image64, b: &Image64) -> f64 {
    let d = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>();
    d(&a.rgb, &b.rgb) + d(&a.depth, &b.depth) + d(&a.alpha, &b.alpha)
}

fn render(splats: &[Splat], camera: &PinholeCamera, pose: &Isometry3<f64>) -> Image64 {
    let projected = project(splats, camera, pose);
    let bins = bin_tiles(&projected, camera);
    rasterize_forward(&projected, &bins, camera.width, camera.height, AlphaCutoff::Smooth)
}

/// Asserts `|analytic - numeric| <= 1e-6 · scale + 1e-5 · |numeric|` for each entry, where
/// `scale` is the largest gradient magnitude (so tiny entries are judged against the whole).
fn assert_close(what: &str, analytic: &[f64], numeric: &[f64]) {
    let scale = numeric.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
    for (k, (a, n)) in analytic.iter().zip(numeric).enumerate() {
        let tol = 1e-6 * scale + 1e-5 * n.abs();
        assert!((a - n).abs() <= tol, "{what}[{k}]: analytic {a:e} vs finite difference {n:e} (tolerance {tol:e})");
    }
}

fn central(f: impl Fn(f64) -> f64) -> f64 {
    (f(STEP) - f(-STEP)) / (2.0 * STEP)
}

#[test]
fn full_chain_gradients_match_finite_differences() {
    let camera = test_camera();
    for seed in 0..3u64 {
        let mut rng = SplitMix64::new(100 + seed);
        let pose = test_pose(&mut rng);
        let splats = random_splats(&mut rng, 5, &camera, &pose);
        let cot = random_image(&mut rng, camera.width, camera.height);

        let projected = project(&splats, &camera, &pose);
        assert!(projected.iter().all(Option::is_some), "test scene must not cull");
        let bins = bin_tiles(&projected, &camera);
        let raster_grads = rasterize_backward(&projected, &bins, &cot, AlphaCutoff::Smooth);
        let (grads, twist) = project_backward(&splats, &camera, &pose, &raster_grads);

        let mut analytic = Vec::new();
        let mut numeric = Vec::new();
        for (i, g) in grads.iter().enumerate() {
            for k in 0..GAUSSIAN_PARAMS {
                analytic.push(g.to_array()[k]);
                numeric.push(central(|h| {
                    let mut moved = splats.clone();
                    let mut p = moved[i].to_array();
                    p[k] += h;
                    moved[i] = Splat::from_array(&p);
                    dot(&render(&moved, &camera, &pose), &cot)
                }));
            }
        }
        assert_close(&format!("seed {seed} gaussian params"), &analytic, &numeric);

        let numeric_twist: Vec<f64> = (0..6)
            .map(|k| {
                central(|h| {
                    let mut delta = Vector6::zeros();
                    delta[k] = h;
                    dot(&render(&splats, &camera, &(se3::exp(&delta) * pose)), &cot)
                })
            })
            .collect();
        assert_close(&format!("seed {seed} camera twist"), twist.as_slice(), &numeric_twist);
    }
}

#[test]
fn raster_backward_matches_finite_differences_of_projected_values() {
    let camera = test_camera();
    let mut rng = SplitMix64::new(7);
    let pose = test_pose(&mut rng);
    let splats = random_splats(&mut rng, 6, &camera, &pose);
    let cot = random_image(&mut rng, camera.width, camera.height);
    let projected = project(&splats, &camera, &pose);
    let bins = bin_tiles(&projected, &camera);
    let grads = rasterize_backward(&projected, &bins, &cot, AlphaCutoff::Smooth);
    // Ten projected values per splat: mean2d, conic, opacity, colour, depth. The bins stay
    // fixed: a small change of the extent only adds or drops intersections whose alpha is zero.
    let loss = |i: usize, k: usize, h: f64| {
        let mut moved = projected.clone();
        if let Some(p) = moved[i].as_mut() {
            match k {
                0 | 1 => p.mean2d[k] += h,
                2..=4 => p.conic[k - 2] += h,
                5 => p.opacity += h,
                6..=8 => p.color[k - 6] += h,
                _ => p.depth += h,
            }
        }
        dot(&rasterize_forward(&moved, &bins, camera.width, camera.height, AlphaCutoff::Smooth), &cot)
    };
    let mut analytic = Vec::new();
    let mut numeric = Vec::new();
    for (i, g) in grads.iter().enumerate() {
        let values = [
            g.mean2d.x, g.mean2d.y, g.conic[0], g.conic[1], g.conic[2], g.opacity, g.color.x, g.color.y, g.color.z,
            g.depth,
        ];
        for (k, v) in values.iter().enumerate() {
            analytic.push(*v);
            numeric.push(central(|h| loss(i, k, h)));
        }
    }
    assert_close("projected values", &analytic, &numeric);
}

#[test]
fn project_backward_matches_finite_differences() {
    let camera = test_camera();
    let mut rng = SplitMix64::new(11);
    let pose = test_pose(&mut rng);
    let splats = random_splats(&mut rng, 8, &camera, &pose);
    let cots: Vec<ProjectedGrad> = (0..splats.len())
        .map(|_| ProjectedGrad {
            mean2d: Vector2::new(rng.normal(), rng.normal()),
            conic: [rng.normal(), rng.normal(), rng.normal()],
            opacity: rng.normal(),
            color: Vector3::new(rng.normal(), rng.normal(), rng.normal()),
            depth: rng.normal(),
        })
        .collect();
    let loss = |splats: &[Splat], pose: &Isometry3<f64>| -> f64 {
        project(splats, &camera, pose)
            .iter()
            .zip(&cots)
            .map(|(p, g)| {
                let Some(p) = p else { return 0.0 };
                g.mean2d.dot(&p.mean2d)
                    + (0..3).map(|k| g.conic[k] * p.conic[k]).sum::<f64>()
                    + g.opacity * p.opacity
                    + g.color.dot(&p.color)
                    + g.depth * p.depth
            })
            .sum()
    };
    let (grads, twist) = project_backward(&splats, &camera, &pose, &cots);
    let mut analytic = Vec::new();
    let mut numeric = Vec::new();
    for (i, g) in grads.iter().enumerate() {
        for k in 0..GAUSSIAN_PARAMS {
            analytic.push(g.to_array()[k]);
            numeric.push(central(|h| {
                let mut moved = splats.clone();
                let mut p = moved[i].to_array();
                p[k] += h;
                moved[i] = Splat::from_array(&p);
                loss(&moved, &pose)
            }));
        }
    }
    assert_close("gaussian params", &analytic, &numeric);
    let numeric_twist: Vec<f64> = (0..6)
        .map(|k| {
            central(|h| {
                let mut delta = Vector6::zeros();
                delta[k] = h;
                loss(&splats, &(se3::exp(&delta) * pose))
            })
        })
        .collect();
    assert_close("camera twist", twist.as_slice(), &numeric_twist);
}

#[test]
fn hard_and_smooth_cutoffs_agree_away_from_the_threshold_band() {
    // The smooth ramp only changes alphas in [1/255, 2/255): the images differ by at most that.
    let camera = test_camera();
    let mut rng = SplitMix64::new(3);
    let pose = test_pose(&mut rng);
    let splats = random_splats(&mut rng, 6, &camera, &pose);
    let projected = project(&splats, &camera, &pose);
    let bins = bin_tiles(&projected, &camera);
    let hard = rasterize_forward(&projected, &bins, camera.width, camera.height, AlphaCutoff::Hard);
    let smooth = rasterize_forward(&projected, &bins, camera.width, camera.height, AlphaCutoff::Smooth);
    let max_diff = hard.alpha.iter().zip(&smooth.alpha).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(max_diff < 6.0 * 2.0 / 255.0, "alpha differs by {max_diff}");
    assert!(hard.alpha.iter().any(|&a| a > 0.3), "the scene should be visible");
}

#[test]
fn non_finite_and_behind_camera_splats_are_culled_and_get_zero_gradients() {
    let camera = test_camera();
    let mut rng = SplitMix64::new(5);
    let pose = Isometry3::identity();
    let mut splats = random_splats(&mut rng, 4, &camera, &pose);
    splats[0].mean.x = f64::NAN;
    splats[1].log_scale.y = f64::INFINITY;
    splats[2].mean.z = -1.0;
    let projected = project(&splats, &camera, &pose);
    assert!(projected[..3].iter().all(Option::is_none));
    assert!(projected[3].is_some());
    let bins = bin_tiles(&projected, &camera);
    let image = rasterize_forward(&projected, &bins, camera.width, camera.height, AlphaCutoff::Hard);
    assert!(image.rgb.iter().chain(&image.depth).chain(&image.alpha).all(|v| v.is_finite()));
    let cot = random_image(&mut rng, camera.width, camera.height);
    let raster = rasterize_backward(&projected, &bins, &cot, AlphaCutoff::Hard);
    let (grads, twist) = project_backward(&splats, &camera, &pose, &raster);
    assert!(grads[..3].iter().all(|g| g.to_array().iter().all(|v| *v == 0.0)));
    assert!(twist.iter().all(|v| v.is_finite()));
}

#[test]
fn bins_are_sorted_by_tile_then_depth() {
    let camera = PinholeCamera::new(40.0, 40.0, 31.5, 23.5, 64, 48).unwrap();
    let mut rng = SplitMix64::new(9);
    let pose = Isometry3::identity();
    let splats = random_splats(&mut rng, 30, &camera, &pose);
    let projected = project(&splats, &camera, &pose);
    let bins = bin_tiles(&projected, &camera);
    assert_eq!(bins.ranges.len(), 4 * 3);
    let expected: usize = projected.iter().flatten().map(|p| p.tile_count() as usize).sum();
    assert_eq!(bins.splat_ids.len(), expected);
    for tile in 0..bins.ranges.len() {
        let depths: Vec<f64> = bins.tile(tile).iter().map(|&i| projected[i as usize].unwrap().depth).collect();
        assert!(depths.windows(2).all(|w| w[0] <= w[1]), "tile {tile} not front to back");
    }
}

#[test]
fn adam_first_step_moves_each_parameter_by_its_learning_rate() {
    let config = AdamConfig::default();
    let mut params = vec![1.0f32; 2 * GAUSSIAN_PARAMS];
    let grads: Vec<f32> = (0..params.len()).map(|k| if k % 3 == 0 { -2.0 } else { 0.5 }).collect();
    let mut state = AdamState::new(params.len());
    adam_step(&mut params, &grads, &mut state, &config);
    let lr = config.per_param_lr();
    for (k, p) in params.iter().enumerate() {
        // With bias correction the first step is lr · g / |g| exactly (eps aside).
        let expected = 1.0 - lr[k % GAUSSIAN_PARAMS] * grads[k].signum();
        assert!((p - expected).abs() < 1e-6, "param {k}: {p} vs {expected}");
    }
    assert_eq!(state.step, 1);
}
