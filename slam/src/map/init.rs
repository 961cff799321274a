//! New Gaussians from a keyframe's depth (docs/DESIGN.md §4.6): a random subset of the valid depth
//! pixels (1/16 of them during warm-up, 1/32 afterwards) is back-projected to the surface, each
//! point becoming an isotropic Gaussian with the pixel's colour and opacity 0.5.
//!
//! Scale: the sampled points lie about `1/√fraction` pixels apart, a pixel at depth `z` spans
//! `z/f` metres, so a standard deviation of `k · z/f / √fraction` (`k` =
//! [`super::MapperConfig::init_scale_factor`], 0.5) lets neighbours overlap without smearing.
//! MonoGS uses the mean distance to the three nearest points instead, which for a regular
//! sample is the same spacing.

use nalgebra::Isometry3;

use crate::geom::PinholeCamera;
use crate::gpu::Gaussian;
use crate::rng::SplitMix64;

/// What to initialise from: one keyframe at the mapping resolution.
#[derive(Debug, Clone, Copy)]
pub(crate) struct InitSource<'a> {
    pub(crate) camera: &'a PinholeCamera,
    pub(crate) world_from_camera: &'a Isometry3<f64>,
    /// Interleaved RGB in `[0, 1]`.
    pub(crate) color: &'a [f32],
    /// Metres, 0 where missing.
    pub(crate) depth: &'a [f32],
}

/// How many and how large.
#[derive(Debug, Clone, Copy)]
pub(crate) struct InitSettings {
    pub(crate) fraction: f64,
    pub(crate) opacity: f32,
    pub(crate) scale_factor: f32,
    pub(crate) max_depth_m: f32,
    /// At most this many Gaussians are returned.
    pub(crate) max_count: usize,
}

/// The opacity logit of an opacity in `(0, 1)`.
pub(crate) fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// Gaussians on the surface seen by `source`, from `round(fraction · valid pixels)` pixels drawn
/// without replacement (at most `max_count`).
pub(crate) fn gaussians_from_depth(
    source: &InitSource<'_>,
    settings: &InitSettings,
    rng: &mut SplitMix64,
) -> Vec<Gaussian> {
    let camera = source.camera;
    let width = camera.width as usize;
    let mut valid: Vec<usize> = source
        .depth
        .iter()
        .enumerate()
        .filter(|(_, d)| d.is_finite() && **d > 0.0 && **d <= settings.max_depth_m)
        .map(|(i, _)| i)
        .collect();
    let wanted = ((valid.len() as f64 * settings.fraction).round() as usize).min(settings.max_count).min(valid.len());
    // Partial Fisher-Yates: the first `wanted` entries become a uniform random subset.
    for k in 0..wanted {
        let j = k + (rng.next_u64() % (valid.len() - k) as u64) as usize;
        valid.swap(k, j);
    }
    valid.truncate(wanted);
    valid.sort_unstable();
    let focal = 0.5 * (camera.fx + camera.fy);
    let spacing = 1.0 / settings.fraction.sqrt();
    let opacity_logit = logit(settings.opacity);
    valid
        .iter()
        .map(|&i| {
            let (u, v) = ((i % width) as f64, (i / width) as f64);
            let z = f64::from(source.depth[i]);
            let point = source.world_from_camera * camera.unproject(u, v, z);
            let sigma = f64::from(settings.scale_factor) * z / focal * spacing;
            let log_sigma = sigma.ln() as f32;
            Gaussian {
                mean: [point.x as f32, point.y as f32, point.z as f32],
                log_scale: [log_sigma; 3],
                rotation: [1.0, 0.0, 0.0, 0.0],
                opacity_logit,
                color: [source.color[3 * i], source.color[3 * i + 1], source.color[3 * i + 2]],
            }
        })
        .collect()
}

/// The camera-frame point of a Gaussian's mean.
pub(crate) fn mean_in_camera(g: &Gaussian, camera_from_world: &Isometry3<f64>) -> nalgebra::Point3<f64> {
    camera_from_world * nalgebra::Point3::new(f64::from(g.mean[0]), f64::from(g.mean[1]), f64::from(g.mean[2]))
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    use super::*;

    #[test]
    fn gaussians_lie_on_the_depth_surface_with_the_pixel_colour() {
        let camera = PinholeCamera::new(40.0, 40.0, 19.5, 14.5, 40, 30).unwrap();
        let world_from_camera = Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 1.0),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3),
        );
        // A slanted plane z = 2 + 0.02·x in the camera frame, missing depth in the left column.
        let n = 40 * 30;
        let depth: Vec<f32> = (0..n).map(|i| if i % 40 == 0 { 0.0 } else { 2.0 + 0.02 * (i % 40) as f32 }).collect();
        let color: Vec<f32> = (0..3 * n).map(|k| (k % 3) as f32 * 0.25 + 0.1).collect();
        let source =
            InitSource { camera: &camera, world_from_camera: &world_from_camera, color: &color, depth: &depth };
        let settings =
            InitSettings { fraction: 1.0 / 16.0, opacity: 0.5, scale_factor: 0.5, max_depth_m: 10.0, max_count: 1000 };
        let mut rng = SplitMix64::new(1);
        let gaussians = gaussians_from_depth(&source, &settings, &mut rng);
        let valid = n - 30;
        assert_eq!(gaussians.len(), (valid as f64 / 16.0).round() as usize);
        let camera_from_world = world_from_camera.inverse();
        for g in &gaussians {
            let p = mean_in_camera(g, &camera_from_world);
            let pixel = camera.project(&p).unwrap();
            let (u, v) = (pixel.x.round() as usize, pixel.y.round() as usize);
            assert!((pixel.x - u as f64).abs() < 1e-4 && (pixel.y - v as f64).abs() < 1e-4);
            assert!(u > 0, "no Gaussian from missing depth");
            assert!((p.z - (2.0 + 0.02 * u as f64)).abs() < 1e-5, "on the surface");
            assert_eq!(g.color, [0.1, 0.35, 0.6]);
            assert!((g.opacity() - 0.5).abs() < 1e-6);
            // σ = 0.5 · z / f · 4 px ≈ 0.1 m at 2 m.
            let sigma = f64::from(g.log_scale[0]).exp();
            assert!((sigma - 0.5 * p.z / 40.0 * 4.0).abs() < 1e-5);
        }
        // The cap holds.
        let capped = gaussians_from_depth(&source, &InitSettings { max_count: 5, ..settings }, &mut rng);
        assert_eq!(capped.len(), 5);
    }
}
