//! Which of a frame's flow correspondences agree on one rigid motion of the camera: RANSAC over
//! minimal 3-D–3-D samples (the keyframe's point and the current frame's depth at the flow
//! target), each hypothesis scored by how well it reprojects every sampled correspondence at
//! grid resolution (MSAC: a truncated quadratic, weighted by the correspondence's BA weight).
//!
//! Why it exists: motion-only BA starts from the constant-velocity prediction and its robust
//! stage takes its cut-off from the median residual of a least-squares solve, so a mover that
//! covers a third of the view and moves a pixel per frame sits inside the cut-off, pulls the
//! pose, and the next prediction carries the pull on: the tracker ends up following the mover
//! (a semi-real 7-Scenes walk, 2.5 cm per frame for 25 frames, with uniform weights and with
//! uncertainty). The largest set of correspondences that one rigid motion explains is the static
//! scene whenever the movers cover less than half of the view, whatever the prediction says and
//! whatever the learned confidence believes; weighting the score by the confidence lets the
//! uncertainty decide when movers are the majority.

use nalgebra::{Isometry3, Point3};

use crate::geom::PinholeCamera;
use crate::geom::umeyama::umeyama;
use crate::rng::SplitMix64;

/// One correspondence between a keyframe pixel and the current frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// The keyframe pixel's point, world frame.
    pub world: Point3<f64>,
    /// Where the flow puts it in the current frame, grid pixels.
    pub target_px: [f64; 2],
    /// The current frame's point at the flow target (camera frame), where its depth is
    /// measured; only such correspondences seed hypotheses.
    pub target_camera: Option<Point3<f64>>,
    /// Its BA weight (flow confidence, times the uncertainty's where that is on).
    pub weight: f64,
}

/// Settings of the search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsensusConfig {
    /// Minimal-sample hypotheses tried per frame.
    pub hypotheses: usize,
    /// Reprojection error (grid pixels) at which a correspondence stops counting.
    pub threshold_px: f64,
    /// Correspondences scored per hypothesis (a fixed random subset; the winner is rescored on
    /// all of them).
    pub scored: usize,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        Self { hypotheses: 96, threshold_px: 0.5, scored: 512 }
    }
}

/// The winning motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Consensus {
    /// The current frame's pose.
    pub camera_from_world: Isometry3<f64>,
    /// Its MSAC score over every correspondence (sum of weight × (1 − (e/τ)²) for e < τ).
    pub score: f64,
    /// The score as a fraction of the total weight.
    pub support: f64,
    /// Whether a sampled hypothesis beat every given candidate pose.
    pub from_sample: bool,
}

/// Reprojection error of `c` under `camera_from_world`, grid pixels; infinite behind the camera.
pub fn residual_px(camera: &PinholeCamera, camera_from_world: &Isometry3<f64>, c: &Correspondence) -> f64 {
    match camera.project(&(camera_from_world * c.world)) {
        Some(p) => (p.x - c.target_px[0]).hypot(p.y - c.target_px[1]),
        None => f64::INFINITY,
    }
}

/// The MSAC score of `pose` over `set`: Σ weight · (1 − (e/τ)²) over the correspondences whose
/// reprojection error `e` is below `threshold_px` (τ).
pub fn msac(camera: &PinholeCamera, pose: &Isometry3<f64>, set: &[Correspondence], threshold_px: f64) -> f64 {
    set.iter()
        .map(|c| {
            let r = residual_px(camera, pose, c) / threshold_px;
            if r < 1.0 { c.weight * (1.0 - r * r) } else { 0.0 }
        })
        .sum()
}

/// The rigid motion through the correspondences with target points that the most weight
/// agrees on, among `candidates` (the prediction, the last pose) and hypotheses from random
/// triples; the winner is refitted once on its inliers (3-D–3-D) and kept if that scores
/// better. `None` when nothing has weight. Deterministic for a given `seed`.
pub fn find_consensus(
    camera: &PinholeCamera,
    correspondences: &[Correspondence],
    candidates: &[Isometry3<f64>],
    config: &ConsensusConfig,
    seed: u64,
) -> Option<Consensus> {
    let total: f64 = correspondences.iter().map(|c| c.weight).sum();
    if total.is_nan() || total <= 0.0 || candidates.is_empty() {
        return None;
    }
    let mut rng = SplitMix64::new(seed);
    let pick = |rng: &mut SplitMix64, n: usize| ((rng.next_f64() * n as f64) as usize).min(n - 1);
    let scored: Vec<Correspondence> = if correspondences.len() <= config.scored {
        correspondences.to_vec()
    } else {
        (0..config.scored).map(|_| correspondences[pick(&mut rng, correspondences.len())]).collect()
    };
    let seeds: Vec<&Correspondence> =
        correspondences.iter().filter(|c| c.target_camera.is_some() && c.weight > 0.0).collect();
    let score = |pose: &Isometry3<f64>| msac(camera, pose, &scored, config.threshold_px);

    let (mut best, mut best_score, mut from_sample) = (candidates[0], f64::NEG_INFINITY, false);
    for candidate in candidates {
        let s = score(candidate);
        if s > best_score {
            (best, best_score) = (*candidate, s);
        }
    }
    if seeds.len() >= 3 {
        for _ in 0..config.hypotheses {
            let triple = [
                seeds[pick(&mut rng, seeds.len())],
                seeds[pick(&mut rng, seeds.len())],
                seeds[pick(&mut rng, seeds.len())],
            ];
            let Some(pose) = fit(&triple) else { continue };
            let s = score(&pose);
            if s > best_score {
                (best, best_score, from_sample) = (pose, s, true);
            }
        }
    }
    // One local refit on the winner's inliers: three points are noisy at Kinect depth noise.
    let inliers: Vec<&Correspondence> =
        seeds.iter().copied().filter(|c| residual_px(camera, &best, c) < config.threshold_px).collect();
    if let Some(refit) = fit(&inliers) {
        let s = score(&refit);
        if s > best_score {
            best = refit;
        }
    }
    let full = msac(camera, &best, correspondences, config.threshold_px);
    Some(Consensus { camera_from_world: best, score: full, support: full / total, from_sample })
}

/// The least-squares rigid motion taking the correspondences' world points to their target
/// points; `None` for fewer than three or a degenerate set.
fn fit(set: &[&Correspondence]) -> Option<Isometry3<f64>> {
    let (world, target): (Vec<Point3<f64>>, Vec<Point3<f64>>) =
        set.iter().filter_map(|c| Some((c.world, c.target_camera?))).unzip();
    let sim = umeyama(&world, &target, false).ok()?;
    let pose = sim.rigid_part();
    pose.translation.vector.iter().all(|v| v.is_finite()).then_some(pose)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn camera() -> PinholeCamera {
        PinholeCamera::new(60.0, 60.0, 32.0, 24.0, 64, 48).unwrap()
    }

    /// A static scene seen from `truth`, plus a mover (a fraction of the points) that moved by
    /// `mover_shift` in the world since the keyframe.
    fn scene(truth: &Isometry3<f64>, mover_fraction: f64, mover_shift: Vector3<f64>) -> Vec<Correspondence> {
        let camera = camera();
        let mut rng = SplitMix64::new(3);
        (0..600)
            .filter_map(|i| {
                let world = Point3::new(rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8), rng.uniform(2.0, 4.0));
                let moved = (i as f64) < 600.0 * mover_fraction;
                let seen = if moved { world + mover_shift } else { world };
                let in_camera = truth * seen;
                let p = camera.project(&in_camera)?;
                Some(Correspondence { world, target_px: [p.x, p.y], target_camera: Some(in_camera), weight: 1.0 })
            })
            .collect()
    }

    #[test]
    fn the_static_majority_wins_over_a_mover_and_a_bad_prediction() {
        let truth = Isometry3::from_parts(
            Translation3::new(0.05, -0.02, 0.03),
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.01),
        );
        let mover = Vector3::new(0.15, 0.0, 0.0);
        let set = scene(&truth, 0.4, mover);
        // The prediction followed the mover: the camera moved with it.
        let followed = truth * Isometry3::translation(mover.x, mover.y, mover.z);
        let found = find_consensus(&camera(), &set, &[followed], &ConsensusConfig::default(), 7).unwrap();
        assert!(found.from_sample);
        let error = (found.camera_from_world.translation.vector - truth.translation.vector).norm();
        assert!(error < 1e-6, "{error}");
        assert!((found.support - 0.6).abs() < 0.05, "{}", found.support);
    }

    #[test]
    fn a_good_prediction_is_kept_without_depth_and_confidence_decides_a_mover_majority() {
        let truth = Isometry3::translation(0.02, 0.0, 0.0);
        let mover = Vector3::new(0.2, 0.0, 0.0);
        let mut set = scene(&truth, 0.0, mover);
        set.iter_mut().for_each(|c| c.target_camera = None);
        let found = find_consensus(&camera(), &set, &[truth], &ConsensusConfig::default(), 1).unwrap();
        assert!(!found.from_sample);
        assert_eq!(found.camera_from_world, truth);

        // 70 % mover: by count it wins, but its weight (the uncertainty's confidence) is low.
        let mut set = scene(&truth, 0.7, mover);
        let cut = set.len() * 7 / 10;
        set.iter_mut().take(cut).for_each(|c| c.weight = 0.05);
        let found = find_consensus(&camera(), &set, &[Isometry3::identity()], &ConsensusConfig::default(), 2).unwrap();
        let error = (found.camera_from_world.translation.vector - truth.translation.vector).norm();
        assert!(error < 1e-6, "{error}");
        assert!(find_consensus(&camera(), &[], &[truth], &ConsensusConfig::default(), 1).is_none());
    }
}
