//! The pipeline on the real TUM fr1/desk fixture (9 frames with motion-capture ground truth).

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::image::pyramid::downsample_depth;
use crate::image::{DepthImage, ImageF32, RgbImage};
use crate::pipeline::{InputFrame, Pipeline, PipelineConfig, TrackerKind};
use crate::track::bundle::BundleConfig;
use crate::track::uncertainty::TrackUncertaintyConfig;

/// TUM stores depth as 16-bit millimetre-ish units: metres = raw / 5000.
const TUM_DEPTH_SCALE: f32 = 5000.0;

/// Required translation ATE RMSE on the fixture (the goal is below 1 cm).
const MAX_ATE_M: f64 = 0.02;

/// `$SCOUT_TUM_FIXTURE`, else the repository's copy (`tests/data`), else the team's shared copy
/// beside the repository.
fn fixture_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("SCOUT_TUM_FIXTURE") {
        return PathBuf::from(dir);
    }
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let candidates =
        [crate_dir.join("../tests/data/tum_fr1_desk_9"), crate_dir.join("../../shared/data/tum_fr1_desk_9")];
    candidates.iter().find(|dir| dir.join("associations.txt").is_file()).unwrap_or(&candidates[1]).clone()
}

fn tum_camera() -> Result<PinholeCamera, EngineError> {
    PinholeCamera::new(517.3, 516.5, 318.6, 255.3, 640, 480).map_err(EngineError::from)
}

fn dataset_error(what: impl std::fmt::Display) -> EngineError {
    EngineError::Dataset(what.to_string())
}

fn read_lines(path: &Path) -> Result<Vec<Vec<String>>, EngineError> {
    let text = std::fs::read_to_string(path).map_err(|e| EngineError::io(path, e))?;
    Ok(text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| l.split_whitespace().map(str::to_owned).collect())
        .collect())
}

fn parse(s: &str) -> Result<f64, EngineError> {
    s.parse().map_err(|e| dataset_error(format!("{s}: {e}")))
}

/// Frames of the fixture, in order, with their colour timestamps.
fn load_frames() -> Result<Vec<InputFrame>, EngineError> {
    let dir = fixture_dir();
    let mut frames = Vec::new();
    for (sequence, fields) in read_lines(&dir.join("associations.txt"))?.into_iter().enumerate() {
        let [t_rgb, rgb, _, depth] = fields.as_slice() else {
            return Err(dataset_error(format!("bad association line {fields:?}")));
        };
        let color = image::open(dir.join(rgb)).map_err(dataset_error)?.to_rgb8();
        let raw = image::open(dir.join(depth)).map_err(dataset_error)?.to_luma16();
        let (width, height) = color.dimensions();
        let depth_m = ImageF32 {
            width: raw.width(),
            height: raw.height(),
            data: raw.as_raw().iter().map(|d| f32::from(*d) / TUM_DEPTH_SCALE).collect(),
        };
        frames.push(InputFrame {
            sequence: sequence as u64,
            timestamp_s: parse(t_rgb)?,
            color: RgbImage { width, height, data: color.into_raw() },
            depth: Some(depth_m),
        });
    }
    Ok(frames)
}

/// Ground-truth `(timestamp, world_from_camera)` poses.
fn load_ground_truth() -> Result<Vec<(f64, Isometry3<f64>)>, EngineError> {
    read_lines(&fixture_dir().join("groundtruth.txt"))?
        .iter()
        .map(|fields| {
            let v = fields.iter().map(|s| parse(s)).collect::<Result<Vec<_>, _>>()?;
            let [t, tx, ty, tz, qx, qy, qz, qw] = v.as_slice() else {
                return Err(dataset_error(format!("bad ground-truth line {fields:?}")));
            };
            let rotation = UnitQuaternion::from_quaternion(Quaternion::new(*qw, *qx, *qy, *qz));
            Ok((*t, Isometry3::from_parts(Translation3::new(*tx, *ty, *tz), rotation)))
        })
        .collect()
}

/// Ground truth at time `t`, interpolated between the two bracketing poses (the motion capture
/// runs at 100 Hz, and fr1/desk turns fast enough that the nearest pose alone is off by ~2 mm).
fn ground_truth_at(gt: &[(f64, Isometry3<f64>)], t: f64) -> Result<Isometry3<f64>, EngineError> {
    let after = gt.partition_point(|(tg, _)| *tg < t);
    let (Some((t0, p0)), Some((t1, p1))) = (after.checked_sub(1).and_then(|i| gt.get(i)), gt.get(after)) else {
        return Err(dataset_error(format!("no ground truth around {t}")));
    };
    if t1 - t0 > 0.02 {
        return Err(dataset_error(format!("ground-truth gap of {} s around {t}", t1 - t0)));
    }
    let a = (t - t0) / (t1 - t0);
    let translation = p0.translation.vector.lerp(&p1.translation.vector, a);
    let rotation = p0.rotation.slerp(&p1.rotation, a);
    Ok(Isometry3::from_parts(Translation3::from(translation), rotation))
}

/// Translation RMSE after anchoring the estimate (which starts at the identity) at the first
/// ground-truth pose.
fn ate_rmse(pipeline: &Pipeline, gt: &[(f64, Isometry3<f64>)]) -> Result<f64, EngineError> {
    let trajectory = pipeline.trajectory();
    let first = trajectory.first().ok_or_else(|| dataset_error("empty trajectory"))?;
    let anchor = ground_truth_at(gt, first.timestamp_s)?;
    let mut sum = 0.0;
    for result in &trajectory {
        let truth = ground_truth_at(gt, result.timestamp_s)?;
        let estimate = anchor * result.world_from_camera;
        let error = (estimate.translation.vector - truth.translation.vector).norm();
        println!(
            "seq {} kf {} ({}) err {:.2} mm, {} it, inliers {:.2}, flow {:.2} px, {:.1} ms",
            result.sequence,
            result.keyframe_index,
            result.is_keyframe,
            error * 1e3,
            result.iterations,
            result.inlier_ratio,
            result.mean_flow_px,
            result.compute_ms
        );
        sum += error * error;
    }
    Ok((sum / trajectory.len() as f64).sqrt())
}

/// Tracks the fixture's nine frames with `config`; the ATE, the pipeline, and how many frames
/// reported a `u_track` map.
fn track_fixture(config: PipelineConfig) -> Result<(f64, Pipeline, usize), EngineError> {
    let frames = load_frames()?;
    assert_eq!(frames.len(), 9);
    let gt = load_ground_truth()?;
    let mut pipeline = Pipeline::new(tum_camera()?, config)?;
    let mut maps = 0;
    for frame in frames {
        maps += usize::from(pipeline.process(frame)?.u_track.is_some());
    }
    let ate = ate_rmse(&pipeline, &gt)?;
    println!("ATE RMSE {:.2} mm, {} keyframes", ate * 1e3, pipeline.keyframe_count());
    Ok((ate, pipeline, maps))
}

#[test]
fn tracks_the_tum_fixture_within_the_ate_budget() -> Result<(), EngineError> {
    let (ate, pipeline, _) = track_fixture(PipelineConfig::default())?;
    assert!(ate < MAX_ATE_M, "ATE {ate} m");
    assert_eq!(pipeline.frames_tracked(), 9);
    assert!(pipeline.trajectory().iter().skip(1).all(|r| r.inlier_ratio > 0.5));
    Ok(())
}

#[test]
fn the_uncertainty_weighted_bundle_tracker_holds_the_budget_on_real_frames() -> Result<(), EngineError> {
    // Real sensor depth has holes and edges the generator's lacks: MFC's depth tests and the
    // smoothed confidence must not cost the tracker its accuracy there.
    let bundle = |uncertainty| PipelineConfig {
        tracker: TrackerKind::Bundle,
        bundle: BundleConfig { uncertainty, ..BundleConfig::default() },
        ..PipelineConfig::default()
    };
    let (uniform, _, _) = track_fixture(bundle(None))?;
    let (weighted, pipeline, maps) = track_fixture(bundle(Some(TrackUncertaintyConfig::default())))?;
    println!("bundle ATE: uniform {:.2} mm, uncertainty {:.2} mm; {maps} u_track maps", uniform * 1e3, weighted * 1e3);
    assert!(weighted < MAX_ATE_M, "ATE {weighted} m");
    assert_eq!(pipeline.frames_tracked(), 9);
    // The uncertainty path ran on the real frames: the keyframe after the first (and any
    // removed candidate) reports its map.
    assert!(maps >= 1, "no u_track map on the fixture");
    Ok(())
}

/// Halves an RGB image with a 2×2 box filter (even sizes).
fn halve_color(color: &RgbImage) -> RgbImage {
    let (w, h) = (color.width as usize / 2, color.height as usize / 2);
    let src = |x: usize, y: usize, c: usize| u32::from(color.data[(y * color.width as usize + x) * 3 + c]);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let sum = src(2 * x, 2 * y, c)
                    + src(2 * x + 1, 2 * y, c)
                    + src(2 * x, 2 * y + 1, c)
                    + src(2 * x + 1, 2 * y + 1, c);
                data.push(((sum + 2) / 4) as u8);
            }
        }
    }
    RgbImage { width: w as u32, height: h as u32, data }
}

fn halve(frame: &InputFrame) -> InputFrame {
    InputFrame {
        color: halve_color(&frame.color),
        depth: frame.depth.as_ref().map(|d: &DepthImage| downsample_depth(d)),
        ..frame.clone()
    }
}

/// Prints ms/frame at 640×480 and 320×240. Run with
/// `cargo test --release -p scout-slam tum_timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing report, run in release"]
fn tum_timing() -> Result<(), EngineError> {
    const PASSES: usize = 10;
    let frames = load_frames()?;
    let gt = load_ground_truth()?;
    let half: Vec<InputFrame> = frames.iter().map(halve).collect();
    let camera = tum_camera()?;
    for (label, camera, frames) in [("640x480", camera, &frames), ("320x240", camera.scaled(0.5), &half)] {
        let mut total_ms = 0.0;
        let mut tracked = 0usize;
        let mut ate = 0.0;
        for _ in 0..PASSES {
            let mut pipeline = Pipeline::new(camera, PipelineConfig::default())?;
            for frame in frames {
                pipeline.process(frame.clone())?;
            }
            total_ms += pipeline.trajectory().iter().skip(1).map(|r| r.compute_ms).sum::<f64>();
            tracked += pipeline.trajectory().len() - 1;
            ate = ate_rmse(&pipeline, &gt)?;
        }
        println!(
            "{label}: {:.2} ms/frame (mean over {tracked} tracked frames), ATE {:.2} mm",
            total_ms / tracked as f64,
            ate * 1e3
        );
    }
    Ok(())
}
