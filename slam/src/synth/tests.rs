//! Tests of the synthetic scene generator against its own ground truth.

use super::*;

use crate::image::ImageF32;

/// A preset shrunk to `width × height` (intrinsics scale with it).
fn small(name: &str, width: u32, height: u32) -> Synthesizer {
    let config = SynthConfig { width, height, ..SynthConfig::preset(name).expect("known preset") };
    Synthesizer::new(config).expect("valid config")
}

fn coverage(frame: &SynthFrame) -> f64 {
    frame.dynamic_mask.iter().filter(|&&d| d).count() as f64 / frame.dynamic_mask.len() as f64
}

#[test]
fn same_config_gives_identical_bytes_and_seed_changes_noise() {
    let a = small("dynamic_walk", 64, 48);
    let b = small("dynamic_walk", 64, 48);
    for index in [0, 7, 61] {
        let fa = a.frame(index);
        assert_eq!(fa, b.frame(index), "frame {index} differs between synthesizers");
        assert_eq!(fa, a.frame(index), "frame {index} differs between calls");
    }
    assert_eq!(a.ground_truth(), b.ground_truth());

    let other = Synthesizer::new(SynthConfig { seed: 8, ..a.config().clone() }).expect("valid config");
    let (fa, fo) = (a.frame(7), other.frame(7));
    assert_ne!(fa.color, fo.color);
    assert_ne!(fa.depth, fo.depth);
    assert_ne!(fa.world_from_camera, fo.world_from_camera, "hand jitter is seeded");
}

#[test]
fn camera_timestamps_and_ground_truth() {
    let synth = Synthesizer::new(SynthConfig::default()).expect("valid config");
    let camera = synth.camera();
    assert_eq!((camera.fx, camera.fy, camera.cx, camera.cy), (262.5, 262.5, 159.5, 119.5));
    assert_eq!((camera.width, camera.height), (320, 240));
    let big = Synthesizer::new(SynthConfig { width: 640, height: 480, ..SynthConfig::default() }).expect("valid");
    let c = big.camera();
    assert_eq!((c.fx, c.fy, c.cx, c.cy), (525.0, 525.0, 319.5, 239.5));

    assert_eq!(synth.len(), 120);
    assert!(!synth.is_empty());
    let gt = synth.ground_truth();
    assert_eq!(gt.len(), 120);
    assert_eq!(gt[0].0, 1_305_031_453.0);
    assert!((gt[30].0 - gt[0].0 - 1.0).abs() < 1e-6);
    let stamps: std::collections::BTreeSet<String> = gt.iter().map(|(t, _)| format!("{t:.6}")).collect();
    assert_eq!(stamps.len(), gt.len(), "six-decimal timestamps must be distinct");
    assert_eq!(gt[5].1, synth.world_from_camera(5));
}

#[test]
fn config_is_validated_and_presets_resolve() {
    for name in PRESETS {
        let config = SynthConfig::preset(name).expect("every listed preset resolves");
        assert_eq!(config.dynamic, name.starts_with("dynamic"), "{name}");
    }
    for name in ["static_xyz", "static_halfsphere", "static_rpy", "dynamic_walk", "dynamic_crowd", "dynamic_static_cam"]
    {
        assert!(PRESETS.contains(&name), "{name} missing");
    }
    assert!(SynthConfig::preset("nope").is_none());
    let bad = [
        SynthConfig { width: 0, ..SynthConfig::default() },
        SynthConfig { frames: 0, ..SynthConfig::default() },
        SynthConfig { fps: f64::NAN, ..SynthConfig::default() },
        SynthConfig { fps: -30.0, ..SynthConfig::default() },
        SynthConfig { color_noise_sigma: f32::INFINITY, ..SynthConfig::default() },
    ];
    for config in bad {
        let err = Synthesizer::new(config.clone()).expect_err("invalid config accepted");
        assert!(matches!(err, EngineError::InvalidInput(_)), "{config:?}: {err}");
    }
}

/// Back-projects static pixels of frame `i` with their exact depth, moves them to frame `j` with
/// the ground-truth poses and compares the static colour there: geometry and poses must agree.
/// Returns (mean absolute grey difference, fraction of points whose depth agrees, count).
fn reprojection_error(synth: &Synthesizer, i: usize, j: usize, j_perturbation: Isometry3<f64>) -> (f64, f64, usize) {
    let camera = synth.camera();
    let (fi, fj) = (synth.frame(i), synth.frame(j));
    let (gray_i, gray_j) = (fi.static_color.to_gray(), fj.static_color.to_gray());
    let j_from_i = (fj.world_from_camera * j_perturbation).inverse() * fi.world_from_camera;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let (mut sum, mut count, mut depth_ok) = (0.0, 0usize, 0usize);
    for y in (2..h - 2).step_by(3) {
        for x in (2..w - 2).step_by(3) {
            let z = f64::from(fi.static_depth.at(x, y));
            let p = j_from_i * camera.unproject(x as f64, y as f64, z);
            let Some(q) = camera.project(&p) else { continue };
            let Some(g) = gray_j.sample(q.x as f32, q.y as f32) else { continue };
            let Some(zj) = fj.static_depth.sample(q.x as f32, q.y as f32) else { continue };
            count += 1;
            // Occluded or on a depth edge in j: the colours need not match.
            if (f64::from(zj) - p.z).abs() > 0.01 * p.z {
                continue;
            }
            depth_ok += 1;
            sum += f64::from((g - gray_i.at(x, y)).abs());
        }
    }
    (sum / depth_ok.max(1) as f64, depth_ok as f64 / count.max(1) as f64, count)
}

#[test]
fn ground_truth_poses_and_geometry_agree() {
    for name in ["static_halfsphere", "static_xyz", "static_rpy"] {
        let synth = small(name, 160, 120);
        let (err, depth_agree, count) = reprojection_error(&synth, 10, 25, Isometry3::identity());
        // Nudge frame j's pose by 0.5°: a wrong pose must look clearly worse.
        let nudge = Isometry3::rotation(nalgebra::Vector3::new(0.0, 0.5f64.to_radians(), 0.0));
        let (err_nudged, _, _) = reprojection_error(&synth, 10, 25, nudge);
        assert!(count > 1000, "{name}: only {count} points reproject");
        assert!(depth_agree > 0.9, "{name}: depth agrees on only {depth_agree}");
        assert!(err < 0.02, "{name}: reprojected colour differs by {err}");
        assert!(err_nudged > 2.0 * err, "{name}: nudged {err_nudged} vs exact {err}");
    }
}

#[test]
fn dynamic_coverage_is_in_range_and_zero_without_people() {
    for name in PRESETS {
        let synth = small(name, 48, 36);
        let frames: Vec<f64> = (0..synth.len()).step_by(5).map(|i| coverage(&synth.frame(i))).collect();
        let mean = frames.iter().sum::<f64>() / frames.len() as f64;
        let max = frames.iter().cloned().fold(0.0, f64::max);
        if name.starts_with("dynamic") {
            assert!((0.05..=0.6).contains(&mean), "{name}: mean coverage {mean}");
        } else {
            assert_eq!(max, 0.0, "{name}: a static preset shows moving objects");
        }
        if *name == "dynamic_crowd" {
            assert!(max > 0.5, "the close passer should fill most of the view, max {max}");
        }
    }
}

#[test]
fn people_occlude_the_static_scene_consistently() {
    let config = SynthConfig {
        width: 96,
        height: 72,
        depth_noise: false,
        ..SynthConfig::preset("dynamic_walk").expect("preset")
    };
    let synth = Synthesizer::new(config).expect("valid config");
    let frame = synth.frame(40);
    assert!(coverage(&frame) > 0.2, "frame 40 should show a person near the camera");
    let (mut diff_sum, mut diff_count) = (0.0, 0usize);
    for (i, &dynamic) in frame.dynamic_mask.iter().enumerate() {
        let depth = frame.depth.data[i];
        if dynamic && depth > 0.0 {
            assert!(depth < frame.static_depth.data[i] + 1e-3, "a person behind the static surface at {i}");
        }
        if !dynamic {
            for c in 0..3 {
                diff_sum +=
                    (f64::from(frame.color.data[3 * i + c]) - f64::from(frame.static_color.data[3 * i + c])).abs();
                diff_count += 1;
            }
        }
    }
    // Off the mask only colour noise (σ = 2) and anti-aliased silhouettes differ.
    assert!(diff_sum / (diff_count as f64) < 3.0, "mean difference {}", diff_sum / diff_count as f64);
}

#[test]
fn depth_noise_follows_the_kinect_model_and_range_limits() {
    let synth = small("static_xyz", 160, 120);
    let (mut sum, mut sum2, mut n, mut far, mut far_missing, mut valid) = (0.0, 0.0, 0usize, 0usize, 0usize, 0usize);
    for index in [0, 40, 80] {
        let frame = synth.frame(index);
        for (&d, &truth) in frame.depth.data.iter().zip(&frame.static_depth.data) {
            if truth > 4.5 {
                far += 1;
                far_missing += usize::from(d == 0.0);
            }
            if d == 0.0 {
                continue;
            }
            valid += 1;
            let z = f64::from(truth);
            let r = (f64::from(d) - z) / (z * z);
            sum += r;
            sum2 += r * r;
            n += 1;
        }
    }
    let pixels = 3 * 160 * 120;
    let mean = sum / n as f64;
    let sigma = (sum2 / n as f64 - mean * mean).sqrt();
    assert!(mean.abs() < 2e-4, "depth bias {mean} m/m²");
    assert!((0.0012..0.0018).contains(&sigma), "σ/z² = {sigma} m/m², want 0.0015");
    assert!(far > pixels / 100, "the view should reach beyond 4.5 m ({far} pixels)");
    assert_eq!(far_missing, far, "depth beyond 4.5 m must be missing");
    let valid_fraction = valid as f64 / pixels as f64;
    assert!((0.7..0.99).contains(&valid_fraction), "valid depth fraction {valid_fraction}");

    // Without noise: exact up to quantisation, still range limited.
    let clean = Synthesizer::new(SynthConfig { depth_noise: false, ..synth.config().clone() }).expect("valid");
    let frame = clean.frame(40);
    for (&d, &truth) in frame.depth.data.iter().zip(&frame.static_depth.data) {
        if (0.4..=4.5).contains(&truth) {
            assert!((d - truth).abs() <= 0.5 / 5000.0 + 1e-6, "{d} vs {truth}");
        } else {
            assert_eq!(d, 0.0);
        }
    }
}

#[test]
fn colour_noise_has_the_configured_sigma() {
    let synth = small("static_static", 128, 96);
    let frame = synth.frame(3);
    let (mut sum, mut sum2, mut n) = (0.0, 0.0, 0usize);
    for (&a, &b) in frame.color.data.iter().zip(&frame.static_color.data) {
        // Skip clipped values, where noise is one-sided.
        if !(10..=245).contains(&b) {
            continue;
        }
        let d = f64::from(a) - f64::from(b);
        sum += d;
        sum2 += d * d;
        n += 1;
    }
    let mean = sum / n as f64;
    let sigma = (sum2 / n as f64 - mean * mean).sqrt();
    // σ = 2 levels, plus the rounding of both images.
    assert!(mean.abs() < 0.1, "colour bias {mean}");
    assert!((1.8..2.4).contains(&sigma), "colour noise σ = {sigma} levels");

    let quiet = Synthesizer::new(SynthConfig { color_noise_sigma: 0.0, ..synth.config().clone() }).expect("valid");
    let frame = quiet.frame(3);
    assert_eq!(frame.color, frame.static_color);
}

#[test]
fn images_have_texture_everywhere() {
    // A photometric tracker needs gradients: most 8×8 blocks must have some contrast.
    let synth = small("static_xyz", 160, 120);
    let frame = synth.frame(0);
    let gray: ImageF32 = frame.static_color.to_gray();
    let (mut textured, mut blocks) = (0, 0);
    for by in 0..15 {
        for bx in 0..20 {
            let values: Vec<f32> = (0..64).map(|k| gray.at(bx * 8 + k % 8, by * 8 + k / 8)).collect();
            let mean = values.iter().sum::<f32>() / 64.0;
            let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 64.0;
            blocks += 1;
            textured += usize::from(var.sqrt() > 0.01);
        }
    }
    assert!(textured as f64 > 0.9 * blocks as f64, "{textured}/{blocks} blocks textured");
}

#[test]
fn write_tum_layout_parses() {
    let config =
        SynthConfig { width: 32, height: 24, frames: 4, ..SynthConfig::preset("dynamic_walk").expect("preset") };
    let synth = Synthesizer::new(config).expect("valid config");
    let dir = tempfile::tempdir().expect("tempdir");
    let mut calls = Vec::new();
    write_tum(&synth, dir.path(), &mut |done, total| calls.push((done, total))).expect("write");
    assert_eq!(calls, vec![(1, 4), (2, 4), (3, 4), (4, 4)]);

    let read = |name: &str| std::fs::read_to_string(dir.path().join(name)).expect("list file");
    let data_lines = |text: &str| -> Vec<Vec<String>> {
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| l.split_whitespace().map(str::to_string).collect())
            .collect()
    };
    let rgb = read("rgb.txt");
    assert!(rgb.lines().any(|l| l == "# timestamp filename"));
    let rgb = data_lines(&rgb);
    let depth = data_lines(&read("depth.txt"));
    let assoc = data_lines(&read("associations.txt"));
    let gt_text = read("groundtruth.txt");
    assert!(gt_text.lines().any(|l| l == "# timestamp tx ty tz qx qy qz qw"));
    let gt = data_lines(&gt_text);
    assert_eq!((rgb.len(), depth.len(), assoc.len(), gt.len()), (4, 4, 4, 4));
    let calib = data_lines(&read("calib.txt"));
    let calib: Vec<f64> = calib[0].iter().map(|v| v.parse().expect("number")).collect();
    assert_eq!(calib, vec![26.25, 26.25, 15.5, 11.5]);

    for (index, ((r, d), (a, g))) in rgb.iter().zip(&depth).zip(assoc.iter().zip(&gt)).enumerate() {
        let frame = synth.frame(index);
        let stamp = format!("{:.6}", frame.timestamp_s);
        assert_eq!(r, &vec![stamp.clone(), format!("rgb/{stamp}.png")]);
        assert_eq!(d, &vec![stamp.clone(), format!("depth/{stamp}.png")]);
        assert_eq!(a, &vec![stamp.clone(), format!("rgb/{stamp}.png"), stamp.clone(), format!("depth/{stamp}.png")]);
        assert_eq!(g.len(), 8);
        assert_eq!(g[0], stamp);
        let v: Vec<f64> = g[1..].iter().map(|s| s.parse().expect("number")).collect();
        let t = frame.world_from_camera.translation.vector;
        let q = frame.world_from_camera.rotation;
        assert_eq!((v[0], v[1], v[2]), (t.x, t.y, t.z), "translation must round-trip exactly");
        let dot = v[3] * q.i + v[4] * q.j + v[5] * q.k + v[6] * q.w;
        assert!((dot.abs() - 1.0).abs() < 1e-12);

        let open = |rel: String| image::open(dir.path().join(rel)).expect("png decodes");
        let color = open(format!("rgb/{stamp}.png"));
        assert_eq!((color.width(), color.height(), color.color()), (32, 24, image::ColorType::Rgb8));
        assert_eq!(color.to_rgb8().into_raw(), frame.color.data);
        let depth_png = open(format!("depth/{stamp}.png"));
        assert_eq!(depth_png.color(), image::ColorType::L16);
        let raw = depth_png.to_luma16().into_raw();
        for (&units, &metres) in raw.iter().zip(&frame.depth.data) {
            assert!((f64::from(units) / DEPTH_SCALE - f64::from(metres)).abs() < 1e-6);
        }
        let mask = open(format!("masks/{stamp}.png"));
        assert_eq!(mask.color(), image::ColorType::L8);
        let mask: Vec<bool> = mask.to_luma8().into_raw().iter().map(|&m| m == 255).collect();
        assert_eq!(mask, frame.dynamic_mask);
        let static_rgb = open(format!("static/rgb/{stamp}.png"));
        assert_eq!(static_rgb.to_rgb8().into_raw(), frame.static_color.data);
        let static_depth = open(format!("static/depth/{stamp}.png"));
        assert_eq!(
            (static_depth.width(), static_depth.height(), static_depth.color()),
            (32, 24, image::ColorType::L16)
        );
    }
}

#[test]
#[ignore = "writes preview images to $SYNTH_PREVIEW; for looking at the scene"]
fn preview() {
    let dir = std::path::PathBuf::from(std::env::var("SYNTH_PREVIEW").unwrap_or_else(|_| "/tmp/synth_preview".into()));
    std::fs::create_dir_all(&dir).expect("mkdir");
    for name in PRESETS {
        let config = SynthConfig::preset(name).expect("preset");
        let synth = Synthesizer::new(config).expect("synth");
        let start = std::time::Instant::now();
        let mut coverage = Vec::new();
        for i in (0..synth.len()).step_by(30).chain([236, 240, 244]) {
            let f = synth.frame(i);
            coverage.push(f.dynamic_mask.iter().filter(|&&d| d).count() as f64 / f.dynamic_mask.len() as f64);
            let png = crate::image::decode::encode_png_rgb(&f.color).expect("png");
            std::fs::write(dir.join(format!("{name}_{i:03}.png")), png).expect("write");
            // Depth as grey (black = missing, white = 5 m), for a look at dropouts and range.
            let grey: Vec<u8> = f.depth.data.iter().flat_map(|&d| [(d / 5.0 * 255.0).min(255.0) as u8; 3]).collect();
            let depth = crate::image::RgbImage { width: f.depth.width, height: f.depth.height, data: grey };
            let png = crate::image::decode::encode_png_rgb(&depth).expect("png");
            std::fs::write(dir.join(format!("{name}_{i:03}_depth.png")), png).expect("write");
        }
        let ms = start.elapsed().as_secs_f64() * 1000.0 / coverage.len() as f64;
        println!(
            "{name}: {ms:.1} ms/frame, coverage {:?}",
            coverage.iter().map(|c| (c * 100.0).round()).collect::<Vec<_>>()
        );
    }
}

#[test]
#[ignore = "prints per-frame dynamic coverage and camera clearance of the dynamic presets"]
fn coverage_profile() {
    for name in ["dynamic_walk", "dynamic_crowd", "dynamic_static_cam", "dynamic_rpy"] {
        let config = SynthConfig { width: 80, height: 60, ..SynthConfig::preset(name).expect("preset") };
        let synth = Synthesizer::new(config).expect("synth");
        let mut line = Vec::new();
        let mut total = 0.0;
        let mut min_clear = f64::INFINITY;
        for i in 0..synth.len() {
            let f = synth.frame(i);
            let c = f.dynamic_mask.iter().filter(|&&d| d).count() as f64 / f.dynamic_mask.len() as f64;
            total += c;
            let t = f.world_from_camera.translation.vector;
            min_clear = min_clear.min(synth.scene.clearance_m(scene::V3::new(t.x, t.y, t.z), i as f64 / 30.0));
            if i % 10 == 0 {
                line.push((c * 100.0).round() as i32);
            }
        }
        println!("{name}: mean {:.1}% clearance {min_clear:.2} m {line:?}", 100.0 * total / synth.len() as f64);
    }
}

#[test]
#[ignore = "timing of a 320x240 frame"]
fn timing() {
    let synth = Synthesizer::new(SynthConfig::preset("dynamic_walk").expect("preset")).expect("synth");
    let pose = synth.world_from_camera(10);
    let people = synth.scene.people_at(0.3);
    let n = 10;
    let start = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(render::render_view(&synth.scene, &people, &synth.camera, &pose));
    }
    let render_ms = start.elapsed().as_secs_f64() * 1000.0 / n as f64;
    let start = std::time::Instant::now();
    for i in 0..n {
        std::hint::black_box(synth.frame(i));
    }
    let frame_ms = start.elapsed().as_secs_f64() * 1000.0 / n as f64;
    println!("render_view {render_ms:.1} ms, frame {frame_ms:.1} ms");
}
