//! Running the engine directly over a frame source, without a server (`scout run`).

use std::time::{Duration, Instant};

use scout_slam::io::TrajectoryEntry;
use scout_slam::pipeline::{Pipeline, PipelineConfig, TrackingStatus};

use crate::source::FrameSource;

/// What an offline run produced.
#[derive(Debug, Clone)]
pub struct OfflineReport {
    /// The pose of every frame.
    pub trajectory: Vec<TrajectoryEntry>,
    /// Keyframes created.
    pub keyframes: usize,
    /// Wall time including decoding.
    pub elapsed: Duration,
    /// Time inside the tracker only, summed over frames, milliseconds.
    pub tracking_ms: f64,
    /// Frames the tracker reported lost (their poses are predictions).
    pub lost_frames: usize,
}

/// Tracks every frame of `source` in order; `progress` is called after each frame.
pub fn run_offline(
    source: &dyn FrameSource,
    config: PipelineConfig,
    progress: &dyn Fn(usize),
) -> anyhow::Result<OfflineReport> {
    run_offline_then(source, config, progress, &|_| Ok(()))
}

/// [`run_offline`], then `after` with the finished pipeline (its map is still alive then).
pub fn run_offline_then(
    source: &dyn FrameSource,
    config: PipelineConfig,
    progress: &dyn Fn(usize),
    after: &dyn Fn(&Pipeline) -> anyhow::Result<()>,
) -> anyhow::Result<OfflineReport> {
    let camera = source.camera();
    let mut pipeline = Pipeline::new(camera, config)?;
    let started = Instant::now();
    let mut tracking_ms = 0.0;
    let mut lost_frames = 0;
    for index in 0..source.len() {
        let frame = source.frame(index)?.decode(index as u64, &camera, source.depth_scale())?;
        let result = pipeline.process(frame)?;
        tracking_ms += result.compute_ms;
        lost_frames += usize::from(result.tracking == TrackingStatus::Lost);
        progress(index + 1);
    }
    pipeline.finish()?;
    after(&pipeline)?;
    let trajectory = pipeline
        .trajectory()
        .iter()
        .map(|r| TrajectoryEntry { timestamp_s: r.timestamp_s, world_from_camera: r.world_from_camera })
        .collect();
    Ok(OfflineReport {
        trajectory,
        keyframes: pipeline.keyframe_count(),
        elapsed: started.elapsed(),
        tracking_ms,
        lost_frames,
    })
}
