//! GPU kernels against the CPU reference on lavapipe (or any adapter), and small optimisation
//! runs on both backends.
//!
//! Without an adapter these tests print a skip note and pass, unless `SCOUT_REQUIRE_GPU=1`, where
//! they fail (CI sets it after installing lavapipe).

use std::sync::OnceLock;

use nalgebra::{Isometry3, Vector3};

use super::reference::tests::{random_splats, test_pose};
use super::reference::{self, AdamState, Splat};
use super::*;
use crate::geom::PinholeCamera;
use crate::geom::test_rng::SplitMix64;

fn context_with(cell: &'static OnceLock<Result<GpuContext, String>>, options: GpuOptions) -> Option<GpuContext> {
    match cell.get_or_init(|| GpuContext::with_options(&options).map_err(|e| e.to_string())) {
        Ok(ctx) => Some(ctx.clone()),
        Err(e) => {
            if std::env::var("SCOUT_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("SCOUT_REQUIRE_GPU=1 but no GPU context: {e}");
            }
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}

/// The shared device of the GPU tests (native float atomics where the adapter has them).
pub(crate) fn test_context() -> Option<GpuContext> {
    static CELL: OnceLock<Result<GpuContext, String>> = OnceLock::new();
    context_with(&CELL, GpuOptions::default())
}

/// A device whose backward pass uses the compare-exchange float add.
fn cas_context() -> Option<GpuContext> {
    static CELL: OnceLock<Result<GpuContext, String>> = OnceLock::new();
    context_with(&CELL, GpuOptions { force_cas_atomics: true })
}

/// A 61×47 camera: 4×3 tiles, the last column and row partial.
pub(crate) fn camera() -> PinholeCamera {
    PinholeCamera::new(50.0, 52.0, 30.0, 23.0, 61, 47).unwrap()
}

pub(crate) fn scene(seed: u64, n: usize, camera: &PinholeCamera) -> (Vec<Gaussian>, Isometry3<f64>) {
    let mut rng = SplitMix64::new(seed);
    let pose = test_pose(&mut rng);
    let splats = random_splats(&mut rng, n, camera, &pose);
    (splats.iter().map(Splat::to_gaussian).collect(), pose)
}

pub(crate) fn random_cotangents(seed: u64, camera: &PinholeCamera) -> PixelCotangents {
    let mut rng = SplitMix64::new(seed);
    let mut cot = PixelCotangents::zeros(camera.width, camera.height);
    for v in cot.rgb.iter_mut().chain(cot.depth.iter_mut()).chain(cot.alpha.iter_mut()) {
        *v = rng.uniform(-1.0, 1.0) as f32;
    }
    cot
}

pub(crate) fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
}

pub(crate) fn max_abs(a: &[f32]) -> f32 {
    a.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Asserts every entry of `got` is within `rel · max|reference| + rel · |reference|` of it.
pub(crate) fn assert_grads_close(what: &str, got: &[f32], reference: &[f32], rel: f32) {
    assert_eq!(got.len(), reference.len(), "{what}: lengths");
    let scale = max_abs(reference);
    for (k, (g, r)) in got.iter().zip(reference).enumerate() {
        let tol = rel * (scale + r.abs());
        assert!((g - r).abs() <= tol, "{what}[{k}]: {g:e} vs reference {r:e} (tolerance {tol:e})");
    }
}

#[test]
fn gpu_projection_and_bins_match_the_reference() {
    let Some(ctx) = test_context() else { return };
    let camera = camera();
    let (mut gaussians, pose) = scene(21, 40, &camera);
    // Culled cases mixed in: behind the camera, NaN, Inf, zero quaternion, outside the guard band.
    gaussians[3].mean = [0.0, 0.0, -50.0];
    gaussians[4].mean[1] = f32::NAN;
    gaussians[5].log_scale[0] = f32::INFINITY;
    gaussians[6].rotation = [0.0; 4];
    gaussians[7].mean = [1e4, 0.0, 1.0];
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    gpu.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
    let got = gpu.intermediates().unwrap();
    let splats: Vec<Splat> = gaussians.iter().map(Splat::from_gaussian).collect();
    let expected = reference::project(&splats, &camera, &pose);
    for (i, e) in expected.iter().enumerate() {
        let p = &got.proj[i * 12..i * 12 + 12];
        match e {
            None => assert_eq!(got.counts[i], 0, "splat {i} should be culled"),
            Some(e) => {
                // f32 against f64: positions to 1e-3 px, everything else to 1e-4 relative.
                assert!((f64::from(p[0]) - e.mean2d.x).abs() < 1e-3 && (f64::from(p[1]) - e.mean2d.y).abs() < 1e-3);
                for (k, c) in e.conic.iter().enumerate() {
                    assert!(
                        (f64::from(p[2 + k]) - c).abs() <= 1e-4 * (e.conic[0].abs() + e.conic[2].abs()),
                        "conic {i}"
                    );
                }
                assert!((f64::from(p[5]) - e.opacity).abs() < 1e-6, "opacity {i}");
                assert!((f64::from(p[6]) - e.depth).abs() < 1e-5 * e.depth, "depth {i}");
                assert!((f64::from(p[10]) - e.radius).abs() < 1e-4 * e.radius, "radius {i}");
                assert_eq!(got.rects[i], [e.tile_min[0], e.tile_min[1], e.tile_max[0], e.tile_max[1]], "rect {i}");
                assert_eq!(got.counts[i], e.tile_count(), "count {i}");
            }
        }
    }
    assert!(expected[3..8].iter().all(Option::is_none));
    let bins = reference::bin_tiles(&expected, &camera);
    assert_eq!(got.ranges, bins.ranges);
    assert_eq!(got.sorted_splats, bins.splat_ids);
}

/// Forward: f32 kernels against the f64 reference. Observed on lavapipe: ≤ 1e-6 for rgb and
/// alpha, ≤ 4e-6 for depth (values ~3 m); the tolerances leave 20× for other f32 `exp`s. A splat
/// whose alpha rounds across 1/255 differently in f32 would break this (by ~4e-3 at one pixel);
/// these seeds have none.
#[test]
fn gpu_forward_matches_the_reference() {
    let Some(ctx) = test_context() else { return };
    let camera = camera();
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    let mut cpu = CpuRasterizer::new();
    for (seed, n) in [(1u64, 1usize), (2, 12), (3, 60)] {
        let (gaussians, pose) = scene(seed, n, &camera);
        let g = gpu.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        let c = cpu.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        assert!(max_abs(&c.alpha) > 0.3, "seed {seed}: the scene should be visible");
        assert!(max_abs_diff(&g.rgb, &c.rgb) < 2e-5, "rgb seed {seed}: {}", max_abs_diff(&g.rgb, &c.rgb));
        assert!(max_abs_diff(&g.depth, &c.depth) < 1e-4, "depth seed {seed}: {}", max_abs_diff(&g.depth, &c.depth));
        assert!(max_abs_diff(&g.alpha, &c.alpha) < 2e-5, "alpha seed {seed}: {}", max_abs_diff(&g.alpha, &c.alpha));
    }
}

#[test]
fn gpu_empty_scene_renders_transparent_black() {
    let Some(ctx) = test_context() else { return };
    let camera = camera();
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    let out = gpu.forward(&[], &Viewpoint::new(&camera, &Isometry3::identity()).unwrap()).unwrap();
    assert!(out.rgb.iter().chain(&out.depth).chain(&out.alpha).all(|v| *v == 0.0));
    let grads = gpu.backward(&random_cotangents(1, &camera)).unwrap();
    assert!(grads.gaussians.is_empty());
    assert_eq!(grads.camera_twist, nalgebra::Vector6::zeros());
}

pub(crate) fn gradient_vectors(g: &Gradients) -> Vec<f32> {
    g.gaussians.iter().flat_map(|x| x.to_array()).collect()
}

/// Backward: random cotangents; every gradient within 5e-5 × (largest reference gradient + its
/// own size). Observed on lavapipe: ≤ 7e-7; f32 atomics sum hundreds of per-pixel terms in
/// arbitrary order and T is recovered by division, hence the margin.
#[test]
fn gpu_backward_matches_the_reference() {
    let Some(ctx) = test_context() else { return };
    let camera = camera();
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    let mut cpu = CpuRasterizer::new();
    for (seed, n) in [(4u64, 3usize), (5, 40)] {
        let (gaussians, pose) = scene(seed, n, &camera);
        let cot = random_cotangents(seed + 100, &camera);
        gpu.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        cpu.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        let g = gpu.backward(&cot).unwrap();
        let c = cpu.backward(&cot).unwrap();
        assert_grads_close(&format!("params seed {seed}"), &gradient_vectors(&g), &gradient_vectors(&c), 5e-5);
        let m2 = |x: &Gradients| x.mean2d.iter().flatten().copied().collect::<Vec<f32>>();
        assert_grads_close(&format!("mean2d seed {seed}"), &m2(&g), &m2(&c), 5e-5);
        let tw = |x: &Gradients| x.camera_twist.iter().map(|v| *v as f32).collect::<Vec<f32>>();
        assert_grads_close(&format!("twist seed {seed}"), &tw(&g), &tw(&c), 5e-5);
    }
}

#[test]
fn gpu_cas_atomics_match_native_atomics() {
    let (Some(native), Some(cas)) = (test_context(), cas_context()) else { return };
    assert!(!cas.native_float_atomics());
    if !native.native_float_atomics() {
        eprintln!("adapter has no SHADER_FLOAT32_ATOMIC: both contexts use the compare-exchange path");
    }
    let camera = camera();
    let (gaussians, pose) = scene(6, 30, &camera);
    let cot = random_cotangents(60, &camera);
    let mut results = Vec::new();
    for ctx in [native, cas] {
        let mut gpu = GpuRasterizer::new(ctx).unwrap();
        gpu.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        results.push(gpu.backward(&cot).unwrap());
    }
    // Same terms, summed in a different order: agreement to f32 rounding of the sums.
    assert_grads_close("cas vs native", &gradient_vectors(&results[1]), &gradient_vectors(&results[0]), 1e-5);
}

#[test]
fn gpu_non_finite_parameters_are_culled_without_poisoning_the_image() {
    let Some(ctx) = test_context() else { return };
    let camera = camera();
    let (clean, pose) = scene(8, 10, &camera);
    let mut dirty = clean.clone();
    let mut bad = clean[0];
    bad.mean[0] = f32::NAN;
    dirty.push(bad);
    bad = clean[1];
    bad.opacity_logit = f32::INFINITY;
    dirty.push(bad);
    bad = clean[2];
    bad.rotation[2] = f32::NEG_INFINITY;
    dirty.push(bad);
    bad = clean[3];
    bad.color[1] = f32::NAN;
    dirty.push(bad);
    bad = clean[4];
    bad.log_scale = [200.0; 3];
    dirty.push(bad);
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    let expected = gpu.forward(&clean, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
    let got = gpu.forward(&dirty, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
    assert!(got.rgb.iter().chain(&got.depth).chain(&got.alpha).all(|v| v.is_finite()));
    assert!(max_abs_diff(&got.rgb, &expected.rgb) < 1e-6);
    assert!(max_abs_diff(&got.alpha, &expected.alpha) < 1e-6);
    let grads = gpu.backward(&random_cotangents(80, &camera)).unwrap();
    assert!(gradient_vectors(&grads).iter().all(|v| v.is_finite()));
    assert!(grads.gaussians[10..].iter().all(|g| g.to_array().iter().all(|v| *v == 0.0)));
    assert!(grads.camera_twist.iter().all(|v| v.is_finite()));
}

#[test]
fn gpu_adam_matches_the_reference() {
    let Some(ctx) = test_context() else { return };
    let camera = camera();
    let (mut gaussians, _) = scene(9, 20, &camera);
    let mut rng = SplitMix64::new(90);
    let config = AdamConfig::default();
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    let mut params = types::flatten(&gaussians);
    let mut state = AdamState::new(params.len());
    for _ in 0..3 {
        let grads: Vec<Gaussian> =
            (0..gaussians.len()).map(|_| Gaussian::from_array(&std::array::from_fn(|_| rng.normal() as f32))).collect();
        gpu.adam_step(&mut gaussians, &grads, &config).unwrap();
        reference::adam_step(&mut params, &types::flatten(&grads), &mut state, &config);
    }
    // Each step moves a parameter by at most ~lr; f32 rounding of the update is ~1e-7 of the value.
    assert!(max_abs_diff(&types::flatten(&gaussians), &params) < 1e-5);
}

/// Fits `n` Gaussians, started from a perturbed copy, to a render of the target Gaussians
/// (RGB L2 loss); returns the first and last loss.
fn fit(rasterizer: &mut Rasterizer, iterations: usize) -> (f64, f64) {
    let camera = PinholeCamera::new(36.0, 36.0, 15.5, 15.5, 32, 32).unwrap();
    let pose = Isometry3::identity();
    let mut rng = SplitMix64::new(33);
    let target_splats = random_splats(&mut rng, 5, &camera, &pose);
    let target: Vec<Gaussian> = target_splats.iter().map(Splat::to_gaussian).collect();
    let target_image = rasterizer.forward(&target, &camera, &pose).unwrap();
    let mut gaussians: Vec<Gaussian> = target_splats
        .iter()
        .map(|s| {
            let mut s = *s;
            s.mean += Vector3::new(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0);
            s.color = Vector3::new(0.5, 0.5, 0.5);
            s.log_scale.add_scalar_mut(0.2);
            s.opacity_logit = 0.0;
            s.to_gaussian()
        })
        .collect();
    let config = AdamConfig { lr_mean: 2e-3, lr_log_scale: 1e-2, lr_color: 2e-2, ..AdamConfig::default() };
    let mut losses = Vec::new();
    for _ in 0..iterations {
        let image = rasterizer.forward(&gaussians, &camera, &pose).unwrap();
        let mut cot = PixelCotangents::zeros(camera.width, camera.height);
        let mut loss = 0.0;
        for (k, (a, b)) in image.rgb.iter().zip(&target_image.rgb).enumerate() {
            let r = a - b;
            loss += f64::from(r * r);
            cot.rgb[k] = 2.0 * r;
        }
        losses.push(loss);
        let grads = rasterizer.backward(&cot).unwrap();
        rasterizer.adam_step(&mut gaussians, &grads.gaussians, &config).unwrap();
    }
    (losses[0], losses[losses.len() - 1])
}

#[test]
fn gpu_reference_optimisation_reduces_the_loss() {
    let mut cpu = Rasterizer::Cpu(Box::default());
    let (first, last) = fit(&mut cpu, 150);
    eprintln!("CPU fit: loss {first:.4} -> {last:.4}");
    assert!(last < 0.1 * first, "CPU fit: loss {first} -> {last}");
}

#[test]
fn gpu_optimisation_reduces_the_loss() {
    let Some(ctx) = test_context() else { return };
    let mut gpu = Rasterizer::Gpu(Box::new(GpuRasterizer::new(ctx).unwrap()));
    let (first, last) = fit(&mut gpu, 150);
    eprintln!("GPU fit: loss {first:.4} -> {last:.4}");
    assert!(last < 0.1 * first, "GPU fit: loss {first} -> {last}");
}

/// Ad hoc timings (not a test): `cargo test --release -p scout-slam --lib gpu_timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing report, run by hand in release"]
fn gpu_timing_report() {
    use std::time::Instant;
    let Some(ctx) = test_context() else { return };
    eprintln!(
        "adapter: {} ({:?}, {:?})",
        ctx.adapter_info().name,
        ctx.adapter_info().backend,
        ctx.adapter_info().device_type
    );
    let mut gpu = GpuRasterizer::new(ctx).unwrap();
    let mut cpu = CpuRasterizer::new();
    for (width, height, n) in [(64u32, 64u32, 2_000usize), (320, 240, 2_000), (320, 240, 20_000)] {
        let f = f64::from(width);
        let camera =
            PinholeCamera::new(f, f, f64::from(width) / 2.0 - 0.5, f64::from(height) / 2.0 - 0.5, width, height)
                .unwrap();
        let mut rng = SplitMix64::new(77);
        let pose = Isometry3::identity();
        let splats: Vec<Gaussian> = random_splats(&mut rng, n, &camera, &pose)
            .iter()
            .map(|s| {
                // About 1-3 % of the image width across, as a mapped scene's Gaussians are.
                let mut s = *s;
                s.log_scale = Vector3::new(rng.uniform(-4.0, -3.0), rng.uniform(-4.0, -3.0), rng.uniform(-4.0, -3.0));
                s.to_gaussian()
            })
            .collect();
        let cot = random_cotangents(5, &camera);
        let time = |f: &mut dyn FnMut()| {
            f();
            let start = Instant::now();
            for _ in 0..3 {
                f();
            }
            start.elapsed().as_secs_f64() * 1e3 / 3.0
        };
        let fwd = time(&mut || {
            gpu.forward(&splats, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        });
        let bwd = time(&mut || {
            gpu.backward(&cot).unwrap();
        });
        let m = gpu.last_intersection_count().unwrap_or(0);
        let start = Instant::now();
        cpu.forward(&splats, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        let cpu_fwd = start.elapsed().as_secs_f64() * 1e3;
        let start = Instant::now();
        cpu.backward(&cot).unwrap();
        let cpu_bwd = start.elapsed().as_secs_f64() * 1e3;
        eprintln!(
            "{width}x{height}, {n} Gaussians, {m} intersections: gpu forward {fwd:.1} ms, backward {bwd:.1} ms; \
             cpu reference forward {cpu_fwd:.1} ms, backward {cpu_bwd:.1} ms"
        );
    }
}
