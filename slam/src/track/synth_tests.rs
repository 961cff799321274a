//! The pipeline on the synthetic sequences (see [`crate::synth`]): ATE against exact ground truth,
//! on a static and a dynamic scene, plus an ignored release benchmark over every preset.

use std::time::Instant;

use crate::EngineError;
use crate::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use crate::io::TrajectoryEntry;
use crate::pipeline::{FrameResult, InputFrame, Pipeline, PipelineConfig};
use crate::synth::{SynthConfig, Synthesizer};

/// Outcome of one run.
struct Run {
    ate_m: f64,
    keyframes: usize,
    ms_per_frame: f64,
    results: Vec<FrameResult>,
    dynamic_fraction: Vec<f64>,
    gt: Vec<TrajectoryEntry>,
}

/// Runs the pipeline on frames `range` of `config` and scores it (SE(3)-aligned ATE RMSE).
fn run(config: SynthConfig, range: std::ops::Range<usize>) -> Result<Run, EngineError> {
    let synth = Synthesizer::new(config)?;
    let mut pipeline = Pipeline::new(synth.camera(), PipelineConfig::default())?;
    let mut gt = Vec::new();
    let mut est = Vec::new();
    let mut dynamic_fraction = Vec::new();
    let mut tracking_s = 0.0;
    for i in range {
        let mut frame = synth.frame(i);
        if std::env::var_os("SCOUT_ORACLE").is_some() {
            for (d, m) in frame.depth.data.iter_mut().zip(&frame.dynamic_mask) {
                if *m {
                    *d = 0.0;
                }
            }
        }
        let mask = &frame.dynamic_mask;
        dynamic_fraction.push(mask.iter().filter(|m| **m).count() as f64 / mask.len() as f64);
        gt.push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: frame.world_from_camera });
        let started = Instant::now();
        let result = pipeline.process(InputFrame {
            sequence: i as u64,
            timestamp_s: frame.timestamp_s,
            color: frame.color,
            depth: Some(frame.depth),
        })?;
        tracking_s += started.elapsed().as_secs_f64();
        est.push(TrajectoryEntry::from(&result));
    }
    let ate = absolute_trajectory_error(&gt, &est, Alignment::Se3, DEFAULT_MAX_DT_S)?;
    Ok(Run {
        ate_m: ate.rmse_m,
        keyframes: pipeline.keyframe_count(),
        ms_per_frame: tracking_s * 1e3 / est.len() as f64,
        results: pipeline.trajectory().to_vec(),
        dynamic_fraction,
        gt,
    })
}

fn preset(name: &str) -> Result<SynthConfig, EngineError> {
    SynthConfig::preset(name).ok_or_else(|| EngineError::InvalidInput(format!("no preset {name}")))
}

/// `cargo test --release -p scout-slam synthetic_presets_report -- --ignored --nocapture`
#[test]
#[ignore = "benchmark: run in release with --nocapture"]
fn synthetic_presets_report() -> Result<(), EngineError> {
    for name in crate::synth::PRESETS {
        let config = preset(name)?;
        let frames = config.frames;
        let r = run(config, 0..frames)?;
        println!(
            "{name:20} ATE {:7.1} mm  keyframes {:3}/{frames}  {:5.1} ms/frame",
            r.ate_m * 1e3,
            r.keyframes,
            r.ms_per_frame
        );
    }
    Ok(())
}

/// Per-frame diagnosis of one preset: `SCOUT_PRESET=dynamic_walk cargo test --release -p
/// scout-slam synthetic_preset_trace -- --ignored --nocapture`.
#[test]
#[ignore = "diagnostic: run in release with --nocapture"]
fn synthetic_preset_trace() -> Result<(), EngineError> {
    let name = std::env::var("SCOUT_PRESET").unwrap_or_else(|_| "dynamic_walk".into());
    let config = preset(&name)?;
    let frames = std::env::var("SCOUT_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(config.frames);
    let r = run(config, 0..frames)?;
    if std::env::var_os("SCOUT_QUIET").is_some() {
        println!("{name}: ATE {:.1} mm, {} keyframes, {:.1} ms/frame", r.ate_m * 1e3, r.keyframes, r.ms_per_frame);
        return Ok(());
    }
    println!("{name}: ATE {:.1} mm, {} keyframes", r.ate_m * 1e3, r.keyframes);
    for i in 1..r.results.len() {
        let (a, b) = (&r.results[i - 1], &r.results[i]);
        let est_rel = a.world_from_camera.inverse() * b.world_from_camera;
        let gt_rel = r.gt[i - 1].world_from_camera.inverse() * r.gt[i].world_from_camera;
        let err = gt_rel.inverse() * est_rel;
        println!(
            "{i:3} dyn {:4.2} kf {} (ref {:3}) inl {:4.2} flow {:5.2} it {:3}  rel err {:6.2} mm {:5.3} deg",
            r.dynamic_fraction[i],
            u8::from(b.is_keyframe),
            b.keyframe_index,
            b.inlier_ratio,
            b.mean_flow_px,
            b.iterations,
            err.translation.vector.norm() * 1e3,
            err.rotation.angle().to_degrees()
        );
    }
    Ok(())
}

/// The shortened sequences of the tests: full size (at 160×120 the people still win: the pyramid is too coarse), the first frames.
fn short(name: &str, frames: usize) -> Result<SynthConfig, EngineError> {
    Ok(SynthConfig { frames, ..preset(name)? })
}

#[test]
fn dynamic_walk_is_tracked_despite_the_people() -> Result<(), EngineError> {
    // Frames 0–60 hold the hard part: the two people cover 9–45 % of the view from frame 0 to
    // about 75 (45 % from frame 20 to 30). Before the moving objects were kept out of keyframes
    // and given no influence, the tracker followed them: ATE about 0.5 m over these frames.
    let frames = 60;
    let r = run(short("dynamic_walk", frames)?, 0..frames)?;
    let peak = r.dynamic_fraction.iter().copied().fold(0.0, f64::max);
    println!(
        "dynamic_walk 320x240x{frames}: ATE {:.1} mm, {} keyframes, peak dynamic {peak:.2}",
        r.ate_m * 1e3,
        r.keyframes
    );
    assert!(peak > 0.3, "the people must be in view: peak dynamic fraction {peak}");
    assert!(r.ate_m < 0.03, "ATE {} m", r.ate_m);
    Ok(())
}

#[test]
fn static_xyz_is_tracked_accurately() -> Result<(), EngineError> {
    let frames = 45;
    let r = run(short("static_xyz", frames)?, 0..frames)?;
    println!("static_xyz 320x240x{frames}: ATE {:.1} mm, {} keyframes", r.ate_m * 1e3, r.keyframes);
    assert!(r.ate_m < 0.01, "ATE {} m", r.ate_m);
    Ok(())
}
