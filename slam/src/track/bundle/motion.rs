//! Tracking one frame against the newest keyframes: the constant-velocity prediction, the flow
//! into the frame, the motion consensus that picks where motion-only BA starts, the robust
//! motion-only solve with its occlusion test, and the optional photometric refinement.

use nalgebra::Isometry3;

use super::weights::{biweight, reweight_edges, sample_grid};
use super::{BundleTracker, MAX_OCCLUDED_FRAMES, OCCLUSION_CLEARS};
use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::geom::se3::renormalized;
use crate::image::pyramid::RgbdPyramid;
use crate::track::consensus::{Correspondence, find_consensus};
use crate::track::dba::{self, BaConfig, BaProblem};
use crate::track::flow::FlowImage;

/// Motion-only tracking measures flow a second time when its pose correction moves pixels by
/// more than this (grid pixels).
pub(super) const REMEASURE_PX: f64 = 0.5;

/// The occlusion test of motion-only tracking: per edge, the mean confidence of its measured
/// correspondences taken at both ends (the source pixel's own times the current frame's where
/// it lands); the least of them over the edges. One source whose view is mostly hidden is
/// enough: the window's sources are the newest keyframes, which see about the same scene.
#[derive(Debug, Default)]
pub(super) struct VisibleConfidence {
    least: Option<f32>,
}

impl VisibleConfidence {
    /// Adds one edge's measured pixels (those with a flow weight).
    fn add(
        &mut self,
        own: Option<&[f32]>,
        current: &[f32],
        targets: &crate::track::flow::FlowTargets,
        grid: &PinholeCamera,
    ) {
        let (width, height) = (grid.width as usize, grid.height as usize);
        let (mut sum, mut count) = (0.0f32, 0usize);
        for (index, (w, p)) in targets.weight.iter().zip(&targets.target_px).enumerate() {
            if w[0] > 0.0 || w[1] > 0.0 {
                sum += own.map_or(1.0, |c| c[index]) * sample_grid(current, width, height, p[0], p[1]);
                count += 1;
            }
        }
        if count > 0 {
            let mean = sum / count as f32;
            self.least = Some(self.least.map_or(mean, |least| least.min(mean)));
        }
    }

    /// The least edge mean; `None` before any measured pixel.
    fn mean(&self) -> Option<f32> {
        self.least
    }
}

impl BundleTracker {
    /// Motion-only BA of the frame against the newest keyframes of the window.
    pub(super) fn track_motion(
        &mut self,
        image: &FlowImage,
        predicted: Isometry3<f64>,
        current_confidence: Option<&[f32]>,
        current_inverse_depth: Option<&[f32]>,
    ) -> Result<(Isometry3<f64>, f64, u32, bool), EngineError> {
        let newest = self.graph.len();
        let first = newest.saturating_sub(self.config.motion_sources).max(self.graph.window_start);
        let sources: Vec<usize> = (first..newest).filter(|&k| self.graph.keyframes[k].image.is_some()).collect();
        let mut pose = predicted;
        let mut inlier_ratio = 0.0;
        let mut iterations = 0;
        let (both_ends, occluded_below) = match &self.uncertainty {
            Some(u) => (u.config().target_confidence, u.config().occluded_below),
            None => (false, None),
        };
        // Two rounds: the second measures flow from the refined pose, which matters when the
        // prediction was poor (sudden motion).
        for _round in 0..2 {
            let mut edges = Vec::with_capacity(sources.len());
            let mut poses = Vec::with_capacity(sources.len() + 1);
            let mut depths = Vec::with_capacity(sources.len() + 1);
            let mut confident = 0usize;
            let mut total = 0usize;
            let mut visible = VisibleConfidence::default();
            for (local, &k) in sources.iter().enumerate() {
                let keyframe = &self.graph.keyframes[k];
                let Some(source_image) = &keyframe.image else { continue };
                let initial = dba::reproject(&self.grid, &keyframe.camera_from_world, &pose, &keyframe.inverse_depth);
                let targets = self.operator.update(source_image, image, self.grid.width, self.grid.height, &initial);
                confident += targets.weight.iter().filter(|w| w[0] > 0.5 && w[1] > 0.5).count();
                total += targets.weight.len();
                let scale = self.config.flow_weight_scale;
                let mut weight: Vec<[f32; 2]> = targets.weight.iter().map(|w| [w[0] * scale, w[1] * scale]).collect();
                let own = self.own_confidence(k);
                if let (Some(current), true) = (current_confidence, occluded_below.is_some()) {
                    visible.add(own.as_deref(), current, &targets, &self.grid);
                }
                let target = if both_ends { current_confidence } else { None };
                self.apply_confidence(own.as_deref(), target, &targets.target_px, &mut weight);
                edges.push(dba::BaEdge { source: local, target: sources.len(), target_px: targets.target_px, weight });
                poses.push(keyframe.camera_from_world);
                depths.push(keyframe.inverse_depth.clone());
            }
            if edges.is_empty() {
                return Ok((pose, 0.0, iterations, false));
            }
            // The first round's measurement decides: the view is occluded when few of the
            // correspondences the window measures are confident at both ends.
            if let (Some(limit), Some(mean), 0) = (occluded_below, visible.mean(), iterations) {
                // Hysteresis: an occlusion ends only once the view is clearly visible again; a
                // half-hidden frame in the middle of one is measured on the person.
                let threshold = if self.occluded_frames > 0 { (OCCLUSION_CLEARS * limit).min(1.0) } else { limit };
                if mean >= threshold {
                    self.occluded_frames = 0;
                } else if self.occluded_frames < MAX_OCCLUDED_FRAMES {
                    self.occluded_frames += 1;
                    tracing::debug!(mean, frames = self.occluded_frames, "view occluded; keeping the predicted pose");
                    return Ok((pose, 0.0, iterations, true));
                }
                // Occluded for longer than coasting may last: measure what is visible.
            }
            if let (Some(config), Some(current_depth)) = (&self.config.consensus, current_inverse_depth) {
                let correspondences = correspondences(&self.grid, &edges, &poses, &depths, current_depth);
                let candidates = [pose, self.motion.poses()[1].unwrap_or(pose)];
                let seed = self.frames.len() as u64 ^ (iterations as u64) << 32;
                if let Some(found) = find_consensus(&self.grid, &correspondences, &candidates, config, seed) {
                    pose = found.camera_from_world;
                    let cutoff = (CONSENSUS_MASK_FACTOR * config.threshold_px) as f32;
                    for edge in &mut edges {
                        keep_explained(&self.grid, edge, &poses[edge.source], &depths[edge.source], &pose, cutoff);
                    }
                }
            }
            poses.push(pose);
            depths.push(vec![1.0; self.grid.width as usize * self.grid.height as usize]);
            let fixed = poses.len() - 1;
            let config = BaConfig {
                iterations: self.config.motion_iterations,
                optimize_depths: false,
                min_depth_m: if self.monocular { None } else { self.config.ba.min_depth_m },
                ..self.config.ba.clone()
            };
            let mut problem = BaProblem {
                camera: self.grid,
                camera_from_world: &mut poses,
                inverse_depth: &mut depths,
                depth_prior: &[],
                edges: &edges,
                pose_factors: &[],
                fixed_poses: fixed,
            };
            // A numerical failure must not fail the frame: keep the prediction and go on.
            let report = match dba::solve(&mut problem, &config) {
                Ok(report) => report,
                Err(error) => {
                    tracing::warn!(%error, "motion-only BA failed; keeping the predicted pose");
                    return Ok((pose, 0.0, iterations, false));
                }
            };
            iterations += report.iterations;
            let robust = reweight_edges(&self.grid, &edges, &poses, &depths, self.config.huber_px, self.tukey_sigmas());
            let mut problem = BaProblem {
                camera: self.grid,
                camera_from_world: &mut poses,
                inverse_depth: &mut depths,
                depth_prior: &[],
                edges: &robust,
                pose_factors: &[],
                fixed_poses: fixed,
            };
            match dba::solve(&mut problem, &config) {
                Ok(report) => iterations += report.iterations,
                Err(error) => {
                    tracing::warn!(%error, "robust motion-only BA failed; keeping the predicted pose");
                    return Ok((pose, 0.0, iterations, false));
                }
            }
            let refined = renormalized(poses[fixed]);
            // How far the refined pose moves the newest keyframe's pixels from where the flow
            // was measured: the patch aligner converges from about a grid pixel off, so only a
            // larger correction is worth a second measurement.
            let newest = &self.graph.keyframes[newest - 1];
            let moved_px = dba::mean_flow(&self.grid, &pose, &refined, &newest.inverse_depth).unwrap_or(f64::INFINITY);
            pose = refined;
            inlier_ratio = if total == 0 { 0.0 } else { confident as f64 / total as f64 };
            if moved_px < REMEASURE_PX {
                break;
            }
        }
        Ok((pose, inlier_ratio, iterations, false))
    }

    /// Dense refinement of a motion-only BA pose against the aligner's keyframe. Returns the pose
    /// to use, when the aligner ran its `camera_from_keyframe` (for the next keyframe's
    /// static-pixel check), and when its pose was kept the relative-pose factor it measured
    /// (its `target` is the frame's future keyframe index, [`FrameGraph::len`]).
    ///
    /// [`FrameGraph::len`]: crate::track::graph::FrameGraph::len
    pub(super) fn refine(&mut self, dense: Option<&RgbdPyramid>, camera_from_world: Isometry3<f64>) -> Refined {
        let unrefined = Refined { camera_from_world, camera_from_reference: None, factor: None };
        let (Some(refiner), Some(pyramid), Some(refinement), Some(reference)) =
            (&mut self.refiner, dense, &self.config.photometric_refinement, self.refiner_keyframe)
        else {
            return unrefined;
        };
        let Some(keyframe_pose) = self.graph.keyframes.get(reference).map(|k| k.camera_from_world) else {
            return unrefined;
        };
        let initial = camera_from_world * keyframe_pose.inverse();
        let Ok(tracked) = refiner.track(pyramid, &initial) else {
            return unrefined;
        };
        let correction = tracked.camera_from_keyframe * initial.inverse();
        let accepted = tracked.inlier_ratio >= refinement.min_inlier_ratio
            && correction.translation.vector.norm() < refinement.max_correction_m
            && correction.rotation.angle() < refinement.max_correction_rad;
        if !accepted {
            return Refined { camera_from_reference: Some(initial), ..unrefined };
        }
        let factor =
            (refinement.keyframe_factor_weight > 0.0).then_some(tracked.information).flatten().map(|information| {
                dba::PoseFactor {
                    source: reference,
                    target: self.graph.len(),
                    target_from_source: tracked.camera_from_keyframe,
                    information: (information + information.transpose()) * (0.5 * refinement.keyframe_factor_weight),
                }
            });
        Refined {
            camera_from_world: renormalized(tracked.camera_from_keyframe * keyframe_pose),
            camera_from_reference: Some(tracked.camera_from_keyframe),
            factor,
        }
    }
}

/// What [`BundleTracker::refine`] gives a frame.
pub(super) struct Refined {
    /// The pose to use.
    pub(super) camera_from_world: Isometry3<f64>,
    /// The aligner's `camera_from_keyframe`, when it ran.
    pub(super) camera_from_reference: Option<Isometry3<f64>>,
    /// The relative-pose factor to add if the frame becomes a keyframe.
    pub(super) factor: Option<dba::PoseFactor>,
}

/// Motion-only tracking keeps a correspondence by Tukey's biweight of its distance to where the
/// consensus motion puts it, cut off at this multiple of the consensus threshold.
pub(super) const CONSENSUS_MASK_FACTOR: f64 = 2.0;

/// Scales an edge's weights by Tukey's biweight of each pixel's distance to where the motion
/// `target_from_world` puts it (cut off at [`CONSENSUS_MASK_FACTOR`] × the consensus
/// threshold): what that motion does not explain stops counting.
pub(super) fn keep_explained(
    grid: &PinholeCamera,
    edge: &mut dba::BaEdge,
    source_from_world: &Isometry3<f64>,
    source_inverse_depth: &[f32],
    target_from_world: &Isometry3<f64>,
    cutoff: f32,
) {
    let predicted = dba::reproject(grid, source_from_world, target_from_world, source_inverse_depth);
    for ((w, t), p) in edge.weight.iter_mut().zip(&edge.target_px).zip(&predicted) {
        let keep = biweight((t[0] - p[0]).hypot(t[1] - p[1]) / cutoff);
        *w = [w[0] * keep, w[1] * keep];
    }
}

/// The consensus search's correspondences of a motion-only problem: every weighted pixel of
/// every source keyframe (`poses[i]`, `depths[i]` of edge source `i`), its point in the world,
/// where its flow lands, and the current frame's point there where its depth is measured
/// (`current_inverse_depth` at grid resolution, nearest cell).
pub(super) fn correspondences(
    grid: &PinholeCamera,
    edges: &[dba::BaEdge],
    poses: &[Isometry3<f64>],
    depths: &[Vec<f32>],
    current_inverse_depth: &[f32],
) -> Vec<Correspondence> {
    let (width, height) = (grid.width as usize, grid.height as usize);
    let mut out = Vec::new();
    for edge in edges {
        let world_from_source = poses[edge.source].inverse();
        let depth = &depths[edge.source];
        for (index, (t, w)) in edge.target_px.iter().zip(&edge.weight).enumerate() {
            let weight = f64::from(w[0].max(0.0) * w[1].max(0.0)).sqrt();
            let d = depth[index];
            if !(weight > 0.0 && d > 0.0 && t[0].is_finite() && t[1].is_finite()) {
                continue;
            }
            let source = grid.unproject((index % width) as f64, (index / width) as f64, 1.0 / f64::from(d));
            let target_px = [f64::from(t[0]), f64::from(t[1])];
            let (x, y) = (target_px[0].round(), target_px[1].round());
            let target_camera = (x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height)
                .then(|| current_inverse_depth[y as usize * width + x as usize])
                .filter(|&d| d > 0.0)
                .map(|d| grid.unproject(target_px[0], target_px[1], 1.0 / f64::from(d)));
            out.push(Correspondence { world: world_from_source * source, target_px, target_camera, weight });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn visible_confidence_is_the_least_edge_mean_over_both_ends_of_measured_pixels() {
        let grid = PinholeCamera::new(100.0, 100.0, 1.0, 0.5, 2, 1).expect("camera");
        // Both pixels measured, landing on cells 1 and 0 of the current frame.
        let targets =
            crate::track::flow::FlowTargets { target_px: vec![[1.0, 0.0], [0.0, 0.0]], weight: vec![[1.0; 2]; 2] };
        let mut visible = VisibleConfidence::default();
        assert_eq!(visible.mean(), None);
        visible.add(Some(&[1.0, 0.5]), &[0.3, 0.1], &targets, &grid);
        // (1.0 · 0.1 + 0.5 · 0.3) / 2
        assert!((visible.mean().expect("measured") - 0.125).abs() < 1e-6);
        // A pixel without a flow weight does not count.
        let unmeasured = crate::track::flow::FlowTargets { target_px: vec![[0.0, 0.0]; 2], weight: vec![[0.0; 2]; 2] };
        visible.add(None, &[0.0, 0.0], &unmeasured, &grid);
        assert!((visible.mean().expect("measured") - 0.125).abs() < 1e-6);
        // A better-seen source does not hide the occluded one.
        visible.add(None, &[0.9, 0.9], &targets, &grid);
        assert!((visible.mean().expect("measured") - 0.125).abs() < 1e-6);
    }
}
