//! What the bundle-adjustment tracker saves to resume a session, and how it restores it.
//!
//! Two parts, so a checkpoint taken on every keyframe writes little:
//! - **keyframe blobs**, one per window keyframe, written once: what never changes after the
//!   keyframe is made (its processing-size intensity, from which the flow pyramid is rebuilt
//!   exactly; its masked depth prior; the extractor's patch features, from which the grid
//!   features are resized again);
//! - **the state**: every frame record and keyframe pose (the trajectory follows the graph as
//!   before), the window's inverse depths, confidences and `u_track`, the window's edges with
//!   their flow targets at full precision, the relative-pose factors between window keyframes,
//!   the counters of the keyframe policy and of the occlusion test, the constant velocity, and
//!   the uncertainty networks with their optimisers.
//!
//! Restored, the window is exactly as saved, so the next frames are tracked and bundle-adjusted
//! as they would have been. Not kept: keyframes older than the window keep only their poses (a
//! global BA after the restart starts at the window: older keyframes are no longer refined), and
//! the photometric refinement's keyframe (it starts again at the next keyframe).

use super::{BundleTracker, FrameRecord};
use crate::EngineError;
use crate::image::ImageF32;
use crate::io::codec::{Decoder, Encoder, invalid};
use crate::track::dba::{self, BaEdge, DepthPrior};
use crate::track::flow::FlowImage;
use crate::track::graph::{ActiveEdge, KeyframeNode};
use crate::track::motion_model::ConstantVelocity;

/// First bytes of a keyframe blob.
const KEYFRAME_MAGIC: [u8; 8] = *b"SCOUTBKF";
/// Version of the keyframe blob format.
const KEYFRAME_VERSION: u32 = 1;
/// Bytes of one frame record in the state: timestamp, reference, two poses (7 × f64 each),
/// keyframe flag and index.
const FRAME_RECORD_BYTES: usize = 8 + 8 + 2 * 7 * 8 + 1 + 8;
/// The fewest bytes of one keyframe in the state (frame index, timestamp, pose, flag; its
/// images follow), so a keyframe count is checked against what the input still holds.
const KEYFRAME_RECORD_MIN_BYTES: usize = 8 + 8 + 7 * 8 + 1;

/// Bytes of one pose factor in the state: two indices, a pose, the information's length and 36
/// values.
const POSE_FACTOR_MIN_BYTES: usize = 8 + 8 + 7 * 8 + 8 + 36 * 8;

/// The immutable part of a restored keyframe.
struct KeyframeBlob {
    gray: ImageF32,
    depth_prior: Option<DepthPrior>,
    patch_features: Option<crate::features::FeatureMap>,
}

impl BundleTracker {
    /// Frames tracked (the tracker's own count, which a resumed trajectory must match).
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    /// Appends a frame known only by its pose (a journal record of a frame tracked after the
    /// checkpoint), referenced to the newest keyframe; it moves the constant-velocity prediction
    /// and the keyframe policy's frame count as a tracked frame does.
    pub fn append_restored_frame(
        &mut self,
        timestamp_s: f64,
        world_from_camera: &nalgebra::Isometry3<f64>,
    ) -> Result<(), EngineError> {
        let reference = self
            .graph
            .len()
            .checked_sub(1)
            .ok_or_else(|| EngineError::InvalidInput("no keyframe to attach a restored frame to".into()))?;
        let reference_pose = self.graph.keyframes[reference].camera_from_world;
        let camera_from_world = world_from_camera.inverse();
        self.frames.push(FrameRecord {
            timestamp_s,
            reference,
            reference_from_camera: reference_pose * world_from_camera,
            reference_at_tracking: reference_pose,
            keyframe: None,
        });
        self.motion.push(camera_from_world);
        self.frames_since_keyframe += 1;
        Ok(())
    }

    /// Keyframes whose blobs the state needs: the window.
    pub fn checkpoint_keyframes(&self) -> std::ops::Range<usize> {
        self.graph.window_start..self.graph.len()
    }

    /// The blob of window keyframe `index` (`None` outside the window).
    pub fn encode_keyframe(&self, index: usize) -> Option<Vec<u8>> {
        let keyframe = self.graph.keyframes.get(index).filter(|_| index >= self.graph.window_start)?;
        let image = keyframe.image.as_ref()?;
        let mut e = Encoder::new(&KEYFRAME_MAGIC, KEYFRAME_VERSION);
        e.size(index);
        e.image(image.base());
        e.bool(keyframe.depth_prior.is_some());
        if let Some(prior) = &keyframe.depth_prior {
            e.f32s(&prior.inverse_depth);
            e.f32s(&prior.weight);
        }
        e.opt_features(keyframe.patch_features.as_ref());
        Some(e.finish())
    }

    fn decode_keyframe(&self, index: usize, bytes: &[u8]) -> Result<KeyframeBlob, EngineError> {
        let what = format!("keyframe {index}");
        let mut d = Decoder::new(bytes, &KEYFRAME_MAGIC, KEYFRAME_VERSION, &what)?;
        if d.size()? != index {
            return Err(invalid(format!("{what}: the blob is another keyframe's")));
        }
        let gray = d.image("keyframe intensity")?;
        let processing = self.prep.processing_camera();
        if (gray.width, gray.height) != (processing.width, processing.height) {
            return Err(invalid(format!(
                "{what}: intensity is {}x{}, the tracker processes {}x{}",
                gray.width, gray.height, processing.width, processing.height
            )));
        }
        let pixels = self.grid_pixels();
        let depth_prior = if d.bool()? {
            let inverse_depth = d.f32s()?;
            let weight = d.finite_f32s(pixels, "prior weight")?;
            if inverse_depth.len() != pixels {
                return Err(invalid(format!("{what}: prior of {} pixels", inverse_depth.len())));
            }
            Some(DepthPrior { inverse_depth, weight })
        } else {
            None
        };
        let patch_features = d.opt_features()?;
        if let (Some(f), Some(u)) = (&patch_features, &self.uncertainty)
            && f.channels != u.channels()
        {
            return Err(invalid(format!("{what}: {} feature channels, MUNet takes {}", f.channels, u.channels())));
        }
        Ok(KeyframeBlob { gray, depth_prior, patch_features })
    }

    fn grid_pixels(&self) -> usize {
        self.grid.width as usize * self.grid.height as usize
    }

    /// Writes the tracker's mutable state (see the module documentation).
    pub fn encode_state(&self, e: &mut Encoder) {
        e.camera(&self.grid);
        e.bool(self.monocular);
        e.size(self.frames.len());
        for f in &self.frames {
            e.f64(f.timestamp_s);
            e.size(f.reference);
            e.pose(&f.reference_from_camera);
            e.pose(&f.reference_at_tracking);
            e.bool(f.keyframe.is_some());
            e.size(f.keyframe.unwrap_or(0));
        }
        let [before, last] = self.motion.poses();
        e.opt_pose(before.as_ref());
        e.opt_pose(last.as_ref());
        e.size(self.frames_since_keyframe);
        e.size(self.keyframes_since_global);
        e.size(self.occluded_frames);
        let graph = &self.graph;
        e.size(graph.len());
        e.size(graph.window_start);
        for (k, keyframe) in graph.keyframes.iter().enumerate() {
            e.size(keyframe.frame_index);
            e.f64(keyframe.timestamp_s);
            e.pose(&keyframe.camera_from_world);
            e.bool(keyframe.forced);
            if k >= graph.window_start {
                e.f32s(&keyframe.inverse_depth);
                e.opt_f32s(keyframe.confidence.as_deref());
                e.opt_image(keyframe.u_track.as_ref());
            }
        }
        e.size(graph.active.len());
        for edge in &graph.active {
            e.size(edge.edge.source);
            e.size(edge.edge.target);
            e.pairs(&edge.edge.target_px);
            e.pairs(&edge.edge.weight);
        }
        let window = graph.window_start..graph.len();
        let factors: Vec<&dba::PoseFactor> =
            graph.pose_factors.iter().filter(|f| window.contains(&f.source) && window.contains(&f.target)).collect();
        e.size(factors.len());
        for factor in factors {
            e.size(factor.source);
            e.size(factor.target);
            e.pose(&factor.target_from_source);
            e.f64s(factor.information.as_slice());
        }
        e.bool(self.uncertainty.is_some());
        if let Some(u) = &self.uncertainty {
            u.encode(e);
        }
    }

    /// Restores a state written by [`Self::encode_state`] into this fresh tracker (same camera
    /// and configuration); `blob(k)` returns keyframe `k`'s blob.
    pub fn restore_state(
        &mut self,
        d: &mut Decoder<'_>,
        blob: &mut dyn FnMut(usize) -> Result<Vec<u8>, EngineError>,
    ) -> Result<(), EngineError> {
        if !self.graph.is_empty() || !self.frames.is_empty() {
            return Err(EngineError::InvalidInput("a tracker resumes only before its first frame".into()));
        }
        let grid = d.camera()?;
        if (grid.width, grid.height, grid.fx, grid.fy)
            != (self.grid.width, self.grid.height, self.grid.fx, self.grid.fy)
        {
            return Err(invalid("the tracker grid differs from this configuration's"));
        }
        if d.bool()? != self.monocular {
            return Err(invalid("saved as monocular/RGB-D, configured the other way"));
        }
        let frame_count = d.count(FRAME_RECORD_BYTES)?;
        let mut frames = Vec::with_capacity(frame_count);
        for _ in 0..frame_count {
            let timestamp_s = d.f64()?;
            let reference = d.size()?;
            let reference_from_camera = d.pose()?;
            let reference_at_tracking = d.pose()?;
            let is_keyframe = d.bool()?;
            let keyframe = d.size()?;
            frames.push(FrameRecord {
                timestamp_s,
                reference,
                reference_from_camera,
                reference_at_tracking,
                keyframe: is_keyframe.then_some(keyframe),
            });
        }
        let last_poses = [d.opt_pose()?, d.opt_pose()?];
        let frames_since_keyframe = d.size()?;
        let keyframes_since_global = d.size()?;
        let occluded_frames = d.size()?;
        let keyframe_count = d.count(KEYFRAME_RECORD_MIN_BYTES)?;
        let window_start = d.size()?;
        if window_start > keyframe_count || keyframe_count == 0 {
            return Err(invalid(format!("window starts at {window_start} of {keyframe_count} keyframes")));
        }
        let pixels = self.grid_pixels();
        let mut keyframes = Vec::with_capacity(keyframe_count);
        for k in 0..keyframe_count {
            let frame_index = d.size()?;
            let timestamp_s = d.f64()?;
            let camera_from_world = d.pose()?;
            let forced = d.bool()?;
            let mut node = KeyframeNode {
                frame_index,
                timestamp_s,
                camera_from_world,
                inverse_depth: Vec::new(),
                depth_prior: None,
                image: None,
                forced,
                features: None,
                patch_features: None,
                confidence: None,
                u_track: None,
            };
            if frame_index >= frames.len() || frames[frame_index].keyframe != Some(k) {
                return Err(invalid(format!("keyframe {k} names frame {frame_index}, which is not it")));
            }
            if k >= window_start {
                node.inverse_depth = d.finite_f32s(pixels, "inverse depth")?;
                node.confidence = d.opt_f32s(pixels, "confidence")?;
                node.u_track = d.opt_image("u_track")?;
                let saved = self.decode_keyframe(k, &blob(k)?)?;
                node.image = Some(FlowImage::new(&saved.gray, self.config.pyramid_levels));
                node.depth_prior = saved.depth_prior;
                node.features = saved
                    .patch_features
                    .as_ref()
                    .map(|p| p.resized(self.grid.width as usize, self.grid.height as usize));
                node.patch_features = saved.patch_features;
            }
            keyframes.push(node);
        }
        if let Some(f) =
            frames.iter().find(|f| f.reference >= keyframe_count || f.keyframe.is_some_and(|k| k >= keyframe_count))
        {
            return Err(invalid(format!("a frame refers to keyframe {} of {keyframe_count}", f.reference)));
        }
        let edge_count = d.size()?;
        let mut active = Vec::with_capacity(edge_count.min(4096));
        for _ in 0..edge_count {
            let (source, target) = (d.size()?, d.size()?);
            let target_px = d.pairs()?;
            let weight = d.pairs()?;
            let window = window_start..keyframe_count;
            if !window.contains(&source) || !window.contains(&target) || source == target {
                return Err(invalid(format!("edge {source} → {target} outside the window")));
            }
            if target_px.len() != pixels || weight.len() != pixels || weight.iter().flatten().any(|w| !w.is_finite()) {
                return Err(invalid(format!("edge {source} → {target}: bad targets")));
            }
            let edge = BaEdge { source, target, target_px, weight };
            active.push(ActiveEdge { edge, measured_from: Vec::new() });
        }
        let factor_count = d.count(POSE_FACTOR_MIN_BYTES)?;
        let mut pose_factors = Vec::with_capacity(factor_count);
        for _ in 0..factor_count {
            let (source, target) = (d.size()?, d.size()?);
            let target_from_source = d.pose()?;
            let information = d.f64s()?;
            let window = window_start..keyframe_count;
            if !window.contains(&source) || !window.contains(&target) || source == target {
                return Err(invalid(format!("pose factor {source} → {target} outside the window")));
            }
            if information.len() != 36 {
                return Err(invalid(format!("pose factor {source} → {target}: bad information")));
            }
            let information = nalgebra::Matrix6::from_column_slice(&information);
            let factor = dba::PoseFactor { source, target, target_from_source, information };
            if !factor.has_valid_information() {
                return Err(invalid(format!("pose factor {source} → {target}: bad information")));
            }
            pose_factors.push(factor);
        }
        let saved_uncertainty = d.bool()?;
        match (&mut self.uncertainty, saved_uncertainty) {
            (Some(u), true) => u.decode(d)?,
            (None, false) => {}
            _ => return Err(invalid("saved with uncertainty on/off, configured the other way")),
        }
        // Flow is re-measured once the prediction leaves where it stands now.
        for edge in &mut active {
            let (s, t) = (&keyframes[edge.edge.source], &keyframes[edge.edge.target]);
            edge.measured_from =
                dba::reproject(&self.grid, &s.camera_from_world, &t.camera_from_world, &s.inverse_depth);
        }
        self.frames = frames;
        self.motion = ConstantVelocity::from_poses(last_poses);
        self.frames_since_keyframe = frames_since_keyframe;
        self.keyframes_since_global = keyframes_since_global;
        self.occluded_frames = occluded_frames;
        self.graph.keyframes = keyframes;
        self.graph.active = active;
        self.graph.retired = Vec::new();
        self.graph.pose_factors = pose_factors;
        self.graph.window_start = window_start;
        self.graph.history_start = window_start;
        Ok(())
    }
}
