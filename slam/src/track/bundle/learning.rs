//! The tracker's side of the dual uncertainty: keyframe and current-frame features, the online
//! training of MUNet and the TUA on the window, and the BA confidences they give.

use std::ops::Range;

use nalgebra::Isometry3;

use super::BundleTracker;
use crate::EngineError;
use crate::features::{FeatureExtractor, FeatureMap};
use crate::geom::PinholeCamera;
use crate::image::RgbImage;
use crate::track::input::PreparedFrame;
use crate::track::uncertainty::TrackUncertainty;
use crate::track::uncertainty::has_features;
use crate::uncertainty::tua::TuaInputs;

/// The current frame's features and BA confidence (both ends weighted). Only the extractor's
/// map: the grid-resolution one is made when the frame becomes a keyframe candidate.
pub(super) struct CurrentFrame {
    pub(super) patch_features: Option<FeatureMap>,
    pub(super) confidence: Option<Vec<f32>>,
}

impl BundleTracker {
    /// A keyframe's features, at the grid and at the extractor's resolution, when an extractor
    /// is set.
    pub(super) fn extract_features(
        &mut self,
        prepared: &PreparedFrame,
    ) -> Result<(Option<FeatureMap>, Option<FeatureMap>), EngineError> {
        let Some(patch) = self.extract_patch_features(prepared)? else { return Ok((None, None)) };
        Ok((Some(self.grid_features(&patch)), Some(patch)))
    }

    /// The extractor's feature map of a frame, when an extractor is set.
    fn extract_patch_features(&mut self, prepared: &PreparedFrame) -> Result<Option<FeatureMap>, EngineError> {
        let (Some(extractor), Some(color)) = (&mut self.extractor, &prepared.color) else { return Ok(None) };
        Ok(Some(extractor.extract(color)?))
    }

    /// A feature map resized to the BA grid (what MFC compares).
    pub(super) fn grid_features(&self, patch: &FeatureMap) -> FeatureMap {
        patch.resized(self.grid.width as usize, self.grid.height as usize)
    }

    /// Whether the current frame's own uncertainty is needed: when edges are weighted at both
    /// ends ([`TrackUncertaintyConfig::target_confidence`]) or occlusions are detected
    /// ([`TrackUncertaintyConfig::occluded_below`]).
    ///
    /// [`TrackUncertaintyConfig::target_confidence`]: crate::track::uncertainty::TrackUncertaintyConfig::target_confidence
    /// [`TrackUncertaintyConfig::occluded_below`]: crate::track::uncertainty::TrackUncertaintyConfig::occluded_below
    pub(super) fn wants_frame_uncertainty(&self) -> bool {
        self.uncertainty.as_ref().is_some_and(|u| u.config().target_confidence || u.config().occluded_below.is_some())
    }

    /// One training call of the uncertainty networks on the window's edges from its newest
    /// keyframes, then fresh `u_track` and confidences for those keyframes. A failure is logged
    /// and leaves the previous confidences: uncertainty must never stop tracking.
    pub(super) fn train_uncertainty(&mut self) {
        let Some(uncertainty) = &mut self.uncertainty else { return };
        let start = self.graph.window_start;
        let newest = self.graph.len();
        let first_source = newest.saturating_sub(uncertainty.config().train_sources).max(start);
        let keyframes = &self.graph.keyframes;
        // Local numbering over the window keyframes that have features.
        let members: Vec<usize> = (start..newest).filter(|&k| has_features(&keyframes[k])).collect();
        let local = |k: usize| members.binary_search(&k).ok();
        let edges: Vec<(usize, usize)> = self
            .graph
            .active
            .iter()
            .filter(|e| e.edge.source >= first_source)
            .filter_map(|e| Some((local(e.edge.source)?, local(e.edge.target)?)))
            .collect();
        if !edges.is_empty() {
            let poses: Vec<Isometry3<f64>> = members.iter().map(|&k| keyframes[k].camera_from_world).collect();
            let depths: Vec<Vec<f32>> = members.iter().map(|&k| keyframes[k].inverse_depth.clone()).collect();
            let patch: Vec<&FeatureMap> =
                members.iter().filter_map(|&k| keyframes[k].patch_features.as_ref()).collect();
            let grid: Vec<&FeatureMap> = members.iter().filter_map(|&k| keyframes[k].features.as_ref()).collect();
            let inputs = TuaInputs {
                grid_camera: &self.grid,
                camera_from_world: &poses,
                inverse_depth: &depths,
                patch_features: &patch,
                grid_features: &grid,
                edges: &edges,
            };
            match uncertainty.train(&inputs) {
                Ok(report) => tracing::debug!(
                    loss = report.tua.loss,
                    bootstrap = report.bootstrap_loss,
                    sources = report.tua.sources,
                    "uncertainty training step"
                ),
                Err(error) => tracing::warn!(%error, "uncertainty training failed; keeping the previous confidences"),
            }
        }
        self.refresh_confidences(first_source..newest);
    }

    /// Recomputes `u_track` and the BA confidence of the keyframes in `range` (those with
    /// features) with the current networks, each keyframe on its own thread's share. After a
    /// training call that is its newest sources. A keyframe's confidence is otherwise frozen once
    /// it leaves the newest training sources, at whatever the networks knew then: the first
    /// keyframes of a session were weighted by networks that had seen one or two windows. The
    /// final optimisation refreshes them all, so every keyframe is weighted by the best estimate
    /// of what moves.
    pub(super) fn refresh_confidences(&mut self, range: Range<usize>) {
        let Some(uncertainty) = &self.uncertainty else { return };
        let grid = &self.grid;
        crate::parallel::map_ordered_mut(&mut self.graph.keyframes[range], |keyframe| {
            let Some(patch) = &keyframe.patch_features else { return };
            match uncertainty.u_track_and_confidence(patch, grid) {
                Ok((u, w)) => {
                    keyframe.u_track = Some(u);
                    keyframe.confidence = Some(w);
                }
                Err(error) => tracing::warn!(%error, "u_track failed"),
            }
        });
    }
}

/// The current frame's features and BA confidence from its processing-size colour: the
/// extractor's map (kept for the keyframe the frame may become) and the networks' confidence,
/// or `external` where a research override gives one. A confidence that fails to compute
/// leaves the frame unweighted. Free of the tracker so that it can run beside the rest of the
/// frame's preparation.
pub(super) fn frame_uncertainty(
    extractor: &mut Option<Box<dyn FeatureExtractor>>,
    uncertainty: Option<&TrackUncertainty>,
    grid: &PinholeCamera,
    color: Option<&RgbImage>,
    external: Option<Vec<f32>>,
) -> Result<CurrentFrame, EngineError> {
    let patch_features = match (extractor, color) {
        (Some(extractor), Some(color)) => Some(extractor.extract(color)?),
        _ => None,
    };
    let confidence = match (external, uncertainty, &patch_features) {
        (Some(external), _, _) => Some(external),
        (None, Some(uncertainty), Some(patch)) => match uncertainty.u_track_and_confidence(patch, grid) {
            Ok((_, w)) => Some(w),
            Err(error) => {
                tracing::warn!(%error, "u_track of the current frame failed; its pixels stay unweighted");
                None
            }
        },
        _ => None,
    };
    Ok(CurrentFrame { patch_features, confidence })
}
