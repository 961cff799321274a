//! Adaptive density control (3DGS §5 with WildGS-SLAM's thresholds, docs/DESIGN.md §4.6).
//!
//! At each scheduled step, over the Gaussians as they are:
//!
//! 1. **Prune** a Gaussian that is non-finite, less opaque than `min_opacity` (0.7) once older
//!    than `min_age_iterations`, larger than `max_world_scale_m`, or whose screen radius in any
//!    window keyframe exceeds `max_screen_radius_px` (the caller projects them; 3DGS tracks the
//!    largest radius over the recent iterations, whose views are the window's).
//! 2. **Densify** the survivors whose mean screen-space gradient since the last step (NDC units,
//!    as 3DGS's threshold 0.0004 assumes) reaches `grad_threshold`: a small one
//!    (largest σ ≤ `split_scale_m`) is **cloned** (an identical copy; the two diverge because
//!    compositing treats the front and back copy differently), a large one is **split** into two
//!    children sampled from itself with σ / 1.6, the parent removed.
//!
//! New Gaussians start with zero Adam moments, the survivors keep theirs ([`super::optim`]).
//! When the cap on the number of Gaussians leaves less room than there are candidates, the
//! candidates with the largest gradients go first.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::config::DensifyConfig;
use super::store::GaussianStore;
use crate::gpu::Gaussian;
use crate::rng::SplitMix64;

/// What one densification step did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DensifyOutcome {
    /// Gaussians cloned.
    pub cloned: usize,
    /// Gaussians split (each replaced by two).
    pub split: usize,
    /// Gaussians pruned.
    pub pruned: usize,
}

/// Samples of a split: the parent's σ is divided by this (3DGS: 0.8 · 2).
const SPLIT_SHRINK: f32 = 1.6;

fn is_finite(g: &Gaussian) -> bool {
    g.to_array().iter().all(|v| v.is_finite()) && g.rotation.iter().any(|v| *v != 0.0)
}

/// The unit rotation of a Gaussian's (possibly unnormalised) quaternion `[w, x, y, z]`.
pub(crate) fn rotation_of(g: &Gaussian) -> UnitQuaternion<f64> {
    let [w, x, y, z] = g.rotation.map(f64::from);
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
}

/// Prunes and densifies `store` in place; `max_radius_px` is each Gaussian's largest screen
/// radius over the window keyframes (0 where never visible), `iteration` the current mapping
/// iteration, `max_gaussians` the cap.
pub(crate) fn densify_and_prune(
    store: &mut GaussianStore,
    max_radius_px: &[f32],
    config: &DensifyConfig,
    iteration: u64,
    max_gaussians: usize,
    rng: &mut SplitMix64,
) -> DensifyOutcome {
    let n = store.len();
    let mut keep = vec![true; n];
    let mut pruned = 0;
    for i in 0..n {
        let g = &store.gaussians[i];
        let old = iteration.saturating_sub(store.born[i]) >= config.min_age_iterations;
        let max_scale = g.log_scale.iter().fold(f32::NEG_INFINITY, |m, s| m.max(*s)).exp();
        let prune = !is_finite(g)
            || (old && g.opacity() < config.min_opacity)
            || max_scale > config.max_world_scale_m
            || max_radius_px[i] > config.max_screen_radius_px;
        if prune {
            keep[i] = false;
            pruned += 1;
        }
    }
    // Candidates among the survivors, largest mean gradient first.
    let mut candidates: Vec<(f32, usize)> = (0..n)
        .filter(|&i| keep[i] && store.grad_count[i] > 0)
        .map(|i| (store.grad_accum[i] / store.grad_count[i] as f32, i))
        .filter(|(g, _)| *g >= config.grad_threshold)
        .collect();
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    let survivors = n - pruned;
    let room = max_gaussians.saturating_sub(survivors);
    candidates.truncate(room);
    let (mut cloned, mut split) = (0, 0);
    let mut children = Vec::new();
    for &(_, i) in &candidates {
        let g = store.gaussians[i];
        let max_scale = g.log_scale.iter().fold(f32::NEG_INFINITY, |m, s| m.max(*s)).exp();
        if max_scale <= config.split_scale_m {
            children.push((g, i));
            cloned += 1;
        } else {
            let rotation = rotation_of(&g);
            let sigma = Vector3::from(g.log_scale.map(|s| f64::from(s).exp()));
            let shrink = SPLIT_SHRINK.ln();
            for _ in 0..2 {
                let sample = Vector3::new(rng.normal(), rng.normal(), rng.normal()).component_mul(&sigma);
                let offset = rotation * sample;
                let mut child = g;
                for k in 0..3 {
                    child.mean[k] = (f64::from(g.mean[k]) + offset[k]) as f32;
                    child.log_scale[k] = g.log_scale[k] - shrink;
                }
                children.push((child, i));
            }
            keep[i] = false;
            split += 1;
        }
    }
    for (child, parent) in children {
        store.push_child(child, parent, iteration);
    }
    keep.resize(store.len(), true);
    store.retain(&keep);
    store.reset_gradients();
    DensifyOutcome { cloned, split, pruned }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> DensifyConfig {
        DensifyConfig {
            interval: 10,
            offset: 0,
            grad_threshold: 4e-4,
            split_scale_m: 0.05,
            min_opacity: 0.7,
            max_screen_radius_px: 20.0,
            max_world_scale_m: 0.6,
            min_age_iterations: 5,
        }
    }

    fn gaussian(x: f32, sigma: f32, opacity_logit: f32) -> Gaussian {
        Gaussian {
            mean: [x, 0.0, 2.0],
            log_scale: [sigma.ln(); 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            opacity_logit,
            color: [0.5; 3],
        }
    }

    #[test]
    fn prune_clone_and_split() {
        let mut store = GaussianStore::default();
        let opaque = 3.0; // opacity 0.95
        store.extend(
            &[
                gaussian(0.0, 0.01, opaque), // 0: small, high gradient -> clone
                gaussian(1.0, 0.2, opaque),  // 1: large, high gradient -> split
                gaussian(2.0, 0.01, -1.0),   // 2: transparent, old -> pruned
                gaussian(3.0, 0.01, opaque), // 3: huge on screen -> pruned
                gaussian(4.0, 0.01, opaque), // 4: low gradient -> kept as is
                gaussian(5.0, 0.01, -1.0),   // 5: transparent but young -> kept
            ],
            0,
            0,
        );
        store.born[5] = 8;
        store.grad_accum = vec![1e-3, 2e-3, 1e-3, 1e-3, 1e-5, 0.0];
        store.grad_count = vec![1, 1, 1, 1, 1, 0];
        let radius = [2.0, 5.0, 2.0, 30.0, 2.0, 2.0];
        let mut rng = SplitMix64::new(3);
        let outcome = densify_and_prune(&mut store, &radius, &config(), 10, 100, &mut rng);
        assert_eq!(outcome, DensifyOutcome { cloned: 1, split: 1, pruned: 2 });
        assert!(store.is_consistent());
        // 0, 4, 5 kept; a clone of 0 and two children of 1 appended.
        assert_eq!(store.len(), 6);
        let xs: Vec<f32> = store.gaussians.iter().map(|g| g.mean[0]).collect();
        assert_eq!(&xs[..3], &[0.0, 4.0, 5.0]);
        // Candidates are handled largest gradient first: the split of 1, then the clone of 0.
        assert_eq!(store.gaussians[5], store.gaussians[0]);
        for child in &store.gaussians[3..5] {
            assert!((child.log_scale[0] - (0.2f32 / 1.6).ln()).abs() < 1e-5);
            assert!((child.mean[0] - 1.0).abs() < 1.0, "sampled near the parent");
        }
        assert_eq!(&store.born[3..], &[10, 10, 10]);
        assert!(store.grad_accum.iter().all(|g| *g == 0.0));
    }

    #[test]
    fn the_cap_keeps_the_largest_gradients() {
        let mut store = GaussianStore::default();
        store.extend(&[gaussian(0.0, 0.01, 3.0), gaussian(1.0, 0.01, 3.0), gaussian(2.0, 0.01, 3.0)], 0, 0);
        store.grad_accum = vec![1e-3, 3e-3, 2e-3];
        store.grad_count = vec![1, 1, 1];
        let mut rng = SplitMix64::new(4);
        let outcome = densify_and_prune(&mut store, &[0.0; 3], &config(), 10, 4, &mut rng);
        assert_eq!(outcome.cloned, 1);
        assert_eq!(store.len(), 4);
        assert_eq!(store.gaussians[3].mean[0], 1.0);
    }

    #[test]
    fn splits_at_the_cap_stay_within_it() {
        // Every Gaussian is large with a high gradient (a split: −1 parent, +2 children), and
        // there is room for 2 more: exactly 2 are split and the count lands on the cap.
        let mut store = GaussianStore::default();
        let big: Vec<Gaussian> = (0..6).map(|i| gaussian(i as f32, 0.2, 3.0)).collect();
        store.extend(&big, 0, 0);
        store.grad_accum = vec![1e-3; 6];
        store.grad_count = vec![1; 6];
        let mut rng = SplitMix64::new(6);
        let outcome = densify_and_prune(&mut store, &[0.0; 6], &config(), 10, 8, &mut rng);
        assert_eq!(outcome, DensifyOutcome { cloned: 0, split: 2, pruned: 0 });
        assert_eq!(store.len(), 8);
        assert!(store.is_consistent());
    }

    #[test]
    fn non_finite_gaussians_are_pruned() {
        let mut store = GaussianStore::default();
        let mut bad = gaussian(0.0, 0.01, 3.0);
        bad.color[1] = f32::NAN;
        store.extend(&[bad, gaussian(1.0, 0.01, 3.0)], 0, 0);
        let mut rng = SplitMix64::new(5);
        let outcome = densify_and_prune(&mut store, &[0.0; 2], &config(), 0, 10, &mut rng);
        assert_eq!(outcome.pruned, 1);
        assert_eq!(store.len(), 1);
    }
}
