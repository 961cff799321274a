//! Running the engine directly over a frame source, without a server (`scout run`).

use std::time::{Duration, Instant};

use scout_slam::io::TrajectoryEntry;
use scout_slam::pipeline::{Pipeline, PipelineConfig, StageTimes, TrackingStatus};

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
    /// The BA tracker's stages, summed over the frames that report them (all of a BA run's;
    /// `None` for the odometry).
    pub stage_ms: Option<StageTimes>,
    /// Frames the tracker reported lost (their poses are predictions).
    pub lost_frames: usize,
}

/// One line of a run's mean stage times per frame; `other_ms`, when known, is the rest of the
/// tracking time.
pub fn stage_breakdown(stages: &StageTimes, other_ms: Option<f64>) -> String {
    let other = other_ms.map_or(String::new(), |ms| format!(", other {:.1}", ms.max(0.0)));
    format!(
        "per frame: prepare {:.1}, own uncertainty {:.1}, motion-only BA {:.1}, refinement {:.1}, keyframes {:.1}{other} ms",
        stages.prepare_ms, stages.uncertainty_ms, stages.motion_ms, stages.refinement_ms, stages.keyframe_ms,
    )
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
    let mut stage_ms: Option<StageTimes> = None;
    let mut lost_frames = 0;
    for index in 0..source.len() {
        let frame = source.frame(index)?.decode(index as u64, &camera, source.depth_scale())?;
        let result = pipeline.process(frame)?;
        tracking_ms += result.compute_ms;
        if let Some(stages) = &result.stages {
            stage_ms.get_or_insert_with(StageTimes::default).accumulate(stages);
        }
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
        stage_ms,
        lost_frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_breakdown_names_every_stage_and_the_rest_when_known() {
        let stages =
            StageTimes { prepare_ms: 1.0, uncertainty_ms: 2.0, motion_ms: 3.0, refinement_ms: 4.0, keyframe_ms: 5.24 };
        assert_eq!(
            stage_breakdown(&stages, Some(0.5)),
            "per frame: prepare 1.0, own uncertainty 2.0, motion-only BA 3.0, refinement 4.0, keyframes 5.2, other 0.5 ms"
        );
        assert!(stage_breakdown(&stages, None).ends_with("keyframes 5.2 ms"));
        // Rounding can make the rest come out negative; it is shown as none.
        assert!(stage_breakdown(&stages, Some(-0.01)).ends_with("other 0.0 ms"));
    }
}
