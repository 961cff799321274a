//! Mapper tests on tiny synthetic scenes: initialisation, optimisation raising PSNR (CPU
//! reference and, where an adapter exists, the WGSL kernels), rigid deformation, the `u_map`
//! weighting, the Gaussian cap, PLY export and checkpoint round trips.
//!
//! GPU tests follow `gpu/tests.rs`: without an adapter they print a skip note and pass, unless
//! `SCOUT_REQUIRE_GPU=1`, where they fail.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::init::mean_in_camera;
use super::loss::{Exposure, LossWeights, RenderLossInputs, pixel_weights, render_loss};
use super::*;
use crate::eval::render_quality::psnr;
use crate::features::FeatureExtractor;
use crate::geom::PinholeCamera;
use crate::gpu::{CpuRasterizer, Gaussian, GpuContext, GpuRasterizer, RasterBackend, Rasterizer, Viewpoint};
use crate::image::RgbImage;
use crate::synth::{SynthConfig, SynthFrame, Synthesizer};

fn gpu_context() -> Option<GpuContext> {
    static CELL: OnceLock<Result<GpuContext, String>> = OnceLock::new();
    match CELL.get_or_init(|| GpuContext::new().map_err(|e| e.to_string())) {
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

fn cpu() -> Rasterizer {
    Rasterizer::Cpu(Box::new(CpuRasterizer::new()))
}

/// A small static room sequence (64×48, exact poses, Kinect-like depth noise).
fn synth(width: u32, height: u32, dynamic: bool) -> Synthesizer {
    Synthesizer::new(SynthConfig { width, height, frames: 60, dynamic, ..SynthConfig::default() }).unwrap()
}

/// Test settings: the cpu preset at full size of the tiny processing camera.
fn test_config() -> MapperConfig {
    MapperConfig {
        mapping_scale: 1.0,
        warmup_keyframes: 3,
        init_iterations: 0,
        iterations_per_keyframe: 0,
        densify: DensifyConfig { interval: 60, offset: 40, min_age_iterations: 40, ..MapperConfig::cpu().densify },
        ..MapperConfig::cpu()
    }
}

fn keyframe(frame: &SynthFrame, features: bool) -> KeyframeData {
    let patch_features = features.then(|| {
        let mut extractor = crate::features::classical::ClassicalExtractor::with_defaults();
        extractor.extract(&frame.color).unwrap()
    });
    KeyframeData {
        index: frame.index as u32,
        timestamp_s: frame.timestamp_s,
        camera_from_world: frame.world_from_camera.inverse(),
        color: frame.color.clone(),
        depth_m: Some(frame.depth.clone()),
        patch_features,
        tua_confidence: None,
        free_space_views: Vec::new(),
    }
}

/// Mean PSNR of the keyframe renders against the noise-free static views.
fn mean_psnr(mapper: &mut Mapper, frames: &[SynthFrame]) -> f64 {
    let mut total = 0.0;
    for f in frames {
        let view = mapper.render_keyframe(f.index as u32).unwrap();
        total += psnr(&view.color, &f.static_color, None).unwrap();
    }
    total / frames.len() as f64
}

#[test]
fn initialisation_puts_gaussians_on_the_depth_surface() {
    let synth = synth(64, 48, false);
    let frame = synth.frame(0);
    let mut mapper = Mapper::new(synth.camera(), test_config(), cpu()).unwrap();
    let report = mapper.add_keyframe(keyframe(&frame, false)).unwrap();
    assert_eq!(report.iterations, 0, "still warming up");
    let valid = frame.depth.data.iter().filter(|d| **d > 0.0 && **d <= 10.0).count();
    assert_eq!(report.new_gaussians, (valid as f64 / 8.0).round() as usize);
    assert_eq!(mapper.gaussian_count(), report.new_gaussians);
    let camera = synth.camera();
    let pose = frame.world_from_camera.inverse();
    for g in mapper.gaussians() {
        let p = mean_in_camera(g, &pose);
        let pixel = camera.project(&p).unwrap();
        let (u, v) = (pixel.x.round() as usize, pixel.y.round() as usize);
        // On the sensor depth at its pixel, hence within the noise of the exact static depth.
        assert!((p.z - f64::from(frame.depth.at(u, v))).abs() < 1e-4);
        assert!((p.z - f64::from(frame.static_depth.at(u, v))).abs() < 0.05 * p.z * p.z + 0.01);
    }
    assert_eq!(mapper.version(), 1);
}

/// Maps three keyframes (warm-up, then `iterations` of refinement) and returns the PSNR
/// before and after.
fn map_static_scene(rasterizer: Rasterizer, width: u32, height: u32, iterations: usize) -> (f64, f64, Mapper) {
    let synth = synth(width, height, false);
    let frames: Vec<SynthFrame> = [0, 12, 24].iter().map(|&i| synth.frame(i)).collect();
    let mut mapper = Mapper::new(synth.camera(), test_config(), rasterizer).unwrap();
    for f in &frames {
        mapper.add_keyframe(keyframe(f, true)).unwrap();
    }
    let before = mean_psnr(&mut mapper, &frames);
    mapper.refine(iterations).unwrap();
    let after = mean_psnr(&mut mapper, &frames);
    (before, after, mapper)
}

#[test]
fn mapping_a_static_scene_raises_psnr_cpu() {
    let (before, after, mapper) = map_static_scene(cpu(), 64, 48, 240);
    let stats = mapper.stats();
    eprintln!(
        "CPU static mapping: PSNR {before:.2} -> {after:.2} dB, {} Gaussians, {:.2} + {:.2} ms per iteration",
        stats.gaussians,
        stats.forward_ms_per_iteration(),
        stats.backward_ms_per_iteration()
    );
    assert!(after > before + 4.0, "PSNR {before} -> {after}");
    assert!(after > 22.0, "PSNR after mapping {after}");
    assert_eq!(stats.iterations, 240);
    assert!(stats.densified.steps >= 3);
    assert!(stats.munet_steps > 0);
}

/// The fast CPU path maps the same scene as the reference to within a fraction of a dB
/// (its renders differ from the reference's by f32 rounding, which the optimisation amplifies
/// only a little over 240 iterations: observed 30.01 against 30.49 dB).
#[test]
fn mapping_a_static_scene_on_the_fast_cpu_path_matches_the_reference() {
    let (_, reference, _) = map_static_scene(cpu(), 64, 48, 240);
    let (before, after, mapper) = map_static_scene(Rasterizer::fast_cpu(), 64, 48, 240);
    eprintln!("fast CPU static mapping: PSNR {before:.2} -> {after:.2} dB (reference {reference:.2})");
    assert!(after > before + 4.0, "PSNR {before} -> {after}");
    assert!((after - reference).abs() < 1.0, "fast {after} vs reference {reference}");
    assert_eq!(mapper.stats().iterations, 240);
}

#[test]
fn gpu_mapping_a_static_scene_raises_psnr() {
    let Some(ctx) = gpu_context() else { return };
    let rasterizer = Rasterizer::Gpu(Box::new(GpuRasterizer::new(ctx).unwrap()));
    assert_eq!(MapperConfig::for_backend(&rasterizer).iterations_per_keyframe, {
        let info = match &rasterizer {
            Rasterizer::Gpu(g) => g.context().adapter_info().device_type,
            Rasterizer::Cpu(_) | Rasterizer::FastCpu(_) => wgpu::DeviceType::Cpu,
        };
        if info == wgpu::DeviceType::Cpu { MapperConfig::cpu() } else { MapperConfig::paper() }.iterations_per_keyframe
    });
    let (before, after, _) = map_static_scene(rasterizer, 48, 32, 120);
    eprintln!("GPU static mapping: PSNR {before:.2} -> {after:.2} dB");
    assert!(after > before + 3.0, "PSNR {before} -> {after}");
}

#[test]
fn update_poses_moves_the_keyframe_gaussians_rigidly() {
    let synth = synth(48, 36, false);
    let frames = [synth.frame(0), synth.frame(20)];
    let config = MapperConfig { warmup_keyframes: 5, ..test_config() };
    let mut mapper = Mapper::new(synth.camera(), config, cpu()).unwrap();
    for f in &frames {
        mapper.add_keyframe(keyframe(f, false)).unwrap();
    }
    let camera = synth.camera();
    let old = frames[1].world_from_camera.inverse();
    // Only keyframe 20's Gaussians: hide keyframe 0's by rendering them separately below.
    let anchored: Vec<bool> = mapper.store.anchors.iter().map(|a| *a == 1).collect();
    let before_all = mapper.gaussians().to_vec();
    let new = Isometry3::from_parts(
        Translation3::new(0.05, -0.03, 0.08),
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::new(0.3, 1.0, -0.2)), 0.07),
    ) * old;
    let version = mapper.version();
    let moved = mapper.update_poses(&[(20, new)]).unwrap();
    assert_eq!(moved, anchored.iter().filter(|a| **a).count());
    assert_eq!(mapper.version(), version + 1);
    assert_eq!(mapper.keyframe_pose(20), Some(new));
    // Keyframe 0's Gaussians did not move.
    for (i, g) in mapper.gaussians().iter().enumerate() {
        if !anchored[i] {
            assert_eq!(*g, before_all[i]);
        }
    }
    // The moved Gaussians seen from the new pose look exactly as before from the old pose.
    let pick = |gs: &[Gaussian]| gs.iter().zip(&anchored).filter(|(_, a)| **a).map(|(g, _)| *g).collect::<Vec<_>>();
    let mut raster = CpuRasterizer::new();
    let before = raster.forward(&pick(&before_all), &Viewpoint::new(&camera, &old).unwrap()).unwrap();
    let after = raster.forward(&pick(mapper.gaussians()), &Viewpoint::new(&camera, &new).unwrap()).unwrap();
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(max_diff(&before.rgb, &after.rgb) < 2e-3, "rgb {}", max_diff(&before.rgb, &after.rgb));
    assert!(max_diff(&before.alpha, &after.alpha) < 2e-3);
    assert!(max_diff(&before.depth, &after.depth) < 5e-3);
    assert!(mapper.update_poses(&[(7, new)]).is_err(), "unknown keyframe");
}

#[test]
fn high_uncertainty_pixels_pull_less_on_the_gaussians() {
    // A 40×30 render of Gaussians spread over the image against a different observed image;
    // u = 2.5 on the left half, 1 on the right.
    let camera = PinholeCamera::new(40.0, 40.0, 19.5, 14.5, 40, 30).unwrap();
    let pose = Isometry3::identity();
    let mut gaussians = Vec::new();
    for y in 0..6 {
        for x in 0..8 {
            let (u, v) = (2.5 + 5.0 * x as f64, 2.5 + 5.0 * y as f64);
            let p = camera.unproject(u, v, 2.0);
            gaussians.push(Gaussian {
                mean: [p.x as f32, p.y as f32, p.z as f32],
                log_scale: [(0.06f32).ln(); 3],
                rotation: [1.0, 0.0, 0.0, 0.0],
                opacity_logit: 1.0,
                color: [0.3 + 0.05 * x as f32, 0.5, 0.7 - 0.05 * y as f32],
            });
        }
    }
    let mut raster = CpuRasterizer::new();
    let render = raster.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
    let n = 40 * 30;
    let observed: Vec<f32> = (0..3 * n).map(|k| ((k * 7) % 11) as f32 / 11.0).collect();
    let depth = vec![2.2f32; n];
    let u: Vec<f32> = (0..n).map(|p| if p % 40 < 20 { 2.5 } else { 1.0 }).collect();
    let gradient_norms = |weights: &[f32], raster: &mut CpuRasterizer| {
        let inputs = RenderLossInputs {
            render: &render,
            observed: &observed,
            depth: Some(&depth),
            weights,
            exposure: Exposure::default(),
        };
        let loss = render_loss(&inputs, LossWeights { rgb: 0.8, dssim: 0.2 });
        raster.forward(&gaussians, &Viewpoint::new(&camera, &pose).unwrap()).unwrap();
        let grads = raster.backward(&loss.cotangents).unwrap();
        grads.gaussians.iter().map(|g| g.to_array().iter().map(|v| v * v).sum::<f32>().sqrt()).collect::<Vec<f32>>()
    };
    let weighted = gradient_norms(&pixel_weights(&u, 0.1, 1e-3, 0.1), &mut raster);
    let flat = gradient_norms(&vec![1.0; n], &mut raster);
    // Columns 0-2 lie well inside the left half, 5-7 well inside the right.
    let ratio = |cols: std::ops::Range<usize>| {
        let (mut a, mut b) = (0.0, 0.0);
        for y in 0..6 {
            for x in cols.clone() {
                a += weighted[y * 8 + x];
                b += flat[y * 8 + x];
            }
        }
        a / b
    };
    let expected = 1.0 / (2.501f32 * 2.501);
    let (left, right) = (ratio(0..3), ratio(5..8));
    eprintln!("gradient ratio weighted/flat: left {left:.3} (1/u'^2 = {expected:.3}), right {right:.3}");
    assert!((left - expected).abs() < 0.05, "left {left}");
    assert!((right - 1.0).abs() < 0.1, "right {right}");
}

#[test]
fn the_gaussian_cap_holds() {
    let synth = synth(48, 36, false);
    let config = MapperConfig { max_gaussians: 150, warmup_keyframes: 1, init_iterations: 50, ..test_config() };
    let config = MapperConfig {
        densify: DensifyConfig { interval: 10, offset: 5, grad_threshold: 0.0, ..config.densify },
        ..config
    };
    let mut mapper = Mapper::new(synth.camera(), config, cpu()).unwrap();
    for i in [0, 15, 30] {
        mapper.add_keyframe(keyframe(&synth.frame(i), false)).unwrap();
    }
    assert!(mapper.gaussian_count() <= 150);
    assert!(mapper.stats().peak_gaussians <= 150);
    // The memory estimate budgets exactly this cap, so it bounds what the mapper held.
    let pipeline = crate::pipeline::PipelineConfig::default();
    let estimate = crate::memory::estimate_session_memory(&synth.camera(), &pipeline, Some(mapper.config()));
    assert_eq!(estimate.gaussians, 150);
    assert!(mapper.stats().peak_gaussians as u64 <= estimate.gaussians);
}

#[test]
fn export_writes_every_gaussian() {
    let synth = synth(32, 24, false);
    let mut mapper = Mapper::new(synth.camera(), test_config(), cpu()).unwrap();
    mapper.add_keyframe(keyframe(&synth.frame(0), false)).unwrap();
    let mut bytes = Vec::new();
    mapper.export_ply(&mut bytes).unwrap();
    let header = ply::ply_header(mapper.gaussian_count());
    assert!(bytes.starts_with(header.as_bytes()));
    assert_eq!(bytes.len(), header.len() + mapper.gaussian_count() * ply::PLY_RECORD_BYTES);
}

#[test]
fn checkpoint_round_trip_reproduces_renders_and_training() {
    let synth = synth(48, 36, false);
    let config = MapperConfig { warmup_keyframes: 2, init_iterations: 30, ..test_config() };
    let mut mapper = Mapper::new(synth.camera(), config.clone(), cpu()).unwrap();
    let frames = [synth.frame(0), synth.frame(10)];
    mapper.add_keyframe(keyframe(&frames[0], true)).unwrap();
    let mut second = keyframe(&frames[1], true);
    second.depth_m = None;
    mapper.add_keyframe(second).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.ckpt");
    mapper.save_checkpoint(&path).unwrap();
    let mut loaded = Mapper::load_checkpoint(&path, config.clone(), cpu()).unwrap();
    assert_eq!(loaded.gaussians(), mapper.gaussians());
    assert_eq!(loaded.keyframe_indices(), vec![0, 10]);
    assert_eq!(loaded.munet().parameters(), mapper.munet().parameters());
    assert!(loaded.version() > mapper.version());
    for index in [0, 10] {
        assert_eq!(loaded.render_keyframe(index).unwrap(), mapper.render_keyframe(index).unwrap());
        assert_eq!(loaded.keyframe_exposure(index), mapper.keyframe_exposure(index));
        assert_eq!(loaded.u_map(index).unwrap(), mapper.u_map(index).unwrap());
    }
    // Both continue identically (sampling seed, Adam moments, birth iterations restored; MUNet's
    // AdamW restarts, but its u does not weight the loss before its warm-up).
    mapper.refine(5).unwrap();
    loaded.refine(5).unwrap();
    assert_eq!(loaded.gaussians(), mapper.gaussians());
    // Damage is detected.
    let bytes = std::fs::read(&path).unwrap();
    let mut flipped = bytes.clone();
    let middle = flipped.len() / 2;
    flipped[middle] ^= 0x10;
    assert!(Mapper::read_checkpoint(&flipped[..], config.clone(), cpu()).is_err());
    assert!(Mapper::read_checkpoint(&bytes[..bytes.len() - 3], config.clone(), cpu()).is_err());
    assert!(Mapper::read_checkpoint(&b"NOTAMAP0"[..], config.clone(), cpu()).is_err());
    let other_scale = MapperConfig { mapping_scale: 0.5, ..config };
    assert!(Mapper::read_checkpoint(&bytes[..], other_scale, cpu()).is_err());
}

#[test]
fn a_checkpoint_with_a_nan_gaussian_or_the_last_version_is_refused() {
    // Found by fuzzing (fuzz/regressions/map_checkpoint/), with the checksum made right.
    let synth = synth(32, 24, false);
    let config = test_config();
    let mut mapper = Mapper::new(synth.camera(), config.clone(), cpu()).unwrap();
    mapper.add_keyframe(keyframe(&synth.frame(0), true)).unwrap();
    assert!(mapper.gaussian_count() > 0);
    let mut bytes = Vec::new();
    mapper.write_checkpoint(&mut bytes).unwrap();
    let reseal = |mut bytes: Vec<u8>| {
        let end = bytes.len() - 8;
        let hash = crate::io::codec::fnv1a(&bytes[..end]);
        bytes[end..].copy_from_slice(&hash.to_le_bytes());
        bytes
    };
    assert!(Mapper::read_checkpoint(&reseal(bytes.clone())[..], config.clone(), cpu()).is_ok());
    // The map version follows magic, format version, two cameras (40 bytes each), iteration.
    let mut last_version = bytes.clone();
    last_version[100..108].copy_from_slice(&u64::MAX.to_le_bytes());
    let error = Mapper::read_checkpoint(&reseal(last_version)[..], config.clone(), cpu()).err().unwrap();
    assert!(error.to_string().contains("map version"), "{error}");
    // The last Gaussian's record (192 bytes before the trailer) starts with its mean.
    let mut nan = bytes.clone();
    let at = nan.len() - 8 - 192;
    nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let error = Mapper::read_checkpoint(&reseal(nan)[..], config, cpu()).err().unwrap();
    assert!(error.to_string().contains("Gaussian parameters not finite"), "{error}");
}

#[test]
fn bad_keyframes_are_refused_without_changing_the_map() {
    let synth = synth(32, 24, false);
    let mut mapper = Mapper::new(synth.camera(), test_config(), cpu()).unwrap();
    let frame = synth.frame(0);
    mapper.add_keyframe(keyframe(&frame, false)).unwrap();
    let count = mapper.gaussian_count();
    assert!(mapper.add_keyframe(keyframe(&frame, false)).is_err(), "duplicate index");
    let mut wrong = keyframe(&synth.frame(1), false);
    wrong.color = RgbImage { width: 8, height: 8, data: vec![0; 192] };
    assert!(mapper.add_keyframe(wrong).is_err());
    let mut nan = keyframe(&synth.frame(2), false);
    nan.camera_from_world.translation.vector.x = f64::NAN;
    assert!(mapper.add_keyframe(nan).is_err());
    assert_eq!(mapper.gaussian_count(), count);
    assert_eq!(mapper.keyframe_count(), 1);
}

/// Measures what one unit of the mapping thread's work costs with the `cpu` preset at its
/// mapping size for 320×240 input (80×60); prints, asserts nothing about time. Run with
/// `cargo test -p scout-slam --lib unit_cost -- --ignored --nocapture`.
#[test]
#[ignore = "a measurement, not a check"]
fn unit_cost_of_the_cpu_preset() {
    let synth = synth(320, 240, false);
    let config =
        MapperConfig { warmup_keyframes: 3, init_iterations: 0, iterations_per_keyframe: 0, ..MapperConfig::cpu() };
    let mut mapper = Mapper::new(synth.camera(), config, cpu()).unwrap();
    for i in [0, 12, 24] {
        mapper.add_keyframe(keyframe(&synth.frame(i), true)).unwrap();
    }
    mapper.refine(120).unwrap();
    let stats = mapper.stats();
    let per_iteration = stats.refine_ms_total / 120.0;
    eprintln!(
        "cpu preset at {}x{}: {} Gaussians, {per_iteration:.2} ms per iteration, {:.1} ms per unit of {}",
        mapper.mapping_camera().width,
        mapper.mapping_camera().height,
        stats.gaussians,
        per_iteration * crate::map::worker::DEFAULT_UNIT_ITERATIONS as f64,
        crate::map::worker::DEFAULT_UNIT_ITERATIONS
    );
}

/// Maps two keyframes with MUNet's `u` weighting the loss from the first step, and returns the
/// Gaussians.
fn map_with_munet(munet_every: usize, weights_on_training: bool) -> Vec<crate::gpu::Gaussian> {
    let synth = synth(48, 36, false);
    let mut config = MapperConfig {
        warmup_keyframes: 2,
        init_iterations: 20,
        munet_every,
        munet_weights_on_training: weights_on_training,
        ..test_config()
    };
    config.munet.warmup_steps = 0;
    let mut mapper = Mapper::new(
        synth.camera(),
        config,
        Rasterizer::FastCpu(Box::new(crate::gpu::FastCpuRasterizer::with_threads(1))),
    )
    .unwrap();
    for index in [0, 10] {
        mapper.add_keyframe(keyframe(&synth.frame(index), true)).unwrap();
    }
    mapper.refine(10).unwrap();
    mapper.gaussians().to_vec()
}

#[test]
fn munet_weights_on_training_steps_change_nothing_when_every_iteration_trains() {
    assert_eq!(map_with_munet(1, true), map_with_munet(1, false));
}

#[test]
fn between_training_steps_the_loss_reuses_each_keyframes_last_u() {
    let reused = map_with_munet(2, true);
    let fresh = map_with_munet(2, false);
    assert!(reused.iter().all(|g| g.to_array().iter().all(|v| v.is_finite())));
    // The weights of the iterations between MUNet's steps come from an older forward pass.
    assert_ne!(reused, fresh);
}

/// Keyframes of the dynamic room: every mover pixel some other keyframe sees through is marked
/// (most of them), almost no static pixel is, no Gaussian is seeded on a marked pixel, and a
/// restored checkpoint marks the same pixels again.
#[test]
fn movers_that_other_keyframes_see_through_are_marked_and_not_seeded() {
    let synth = synth(64, 48, true);
    let frames: Vec<SynthFrame> = [0, 15, 30, 45].iter().map(|&i| synth.frame(i)).collect();
    let config = MapperConfig { warmup_keyframes: 10, ..test_config() };
    let mut mapper = Mapper::new(synth.camera(), config.clone(), cpu()).unwrap();
    for f in &frames {
        mapper.add_keyframe(keyframe(f, false)).unwrap();
    }
    let (mut mover_pixels, mut mover_marked, mut static_pixels, mut static_marked) = (0, 0, 0, 0);
    for (kf, frame) in mapper.keyframes.iter().zip(&frames) {
        for (moved, dynamic) in kf.moved.iter().zip(&frame.dynamic_mask) {
            if *dynamic {
                mover_pixels += 1;
                mover_marked += usize::from(*moved);
            } else {
                static_pixels += 1;
                static_marked += usize::from(*moved);
            }
        }
    }
    assert!(mover_pixels > 200, "{mover_pixels} mover pixels");
    assert!(mover_marked as f64 > 0.5 * mover_pixels as f64, "{mover_marked} of {mover_pixels} mover pixels marked");
    assert!(
        (static_marked as f64) < 0.01 * static_pixels as f64,
        "{static_marked} of {static_pixels} static pixels marked"
    );
    // Keyframes are marked as later ones arrive; a Gaussian seeded on a pixel marked when its
    // keyframe came in would sit on a mover. The last keyframe had every earlier one to test;
    // its Gaussians drift a little in training, so a few may end up over a marked pixel.
    let last = mapper.keyframes.len() - 1;
    let pose = mapper.keyframes[last].camera_from_world;
    let camera = *mapper.mapping_camera();
    let (width, height) = (camera.width as usize, camera.height as usize);
    let (mut seeded, mut on_marked) = (0usize, 0usize);
    for (g, anchor) in mapper.store.gaussians.iter().zip(&mapper.store.anchors) {
        if *anchor as usize != last {
            continue;
        }
        seeded += 1;
        let Some(pixel) = camera.project(&mean_in_camera(g, &pose)) else { continue };
        let (x, y) = (pixel.x.round(), pixel.y.round());
        if x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height {
            on_marked += usize::from(mapper.keyframes[last].moved[y as usize * width + x as usize]);
        }
    }
    let last_marked = mapper.keyframes[last].moved.iter().filter(|m| **m).count();
    assert!(last_marked > 20, "{last_marked} pixels of the last keyframe marked");
    assert!((on_marked as f64) < 0.02 * seeded as f64, "{on_marked} of {seeded} Gaussians on marked pixels");

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.ckpt");
    mapper.save_checkpoint(&path).unwrap();
    let restored = Mapper::load_checkpoint(&path, config, cpu()).unwrap();
    for (a, b) in mapper.keyframes.iter().zip(&restored.keyframes) {
        assert_eq!(a.moved, b.moved);
    }
    let none = MapperConfig { free_space_margin: None, ..test_config() };
    let restored = Mapper::load_checkpoint(&path, none, cpu()).unwrap();
    assert!(restored.keyframes.iter().all(|k| k.moved.iter().all(|m| !m)));
}

/// Frames tracked between keyframes that see through the people of the first keyframe remove
/// the Gaussians seeded on them and mark their pixels; the room's Gaussians stay. A view of the
/// wrong size is refused with the keyframe.
#[test]
fn tracked_frames_carve_the_gaussians_of_movers_they_see_through() {
    let synth = synth(64, 48, true);
    let first = synth.frame(0);
    let config = MapperConfig { warmup_keyframes: 10, ..test_config() };
    let mut mapper = Mapper::new(synth.camera(), config, cpu()).unwrap();
    mapper.add_keyframe(keyframe(&first, false)).unwrap();
    let camera = synth.camera();
    let pose = first.world_from_camera.inverse();
    // Gaussians of the first keyframe on its movers and off them.
    let split = |mapper: &Mapper| {
        let (mut on_movers, mut off_movers) = (0usize, 0usize);
        for (g, anchor) in mapper.store.gaussians.iter().zip(&mapper.store.anchors) {
            let Some(pixel) = camera.project(&mean_in_camera(g, &pose)) else { continue };
            let (x, y) = (pixel.x.round() as usize, pixel.y.round() as usize);
            if *anchor != 0 || x >= 64 || y >= 48 {
                continue;
            }
            if first.dynamic_mask[y * 64 + x] { on_movers += 1 } else { off_movers += 1 }
        }
        (on_movers, off_movers)
    };
    let (movers_before, room_before) = split(&mapper);
    assert!(movers_before > 20, "{movers_before} Gaussians on the movers");
    assert!(mapper.keyframes[0].moved.iter().all(|m| !m));

    let view = |index| {
        let f = synth.frame(index);
        FreeSpaceView { camera_from_world: f.world_from_camera.inverse(), depth_m: f.depth }
    };
    // In this room the people walk loops along the first view's rays: frames 25, 50 and 55
    // each see behind a part of them (measured: 30, 52 and 85 of 257 pixels), the keyframe
    // at 58 behind few.
    let mut next = keyframe(&synth.frame(58), false);
    next.free_space_views = vec![view(25), view(50), view(55)];
    mapper.add_keyframe(next).unwrap();
    let (movers_after, room_after) = split(&mapper);
    assert!(movers_after * 4 < movers_before * 3, "{movers_after} of {movers_before} Gaussians on the movers left");
    assert!(room_after as f64 > 0.98 * room_before as f64, "{room_after} of {room_before} room Gaussians left");
    let marked = mapper.keyframes[0].moved.iter().zip(&first.dynamic_mask).filter(|(m, d)| **m && **d).count();
    let mover_pixels = first.dynamic_mask.iter().filter(|d| **d).count();
    assert!(marked * 4 > mover_pixels, "{marked} of {mover_pixels} mover pixels marked");
    let room_marked = mapper.keyframes[0].moved.iter().zip(&first.dynamic_mask).filter(|(m, d)| **m && !**d).count();
    assert!(room_marked * 100 < first.dynamic_mask.len() - mover_pixels, "{room_marked} room pixels marked");

    let mut wrong = keyframe(&synth.frame(50), false);
    wrong.free_space_views = vec![FreeSpaceView {
        depth_m: crate::image::DepthImage { width: 3, height: 3, data: vec![1.0; 9] },
        ..view(20)
    }];
    let error = mapper.add_keyframe(wrong).unwrap_err();
    assert!(error.to_string().contains("free-space view depth is 3x3"), "{error}");
}
