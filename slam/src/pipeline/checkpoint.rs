//! Checkpoints of a [`Pipeline`]: what a restarted server needs to continue a session.
//!
//! [`Pipeline::checkpoint`] serialises in memory (the caller writes the bytes wherever it keeps
//! them; the server's session directory): a **state** (the trajectory of every frame with its
//! tracking statistics, the keyframe count, and the tracker's own state) and **keyframe blobs**,
//! the immutable data of the keyframes the state needs (the odometry's current keyframe; the
//! BA tracker's window, see `track::bundle`'s checkpoint module), each written once: the caller
//! says which it already holds. [`Pipeline::resume`] builds a pipeline from them (and the
//! mapper from its own checkpoint, written by the mapping thread).
//!
//! The odometry resumes against its keyframe exactly as saved, except that the keyframe's
//! points are selected again without the static-pixel check against the keyframe before it.

use std::collections::BTreeSet;
use std::path::Path;

use super::{FrameResult, Pipeline, PipelineConfig, Tracker, TrackingStatus};
use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::image::pyramid::RgbdPyramid;
use crate::io::codec::{Decoder, Encoder, invalid};

const STATE_MAGIC: [u8; 8] = *b"SCOUTPIP";
/// Version 2 added the bundle tracker's occlusion counter, version 3 its relative-pose factors.
const STATE_VERSION: u32 = 3;
const ODOMETRY_KEYFRAME_MAGIC: [u8; 8] = *b"SCOUTOKF";
const ODOMETRY_KEYFRAME_VERSION: u32 = 1;
/// Bytes of one trajectory entry in the state: sequence, timestamp, pose (7 × f64), keyframe
/// flag, keyframe index, iterations, inlier ratio, mean flow, compute time.
const TRAJECTORY_RECORD_BYTES: usize = 8 + 8 + 7 * 8 + 1 + 4 + 4 + 8 + 8 + 8;

/// A pipeline's checkpoint, serialised.
#[derive(Debug, Clone, Default)]
pub struct PipelineCheckpoint {
    /// The mutable state, checksummed.
    pub state: Vec<u8>,
    /// Blobs of the keyframes the state needs that the caller did not already hold: `(index, bytes)`.
    pub new_keyframes: Vec<(u32, Vec<u8>)>,
    /// Every keyframe blob the state needs (blobs of other keyframes may be deleted).
    pub needed_keyframes: Vec<u32>,
    /// The last frame's sequence number in the state.
    pub last_sequence: Option<u64>,
}

impl PipelineCheckpoint {
    /// Bytes of the state and the new blobs.
    pub fn bytes(&self) -> usize {
        self.state.len() + self.new_keyframes.iter().map(|(_, b)| b.len()).sum::<usize>()
    }
}

fn tracker_kind(pipeline: &Pipeline) -> u8 {
    u8::from(matches!(pipeline.tracker, Tracker::Bundle(_)))
}

impl Pipeline {
    /// Serialises the session's engine state; blobs of keyframes in `held` are not produced again.
    /// Costs a copy of the state (a few hundred kilobytes to a few megabytes at the default
    /// processing size) and of each new keyframe's images.
    pub fn checkpoint(&self, held: &BTreeSet<u32>) -> Result<PipelineCheckpoint, EngineError> {
        let mut e = Encoder::new(&STATE_MAGIC, STATE_VERSION);
        e.u8(tracker_kind(self));
        e.camera(&self.camera);
        e.bool(self.config.monocular);
        e.size(self.keyframe_count);
        e.size(self.trajectory.len());
        for r in &self.trajectory {
            e.u64(r.sequence);
            e.f64(r.timestamp_s);
            e.pose(&r.world_from_camera);
            e.bool(r.is_keyframe);
            e.u32(r.keyframe_index);
            e.u32(r.iterations);
            e.f64(r.inlier_ratio);
            e.f64(if r.mean_flow_px.is_finite() { r.mean_flow_px } else { -1.0 });
            e.f64(r.compute_ms);
        }
        let mut needed = Vec::new();
        let mut new_keyframes = Vec::new();
        match &self.tracker {
            // Before the first frame the tracker has nothing to save.
            Tracker::Bundle(_) if self.trajectory.is_empty() => {}
            Tracker::Bundle(bundle) => {
                bundle.encode_state(&mut e);
                for k in bundle.checkpoint_keyframes() {
                    let index = k as u32;
                    needed.push(index);
                    if !held.contains(&index) {
                        let blob = bundle
                            .encode_keyframe(k)
                            .ok_or_else(|| EngineError::Numerical(format!("window keyframe {k} has no image")))?;
                        new_keyframes.push((index, blob));
                    }
                }
            }
            Tracker::Odometry(odometry) => {
                let (world_from_keyframe, reference) = odometry.checkpoint_state();
                e.pose(&world_from_keyframe);
                if let (Some(reference), Some(index)) = (reference, self.keyframe_count.checked_sub(1)) {
                    let index = index as u32;
                    needed.push(index);
                    if !held.contains(&index) {
                        let level = &reference.levels[0];
                        let mut k = Encoder::new(&ODOMETRY_KEYFRAME_MAGIC, ODOMETRY_KEYFRAME_VERSION);
                        k.u32(index);
                        k.image(&level.gray);
                        k.image(&level.depth);
                        new_keyframes.push((index, k.finish()));
                    }
                }
            }
        }
        Ok(PipelineCheckpoint {
            state: e.finish(),
            new_keyframes,
            needed_keyframes: needed,
            last_sequence: self.last_sequence(),
        })
    }

    /// Appends frames tracked after the checkpoint that survived only as journal records (the
    /// server stopped before the next checkpoint): they join the trajectory with their poses,
    /// referenced to the current keyframe, and the constant velocity continues from them. A
    /// keyframe among them comes back as a plain frame (its images were not saved). Frames not
    /// after the last sequence are skipped.
    pub fn append_restored(&mut self, frames: &[FrameResult]) -> Result<usize, EngineError> {
        let mut added = 0;
        for frame in frames {
            if self.last_sequence().is_some_and(|last| frame.sequence <= last) {
                continue;
            }
            let keyframe_index = self
                .keyframe_count
                .checked_sub(1)
                .ok_or_else(|| EngineError::InvalidInput("no keyframe to attach a restored frame to".into()))?;
            match &mut self.tracker {
                Tracker::Bundle(bundle) => bundle.append_restored_frame(frame.timestamp_s, &frame.world_from_camera)?,
                Tracker::Odometry(odometry) => odometry.append_restored_frame(&frame.world_from_camera),
            }
            self.trajectory.push(FrameResult {
                is_keyframe: false,
                keyframe_index: keyframe_index as u32,
                u_track: None,
                u_map: None,
                tracking: TrackingStatus::Ok,
                ..frame.clone()
            });
            added += 1;
        }
        Ok(added)
    }

    /// A pipeline that continues from `state` (from [`Self::checkpoint`]), for the same camera
    /// and configuration; `keyframe(k)` returns the blob of keyframe `k`. When the session maps,
    /// the mapper is loaded from `map_checkpoint` (a fresh map when `None`).
    pub fn resume(
        camera: PinholeCamera,
        config: PipelineConfig,
        state: &[u8],
        keyframe: &mut dyn FnMut(u32) -> Result<Vec<u8>, EngineError>,
        map_checkpoint: Option<&Path>,
    ) -> Result<Self, EngineError> {
        Self::resume_with_gate(camera, config, state, keyframe, map_checkpoint, crate::compute::inline_gate())
    }

    /// [`Self::resume`] whose mapping thread runs each unit of work under a permit of `gate`.
    pub fn resume_with_gate(
        camera: PinholeCamera,
        config: PipelineConfig,
        state: &[u8],
        keyframe: &mut dyn FnMut(u32) -> Result<Vec<u8>, EngineError>,
        map_checkpoint: Option<&Path>,
        gate: crate::compute::SharedGate,
    ) -> Result<Self, EngineError> {
        let mut d = Decoder::new(state, &STATE_MAGIC, STATE_VERSION, "pipeline state")?;
        let mut pipeline = Self::with_map(camera, config, gate, map_checkpoint)?;
        if d.u8()? != tracker_kind(&pipeline) {
            return Err(invalid("saved by the other tracker (odometry / bundle adjustment)"));
        }
        let saved = d.camera()?;
        if (saved.fx, saved.fy, saved.cx, saved.cy, saved.width, saved.height)
            != (camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
        {
            return Err(invalid("saved for another camera"));
        }
        if d.bool()? != pipeline.config.monocular {
            return Err(invalid("saved as monocular/RGB-D, configured the other way"));
        }
        let keyframe_count = d.size()?;
        // Found by fuzzing: a count capped at 2^20 still reserved ~200 MB for a few bytes.
        let frames = d.count(TRAJECTORY_RECORD_BYTES)?;
        let mut trajectory: Vec<FrameResult> = Vec::with_capacity(frames);
        for _ in 0..frames {
            let result = FrameResult {
                sequence: d.u64()?,
                timestamp_s: d.f64()?,
                world_from_camera: d.pose()?,
                is_keyframe: d.bool()?,
                keyframe_index: d.u32()?,
                iterations: d.u32()?,
                inlier_ratio: d.f64()?,
                mean_flow_px: d.f64()?,
                compute_ms: d.f64()?,
                u_track: None,
                u_map: None,
                tracking: TrackingStatus::Ok,
                stages: None,
            };
            let result = FrameResult {
                mean_flow_px: if result.mean_flow_px < 0.0 { f64::INFINITY } else { result.mean_flow_px },
                ..result
            };
            if trajectory.last().is_some_and(|last| last.sequence >= result.sequence) {
                return Err(invalid("sequence numbers are not increasing"));
            }
            trajectory.push(result);
        }
        match &mut pipeline.tracker {
            Tracker::Bundle(_) if trajectory.is_empty() => {}
            Tracker::Bundle(bundle) => {
                bundle.restore_state(&mut d, &mut |k| keyframe(k as u32))?;
                if bundle.keyframe_count() != keyframe_count || bundle.frame_count() != trajectory.len() {
                    return Err(invalid("the tracker's frames or keyframes disagree with the trajectory"));
                }
            }
            Tracker::Odometry(odometry) => {
                let world_from_keyframe = d.pose()?;
                let mut reference = None;
                if let Some(index) = keyframe_count.checked_sub(1) {
                    let bytes = keyframe(index as u32)?;
                    let mut k =
                        Decoder::new(&bytes, &ODOMETRY_KEYFRAME_MAGIC, ODOMETRY_KEYFRAME_VERSION, "odometry keyframe")?;
                    if k.u32()? as usize != index {
                        return Err(invalid("the odometry keyframe blob is another keyframe's"));
                    }
                    let gray = k.image("keyframe intensity")?;
                    let depth = k.image("keyframe depth")?;
                    let pyramid = RgbdPyramid::new(&odometry.tracking_camera(), gray, depth, odometry.pyramid_levels())
                        .map_err(|e| invalid(format!("odometry keyframe: {e}")))?;
                    reference = Some(pyramid);
                } else if !trajectory.is_empty() {
                    return Err(invalid("frames without a keyframe"));
                }
                let last_poses = match trajectory.as_slice() {
                    [.., before, last] => [Some(before.world_from_camera), Some(last.world_from_camera)],
                    [last] => [None, Some(last.world_from_camera)],
                    [] => [None, None],
                };
                odometry.restore(world_from_keyframe, keyframe_count, reference.as_ref(), last_poses);
            }
        }
        if !d.is_done() {
            return Err(invalid("pipeline state has trailing bytes"));
        }
        pipeline.keyframe_count = keyframe_count;
        pipeline.trajectory = trajectory;
        Ok(pipeline)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::eval::{Alignment, absolute_trajectory_error};
    use crate::io::TrajectoryEntry;
    use crate::pipeline::{InputFrame, TrackerKind};
    use crate::synth::{SynthConfig, Synthesizer};

    fn scene(frames: usize) -> Synthesizer {
        let mut config = SynthConfig::preset("static_xyz").unwrap();
        config.frames = frames;
        config.width = 160;
        config.height = 120;
        Synthesizer::new(config).unwrap()
    }

    fn input(synth: &Synthesizer, i: usize) -> InputFrame {
        let frame = synth.frame(i);
        InputFrame {
            sequence: i as u64,
            timestamp_s: frame.timestamp_s,
            color: frame.color.clone(),
            depth: Some(frame.depth.clone()),
        }
    }

    fn ate_m(synth: &Synthesizer, pipeline: &Pipeline) -> f64 {
        let entry = |timestamp_s, world_from_camera| TrajectoryEntry { timestamp_s, world_from_camera };
        let estimate: Vec<_> =
            pipeline.trajectory().iter().map(|r| entry(r.timestamp_s, r.world_from_camera)).collect();
        let truth: Vec<_> = (0..estimate.len())
            .map(|i| {
                let frame = synth.frame(i);
                entry(frame.timestamp_s, frame.world_from_camera)
            })
            .collect();
        absolute_trajectory_error(&truth, &estimate, Alignment::Se3, crate::eval::DEFAULT_MAX_DT_S).unwrap().rmse_m
    }

    /// Tracks `total` frames, checkpointing after `cut` (through `held` blobs, as the server
    /// does), resumes into a new pipeline and tracks the rest; returns (uninterrupted, resumed).
    fn interrupted_run(config: PipelineConfig, total: usize, cut: usize) -> (f64, f64, Pipeline, f64, usize) {
        interrupted_run_with_journal(config, total, cut, 0)
    }

    /// [`interrupted_run`] where the last `journaled` frames before the cut come back from
    /// journal records (poses only) instead of the checkpoint.
    fn interrupted_run_with_journal(
        config: PipelineConfig,
        total: usize,
        cut: usize,
        journaled: usize,
    ) -> (f64, f64, Pipeline, f64, usize) {
        let synth = scene(total);
        let camera = synth.camera();
        let mut straight = Pipeline::new(camera, config.clone()).unwrap();
        for i in 0..total {
            straight.process(input(&synth, i)).unwrap();
        }
        let mut first = Pipeline::new(camera, config.clone()).unwrap();
        let mut blobs: BTreeMap<u32, Vec<u8>> = BTreeMap::new();
        let mut bytes = 0;
        let saved_at = cut - journaled;
        let mut journal = Vec::new();
        for i in 0..saved_at {
            let result = first.process(input(&synth, i)).unwrap();
            if result.is_keyframe {
                // Checkpoint on every keyframe, as `checkpoints.every_keyframes = 1` does.
                let held: BTreeSet<u32> = blobs.keys().copied().collect();
                let checkpoint = first.checkpoint(&held).unwrap();
                bytes = checkpoint.bytes();
                blobs.extend(checkpoint.new_keyframes);
                blobs.retain(|k, _| checkpoint.needed_keyframes.contains(k));
            }
        }
        let held: BTreeSet<u32> = blobs.keys().copied().collect();
        let checkpoint = first.checkpoint(&held).unwrap();
        blobs.extend(checkpoint.new_keyframes.clone());
        assert_eq!(checkpoint.last_sequence, Some(saved_at as u64 - 1));
        let before = first.trajectory();
        for i in saved_at..cut {
            journal.push(first.process(input(&synth, i)).unwrap());
        }
        drop(first);
        let mut resumed = Pipeline::resume(
            camera,
            config,
            &checkpoint.state,
            &mut |k| blobs.get(&k).cloned().ok_or_else(|| EngineError::Dataset(format!("no blob {k}"))),
            None,
        )
        .unwrap();
        assert_eq!(resumed.trajectory(), before, "the trajectory resumes exactly");
        assert_eq!(resumed.append_restored(&journal).unwrap(), journaled);
        assert_eq!(resumed.append_restored(&journal).unwrap(), 0, "replaying twice adds nothing");
        assert_eq!(resumed.last_sequence(), Some(cut as u64 - 1));
        for i in cut..total {
            resumed.process(input(&synth, i)).unwrap();
        }
        assert_eq!(resumed.frames_tracked(), total as u64);
        let drift = straight
            .trajectory()
            .iter()
            .zip(resumed.trajectory())
            .map(|(a, b)| (a.world_from_camera.translation.vector - b.world_from_camera.translation.vector).norm())
            .fold(0.0, f64::max);
        eprintln!("largest position difference to the uninterrupted run: {drift:.2e} m");
        (ate_m(&synth, &straight), ate_m(&synth, &resumed), resumed, drift, bytes)
    }

    #[test]
    fn an_odometry_session_resumes_close_to_the_uninterrupted_run() {
        let (straight, resumed, _, _, bytes) = interrupted_run(PipelineConfig::default(), 20, 9);
        eprintln!("odometry ATE: uninterrupted {straight:.5} m, resumed {resumed:.5} m, checkpoint {bytes} B");
        assert!(resumed <= 2.0 * straight + 0.005, "resumed {resumed} vs {straight}");
    }

    #[test]
    fn a_bundle_session_resumes_close_to_the_uninterrupted_run() {
        let mut config = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
        config.bundle.input = crate::track::input::InputConfig { height: 96, width: 128, crop_px: 0 };
        let (straight, resumed, _, _, bytes) = interrupted_run(config.clone(), 20, 9);
        eprintln!("bundle ATE: uninterrupted {straight:.5} m, resumed {resumed:.5} m, checkpoint {bytes} B");
        assert!(resumed <= 2.0 * straight + 0.005, "resumed {resumed} vs {straight}");
        // The whole window is restored, so without the photometric refinement (whose keyframe
        // starts again at the next keyframe) the resumed run is the uninterrupted one.
        config.bundle.photometric_refinement = None;
        let (_, _, _, drift, _) = interrupted_run(config, 20, 9);
        assert!(drift < 1e-9, "the resumed run drifted {drift} m from the uninterrupted one");
    }

    #[test]
    fn journaled_frames_after_the_checkpoint_rejoin_the_trajectory() {
        let mut config = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
        config.bundle.input = crate::track::input::InputConfig { height: 96, width: 128, crop_px: 0 };
        let (straight, resumed, _, _, _) = interrupted_run_with_journal(config, 20, 10, 3);
        eprintln!("bundle ATE with 3 journaled frames: uninterrupted {straight:.5} m, resumed {resumed:.5} m");
        assert!(resumed <= 2.0 * straight + 0.005, "resumed {resumed} vs {straight}");
        let (straight, resumed, _, _, _) = interrupted_run_with_journal(PipelineConfig::default(), 20, 10, 3);
        eprintln!("odometry ATE with 3 journaled frames: uninterrupted {straight:.5} m, resumed {resumed:.5} m");
        assert!(resumed <= 2.0 * straight + 0.005, "resumed {resumed} vs {straight}");
    }

    #[test]
    fn a_bundle_session_with_uncertainty_resumes_its_networks() {
        let mut config = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
        config.bundle.input = crate::track::input::InputConfig { height: 96, width: 128, crop_px: 0 };
        config.bundle.uncertainty = Some(Default::default());
        // Without the photometric refinement, whose keyframe is not kept, the resumed run is exact.
        config.bundle.photometric_refinement = None;
        let (straight, resumed, pipeline, drift, bytes) = interrupted_run(config, 14, 7);
        assert!(drift < 1e-9, "the resumed run drifted {drift} m from the uninterrupted one");
        eprintln!(
            "bundle+uncertainty ATE: uninterrupted {straight:.5} m, resumed {resumed:.5} m, checkpoint {bytes} B"
        );
        assert!(resumed <= 2.0 * straight + 0.005, "resumed {resumed} vs {straight}");
        assert!(pipeline.bundle().and_then(|b| b.munet()).is_some());
    }

    #[test]
    fn a_frame_count_larger_than_the_state_is_refused_before_allocating() {
        // Found by fuzzing (fuzz/regressions/engine_state/): a few bytes claiming 2^20 frames
        // reserved the trajectory for all of them before reading one.
        let synth = scene(1);
        let camera = synth.camera();
        let pipeline = Pipeline::new(camera, PipelineConfig::default()).unwrap();
        let mut e = Encoder::new(&STATE_MAGIC, STATE_VERSION);
        e.u8(tracker_kind(&pipeline));
        e.camera(&camera);
        e.bool(false);
        e.size(0);
        e.size(1 << 40);
        let mut none = |k: u32| Err(EngineError::Dataset(format!("no blob {k}")));
        let error = Pipeline::resume(camera, PipelineConfig::default(), &e.finish(), &mut none, None).err().unwrap();
        assert!(error.to_string().contains("more than the file holds"), "{error}");
    }

    #[test]
    fn a_damaged_or_mismatched_checkpoint_is_refused() {
        let synth = scene(4);
        let camera = synth.camera();
        let mut pipeline = Pipeline::new(camera, PipelineConfig::default()).unwrap();
        for i in 0..4 {
            pipeline.process(input(&synth, i)).unwrap();
        }
        let checkpoint = pipeline.checkpoint(&BTreeSet::new()).unwrap();
        let blobs: BTreeMap<u32, Vec<u8>> = checkpoint.new_keyframes.iter().cloned().collect();
        let mut get = |k: u32| blobs.get(&k).cloned().ok_or_else(|| EngineError::Dataset(format!("no blob {k}")));
        let mut damaged = checkpoint.state.clone();
        damaged[30] ^= 0x40;
        let error = Pipeline::resume(camera, PipelineConfig::default(), &damaged, &mut get, None).err().unwrap();
        assert!(error.to_string().contains("checksum"), "{error}");
        let bundle = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
        assert!(Pipeline::resume(camera, bundle, &checkpoint.state, &mut get, None).is_err());
        let mut missing = |k: u32| Err(EngineError::Dataset(format!("no blob {k}")));
        assert!(Pipeline::resume(camera, PipelineConfig::default(), &checkpoint.state, &mut missing, None).is_err());
        assert!(Pipeline::resume(camera, PipelineConfig::default(), &checkpoint.state, &mut get, None).is_ok());
    }
}
