//! The keyframe graph's optimisation: adding a keyframe candidate (initial depth, consistency
//! mask, edges), local BA over the window with flow re-measured between halves, periodic
//! global BA and the final sweep.

use nalgebra::Isometry3;

use super::BundleTracker;
use super::depth::{grid_inverse_depth, median_positive, warp_inverse_depth};
use super::weights::reweight_edges;
use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::se3::renormalized;
use crate::image::ImageF32;
use crate::track::consistency::{PriorView, consistency_mask};
use crate::track::dba::{self, BaConfig, BaProblem, DepthPrior};
use crate::track::flow::FlowImage;
use crate::track::graph::KeyframeNode;
use crate::track::input::PreparedFrame;

/// What adding a keyframe candidate did.
pub(super) struct CandidateOutcome {
    /// The keyframe's index, or `None` when it was removed as redundant.
    pub(super) kept: Option<usize>,
    /// The frame's pose after local BA.
    pub(super) camera_from_world: Isometry3<f64>,
    /// Local BA iterations run.
    pub(super) iterations: u32,
    /// The candidate's newest `u_track`, when the uncertainty trained on it.
    pub(super) u_track: Option<ImageF32>,
}

impl BundleTracker {
    /// Adds a keyframe candidate, connects it, runs local BA and removes it again if it is
    /// redundant. `patch_features` are the frame's extractor features when they were already
    /// extracted (`Some(None)`: no extractor).
    pub(super) fn add_keyframe(
        &mut self,
        timestamp_s: f64,
        prepared: &PreparedFrame,
        image: FlowImage,
        camera_from_world: Isometry3<f64>,
        forced: bool,
        patch_features: Option<Option<FeatureMap>>,
        factor: Option<dba::PoseFactor>,
    ) -> Result<CandidateOutcome, EngineError> {
        let previous = self.graph.len() - 1;
        // The current frame's extractor map when the occlusion test already made it.
        let (features, patch_features) = match patch_features {
            Some(patch) => (patch.as_ref().map(|p| self.grid_features(p)), patch),
            None => self.extract_features(prepared)?,
        };
        let (inverse_depth, depth_prior) =
            self.initial_depth(prepared, self.graph.keyframes.last(), &camera_from_world);
        let index = self.graph.len();
        self.graph.keyframes.push(KeyframeNode {
            frame_index: self.frames.len(),
            timestamp_s,
            camera_from_world,
            inverse_depth,
            depth_prior,
            image: Some(image),
            forced,
            features,
            patch_features,
            confidence: None,
            u_track: None,
        });
        self.graph.pose_factors.extend(factor.filter(|f| f.target == index && f.source < index));
        self.mask_prior(index);
        self.connect(index);
        let mut iterations = self.local_ba(self.config.local_iterations.0)?;
        let age = self.frames.len() - self.graph.keyframes[previous].frame_index;
        let old = self.config.max_keyframe_age > 0 && age >= self.config.max_keyframe_age;
        if !forced || (self.config.redundant_forced && !old) {
            let prev = &self.graph.keyframes[previous];
            let new = &self.graph.keyframes[index];
            let flow = dba::mean_flow(&self.grid, &prev.camera_from_world, &new.camera_from_world, &prev.inverse_depth)
                .unwrap_or(f64::INFINITY);
            if flow < self.config.redundant_flow_px {
                let removed = self.graph.pop_keyframe();
                let u_track = removed.as_ref().and_then(|k| k.u_track.clone());
                let refined = removed.map_or(camera_from_world, |k| k.camera_from_world);
                return Ok(CandidateOutcome { kept: None, camera_from_world: refined, iterations, u_track });
            }
        }
        iterations += self.local_ba(self.config.local_iterations.1)?;
        self.graph.slide(self.config.window, self.config.max_edges, self.config.edge_radius);
        if self.config.history_keyframes > 0 {
            self.graph.forget_before(self.graph.len().saturating_sub(self.config.history_keyframes));
        }
        self.keyframes_since_global += 1;
        if self.config.global_every > 0 && self.keyframes_since_global >= self.config.global_every {
            self.keyframes_since_global = 0;
            iterations += self.global_ba(self.config.global_iterations, true)?;
        }
        let keyframe = &self.graph.keyframes[index];
        Ok(CandidateOutcome {
            kept: Some(index),
            camera_from_world: keyframe.camera_from_world,
            iterations,
            u_track: keyframe.u_track.clone(),
        })
    }

    /// Grid inverse depth and prior of a new keyframe at `camera_from_world`: from depth where
    /// measured (RGB-D); elsewhere (monocular, or holes) the reference keyframe's inverse depth
    /// moved into the new view, and where that sees nothing, its median.
    pub(super) fn initial_depth(
        &self,
        prepared: &PreparedFrame,
        reference: Option<&KeyframeNode>,
        camera_from_world: &Isometry3<f64>,
    ) -> (Vec<f32>, Option<DepthPrior>) {
        let (gw, gh) = (self.grid.width as usize, self.grid.height as usize);
        let fallback = reference.and_then(|k| median_positive(&k.inverse_depth)).unwrap_or(1.0);
        let warped = reference
            .map(|k| warp_inverse_depth(&self.grid, &k.camera_from_world, &k.inverse_depth, camera_from_world));
        let guess = |i: usize, fill: f32| warped.as_ref().map_or(fill, |w| if w[i] > 0.0 { w[i] } else { fill });
        let Some(depth) = &prepared.depth else {
            return ((0..gw * gh).map(|i| guess(i, fallback)).collect(), None);
        };
        let prior = grid_inverse_depth(depth, gw, gh, self.config.max_depth_m);
        let fill = median_positive(&prior).unwrap_or(fallback);
        let inverse_depth = prior.iter().enumerate().map(|(i, &d)| if d > 0.0 { d } else { guess(i, fill) }).collect();
        let weight = prior.iter().map(|&d| if d > 0.0 { 1.0 } else { 0.0 }).collect();
        (inverse_depth, Some(DepthPrior { inverse_depth: prior, weight }))
    }

    /// Applies the depth-consistency mask `M_i` to a new keyframe's prior, against the newest
    /// earlier keyframes that have one.
    pub(super) fn mask_prior(&mut self, index: usize) {
        let Some(config) = self.config.consistency else { return };
        let Some(prior) = &self.graph.keyframes[index].depth_prior else { return };
        fn view(k: &KeyframeNode, use_features: bool) -> Option<PriorView<'_>> {
            k.depth_prior.as_ref().map(|p| PriorView {
                camera_from_world: &k.camera_from_world,
                prior_inverse_depth: &p.inverse_depth,
                features: k.features.as_ref().filter(|_| use_features),
            })
        }
        let neighbours: Vec<PriorView<'_>> = self.graph.keyframes[..index]
            .iter()
            .rev()
            .filter_map(|k| view(k, config.use_features))
            .take(config.neighbours)
            .collect();
        if neighbours.is_empty() {
            return;
        }
        let keyframe = &self.graph.keyframes[index];
        let own = PriorView {
            camera_from_world: &keyframe.camera_from_world,
            prior_inverse_depth: &prior.inverse_depth,
            features: keyframe.features.as_ref().filter(|_| config.use_features),
        };
        let (keep, stats) = consistency_mask(&self.grid, &own, &neighbours, &config);
        tracing::debug!(keyframe = index, dropped = stats.dropped, of = stats.prior_pixels, "depth-consistency mask");
        if let Some(prior) = &mut self.graph.keyframes[index].depth_prior {
            prior.weight.iter_mut().zip(keep).filter(|(_, k)| !k).for_each(|(w, _)| *w = 0.0);
        }
    }

    /// Edges of a new keyframe: to its `edge_radius` predecessors, and to other window
    /// keyframes it sees with little flow, both directions, measured by the update operator.
    pub(super) fn connect(&mut self, new: usize) {
        let start = self.graph.window_start;
        let mut partners: Vec<(f64, usize)> = Vec::new();
        for k in start..new {
            if self.graph.keyframes[k].image.is_none() {
                continue;
            }
            if new - k <= self.config.edge_radius {
                partners.push((0.0, k));
                continue;
            }
            let (a, b) = (&self.graph.keyframes[new], &self.graph.keyframes[k]);
            if let Some(flow) = dba::mean_flow(&self.grid, &a.camera_from_world, &b.camera_from_world, &a.inverse_depth)
                && flow < self.config.proximity_flow_px
            {
                partners.push((flow, k));
            }
        }
        partners.sort_by(|a, b| a.0.total_cmp(&b.0));
        let budget = self.config.max_edges / 3;
        for (_, k) in partners.into_iter().take(budget.max(2)) {
            for (source, target) in [(new, k), (k, new)] {
                if !self.graph.has_edge(source, target) {
                    let (initial, targets) = self.measure(source, target);
                    self.graph.add_edge(source, target, targets, initial);
                }
            }
        }
    }

    /// Flow targets of `source → target` from the current estimate.
    pub(super) fn measure(&mut self, source: usize, target: usize) -> (Vec<[f32; 2]>, crate::track::flow::FlowTargets) {
        let (s, t) = (&self.graph.keyframes[source], &self.graph.keyframes[target]);
        let initial = dba::reproject(&self.grid, &s.camera_from_world, &t.camera_from_world, &s.inverse_depth);
        let mut targets = match (&s.image, &t.image) {
            (Some(si), Some(ti)) => self.operator.update(si, ti, self.grid.width, self.grid.height, &initial),
            _ => crate::track::flow::FlowTargets { target_px: initial.clone(), weight: vec![[0.0; 2]; initial.len()] },
        };
        let scale = self.config.flow_weight_scale;
        for w in &mut targets.weight {
            *w = [w[0] * scale, w[1] * scale];
        }
        (initial, targets)
    }

    /// Re-measures edges whose prediction moved by more than `refresh_px` on average.
    pub(super) fn refresh_edges(&mut self) {
        // The staleness test reprojects every edge: in parallel, as the edges are independent.
        let (graph, grid, refresh_px) = (&self.graph, &self.grid, self.config.refresh_px);
        let stale = crate::parallel::map_ordered(&graph.active, |active| {
            let (s, t) = (&graph.keyframes[active.edge.source], &graph.keyframes[active.edge.target]);
            let now = dba::reproject(grid, &s.camera_from_world, &t.camera_from_world, &s.inverse_depth);
            let (sum, count) = now.iter().zip(&active.measured_from).fold((0.0f32, 0usize), |(sum, n), (a, b)| {
                let d = (a[0] - b[0]).hypot(a[1] - b[1]);
                if d.is_finite() { (sum + d, n + 1) } else { (sum, n) }
            });
            count > 0 && sum / count as f32 > refresh_px
        });
        for (e, stale) in stale.into_iter().enumerate() {
            if stale {
                let (source, target) = (self.graph.active[e].edge.source, self.graph.active[e].edge.target);
                let (initial, targets) = self.measure(source, target);
                let active = &mut self.graph.active[e];
                active.edge.target_px = targets.target_px;
                active.edge.weight = targets.weight;
                active.measured_from = initial;
            }
        }
    }

    /// Dense BA over the window; the oldest window keyframe holds the gauge.
    pub(super) fn local_ba(&mut self, iterations: u32) -> Result<u32, EngineError> {
        if iterations == 0 {
            return Ok(0);
        }
        let start = self.graph.window_start;
        let mut done = 0;
        // One uncertainty training step per BA call, on the estimate the call starts from.
        self.train_uncertainty();
        // Flow is re-measured between halves, as DROID re-runs its update operator between BA calls.
        for chunk in [iterations.div_ceil(2), iterations / 2] {
            if chunk == 0 {
                continue;
            }
            self.refresh_edges();
            done += self.solve_range(start, chunk, true, false)?;
        }
        Ok(done)
    }

    /// Periodic global BA: the newest [`BundleConfig::global_window`] keyframes with every kept
    /// edge between them.
    ///
    /// [`BundleConfig::global_window`]: super::BundleConfig::global_window
    pub(super) fn global_ba(&mut self, iterations: u32, with_prior: bool) -> Result<u32, EngineError> {
        if iterations == 0 || self.graph.len() < 2 {
            return Ok(0);
        }
        let span = self.global_span();
        let start = self.graph.len().saturating_sub(span).max(self.graph.history_start);
        self.solve_range(start, iterations, with_prior, true)
    }

    /// Final global BA: spans of [`BundleConfig::global_window`] keyframes, oldest first, each
    /// overlapping the previous by half and anchored on its refined keyframes.
    ///
    /// [`BundleConfig::global_window`]: super::BundleConfig::global_window
    pub(super) fn sweep_ba(&mut self, iterations: u32, with_prior: bool) -> Result<u32, EngineError> {
        let count = self.graph.len();
        if iterations == 0 || count < 2 {
            return Ok(0);
        }
        let span = self.global_span();
        let mut done = 0;
        let mut start = self.graph.history_start;
        loop {
            let end = (start + span).min(count);
            // Two anchors fix a monocular span's scale to its already-refined predecessor's.
            let fixed = if self.monocular { 2 } else { 1 };
            done += self.solve_slice(start, end, fixed, iterations, with_prior, true)?;
            if end == count {
                return Ok(done);
            }
            start += (span / 2).max(1);
        }
    }

    pub(super) fn global_span(&self) -> usize {
        if self.config.global_window == 0 { usize::MAX } else { self.config.global_window.max(2) }
    }

    pub(super) fn solve_range(
        &mut self,
        start: usize,
        iterations: u32,
        with_prior: bool,
        all_edges: bool,
    ) -> Result<u32, EngineError> {
        // Monocular BA has a scale gauge too: hold two poses until the window slides.
        let fixed = if self.monocular && start == 0 { 2 } else { 1 };
        self.solve_slice(start, self.graph.len(), fixed, iterations, with_prior, all_edges)
    }

    /// Dense BA over keyframes `start..end` and the edges between them; the first `fixed` of
    /// them hold the gauge.
    pub(super) fn solve_slice(
        &mut self,
        start: usize,
        end: usize,
        fixed: usize,
        iterations: u32,
        with_prior: bool,
        all_edges: bool,
    ) -> Result<u32, EngineError> {
        let keyframes = &self.graph.keyframes[start..end];
        if keyframes.len() < 2 {
            return Ok(0);
        }
        let mut poses: Vec<Isometry3<f64>> = keyframes.iter().map(|k| k.camera_from_world).collect();
        let mut depths: Vec<Vec<f32>> = keyframes.iter().map(|k| k.inverse_depth.clone()).collect();
        let priors: Vec<Option<DepthPrior>> = if with_prior {
            keyframes.iter().map(|k| k.depth_prior.clone()).collect()
        } else {
            vec![None; keyframes.len()]
        };
        let source_edges =
            if all_edges { self.graph.all_edges() } else { self.graph.active.iter().map(|e| e.edge.clone()).collect() };
        let edges: Vec<dba::BaEdge> = source_edges
            .into_iter()
            .filter(|e| (start..end).contains(&e.source) && (start..end).contains(&e.target))
            .map(|mut e| {
                e.source -= start;
                e.target -= start;
                e
            })
            .collect();
        let mut edges = reweight_edges(&self.grid, &edges, &poses, &depths, self.config.huber_px, self.tukey_sigmas());
        let both_ends = self.uncertainty.as_ref().is_some_and(|u| u.config().target_confidence_in_ba);
        for edge in &mut edges {
            let own = self.own_confidence(start + edge.source);
            let target = if both_ends { self.own_confidence(start + edge.target) } else { None };
            self.apply_confidence(own.as_deref(), target.as_deref(), &edge.target_px, &mut edge.weight);
        }
        if edges.is_empty() {
            return Ok(0);
        }
        let factors: Vec<dba::PoseFactor> = self
            .graph
            .pose_factors
            .iter()
            .filter(|f| (start..end).contains(&f.source) && (start..end).contains(&f.target))
            .map(|f| dba::PoseFactor { source: f.source - start, target: f.target - start, ..f.clone() })
            .collect();
        let config = BaConfig {
            iterations,
            min_depth_m: if self.monocular { None } else { self.config.ba.min_depth_m },
            ..self.config.ba.clone()
        };
        let fixed = fixed.clamp(1, poses.len() - 1);
        let mut problem = BaProblem {
            camera: self.grid,
            camera_from_world: &mut poses,
            inverse_depth: &mut depths,
            depth_prior: &priors,
            edges: &edges,
            pose_factors: &factors,
            fixed_poses: fixed,
        };
        // The estimate is written back only after a successful solve, so a failure leaves the
        // graph as it was and tracking goes on.
        let report = match dba::solve(&mut problem, &config) {
            Ok(report) => report,
            Err(error) => {
                tracing::warn!(%error, start, "bundle adjustment failed; keeping the current estimate");
                return Ok(0);
            }
        };
        for ((keyframe, pose), depth) in self.graph.keyframes[start..end].iter_mut().zip(poses).zip(depths) {
            keyframe.camera_from_world = renormalized(pose);
            keyframe.inverse_depth = depth;
        }
        // Every keyframe of the slice was written back (the held ones renormalised, which may
        // move their last bits): the frames after the keyframe before the slice follow them.
        let first = start.checked_sub(1).map_or(0, |before| self.graph.keyframes[before].frame_index + 1);
        self.poses_moved_from(first);
        Ok(report.iterations)
    }
}
