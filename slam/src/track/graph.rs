//! The keyframe graph of the bundle-adjustment tracker: keyframes with poses and inverse
//! depths, the edges between them with their flow targets, and the sliding window.
//!
//! Only keyframes inside the window are dense (their image pyramids are kept for new flow
//! measurements). A keyframe that leaves the window drops its pyramid and keeps its pose, its
//! grid inverse depth and prior, and its temporal edges in compact form for global BA, so the
//! memory per retired keyframe is a few tens of kilobytes.

use nalgebra::Isometry3;

use super::dba::{BaEdge, DepthPrior, PoseFactor};
use super::flow::{FlowImage, FlowTargets};
use crate::features::FeatureMap;
use crate::image::ImageF32;

/// One keyframe.
pub struct KeyframeNode {
    /// Index of the frame (0-based, in arrival order) this keyframe was made from.
    pub frame_index: usize,
    /// The frame's timestamp, seconds.
    pub timestamp_s: f64,
    /// Current estimate of the pose.
    pub camera_from_world: Isometry3<f64>,
    /// Inverse depth of every grid pixel (1/m; arbitrary scale in monocular mode).
    pub inverse_depth: Vec<f32>,
    /// The sensor (or network) depth prior, when there is one.
    pub depth_prior: Option<DepthPrior>,
    /// The image pyramid, while the keyframe is in the window.
    pub image: Option<FlowImage>,
    /// Made because the frame limit was reached rather than by motion; never removed as redundant.
    pub forced: bool,
    /// L2-normalised features at the grid resolution, when a feature extractor runs (for the
    /// depth-consistency mask and the tracking adapter's feature consistency); dropped with the image.
    pub features: Option<FeatureMap>,
    /// The extractor's own (patch-resolution) features, MUNet's input; dropped with the image.
    pub patch_features: Option<FeatureMap>,
    /// BA confidence `w` of every grid pixel from `u_track` (multiplies the flow weights of the
    /// keyframe's outgoing edges); kept after the window for global BA.
    pub confidence: Option<Vec<f32>>,
    /// The latest `u_track` at patch resolution; dropped with the image.
    pub u_track: Option<ImageF32>,
}

/// An edge whose targets are kept for global BA after one of its keyframes left the window.
/// Targets are stored as fixed point (1/64 grid px) and weights as bytes relative to the edge's
/// largest weight: 6 bytes per pixel. The scale matters: BA weights carry the flow weight scale
/// (0.001), which a byte of absolute weight would round to zero, leaving global BA without its
/// long-range factors.
pub struct RetiredEdge {
    source: usize,
    target: usize,
    target_px: Vec<[i16; 2]>,
    weight: Vec<[u8; 2]>,
    /// The weight a byte of 255 stands for.
    weight_scale: f32,
}

const FIXED_POINT: f32 = 64.0;

impl RetiredEdge {
    fn compress(edge: &BaEdge) -> Self {
        let target_px = edge
            .target_px
            .iter()
            .zip(&edge.weight)
            .map(|(t, w)| {
                if t[0].is_finite() && t[1].is_finite() && (w[0] > 0.0 || w[1] > 0.0) {
                    [quantise(t[0]), quantise(t[1])]
                } else {
                    [i16::MIN, i16::MIN]
                }
            })
            .collect();
        let largest = edge.weight.iter().flatten().copied().filter(|w| w.is_finite()).fold(0.0f32, f32::max);
        let weight_scale = if largest > 0.0 { largest } else { 1.0 };
        let weight = edge.weight.iter().map(|w| [to_byte(w[0] / weight_scale), to_byte(w[1] / weight_scale)]).collect();
        Self { source: edge.source, target: edge.target, target_px, weight, weight_scale }
    }

    fn expand(&self) -> BaEdge {
        let target_px = self
            .target_px
            .iter()
            .map(|t| {
                if t[0] == i16::MIN {
                    [f32::NAN; 2]
                } else {
                    [f32::from(t[0]) / FIXED_POINT, f32::from(t[1]) / FIXED_POINT]
                }
            })
            .collect();
        let scale = self.weight_scale / 255.0;
        let weight = self.weight.iter().map(|w| [f32::from(w[0]) * scale, f32::from(w[1]) * scale]).collect();
        BaEdge { source: self.source, target: self.target, target_px, weight }
    }
}

fn quantise(value: f32) -> i16 {
    (value * FIXED_POINT).round().clamp(f32::from(i16::MIN + 1), f32::from(i16::MAX)) as i16
}

fn to_byte(weight: f32) -> u8 {
    (weight.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// An active edge and the prediction its targets were measured from.
pub struct ActiveEdge {
    /// Keyframe indices and targets, in BA form.
    pub edge: BaEdge,
    /// The reprojection the flow was measured from, to decide when to measure again.
    pub measured_from: Vec<[f32; 2]>,
}

/// Keyframes, edges and the window.
#[derive(Default)]
pub struct FrameGraph {
    /// Every keyframe ever made, oldest first (indices are stable).
    pub keyframes: Vec<KeyframeNode>,
    /// Edges between keyframes of the window.
    pub active: Vec<ActiveEdge>,
    /// Temporal edges kept for global BA.
    pub retired: Vec<RetiredEdge>,
    /// Measured keyframe-to-keyframe motions (the dense aligner's), by keyframe index, kept as
    /// long as both keyframes keep their BA data.
    pub pose_factors: Vec<PoseFactor>,
    /// Index of the oldest keyframe in the window.
    pub window_start: usize,
    /// Keyframes before this one keep only their pose and timestamp (their depths, priors and
    /// edges were dropped by [`Self::forget_before`]); global BA starts here.
    pub history_start: usize,
}

impl FrameGraph {
    /// Number of keyframes.
    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    /// True before the first keyframe.
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// True when an edge `source → target` exists in the window.
    pub fn has_edge(&self, source: usize, target: usize) -> bool {
        self.active.iter().any(|e| e.edge.source == source && e.edge.target == target)
    }

    /// Adds an edge with measured targets.
    pub fn add_edge(&mut self, source: usize, target: usize, targets: FlowTargets, measured_from: Vec<[f32; 2]>) {
        self.active.push(ActiveEdge {
            edge: BaEdge { source, target, target_px: targets.target_px, weight: targets.weight },
            measured_from,
        });
    }

    /// Removes the newest keyframe and its edges (a redundant candidate).
    pub fn pop_keyframe(&mut self) -> Option<KeyframeNode> {
        let last = self.keyframes.len().checked_sub(1)?;
        self.active.retain(|e| e.edge.source != last && e.edge.target != last);
        self.pose_factors.retain(|f| f.source != last && f.target != last);
        self.keyframes.pop()
    }

    /// Slides the window so it holds at most `window` keyframes and at most `max_edges` edges:
    /// keyframes that leave drop their pyramids; their temporal edges (|i − j| ≤ `keep_radius`)
    /// are kept compactly for global BA, other edges are dropped; when there are still too many
    /// edges the oldest go first.
    pub fn slide(&mut self, window: usize, max_edges: usize, keep_radius: usize) {
        let new_start = self.keyframes.len().saturating_sub(window);
        if new_start > self.window_start {
            for keyframe in &mut self.keyframes[self.window_start..new_start] {
                keyframe.image = None;
                keyframe.features = None;
                keyframe.patch_features = None;
                keyframe.u_track = None;
            }
            self.window_start = new_start;
        }
        let start = self.window_start;
        let mut kept = Vec::with_capacity(self.active.len());
        for edge in self.active.drain(..) {
            let (i, j) = (edge.edge.source, edge.edge.target);
            if i >= start && j >= start {
                kept.push(edge);
            } else if i.abs_diff(j) <= keep_radius {
                self.retired.push(RetiredEdge::compress(&edge.edge));
            }
        }
        // Oldest first: the edges among the newest keyframes matter most to the next BA.
        kept.sort_by_key(|e| std::cmp::Reverse(e.edge.source.min(e.edge.target)));
        while kept.len() > max_edges {
            if let Some(edge) = kept.pop() {
                let (i, j) = (edge.edge.source, edge.edge.target);
                if i.abs_diff(j) <= keep_radius {
                    self.retired.push(RetiredEdge::compress(&edge.edge));
                }
            }
        }
        self.active = kept;
    }

    /// Drops the BA data of keyframes before `keyframe` (inverse depth, prior, confidence) and
    /// every retired edge touching them: they keep their pose (for the trajectory) and nothing
    /// else, so a long session's memory stops growing with its length.
    pub fn forget_before(&mut self, keyframe: usize) {
        let keyframe = keyframe.min(self.window_start);
        if keyframe <= self.history_start {
            return;
        }
        for node in &mut self.keyframes[self.history_start..keyframe] {
            node.inverse_depth = Vec::new();
            node.depth_prior = None;
            node.confidence = None;
        }
        self.retired.retain(|e| e.source >= keyframe && e.target >= keyframe);
        self.retired.shrink_to_fit();
        self.pose_factors.retain(|f| f.source >= keyframe && f.target >= keyframe);
        self.history_start = keyframe;
    }

    /// Every edge, active and retired, for global BA.
    pub fn all_edges(&self) -> Vec<BaEdge> {
        self.active.iter().map(|e| e.edge.clone()).chain(self.retired.iter().map(RetiredEdge::expand)).collect()
    }

    /// Approximate heap bytes held (for memory reports).
    pub fn heap_bytes(&self) -> usize {
        let per_keyframe: usize = self
            .keyframes
            .iter()
            .map(|k| {
                k.inverse_depth.len() * 4
                    + k.depth_prior.as_ref().map_or(0, |p| p.inverse_depth.len() * 8)
                    + k.image.as_ref().map_or(0, FlowImage::heap_bytes)
                    + [&k.features, &k.patch_features]
                        .iter()
                        .filter_map(|f| f.as_ref())
                        .map(|f| f.data.len() * 4)
                        .sum::<usize>()
            })
            .sum();
        let active: usize = self.active.iter().map(|e| e.edge.target_px.len() * 24).sum();
        let retired: usize = self.retired.iter().map(|e| e.target_px.len() * 6).sum();
        let factors = self.pose_factors.len() * std::mem::size_of::<PoseFactor>();
        per_keyframe + active + retired + factors
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retired_edges_round_trip_to_a_64th_of_a_pixel() {
        let edge = BaEdge {
            source: 3,
            target: 4,
            target_px: vec![[1.23, 45.678], [f32::NAN, 2.0], [-3.5, 63.9]],
            weight: vec![[1.0, 0.5], [1.0, 1.0], [0.0, 0.0]],
        };
        let back = RetiredEdge::compress(&edge).expand();
        assert_eq!((back.source, back.target), (3, 4));
        assert!((back.target_px[0][0] - 1.23).abs() <= 0.5 / FIXED_POINT);
        assert!((back.target_px[0][1] - 45.678).abs() <= 0.5 / FIXED_POINT);
        assert!(back.target_px[1][0].is_nan() && back.target_px[2][0].is_nan());
        assert!((back.weight[0][1] - 0.5).abs() < 1.0 / 255.0);
    }

    #[test]
    fn retired_edges_keep_the_scale_of_ba_weights() {
        // BA weights are confidences times the flow weight scale (0.001).
        let edge = BaEdge {
            source: 0,
            target: 1,
            target_px: vec![[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]],
            weight: vec![[0.001, 0.001], [0.0005, 0.00025], [0.0, 0.0]],
        };
        let back = RetiredEdge::compress(&edge).expand();
        for (kept, original) in back.weight.iter().flatten().zip(edge.weight.iter().flatten()) {
            assert!((kept - original).abs() <= 0.001 / 255.0, "{kept} vs {original}");
        }
        assert!(back.weight[1][1] > 0.0, "small weights stay non-zero");
    }
}
