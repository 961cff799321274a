//! How much each flow target counts in BA: the learned confidence per source pixel (rescaled to
//! a unit mean per edge), and the robust reweighting of every edge against the current
//! reprojection (Huber, then Tukey's biweight at a multiple of the robust spread).

use std::borrow::Cow;

use nalgebra::Isometry3;

use super::BundleTracker;
use crate::geom::PinholeCamera;
use crate::track::dba;

/// The smallest mean confidence an edge is rescaled from (see `apply_confidence`): the code
/// rule's floor is 0.01, so a view whose every pixel is at the floor keeps uniform weights.
pub(super) const MIN_MEAN_CONFIDENCE: f32 = 0.01;

impl BundleTracker {
    /// Multiplies an outgoing edge's weights of keyframe `source` by its BA confidence,
    /// rescaled so that its mean over the edge's measured pixels is 1 (at most
    /// ×1/[`MIN_MEAN_CONFIDENCE`]): the confidence says which pixels to trust, not how much the
    /// whole edge counts. Without the rescaling a view mostly covered by a moving object shrinks
    /// the whole system until the solver's fixed damping freezes the pose; a cap of ×10 did
    /// exactly that when a person filled 96 % of the view (dynamic_crowd: 300 mm → 7.9 mm ATE
    /// with ×100).
    ///
    /// With a `target` confidence (both ends weighted) each pixel's confidence is the product
    /// of its own and the target's, sampled bilinearly where the pixel's flow target lies.
    pub(super) fn apply_confidence(
        &self,
        own: Option<&[f32]>,
        target: Option<&[f32]>,
        target_px: &[[f32; 2]],
        weight: &mut [[f32; 2]],
    ) {
        let (width, height) = (self.grid.width as usize, self.grid.height as usize);
        let confidence: Cow<'_, [f32]> = match (own, target) {
            (None, None) => return,
            (Some(own), None) => Cow::Borrowed(own),
            (own, Some(target)) => target_px
                .iter()
                .enumerate()
                .map(|(i, p)| own.map_or(1.0, |c| c[i]) * sample_grid(target, width, height, p[0], p[1]))
                .collect(),
        };
        let (sum, count) = weight
            .iter()
            .zip(confidence.iter())
            .filter(|(w, _)| w[0] > 0.0 || w[1] > 0.0)
            .fold((0.0f32, 0usize), |(s, n), (_, c)| (s + c, n + 1));
        if count == 0 {
            return;
        }
        let scale = 1.0 / (sum / count as f32).max(MIN_MEAN_CONFIDENCE);
        for (w, c) in weight.iter_mut().zip(confidence.iter()) {
            let c = c * scale;
            *w = [w[0] * c, w[1] * c];
        }
    }

    /// The redescending stage's cut-off for this session: RGB-D only. A scale-free monocular
    /// session's reprojections are looser while its scale settles, and the cut-off took its
    /// static unit sequence from under 3 cm to 3.1 cm.
    pub(super) fn tukey_sigmas(&self) -> Option<f32> {
        self.config.tukey_sigmas.filter(|_| !self.monocular)
    }

    /// Keyframe `index`'s BA confidence: the override's for its frame, else the networks'.
    pub(super) fn own_confidence(&self, index: usize) -> Option<Cow<'_, [f32]>> {
        self.uncertainty.as_ref()?;
        let keyframe = self.graph.keyframes.get(index)?;
        if let Some(external) = self.external_confidence(keyframe.frame_index) {
            return Some(Cow::Owned(external));
        }
        keyframe.confidence.as_deref().map(Cow::Borrowed)
    }
}

/// Huber reweighting of flow targets against the current reprojection: a target more than
/// `threshold_px` (grid pixels) from where the estimate puts the pixel keeps weight
/// `threshold / distance`, so the patch aligner's occasional wrong matches (and pixels that
/// straddle depth edges) cannot pull the solution; DROID's learned confidence plays this role.
pub(super) fn huber_reweighted(edge: &dba::BaEdge, predicted: &[[f32; 2]], threshold_px: f32) -> dba::BaEdge {
    let weight = edge
        .weight
        .iter()
        .zip(&edge.target_px)
        .zip(predicted)
        .map(|((w, t), p)| {
            let distance = (t[0] - p[0]).hypot(t[1] - p[1]);
            if distance.is_finite() && distance > threshold_px {
                let scale = threshold_px / distance;
                [w[0] * scale, w[1] * scale]
            } else if distance.is_finite() {
                *w
            } else {
                [0.0, 0.0]
            }
        })
        .collect();
    dba::BaEdge { source: edge.source, target: edge.target, target_px: edge.target_px.clone(), weight }
}

/// Bilinear sample of a `width × height` grid of values at grid pixel `(u, v)` (cell centres at
/// integer coordinates), clamped to the border; 0 for a non-finite position.
pub(super) fn sample_grid(values: &[f32], width: usize, height: usize, u: f32, v: f32) -> f32 {
    if !u.is_finite() || !v.is_finite() || width == 0 || height == 0 {
        return 0.0;
    }
    let u = u.clamp(0.0, (width - 1) as f32);
    let v = v.clamp(0.0, (height - 1) as f32);
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (tx, ty) = (u - x0 as f32, v - y0 as f32);
    let at = |x: usize, y: usize| values[y * width + x];
    (1.0 - ty) * ((1.0 - tx) * at(x0, y0) + tx * at(x1, y0)) + ty * ((1.0 - tx) * at(x0, y1) + tx * at(x1, y1))
}

/// Tukey's biweight `(1 − r²)²` of a distance `r` in units of the cut-off; 0 beyond it and for
/// a non-finite distance.
pub(super) fn biweight(r: f32) -> f32 {
    if r.is_finite() && r < 1.0 { (1.0 - r * r).powi(2) } else { 0.0 }
}

/// Reweights every edge of a problem against the reprojection under the given estimate: Huber
/// at `threshold_px`, then (with `tukey_sigmas`) Tukey's biweight at that many robust standard
/// deviations of the problem's distances.
pub(super) fn reweight_edges(
    camera: &PinholeCamera,
    edges: &[dba::BaEdge],
    poses: &[Isometry3<f64>],
    depths: &[Vec<f32>],
    threshold_px: f32,
    tukey_sigmas: Option<f32>,
) -> Vec<dba::BaEdge> {
    // Edges are independent: each step runs over them in parallel, in edge order.
    let first = crate::parallel::map_ordered(edges, |edge| {
        let predicted = dba::reproject(camera, &poses[edge.source], &poses[edge.target], &depths[edge.source]);
        let reweighted = huber_reweighted(edge, &predicted, threshold_px);
        (predicted, reweighted)
    });
    let (predicted, mut reweighted): (Vec<Vec<[f32; 2]>>, Vec<dba::BaEdge>) = first.into_iter().unzip();
    let Some(sigmas) = tukey_sigmas else { return reweighted };
    let distance = |t: &[f32; 2], p: &[f32; 2]| (t[0] - p[0]).hypot(t[1] - p[1]);
    let pairs: Vec<(&dba::BaEdge, &Vec<[f32; 2]>)> = edges.iter().zip(&predicted).collect();
    let per_edge = crate::parallel::map_ordered(&pairs, |&(edge, p)| {
        edge.target_px
            .iter()
            .zip(p)
            .zip(&edge.weight)
            .filter(|(_, w)| w[0] > 0.0 || w[1] > 0.0)
            .map(|((t, p), _)| distance(t, p))
            .filter(|d| d.is_finite())
            .collect::<Vec<f32>>()
    });
    let mut distances: Vec<f32> = per_edge.concat();
    if distances.is_empty() {
        return reweighted;
    }
    let mid = distances.len() / 2;
    distances.select_nth_unstable_by(mid, f32::total_cmp);
    let sigma = (1.4826 * distances[mid]).max(MIN_ROBUST_SIGMA_PX);
    let cutoff = sigmas * sigma;
    let mut outputs: Vec<(usize, &mut dba::BaEdge)> = reweighted.iter_mut().enumerate().collect();
    crate::parallel::map_ordered_mut(&mut outputs, |(e, out)| {
        for ((t, p), w) in edges[*e].target_px.iter().zip(&predicted[*e]).zip(&mut out.weight) {
            let keep = biweight(distance(t, p) / cutoff);
            *w = [w[0] * keep, w[1] * keep];
        }
    });
    reweighted
}

/// The least robust standard deviation of flow residuals, grid pixels: below it the patch
/// aligner's own noise dominates, and a tighter cut-off would reject static pixels.
pub const MIN_ROBUST_SIGMA_PX: f32 = 0.1;

/// The default of [`BundleConfig::tukey_sigmas`]: Tukey's 95 %-efficiency constant. With
/// uniform weights it took a semi-real 7-Scenes sequence with two walkers from 18.4 to 6.5 cm
/// (the real static one stays 3.1 cm) and dynamic_walk / dynamic_crowd from 13.9 / 5.9 to
/// 11.9 / 6.8 mm (BENCHMARKS.md, session 8).
///
/// [`BundleConfig::tukey_sigmas`]: super::BundleConfig::tukey_sigmas
pub const DEFAULT_TUKEY_SIGMAS: f32 = 4.685;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_samples_are_bilinear_and_clamped() {
        // 3 × 2 grid: value = 10·y + x.
        let values = [0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        assert_eq!(sample_grid(&values, 3, 2, 1.0, 1.0), 11.0);
        assert!((sample_grid(&values, 3, 2, 0.5, 0.5) - 5.5).abs() < 1e-6);
        assert!((sample_grid(&values, 3, 2, 1.25, 0.0) - 1.25).abs() < 1e-6);
        // Outside the grid: the border value.
        assert_eq!(sample_grid(&values, 3, 2, 7.0, -3.0), 2.0);
        assert_eq!(sample_grid(&values, 3, 2, f32::NAN, 0.0), 0.0);
    }
}
