//! Tests of the synthetic scene generator against its own ground truth.

use super::*;

use scout_core::image::ImageF32;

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
        assert_eq!(config.dynamic, !name.starts_with("static"), "{name}");
        assert!(preset_description(name).is_some_and(|d| !d.is_empty()), "{name} has no description");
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
        SynthConfig { motion_speed: 0.0, ..SynthConfig::default() },
        SynthConfig { motion_speed: f64::NAN, ..SynthConfig::default() },
        SynthConfig { motion_blur_samples: 17, ..SynthConfig::default() },
    ];
    for config in bad {
        let err = Synthesizer::new(config.clone()).expect_err("invalid config accepted");
        assert!(matches!(err, SynthError::InvalidInput(_)), "{config:?}: {err}");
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
        // The mask is sharp whatever the blur: render without it to keep the test quick.
        let config =
            SynthConfig { width: 48, height: 36, motion_blur_samples: 0, ..SynthConfig::preset(name).expect("preset") };
        let synth = Synthesizer::new(config).expect("valid config");
        let frames: Vec<f64> = (0..synth.len()).step_by(5).map(|i| coverage(&synth.frame(i))).collect();
        let mean = frames.iter().sum::<f64>() / frames.len() as f64;
        let max = frames.iter().cloned().fold(0.0, f64::max);
        if synth.config().dynamic {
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
            let png = scout_core::image::decode::encode_png_rgb(&f.color).expect("png");
            std::fs::write(dir.join(format!("{name}_{i:03}.png")), png).expect("write");
            // Depth as grey (black = missing, white = 5 m), for a look at dropouts and range.
            let grey: Vec<u8> = f.depth.data.iter().flat_map(|&d| [(d / 5.0 * 255.0).min(255.0) as u8; 3]).collect();
            let depth = scout_core::image::RgbImage { width: f.depth.width, height: f.depth.height, data: grey };
            let png = scout_core::image::decode::encode_png_rgb(&depth).expect("png");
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

/// FNV-1a over every byte a frame carries (colour, depth bits, mask, static views, pose bits).
fn frame_hash(frame: &SynthFrame) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    eat(&frame.color.data);
    eat(&frame.static_color.data);
    for d in frame.depth.data.iter().chain(&frame.static_depth.data) {
        eat(&d.to_bits().to_le_bytes());
    }
    let mask: Vec<u8> = frame.dynamic_mask.iter().map(|&d| u8::from(d)).collect();
    eat(&mask);
    let t = frame.world_from_camera.translation.vector;
    let q = frame.world_from_camera.rotation;
    for v in [t.x, t.y, t.z, q.i, q.j, q.k, q.w] {
        eat(&v.to_bits().to_le_bytes());
    }
    h
}

/// How many of [`PRESETS`], first in the list, existed before the evaluation variants.
const ORIGINAL_PRESET_COUNT: usize = 8;

#[test]
fn original_presets_are_byte_identical_to_before_the_variants() {
    // Frames 0, 45 and 150 of every original preset at 64×48, hashed before the variant fields
    // were added (commit 67a488f). Any change to these frames breaks recorded benchmarks. The
    // poses go through the platform's `sin`, so another libm could in principle move a last bit.
    let expected: [(&str, [u64; 3]); ORIGINAL_PRESET_COUNT] = [
        ("static_xyz", [0xb60bf1069e8bafd6, 0x2c2fc27579347e33, 0xf9498a680cd36c22]),
        ("static_halfsphere", [0x9265a824eb6848ef, 0x730fbf2708d6f3ab, 0x5953ccbd5316044a]),
        ("static_rpy", [0xc3d9c138cf15ea8b, 0x7b01dd27678993a5, 0x4f51b3e7ac5ed802]),
        ("static_static", [0xcff4c2070312b6fe, 0xd4b116a02669d160, 0x3442ba46e5d07287]),
        ("dynamic_walk", [0xef5a3369db5f1782, 0x59c744263a102242, 0x44cdc6df5dde30e8]),
        ("dynamic_crowd", [0xb6652b89d3d6dabd, 0xfbd1e0aaaa317c10, 0x75e506352bbe1678]),
        ("dynamic_static_cam", [0x3c6893eff4b020a2, 0x699639f7ddf648cc, 0x76e1b723cae2d43d]),
        ("dynamic_rpy", [0x699c50ed156857fb, 0x430c0a7023e62b90, 0x8dae1371a555ecab]),
    ];
    for (name, hashes) in expected {
        let synth = small(name, 64, 48);
        assert_eq!(synth.config().variant_summary(), "", "{name}");
        for (index, want) in [0usize, 45, 150].into_iter().zip(hashes) {
            assert_eq!(frame_hash(&synth.frame(index)), want, "{name} frame {index} changed");
        }
    }
    assert_eq!(PRESETS[..ORIGINAL_PRESET_COUNT], expected.map(|(name, _)| name));
}

#[test]
fn variant_presets_validate_and_render() {
    for &name in &PRESETS[ORIGINAL_PRESET_COUNT..] {
        let config = SynthConfig { width: 64, height: 48, frames: 3, ..SynthConfig::preset(name).expect("preset") };
        config.validate().expect("valid");
        assert!(config.dynamic, "{name} should have people");
        assert!(!config.variant_summary().is_empty(), "{name} differs from nothing");
        let synth = Synthesizer::new(config).expect("valid config");
        for index in 0..3 {
            let frame = synth.frame(index);
            assert_eq!(frame.color.data.len(), 64 * 48 * 3, "{name}");
            assert_eq!(frame.depth.data.len(), 64 * 48, "{name}");
            assert!(frame.depth.data.iter().any(|&d| d > 0.0), "{name}: no depth at all");
            assert_eq!(frame, synth.frame(index), "{name}: frame {index} not reproducible");
        }
    }
}

/// Mean absolute 4-neighbour Laplacian of the grey image: the energy of the finest detail.
fn fine_detail(frame: &SynthFrame) -> f64 {
    let gray = frame.static_color.to_gray();
    let (w, h) = (gray.width as usize, gray.height as usize);
    let mut sum = 0.0;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let l = 4.0 * gray.at(x, y) - gray.at(x - 1, y) - gray.at(x + 1, y) - gray.at(x, y - 1) - gray.at(x, y + 1);
            sum += f64::from(l.abs());
        }
    }
    sum / ((w - 2) * (h - 2)) as f64
}

/// Fraction of 8×8 blocks of the static grey image with a standard deviation below 1 %.
fn flat_blocks(frame: &SynthFrame) -> f64 {
    let gray = frame.static_color.to_gray();
    let (bw, bh) = (gray.width as usize / 8, gray.height as usize / 8);
    let mut flat = 0;
    for by in 0..bh {
        for bx in 0..bw {
            let values: Vec<f32> = (0..64).map(|k| gray.at(bx * 8 + k % 8, by * 8 + k / 8)).collect();
            let mean = values.iter().sum::<f32>() / 64.0;
            let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 64.0;
            flat += usize::from(var.sqrt() < 0.01);
        }
    }
    flat as f64 / (bw * bh) as f64
}

#[test]
fn texture_styles_change_detail_but_not_geometry() {
    let rich = small("dynamic_walk", 160, 120).frame(20);
    let noise = small("noise_texture_walk", 160, 120).frame(20);
    assert_eq!(noise.static_depth, rich.static_depth);
    assert_eq!(noise.dynamic_mask, rich.dynamic_mask);
    let (fine_rich, fine_noise) = (fine_detail(&rich), fine_detail(&noise));
    assert!(fine_noise > 1.5 * fine_rich, "noise texture detail {fine_noise} vs rich {fine_rich}");

    let rich = small("dynamic_crowd", 96, 72).frame(20);
    let flat = small("flat_texture_halfsphere", 96, 72).frame(20);
    assert_eq!(flat.static_depth, rich.static_depth);
    let (flat_rich, flat_flat) = (flat_blocks(&rich), flat_blocks(&flat));
    assert!(flat_flat > 0.25 && flat_flat > 5.0 * flat_rich, "flat blocks {flat_flat} vs rich {flat_rich}");
}

#[test]
fn big_movers_come_close_stop_and_turn() {
    let synth = small("big_movers", 64, 48);
    let fps = synth.config().fps;
    // Every 6th frame of one 14 s script period.
    let period_frames = (scene::APPROACH_PERIOD_S * fps) as usize;
    let coverages: Vec<f64> = (0..period_frames).step_by(6).map(|i| coverage(&synth.frame(i))).collect();
    let visible: Vec<f64> = coverages.iter().copied().filter(|&c| c > 0.0).collect();
    let mean_visible = visible.iter().sum::<f64>() / visible.len() as f64;
    let max = coverages.iter().copied().fold(0.0, f64::max);
    assert!(
        visible.len() > coverages.len() / 2,
        "people visible in only {} of {} frames",
        visible.len(),
        coverages.len()
    );
    assert!((0.2..=0.45).contains(&mean_visible), "mean coverage while visible {mean_visible}");
    assert!(max > 0.3 && max <= 0.6, "max coverage {max}");

    // The first person stops: consecutive frames in a stop leg have the same pose.
    let at = |i: usize| synth.scene.people_at(i as f64 / fps);
    let legs = |i: usize| synth.scene.script_legs_at(i as f64 / fps);
    let stop = (0..period_frames).find(|&i| legs(i)[0] == "stop" && legs(i + 1)[0] == "stop").expect("a stop leg");
    assert_eq!(at(stop)[0], at(stop + 1)[0], "frame {stop}: the person moved while stopped");
    let walk = (0..period_frames).find(|&i| legs(i)[0] == "walk" && legs(i + 1)[0] == "walk").expect("a walk leg");
    assert_ne!(at(walk)[0], at(walk + 1)[0], "frame {walk}: the person stood still while walking");
    // It turns: some turn leg changes the heading between its frames.
    let turn = (0..period_frames).find(|&i| legs(i)[0] == "turn" && legs(i + 2)[0] == "turn").expect("a turn leg");
    assert_ne!(at(turn)[0], at(turn + 2)[0], "frame {turn}: no turning");
    // And it is away for part of the period.
    assert!((0..period_frames).any(|i| legs(i)[0] == "away"));
}

#[test]
fn auto_exposure_scales_brightness_but_not_geometry() {
    let config = SynthConfig { width: 64, height: 48, ..SynthConfig::preset("exposure_walk").expect("preset") };
    let synth = Synthesizer::new(config.clone()).expect("valid");
    let plain = Synthesizer::new(SynthConfig { auto_exposure: false, ..config }).expect("valid");
    let gains: Vec<f32> = (0..600).map(|i| synth.exposure_gain(i)).collect();
    let (lo, hi) = gains.iter().fold((f32::MAX, 0.0f32), |(lo, hi), &g| (lo.min(g), hi.max(g)));
    assert!(lo >= 0.6 && hi <= 1.5 && hi / lo > 1.6, "gain range {lo}..{hi}");
    let max_step = gains.windows(2).map(|w| (w[1] / w[0] - 1.0).abs()).fold(0.0, f32::max);
    assert!(max_step < 0.04, "gain changes by {max_step} in one frame");
    assert_eq!(plain.exposure_gain(17), 1.0);

    let mean = |image: &scout_core::image::RgbImage| {
        image.data.iter().map(|&v| f64::from(v)).sum::<f64>() / image.data.len() as f64
    };
    // Frames 0 and 60 sit on a dark and a bright knot.
    let (dark, bright) = (synth.frame(0), synth.frame(60));
    let gain_ratio = f64::from(synth.exposure_gain(60) / synth.exposure_gain(0));
    let ratio = mean(&bright.color) / mean(&dark.color);
    assert!(gain_ratio > 1.4, "gain ratio {gain_ratio}");
    assert!((ratio / gain_ratio - 1.0).abs() < 0.1, "brightness ratio {ratio} for gain ratio {gain_ratio}");
    let static_ratio = mean(&bright.static_color) / mean(&dark.static_color);
    assert!((static_ratio / ratio - 1.0).abs() < 0.03, "static view ratio {static_ratio} vs colour {ratio}");
    for (index, frame) in [(0, dark), (60, bright)] {
        let reference = plain.frame(index);
        assert_eq!(frame.depth, reference.depth, "frame {index}: depth changed with exposure");
        assert_eq!(frame.static_depth, reference.static_depth);
        assert_eq!(frame.dynamic_mask, reference.dynamic_mask);
        assert_eq!(frame.world_from_camera, reference.world_from_camera);
        let gain = f64::from(synth.exposure_gain(index));
        let unclipped = mean(&reference.static_color) * gain;
        assert!((mean(&frame.static_color) / unclipped - 1.0).abs() < 0.05, "frame {index}");
    }
}

#[test]
fn motion_blur_smears_edges_only_and_needs_motion() {
    let config = SynthConfig {
        width: 128,
        height: 96,
        color_noise_sigma: 0.0,
        ..SynthConfig::preset("blur_walk").expect("preset")
    };
    let blurred = Synthesizer::new(config.clone()).expect("valid");
    let sharp = Synthesizer::new(SynthConfig { motion_blur_samples: 0, ..config.clone() }).expect("valid");
    // Frame 3: the xyz camera moves at about 0.28 m/s sideways.
    let (b, s) = (blurred.frame(3), sharp.frame(3));
    assert_eq!(b.world_from_camera, s.world_from_camera, "the ground truth is the mid-exposure pose");
    assert_eq!((&b.depth, &b.dynamic_mask, &b.static_color), (&s.depth, &s.dynamic_mask, &s.static_color));
    let (gb, gs) = (b.color.to_gray(), s.color.to_gray());
    let (w, h) = (128usize, 96usize);
    let mut cells: Vec<(f32, f32)> = Vec::new();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let gradient = (gs.at(x + 1, y) - gs.at(x - 1, y)).abs() + (gs.at(x, y + 1) - gs.at(x, y - 1)).abs();
            cells.push((gradient, (gb.at(x, y) - gs.at(x, y)).abs()));
        }
    }
    cells.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = cells.len();
    let mean_diff = |part: &[(f32, f32)]| part.iter().map(|c| f64::from(c.1)).sum::<f64>() / part.len() as f64;
    let (flat, edges) = (mean_diff(&cells[..n / 2]), mean_diff(&cells[n - n / 5..]));
    let all = mean_diff(&cells);
    assert!(all * 255.0 > 0.5, "blur changed the image by only {} levels", all * 255.0);
    assert!(edges > 3.0 * flat, "difference at edges {edges} vs flat areas {flat}");

    // A camera held still (tremor only) with nobody about: no visible blur.
    let still = SynthConfig { motion: CameraMotion::Static, dynamic: false, ..config };
    let b = Synthesizer::new(still.clone()).expect("valid").frame(3);
    let s = Synthesizer::new(SynthConfig { motion_blur_samples: 0, ..still }).expect("valid").frame(3);
    let diffs: Vec<i32> =
        b.color.data.iter().zip(&s.color.data).map(|(&x, &y)| (i32::from(x) - i32::from(y)).abs()).collect();
    let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
    // Tremor moves the camera by a few hundredths of a pixel over the exposure: only rounding
    // and texels near the pixel grid's limit (book spines at 3 m) change, under a fifth of the
    // moving camera's blur.
    assert!(mean < 0.15 && mean < 0.2 * all * 255.0, "still camera blurred by {mean} levels vs moving {}", all * 255.0);
}

#[test]
fn depth_holes_fall_on_dark_and_glossy_surfaces() {
    let config = SynthConfig { width: 64, height: 48, ..SynthConfig::preset("depth_holes_walk").expect("preset") };
    let holes = Synthesizer::new(config.clone()).expect("valid");
    let base = Synthesizer::new(SynthConfig { depth_holes: false, ..config }).expect("valid");
    let (mut extra, mut dark, mut glossy, mut pixels) = (0usize, 0usize, 0usize, 0usize);
    for index in [0, 40, 80, 120] {
        let (fh, fb) = (holes.frame(index), base.frame(index));
        let people = holes.scene.people_at(index as f64 / holes.config().fps);
        let view = render::render_view(&holes.scene, &people, &holes.camera, &fh.world_from_camera);
        for i in 0..fh.depth.data.len() {
            pixels += 1;
            let (h, b) = (fh.depth.data[i], fb.depth.data[i]);
            if h > 0.0 {
                assert_eq!(h, b, "frame {index} pixel {i}: holes changed a reading");
                continue;
            }
            let p = sensor::hole_probability(view.albedo_luma[i], view.glossy[i], view.cos_incidence[i]);
            if b > 0.0 {
                extra += 1;
                assert!(p > 0.0, "frame {index} pixel {i}: a hole on a bright matte surface");
                dark += usize::from(sensor::hole_probability(view.albedo_luma[i], false, 1.0) > 0.0);
                glossy += usize::from(view.glossy[i]);
            }
        }
    }
    let extra_fraction = extra as f64 / pixels as f64;
    assert!(extra_fraction > 0.03, "only {extra_fraction} more pixels without depth");
    assert!(dark > 0 && glossy > 0, "holes: {dark} dark, {glossy} glossy");
}

/// Mean linear (m/s) and angular (°/s) speed of the ground truth over `frames` frames.
fn mean_speeds(synth: &Synthesizer, frames: usize) -> (f64, f64) {
    let dt = 1.0 / synth.config().fps;
    let (mut linear, mut angular) = (0.0, 0.0);
    for i in 0..frames {
        let step = synth.world_from_camera(i).inverse() * synth.world_from_camera(i + 1);
        linear += step.translation.vector.norm() / dt;
        angular += step.rotation.angle().to_degrees() / dt;
    }
    (linear / frames as f64, angular / frames as f64)
}

#[test]
fn fast_paths_move_at_tum_speeds() {
    let fast = small("halfsphere_fast", 32, 24);
    let (mps, dps) = mean_speeds(&fast, 300);
    // The 1.2 m sphere ties travel to turning: at TUM's turn rate the camera moves at the top
    // of TUM's range.
    assert!((0.2..=0.31).contains(&mps), "halfsphere_fast {mps} m/s");
    assert!((15.0..=20.0).contains(&dps), "halfsphere_fast {dps} deg/s");
    let (slow_mps, _) = mean_speeds(&small("dynamic_crowd", 32, 24), 300);
    let (slow_mps, slow_dps) = (slow_mps, mean_speeds(&small("dynamic_crowd", 32, 24), 300).1);
    assert!(slow_mps < mps && slow_dps < 0.85 * dps, "not faster: {slow_mps} m/s {slow_dps} deg/s");
    let (_, dps) = mean_speeds(&small("rpy_fast", 32, 24), 300);
    assert!((40.0..=50.0).contains(&dps), "rpy_fast {dps} deg/s");
    // Same path, swept faster: frame 2i of ×2 is near frame 4i of... the shape is the same.
    let double = Synthesizer::new(SynthConfig { motion_speed: 2.0, ..small("static_rpy", 32, 24).config().clone() })
        .expect("valid");
    let normal = small("static_rpy", 32, 24);
    let a = double.world_from_camera(30).rotation;
    let b = normal.world_from_camera(60).rotation;
    assert!(a.angle_to(&b).to_degrees() < 2.0, "a faster path should pass through the same poses (jitter aside)");
}

#[test]
#[ignore = "prints one figure per variant preset at 320x240: cargo test --release -p scout-slam synth::tests::variant_report -- --ignored --nocapture"]
fn variant_report() {
    let full = |name: &str| Synthesizer::new(SynthConfig::preset(name).expect("preset")).expect("synth");
    let mean_of = |synth: &Synthesizer, f: &dyn Fn(&SynthFrame) -> f64| {
        let v: Vec<f64> = [10usize, 100, 200].iter().map(|&i| f(&synth.frame(i))).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    for name in ["dynamic_walk", "noise_texture_walk", "dynamic_crowd", "flat_texture_halfsphere"] {
        for (w, h) in [(96, 72), (160, 120), (320, 240)] {
            let f = small(name, w, h).frame(20);
            println!("TEX {name} {w}x{h} fine {:.4} flat {:.2}", fine_detail(&f), flat_blocks(&f));
        }
    }
    println!(
        "noise_texture_walk: fine detail {:.4} (dynamic_walk {:.4})",
        mean_of(&full("noise_texture_walk"), &fine_detail),
        mean_of(&full("dynamic_walk"), &fine_detail)
    );
    println!(
        "flat_texture_halfsphere: flat 8x8 blocks {:.2} (dynamic_crowd {:.2})",
        mean_of(&full("flat_texture_halfsphere"), &flat_blocks),
        mean_of(&full("dynamic_crowd"), &flat_blocks)
    );
    let big = full("big_movers");
    let c: Vec<f64> = (0..big.len()).map(|i| coverage(&big.frame(i))).collect();
    let visible: Vec<f64> = c.iter().copied().filter(|&x| x > 0.0).collect();
    println!(
        "big_movers: coverage mean {:.3} over the {} of {} frames with someone visible, max {:.3}",
        visible.iter().sum::<f64>() / visible.len() as f64,
        visible.len(),
        c.len(),
        c.iter().copied().fold(0.0, f64::max)
    );
    for name in ["halfsphere_fast", "dynamic_crowd", "rpy_fast", "dynamic_rpy"] {
        let (mps, dps) = mean_speeds(&full(name), 300);
        println!("{name}: mean {mps:.3} m/s, {dps:.1} deg/s");
    }
    let exposure = full("exposure_walk");
    let brightness: Vec<f64> = (0..exposure.len())
        .step_by(15)
        .map(|i| {
            let f = exposure.frame(i);
            f.color.data.iter().map(|&v| f64::from(v)).sum::<f64>() / f.color.data.len() as f64
        })
        .collect();
    let (lo, hi) = brightness.iter().fold((f64::MAX, 0.0f64), |(l, h), &b| (l.min(b), h.max(b)));
    println!("exposure_walk: mean brightness {lo:.1}..{hi:.1} levels (x{:.2})", hi / lo);
    let blur = full("blur_walk");
    let sharp = Synthesizer::new(SynthConfig { motion_blur_samples: 0, ..blur.config().clone() }).expect("synth");
    let (b, s) = (blur.frame(3), sharp.frame(3));
    let d = b.color.data.iter().zip(&s.color.data).map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs()).sum::<f64>()
        / b.color.data.len() as f64;
    println!("blur_walk: frame 3 differs from the sharp frame by {d:.2} levels on average");
    let holes = full("depth_holes_walk");
    let base = full("dynamic_walk");
    let missing =
        |f: &SynthFrame| f.depth.data.iter().filter(|&&d| d == 0.0).count() as f64 / f.depth.data.len() as f64;
    println!(
        "depth_holes_walk: missing depth {:.3} (dynamic_walk {:.3})",
        mean_of(&holes, &missing),
        mean_of(&base, &missing)
    );
}
