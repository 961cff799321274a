//! Tests of the synthetic scene generator against its own ground truth.

use super::*;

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
        for i in (0..synth.len()).step_by(30) {
            let f = synth.frame(i);
            coverage.push(f.dynamic_mask.iter().filter(|&&d| d).count() as f64 / f.dynamic_mask.len() as f64);
            let png = crate::image::decode::encode_png_rgb(&f.color).expect("png");
            std::fs::write(dir.join(format!("{name}_{i:03}.png")), png).expect("write");
        }
        let ms = start.elapsed().as_secs_f64() * 1000.0 / coverage.len() as f64;
        println!("{name}: {ms:.1} ms/frame, coverage {:?}", coverage.iter().map(|c| (c * 100.0).round()).collect::<Vec<_>>());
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
