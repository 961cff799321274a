//! The multi-view depth-consistency mask `M_i` of the depth prior (docs/DESIGN.md §4.4, WildGS-SLAM):
//! a keyframe's prior inverse depth is used by bundle adjustment only where other keyframes'
//! priors agree with it.
//!
//! Each prior pixel of keyframe `i` is lifted with its prior depth, moved into up to
//! [`ConsistencyConfig::neighbours`] other keyframes with the current pose estimates, and compared
//! there with that keyframe's own prior: a neighbour whose feature at the landing cell matches
//! (cosine above [`ConsistencyConfig::match_cosine`]; every neighbour counts as matching when no
//! features are given) says *accurate* when the two depths agree to
//! [`ConsistencyConfig::accurate_relative`], else *inaccurate*. A pixel is dropped when at most one
//! neighbour calls it accurate and at least one calls it inaccurate. With a sensor prior this
//! removes moving objects and depth-edge outliers; with a network prior, its view-inconsistent
//! parts.

use nalgebra::{Isometry3, Point3};

use crate::features::FeatureMap;
use crate::geom::PinholeCamera;

/// Constants of the mask; the defaults are WildGS-SLAM's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsistencyConfig {
    /// Neighbour keyframes consulted, at most.
    pub neighbours: usize,
    /// Feature cosine above which a neighbour's cell shows the same surface.
    pub match_cosine: f32,
    /// `|1/d_j − 1/d_i| · d_j` below this is an agreement (a relative depth difference).
    pub accurate_relative: f64,
    /// Let the keyframes' features decide which neighbours vote (when the tracker has
    /// features). The bundle tracker turns it on only for DINOv2: the classical descriptor's
    /// cosine does not tell surfaces apart on real frames, and with it a semi-real 7-Scenes
    /// sequence with people went from 6.5 to 11.9 cm with uniform BA weights (synthetic
    /// sequences: 4.7 / 2.7 against 4.6 / 3.0 mm; BENCHMARKS.md, session 8).
    pub use_features: bool,
}

impl Default for ConsistencyConfig {
    fn default() -> Self {
        Self { neighbours: 6, match_cosine: 0.9, accurate_relative: 0.02, use_features: false }
    }
}

/// One keyframe as the mask sees it.
#[derive(Debug, Clone, Copy)]
pub struct PriorView<'a> {
    /// The keyframe's pose estimate.
    pub camera_from_world: &'a Isometry3<f64>,
    /// Its prior inverse depth per grid pixel (≤ 0: none).
    pub prior_inverse_depth: &'a [f32],
    /// Its features at the grid resolution, when an extractor runs.
    pub features: Option<&'a FeatureMap>,
}

/// Counts of one mask computation, for logs and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaskStats {
    /// Prior pixels examined.
    pub prior_pixels: usize,
    /// Prior pixels the mask dropped.
    pub dropped: usize,
}

/// `M_i` for `keyframe` against `neighbours` (the first [`ConsistencyConfig::neighbours`] are
/// used): `true` keeps the prior pixel. Pixels without a prior come out `false`.
pub fn consistency_mask(
    grid: &PinholeCamera,
    keyframe: &PriorView<'_>,
    neighbours: &[PriorView<'_>],
    config: &ConsistencyConfig,
) -> (Vec<bool>, MaskStats) {
    let (width, height) = (grid.width as usize, grid.height as usize);
    let neighbours = &neighbours[..neighbours.len().min(config.neighbours)];
    let world_from_camera = keyframe.camera_from_world.inverse();
    let relative: Vec<Isometry3<f64>> = neighbours.iter().map(|n| n.camera_from_world * world_from_camera).collect();
    let mut keep = vec![false; width * height];
    let mut stats = MaskStats::default();
    for v in 0..height {
        for u in 0..width {
            let index = v * width + u;
            let inverse_depth = keyframe.prior_inverse_depth[index];
            if !(inverse_depth.is_finite() && inverse_depth > 0.0) {
                continue;
            }
            stats.prior_pixels += 1;
            let point = grid.unproject(u as f64, v as f64, 1.0 / f64::from(inverse_depth));
            let (mut accurate, mut inaccurate) = (0usize, 0usize);
            for (neighbour, neighbour_from_keyframe) in neighbours.iter().zip(&relative) {
                match agreement(grid, keyframe, (u, v), &point, neighbour, neighbour_from_keyframe, config) {
                    Some(true) => accurate += 1,
                    Some(false) => inaccurate += 1,
                    None => {}
                }
            }
            let dropped = accurate <= 1 && inaccurate > 0;
            keep[index] = !dropped;
            stats.dropped += usize::from(dropped);
        }
    }
    (keep, stats)
}

/// Whether `neighbour` agrees with the prior point (`Some(true)`), disagrees (`Some(false)`),
/// or has nothing to say: the point lands behind it or outside, on a cell without a prior, or
/// on a different surface by the features.
fn agreement(
    grid: &PinholeCamera,
    keyframe: &PriorView<'_>,
    (u, v): (usize, usize),
    point: &Point3<f64>,
    neighbour: &PriorView<'_>,
    neighbour_from_keyframe: &Isometry3<f64>,
    config: &ConsistencyConfig,
) -> Option<bool> {
    let moved = neighbour_from_keyframe * point;
    let pixel = grid.project(&moved)?;
    // Nearest cell: interpolating inverse depth across a depth edge would invent surfaces.
    let (nu, nv) = (pixel.x.round(), pixel.y.round());
    if nu < 0.0 || nv < 0.0 || nu > f64::from(grid.width - 1) || nv > f64::from(grid.height - 1) {
        return None;
    }
    let n_index = nv as usize * grid.width as usize + nu as usize;
    let neighbour_inverse_depth = f64::from(neighbour.prior_inverse_depth[n_index]);
    if !(neighbour_inverse_depth.is_finite() && neighbour_inverse_depth > 0.0) {
        return None;
    }
    if let (Some(own), Some(other)) = (keyframe.features, neighbour.features) {
        let mut sampled = vec![0.0f32; other.channels];
        other.sample(pixel.x as f32, pixel.y as f32, &mut sampled)?;
        let norm = sampled.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm <= 1e-12 || own.cosine(u, v, &sampled) / norm <= config.match_cosine {
            return None;
        }
    }
    let neighbour_depth_m = 1.0 / neighbour_inverse_depth;
    let relative = (neighbour_inverse_depth - 1.0 / moved.z).abs() * neighbour_depth_m;
    Some(relative < config.accurate_relative)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> PinholeCamera {
        PinholeCamera::new(40.0, 40.0, 15.5, 11.5, 32, 24).unwrap()
    }

    /// Inverse depth of a fronto-parallel wall at `depth_m` seen from `camera_from_world`
    /// (translation only), per grid pixel.
    fn wall(camera_from_world: &Isometry3<f64>, depth_m: f64) -> Vec<f32> {
        let z = depth_m + camera_from_world.translation.vector.z;
        vec![(1.0 / z) as f32; 32 * 24]
    }

    #[test]
    fn a_consistent_wall_is_kept_and_a_moved_patch_is_dropped() {
        let poses: Vec<Isometry3<f64>> =
            (0..4).map(|k| Isometry3::translation(0.02 * k as f64, 0.0, 0.01 * k as f64)).collect();
        let priors: Vec<Vec<f32>> = poses.iter().map(|p| wall(p, 2.0)).collect();
        // An object 0.5 m in front of the wall, only in keyframe 0's prior: it has moved away
        // by the time the others were taken.
        let mut own = priors[0].clone();
        for v in 8..14 {
            for u in 10..16 {
                own[v * 32 + u] = 1.0 / 1.5;
            }
        }
        let keyframe = PriorView { camera_from_world: &poses[0], prior_inverse_depth: &own, features: None };
        let neighbours: Vec<PriorView<'_>> = (1..4)
            .map(|k| PriorView { camera_from_world: &poses[k], prior_inverse_depth: &priors[k], features: None })
            .collect();
        let (keep, stats) = consistency_mask(&grid(), &keyframe, &neighbours, &ConsistencyConfig::default());
        assert_eq!(stats.prior_pixels, 32 * 24);
        for v in 8..14 {
            for u in 10..16 {
                assert!(!keep[v * 32 + u], "moved pixel ({u}, {v}) kept");
            }
        }
        let wall_kept = (0..32 * 24).filter(|&i| keep[i]).count();
        assert_eq!(wall_kept + stats.dropped, 32 * 24);
        assert_eq!(stats.dropped, 36, "only the moved patch is dropped");
    }

    #[test]
    fn features_that_do_not_match_make_a_neighbour_abstain() {
        let poses = [Isometry3::identity(), Isometry3::translation(0.02, 0.0, 0.0)];
        let near = vec![1.0 / 1.5f32; 32 * 24];
        let far = wall(&poses[1], 2.0);
        let mut a = FeatureMap::zeros(32, 24, 2);
        let mut b = FeatureMap::zeros(32, 24, 2);
        a.data.chunks_mut(2).for_each(|c| c.copy_from_slice(&[1.0, 0.0]));
        b.data.chunks_mut(2).for_each(|c| c.copy_from_slice(&[0.0, 1.0]));
        let config = ConsistencyConfig::default();
        let without = consistency_mask(
            &grid(),
            &PriorView { camera_from_world: &poses[0], prior_inverse_depth: &near, features: None },
            &[PriorView { camera_from_world: &poses[1], prior_inverse_depth: &far, features: None }],
            &config,
        );
        assert!(without.1.dropped > 0, "depth disagreement drops pixels without features");
        let with = consistency_mask(
            &grid(),
            &PriorView { camera_from_world: &poses[0], prior_inverse_depth: &near, features: Some(&a) },
            &[PriorView { camera_from_world: &poses[1], prior_inverse_depth: &far, features: Some(&b) }],
            &config,
        );
        assert_eq!(with.1.dropped, 0, "a different surface is not evidence against the prior");
        assert!(with.0.iter().all(|k| *k));
    }
}
