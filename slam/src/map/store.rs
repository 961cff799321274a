//! The Gaussians and everything the mapper keeps per Gaussian, in index-aligned arrays: the
//! keyframe each is anchored to (for deformation), its birth iteration (young Gaussians are
//! spared the opacity prune), its Adam moments and its densification statistics. Every change of
//! the set goes through here, so the arrays cannot fall out of step.

use super::optim::{GaussianAdam, Moments};
use crate::gpu::Gaussian;

/// The mapper's Gaussians with their per-Gaussian state.
#[derive(Debug, Clone, PartialEq, Default)]
pub(crate) struct GaussianStore {
    pub(crate) gaussians: Vec<Gaussian>,
    /// Slot (position in the mapper's keyframe list) of the keyframe that created each Gaussian.
    pub(crate) anchors: Vec<u32>,
    /// Mapping iteration at which each Gaussian was created.
    pub(crate) born: Vec<u64>,
    pub(crate) adam: GaussianAdam,
    /// Sum of the NDC-scaled screen-space mean gradient norms since the last densification.
    pub(crate) grad_accum: Vec<f32>,
    /// Iterations in which each Gaussian was visible since the last densification.
    pub(crate) grad_count: Vec<u32>,
}

impl GaussianStore {
    /// Number of Gaussians.
    pub(crate) fn len(&self) -> usize {
        self.gaussians.len()
    }

    /// Appends new Gaussians anchored to `anchor`, born at `iteration`, with fresh state.
    pub(crate) fn extend(&mut self, new: &[Gaussian], anchor: u32, iteration: u64) {
        self.gaussians.extend_from_slice(new);
        self.anchors.extend(std::iter::repeat_n(anchor, new.len()));
        self.born.extend(std::iter::repeat_n(iteration, new.len()));
        self.adam.push_new(new.len());
        self.grad_accum.extend(std::iter::repeat_n(0.0, new.len()));
        self.grad_count.extend(std::iter::repeat_n(0, new.len()));
    }

    /// Appends one Gaussian derived from Gaussian `parent` (clone or split child): same anchor,
    /// new birth iteration, fresh moments and statistics.
    pub(crate) fn push_child(&mut self, gaussian: Gaussian, parent: usize, iteration: u64) {
        let anchor = self.anchors[parent];
        self.extend(&[gaussian], anchor, iteration);
    }

    /// Keeps the Gaussians whose `keep` entry is true (in order) with their state.
    pub(crate) fn retain(&mut self, keep: &[bool]) {
        fn filter<T: Copy>(values: &mut Vec<T>, keep: &[bool]) {
            let mut k = 0;
            values.retain(|_| {
                let kept = keep[k];
                k += 1;
                kept
            });
        }
        filter(&mut self.gaussians, keep);
        filter(&mut self.anchors, keep);
        filter(&mut self.born, keep);
        filter::<Moments>(&mut self.adam.moments, keep);
        filter(&mut self.grad_accum, keep);
        filter(&mut self.grad_count, keep);
    }

    /// Adds one iteration's screen-space gradients (`mean2d`, pixels) of the visible Gaussians,
    /// scaled to 3DGS's NDC units (× width/2, × height/2).
    pub(crate) fn record_gradients(&mut self, mean2d: &[[f32; 2]], visible: &[bool], width: u32, height: u32) {
        let (sx, sy) = (0.5 * width as f32, 0.5 * height as f32);
        for (i, g) in mean2d.iter().enumerate() {
            if visible[i] {
                self.grad_accum[i] += (g[0] * sx).hypot(g[1] * sy);
                self.grad_count[i] += 1;
            }
        }
    }

    /// Clears the densification statistics.
    pub(crate) fn reset_gradients(&mut self) {
        self.grad_accum.fill(0.0);
        self.grad_count.fill(0);
    }

    /// Checks that every array has the Gaussians' length (an invariant; for tests and loading).
    pub(crate) fn is_consistent(&self) -> bool {
        let n = self.len();
        [self.anchors.len(), self.born.len(), self.adam.moments.len(), self.grad_accum.len(), self.grad_count.len()]
            .iter()
            .all(|l| *l == n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_stay_aligned() {
        let mut store = GaussianStore::default();
        let g = |x: f32| Gaussian { mean: [x, 0.0, 0.0], ..Gaussian::default() };
        store.extend(&[g(0.0), g(1.0), g(2.0)], 4, 10);
        store.push_child(g(3.0), 1, 20);
        store.record_gradients(&[[1.0, 0.0], [0.0, 0.0], [0.0, 2.0], [0.0, 0.0]], &[true, true, true, false], 4, 2);
        assert_eq!(store.grad_accum, vec![2.0, 0.0, 2.0, 0.0]);
        store.retain(&[true, false, true, true]);
        assert!(store.is_consistent());
        assert_eq!(store.gaussians.iter().map(|g| g.mean[0]).collect::<Vec<_>>(), vec![0.0, 2.0, 3.0]);
        assert_eq!(store.anchors, vec![4, 4, 4]);
        assert_eq!(store.born, vec![10, 10, 20]);
        assert_eq!(store.grad_count, vec![1, 1, 0]);
    }
}
