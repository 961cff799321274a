//! Tests of the dense BA: Jacobians against central differences, the Schur step against the full
//! dense normal equations, recovery of a synthetic scene (full, motion-only, noisy, with a depth
//! prior) and a timing print.
//!
//! The synthetic scene is a box-shaped room seen from inside, so every ray hits exactly one wall
//! and the inverse depth is analytic: the largest positive `(n·D)/(c − n·C)` over the walls.

use nalgebra::{DMatrix, DVector, Isometry3, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

use super::residual::{EdgeGeometry, Gate, Intrinsics, residual_jacobians};
use super::solve::gauss_newton_step;
use super::*;
use crate::EngineError;
use crate::geom::test_rng::SplitMix64;
use crate::geom::{PinholeCamera, se3};

/// Walls `n·X = c` of the room (world frame, y down), interior `n·X < c`.
const ROOM: [([f64; 3], f64); 6] = [
    ([0.0, 0.0, 1.0], 1.6),
    ([0.0, 0.0, -1.0], 1.0),
    ([0.0, 1.0, 0.0], 0.45),
    ([0.0, -1.0, 0.0], 0.5),
    ([1.0, 0.0, 0.0], 0.8),
    ([-1.0, 0.0, 0.0], 0.9),
];

/// A 48×64 grid camera (DROID's 1/8 grid of a 384×512 image, roughly TUM's focal length / 8).
fn grid_camera() -> PinholeCamera {
    PinholeCamera::new(66.9, 67.4, 31.5, 23.5, 64, 48).unwrap()
}

/// The analytic inverse depth of the room seen from `camera_from_world`.
fn room_inverse_depth(camera: &PinholeCamera, camera_from_world: &Isometry3<f64>) -> Vec<f32> {
    let world_from_camera = camera_from_world.inverse();
    let centre = world_from_camera.translation.vector;
    let mut out = Vec::with_capacity((camera.width * camera.height) as usize);
    for v in 0..camera.height {
        for u in 0..camera.width {
            let q = Vector3::new((f64::from(u) - camera.cx) / camera.fx, (f64::from(v) - camera.cy) / camera.fy, 1.0);
            let direction = world_from_camera.rotation * q;
            let d = ROOM
                .iter()
                .map(|(n, c)| {
                    let n = Vector3::from(*n);
                    n.dot(&direction) / (c - n.dot(&centre))
                })
                .fold(0.0_f64, f64::max);
            out.push(d as f32);
        }
    }
    out
}

/// Camera from world for a camera at `centre` with yaw/pitch/roll in degrees.
fn pose(centre: [f64; 3], yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Isometry3<f64> {
    let rotation =
        UnitQuaternion::from_euler_angles(pitch_deg.to_radians(), yaw_deg.to_radians(), roll_deg.to_radians());
    Isometry3::from_parts(Translation3::from(Vector3::from(centre)), rotation).inverse()
}

/// A hand-held-like path of `n` keyframes, ~12 cm apart with a few degrees of rotation.
fn camera_path(n: usize) -> Vec<Isometry3<f64>> {
    (0..n)
        .map(|k| {
            let t = k as f64;
            pose(
                [-0.5 + 0.15 * t, 0.1 * (1.3 * t).sin(), -0.3 + 0.1 * (0.9 * t).cos()],
                8.0 * (0.8 * t).sin(),
                5.0 * (0.6 * t).cos(),
                2.0 * t,
            )
        })
        .collect()
}

/// An edge whose targets are the exact reprojections, weight 1 where the reprojection exists.
fn exact_edge(
    camera: &PinholeCamera,
    poses: &[Isometry3<f64>],
    depth: &[Vec<f32>],
    source: usize,
    target: usize,
) -> BaEdge {
    let target_px = reproject(camera, &poses[source], &poses[target], &depth[source]);
    let weight = target_px.iter().map(|t| if t[0].is_finite() { [1.0, 1.0] } else { [0.0, 0.0] }).collect();
    BaEdge { source, target, target_px, weight }
}

/// The ground-truth scene: poses, inverse depths and exact edges between keyframes up to `radius`
/// apart (both directions).
struct Scene {
    camera: PinholeCamera,
    poses: Vec<Isometry3<f64>>,
    depth: Vec<Vec<f32>>,
    edges: Vec<BaEdge>,
}

impl Scene {
    fn new(keyframes: usize, radius: usize) -> Self {
        let camera = grid_camera();
        let poses = camera_path(keyframes);
        let depth: Vec<Vec<f32>> = poses.iter().map(|p| room_inverse_depth(&camera, p)).collect();
        let mut edges = Vec::new();
        for i in 0..keyframes {
            for j in 0..keyframes {
                if i != j && i.abs_diff(j) <= radius {
                    edges.push(exact_edge(&camera, &poses, &depth, i, j));
                }
            }
        }
        Self { camera, poses, depth, edges }
    }

    /// Pixels of keyframe `k` that land inside some target image at the truth: the ones the
    /// edges constrain (the others keep whatever depth they start with).
    fn observed(&self, k: usize) -> Vec<bool> {
        let (w, h) = (f64::from(self.camera.width) - 0.5, f64::from(self.camera.height) - 0.5);
        let mut seen = vec![false; self.depth[k].len()];
        for edge in self.edges.iter().filter(|e| e.source == k) {
            for (p, t) in edge.target_px.iter().enumerate() {
                let (u, v) = (f64::from(t[0]), f64::from(t[1]));
                // A pixel right at the border may start outside and never come in.
                if u >= 0.5 && u <= w - 1.0 && v >= 0.5 && v <= h - 1.0 {
                    seen[p] = true;
                }
            }
        }
        seen
    }

    fn priors(&self, weight: f32) -> Vec<Option<DepthPrior>> {
        self.depth
            .iter()
            .map(|d| Some(DepthPrior { inverse_depth: d.clone(), weight: vec![weight; d.len()] }))
            .collect()
    }
}

/// Perturbs poses `from..` by `translation_m` and `angle_deg` (random directions).
fn perturb_poses(poses: &mut [Isometry3<f64>], from: usize, translation_m: f64, angle_deg: f64, rng: &mut SplitMix64) {
    for pose in poses.iter_mut().skip(from) {
        let rho = rng.unit_vector() * translation_m;
        let omega = rng.unit_vector() * angle_deg.to_radians();
        let delta = Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z);
        *pose = se3::exp(&delta) * *pose;
    }
}

/// Camera-centre distance (m) and rotation angle (degrees) between two camera-from-world poses.
fn pose_error(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    let centre = |p: &Isometry3<f64>| p.inverse().translation.vector;
    let angle = (estimate.rotation * truth.rotation.inverse()).angle().to_degrees();
    ((centre(estimate) - centre(truth)).norm(), angle)
}

/// The worst pose errors over keyframes `from..`.
fn worst_pose_error(estimate: &[Isometry3<f64>], truth: &[Isometry3<f64>]) -> (f64, f64) {
    estimate.iter().zip(truth).map(|(e, t)| pose_error(e, t)).fold((0.0, 0.0), |(a, b), (c, d)| (a.max(c), b.max(d)))
}

/// The worst relative inverse-depth error over the observed pixels of every keyframe.
fn worst_depth_error(scene: &Scene, estimate: &[Vec<f32>]) -> f64 {
    let mut worst = 0.0_f64;
    for (k, (est, truth)) in estimate.iter().zip(&scene.depth).enumerate() {
        for ((e, t), seen) in est.iter().zip(truth).zip(scene.observed(k)) {
            if seen {
                worst = worst.max(((f64::from(*e) - f64::from(*t)) / f64::from(*t)).abs());
            }
        }
    }
    worst
}

#[test]
fn jacobians_match_central_differences() {
    let mut rng = SplitMix64::new(7);
    // A large camera so that random points stay inside the image.
    let camera = PinholeCamera::new(500.0, 480.0, 320.0, 240.0, 640, 480).unwrap();
    let k = Intrinsics::new(&camera);
    let gate = Gate::new(&camera, None);
    let project = |ti: &Isometry3<f64>, tj: &Isometry3<f64>, q: [f64; 2], d: f64| {
        let j = super::residual::project_with_jacobian(&k, &EdgeGeometry::new(ti, tj), &gate, q, d).unwrap();
        Vector3::new(j.projected[0], j.projected[1], 0.0).xy()
    };
    let h = 1e-6;
    let mut checked = 0;
    for _ in 0..50 {
        let angle_i = rng.uniform(0.0, 0.5);
        let ti = se3::exp(&rng.tangent(1.0, angle_i));
        let angle_j = rng.uniform(0.0, 0.2);
        let tj = se3::exp(&rng.tangent(0.3, angle_j)) * ti;
        let q = [rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)];
        let d = rng.uniform(0.2, 2.0);
        let geometry = EdgeGeometry::new(&ti, &tj);
        let Some((projected, d_source, d_target, d_depth)) = residual_jacobians(&k, &geometry, &gate, q, d) else {
            continue;
        };
        let inside = |p: [f64; 2]| p[0] > 10.0 && p[0] < 630.0 && p[1] > 10.0 && p[1] < 470.0;
        if !inside(projected) {
            continue;
        }
        for c in 0..6 {
            let mut e = Vector6::zeros();
            e[c] = h;
            // The residual is f̃ − Π, so its derivatives are minus the projection's.
            let fd_i =
                -(project(&(se3::exp(&e) * ti), &tj, q, d) - project(&(se3::exp(&-e) * ti), &tj, q, d)) / (2.0 * h);
            let fd_j =
                -(project(&ti, &(se3::exp(&e) * tj), q, d) - project(&ti, &(se3::exp(&-e) * tj), q, d)) / (2.0 * h);
            for r in 0..2 {
                let scale = 1.0 + fd_i[r].abs();
                assert!(
                    (d_source[(r, c)] - fd_i[r]).abs() < 1e-5 * scale,
                    "d/dδ_i ({r},{c}): {} vs {}",
                    d_source[(r, c)],
                    fd_i[r]
                );
                let scale = 1.0 + fd_j[r].abs();
                assert!(
                    (d_target[(r, c)] - fd_j[r]).abs() < 1e-5 * scale,
                    "d/dδ_j ({r},{c}): {} vs {}",
                    d_target[(r, c)],
                    fd_j[r]
                );
            }
        }
        let fd_d = -(project(&ti, &tj, q, d + h) - project(&ti, &tj, q, d - h)) / (2.0 * h);
        for r in 0..2 {
            assert!(
                (d_depth[r] - fd_d[r]).abs() < 1e-5 * (1.0 + fd_d[r].abs()),
                "d/dd {r}: {} vs {}",
                d_depth[r],
                fd_d[r]
            );
        }
        checked += 1;
    }
    assert!(checked >= 30, "only {checked} random configurations were usable");
}

/// The full Gauss–Newton system over `[poses; all inverse depths]`, assembled residual by residual
/// from the matrix Jacobians, with the same damping as the solver, solved densely.
fn dense_reference_step(problem: &BaProblem<'_>, config: &BaConfig) -> (DVector<f64>, Vec<f64>) {
    let keyframes = problem.camera_from_world.len();
    let pixels = (problem.camera.width * problem.camera.height) as usize;
    let np = 6 * (keyframes - problem.fixed_poses);
    let n = np + keyframes * pixels;
    let pose_col = |k: usize| k.checked_sub(problem.fixed_poses).map(|v| 6 * v);
    let k = Intrinsics::new(&problem.camera);
    let gate = Gate::new(&problem.camera, config.min_depth_m);
    let mut h = DMatrix::<f64>::zeros(n, n);
    let mut g = DVector::<f64>::zeros(n);
    for edge in problem.edges {
        let geometry =
            EdgeGeometry::new(&problem.camera_from_world[edge.source], &problem.camera_from_world[edge.target]);
        for p in 0..pixels {
            let [wu, wv] = edge.weight[p].map(f64::from);
            if wu == 0.0 && wv == 0.0 {
                continue;
            }
            let d = f64::from(problem.inverse_depth[edge.source][p]);
            let Some((projected, ji, jj, jd)) = residual_jacobians(&k, &geometry, &gate, k.ray(p), d) else {
                continue;
            };
            let mut rows = DMatrix::<f64>::zeros(2, n);
            if let Some(c) = pose_col(edge.source) {
                rows.view_mut((0, c), (2, 6)).copy_from(&ji);
            }
            if let Some(c) = pose_col(edge.target) {
                rows.view_mut((0, c), (2, 6)).copy_from(&jj);
            }
            rows.view_mut((0, np + edge.source * pixels + p), (2, 1)).copy_from(&jd);
            let target = edge.target_px[p].map(f64::from);
            let r = DVector::from_vec(vec![target[0] - projected[0], target[1] - projected[1]]);
            let w = DMatrix::from_diagonal(&DVector::from_vec(vec![wu, wv]));
            h += rows.transpose() * &w * &rows;
            g -= rows.transpose() * &w * r;
        }
    }
    for (kf, prior) in problem.depth_prior.iter().enumerate() {
        let Some(prior) = prior else { continue };
        for p in 0..pixels {
            let w = config.prior_weight * f64::from(prior.weight[p]);
            let target = f64::from(prior.inverse_depth[p]);
            if w > 0.0 && target > 0.0 {
                let col = np + kf * pixels + p;
                h[(col, col)] += w;
                g[col] -= w * (f64::from(problem.inverse_depth[kf][p]) - target);
            }
        }
    }
    for col in np..n {
        h[(col, col)] += config.depth_damping;
    }
    // The solver damps the reduced system's diagonal by `ep + λ S_kk`; adding that to the pose
    // diagonal of the full system is the same system.
    let h_dd_inv = DMatrix::from_diagonal(&h.view((np, np), (n - np, n - np)).diagonal().map(|c| 1.0 / c));
    let schur = h.view((0, 0), (np, np)) - h.view((0, np), (np, n - np)) * h_dd_inv * h.view((np, 0), (n - np, np));
    for c in 0..np {
        h[(c, c)] += config.pose_damping + config.lm_lambda * schur[(c, c)];
    }
    let x = h.lu().solve(&g).unwrap();
    (x.rows(0, np).into_owned(), x.rows(np, n - np).iter().copied().collect())
}

#[test]
fn schur_step_equals_dense_normal_equations() {
    let mut rng = SplitMix64::new(11);
    let camera = PinholeCamera::new(7.0, 7.2, 3.5, 2.5, 8, 6).unwrap();
    let mut poses = vec![
        pose([0.0, 0.0, 0.0], 0.0, 0.0, 0.0),
        pose([0.15, 0.02, 0.05], 3.0, -1.0, 0.5),
        pose([-0.1, 0.05, 0.1], -4.0, 2.0, -1.0),
    ];
    let mut depth: Vec<Vec<f32>> = (0..3).map(|_| (0..48).map(|_| rng.uniform(0.3, 0.8) as f32).collect()).collect();
    let truth_edges: Vec<BaEdge> =
        [(0, 1), (1, 2), (2, 0), (1, 0)].iter().map(|&(i, j)| exact_edge(&camera, &poses, &depth, i, j)).collect();
    // Residuals away from zero: noisy targets, uneven weights, perturbed estimate.
    let edges: Vec<BaEdge> = truth_edges
        .into_iter()
        .map(|mut e| {
            for (t, w) in e.target_px.iter_mut().zip(&mut e.weight) {
                t[0] += rng.uniform(-0.5, 0.5) as f32;
                t[1] += rng.uniform(-0.5, 0.5) as f32;
                *w = [rng.uniform(0.0, 1.0) as f32, rng.uniform(0.0, 1.0) as f32];
            }
            e
        })
        .collect();
    perturb_poses(&mut poses, 1, 0.01, 0.5, &mut rng);
    for d in depth.iter_mut().flatten() {
        *d *= rng.uniform(0.9, 1.1) as f32;
    }
    let prior_map = DepthPrior {
        inverse_depth: (0..48).map(|p| if p % 3 == 0 { 0.0 } else { rng.uniform(0.3, 0.8) as f32 }).collect(),
        weight: (0..48).map(|p| if p % 5 == 0 { 0.0 } else { 1.0 }).collect(),
    };
    let priors = vec![None, Some(prior_map), None];
    for lm_lambda in [0.0, 1e-4, 0.3] {
        let config = BaConfig { lm_lambda, min_depth_m: Some(0.25), ..BaConfig::default() };
        let problem = BaProblem {
            camera,
            camera_from_world: &mut poses,
            inverse_depth: &mut depth,
            depth_prior: &priors,
            edges: &edges,
            pose_factors: &[],
            fixed_poses: 1,
        };
        let (pose_step, depth_step) = gauss_newton_step(&problem, &config).unwrap();
        let (ref_pose, ref_depth) = dense_reference_step(&problem, &config);
        assert!(pose_step.amax() > 1e-4, "degenerate test: pose step {}", pose_step.amax());
        let pose_diff = (&pose_step - &ref_pose).amax();
        let depth_diff = depth_step.iter().zip(&ref_depth).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let depth_scale = ref_depth.iter().map(|x| x.abs()).fold(0.0, f64::max);
        assert!(pose_diff < 1e-8, "λ {lm_lambda}: pose step differs by {pose_diff:e}");
        assert!(depth_diff < 1e-8, "λ {lm_lambda}: depth step differs by {depth_diff:e} (scale {depth_scale:e})");
    }
}

#[test]
fn recovers_poses_and_depths_from_perturbed_start() {
    let scene = Scene::new(6, 2);
    let mut rng = SplitMix64::new(3);
    let mut poses = scene.poses.clone();
    // Two fixed poses fix the gauge including the scale, which the flow alone cannot see.
    let fixed = 2;
    perturb_poses(&mut poses, fixed, 0.02, 1.0, &mut rng);
    let mut depth = scene.depth.clone();
    for d in depth.iter_mut().flatten() {
        *d *= rng.uniform(0.9, 1.1) as f32;
    }
    let config = BaConfig { iterations: 15, ..BaConfig::default() };
    let mut problem = BaProblem {
        camera: scene.camera,
        camera_from_world: &mut poses,
        inverse_depth: &mut depth,
        depth_prior: &[],
        edges: &scene.edges,
        pose_factors: &[],
        fixed_poses: fixed,
    };
    let report = solve(&mut problem, &config).unwrap();
    let (dt, dr) = worst_pose_error(&poses, &scene.poses);
    let dd = worst_depth_error(&scene, &depth);
    eprintln!("full BA: {report:?}, pose error {dt:.2e} m / {dr:.2e} deg, depth rel error {dd:.2e}");
    assert_eq!(report.iterations, 15);
    assert!(report.final_cost < 1e-6 * report.initial_cost);
    assert!(dt < 1e-4 && dr < 1e-3, "pose error {dt} m, {dr} deg");
    assert!(dd < 1e-4, "depth relative error {dd}");
}

#[test]
fn recovers_scene_with_one_fixed_pose_and_depth_priors() {
    // The RGB-D setting: the sensor-depth prior fixes the scale, so one fixed pose suffices. The
    // prior (μ = 0.05 per pixel) is weak next to the flow, so the scale is a weak direction of the
    // reduced system, and DROID's relative damping λ·S_kk (λ = 1e-4) makes it converge slowly:
    // with the default a few millimetres remain after 15 iterations, without it the
    // solution is reached in a handful.
    let scene = Scene::new(6, 2);
    let priors = scene.priors(1.0);
    for (lm_lambda, max_translation_m, max_angle_deg, max_depth_error) in
        [(DEFAULT_LM_LAMBDA, 5e-3, 1e-2, 1e-2), (0.0, 1e-4, 1e-3, 1e-4)]
    {
        let mut rng = SplitMix64::new(5);
        let mut poses = scene.poses.clone();
        perturb_poses(&mut poses, 1, 0.02, 1.0, &mut rng);
        let mut depth = scene.depth.clone();
        for d in depth.iter_mut().flatten() {
            *d *= rng.uniform(0.9, 1.1) as f32;
        }
        let mut problem = BaProblem {
            camera: scene.camera,
            camera_from_world: &mut poses,
            inverse_depth: &mut depth,
            depth_prior: &priors,
            edges: &scene.edges,
            pose_factors: &[],
            fixed_poses: 1,
        };
        let config = BaConfig { iterations: 15, lm_lambda, ..BaConfig::default() };
        let report = solve(&mut problem, &config).unwrap();
        let (dt, dr) = worst_pose_error(&poses, &scene.poses);
        let dd = worst_depth_error(&scene, &depth);
        eprintln!(
            "full BA + prior, λ {lm_lambda}: {report:?}, pose error {dt:.2e} m / {dr:.2e} deg, depth rel error {dd:.2e}"
        );
        assert!(dt < max_translation_m && dr < max_angle_deg, "λ {lm_lambda}: pose error {dt} m, {dr} deg");
        assert!(dd < max_depth_error, "λ {lm_lambda}: depth relative error {dd}");
    }
}

#[test]
fn depth_prior_decides_depth_without_parallax() {
    // One pair, 0.1 mm apart: the flow barely sees depth, so the prior must decide it.
    let camera = grid_camera();
    let poses_true = vec![pose([0.0, 0.0, 0.0], 0.0, 0.0, 0.0), pose([1e-4, 0.0, 0.0], 2.0, 1.0, 0.0)];
    let depth_true: Vec<Vec<f32>> = poses_true.iter().map(|p| room_inverse_depth(&camera, p)).collect();
    let edges = vec![exact_edge(&camera, &poses_true, &depth_true, 0, 1)];
    let prior_depth: Vec<f32> = depth_true[0].iter().map(|d| d * 1.05).collect();
    let priors =
        vec![Some(DepthPrior { inverse_depth: prior_depth.clone(), weight: vec![1.0; prior_depth.len()] }), None];
    let run = |prior_weight: f64| {
        let mut poses = poses_true.clone();
        let mut depth: Vec<Vec<f32>> = depth_true.iter().map(|m| m.iter().map(|d| d * 0.7).collect()).collect();
        let mut problem = BaProblem {
            camera,
            camera_from_world: &mut poses,
            inverse_depth: &mut depth,
            depth_prior: &priors,
            edges: &edges,
            pose_factors: &[],
            fixed_poses: 2,
        };
        solve(&mut problem, &BaConfig { iterations: 10, prior_weight, ..BaConfig::default() }).unwrap();
        depth[0].clone()
    };
    let worst_from = |depth: &[f32], reference: &[f32]| {
        depth.iter().zip(reference).map(|(d, r)| ((d - r) / r).abs()).fold(0.0_f32, f32::max)
    };
    let with_prior = run(DEFAULT_PRIOR_WEIGHT);
    let error = worst_from(&with_prior, &prior_depth);
    eprintln!("prior test: worst relative deviation from the prior {error:.2e}");
    assert!(error < 1e-3, "depth is {error} away from the prior");
    // Without the prior the (exact, noise-free) flow pulls the depths to the truth instead, on
    // the pixels that land inside the other image (the rest has no residual and stays put).
    let without = run(0.0);
    let inside: Vec<bool> =
        edges[0].target_px.iter().map(|t| t[0] >= 0.5 && t[0] <= 62.5 && t[1] >= 0.5 && t[1] <= 46.5).collect();
    let kept = |m: &[f32]| -> Vec<f32> { m.iter().zip(&inside).filter(|(_, i)| **i).map(|(d, _)| *d).collect() };
    let to_truth = worst_from(&kept(&without), &kept(&depth_true[0]));
    eprintln!(
        "without prior: worst relative deviation from the truth {to_truth:.2e} over {} pixels",
        kept(&without).len()
    );
    assert!(to_truth < 1e-3, "without the prior depths are {to_truth} away from the truth");
    assert!(kept(&without).iter().zip(kept(&prior_depth)).all(|(d, p)| ((d - p) / p).abs() > 0.04));
}

#[test]
fn motion_only_keeps_depths_and_recovers_pose() {
    let scene = Scene::new(5, 2);
    let mut rng = SplitMix64::new(9);
    let mut poses = scene.poses.clone();
    perturb_poses(&mut poses, 1, 0.02, 1.0, &mut rng);
    let mut depth = scene.depth.clone();
    // A prior that disagrees with the depths: motion-only must not let it move them.
    let priors: Vec<Option<DepthPrior>> = scene
        .depth
        .iter()
        .map(|d| Some(DepthPrior { inverse_depth: d.iter().map(|x| x * 1.2).collect(), weight: vec![1.0; d.len()] }))
        .collect();
    let config = BaConfig { iterations: 8, optimize_depths: false, ..BaConfig::default() };
    let mut problem = BaProblem {
        camera: scene.camera,
        camera_from_world: &mut poses,
        inverse_depth: &mut depth,
        depth_prior: &priors,
        edges: &scene.edges,
        pose_factors: &[],
        fixed_poses: 1,
    };
    let report = solve(&mut problem, &config).unwrap();
    let (dt, dr) = worst_pose_error(&poses, &scene.poses);
    eprintln!("motion only: {report:?}, pose error {dt:.2e} m / {dr:.2e} deg");
    assert_eq!(depth, scene.depth, "motion-only mode changed inverse depths");
    assert!(dt < 1e-5 && dr < 1e-4, "pose error {dt} m, {dr} deg");
}

/// The predicted standard deviation (rms over the three axes, metres) of each non-fixed camera
/// centre for i.i.d. flow noise of `sigma` px: `σ² S⁻¹` of the reduced system at the truth,
/// mapped to camera centres by central differences.
fn predicted_centre_sd(scene: &Scene, edges: &[BaEdge], fixed: usize, sigma: f64) -> Vec<f64> {
    let pixels = scene.depth[0].len();
    let mut workspace =
        super::schur::Workspace::new(scene.poses.len(), pixels, edges, fixed, true, DEFAULT_DEPTH_DAMPING);
    let estimate = super::schur::Estimate {
        intrinsics: Intrinsics::new(&scene.camera),
        gate: Gate::new(&scene.camera, Some(DEFAULT_MIN_DEPTH_M)),
        camera_from_world: &scene.poses,
        inverse_depth: &scene.depth,
        depth_prior: &[],
        edges,
        pose_factors: &[],
        prior_weight: 0.0,
    };
    workspace.linearize(&estimate);
    let (s, _) = workspace.reduced_system(edges);
    let covariance = s.try_inverse().unwrap() * (sigma * sigma);
    let centre = |p: &Isometry3<f64>| p.inverse().translation.vector;
    (fixed..scene.poses.len())
        .map(|k| {
            let truth = scene.poses[k];
            let h = 1e-6;
            let mut jacobian = nalgebra::Matrix3x6::<f64>::zeros();
            for c in 0..6 {
                let mut e = Vector6::zeros();
                e[c] = h;
                jacobian
                    .set_column(c, &((centre(&(se3::exp(&e) * truth)) - centre(&(se3::exp(&-e) * truth))) / (2.0 * h)));
            }
            let v = 6 * (k - fixed);
            let block = covariance.view((v, v), (6, 6)).into_owned();
            (jacobian * block * jacobian.transpose()).trace().sqrt()
        })
        .collect()
}

#[test]
fn noisy_targets_with_zero_weighted_outliers() {
    let scene = Scene::new(6, 3);
    let sigma = 0.3;
    let mut rng = SplitMix64::new(21);
    let mut edges = scene.edges.clone();
    let mut outliers = 0;
    for edge in &mut edges {
        for (t, w) in edge.target_px.iter_mut().zip(&mut edge.weight) {
            if rng.next_f64() < 0.1 {
                // A gross outlier, which the (simulated) confidence has caught.
                t[0] += rng.uniform(-20.0, 20.0) as f32;
                t[1] += rng.uniform(-20.0, 20.0) as f32;
                *w = [0.0, 0.0];
                outliers += 1;
            } else {
                t[0] += (sigma * rng.normal()) as f32;
                t[1] += (sigma * rng.normal()) as f32;
            }
        }
    }
    // Two fixed poses fix the scale: the 0.05 depth prior would pin it only to a few per cent at
    // this noise (its information, μ Σ d², is tiny next to the flow's).
    let fixed = 2;
    let predicted = predicted_centre_sd(&scene, &edges, fixed, sigma);
    let mut poses = scene.poses.clone();
    perturb_poses(&mut poses, fixed, 0.02, 1.0, &mut rng);
    let mut depth = scene.depth.clone();
    for d in depth.iter_mut().flatten() {
        *d *= rng.uniform(0.9, 1.1) as f32;
    }
    let mut problem = BaProblem {
        camera: scene.camera,
        camera_from_world: &mut poses,
        inverse_depth: &mut depth,
        depth_prior: &[],
        edges: &edges,
        pose_factors: &[],
        fixed_poses: fixed,
    };
    let report = solve(&mut problem, &BaConfig { iterations: 12, ..BaConfig::default() }).unwrap();
    let errors: Vec<(f64, f64)> = poses.iter().zip(&scene.poses).skip(fixed).map(|(e, t)| pose_error(e, t)).collect();
    let errors_mm: Vec<String> = errors.iter().map(|(t, r)| format!("{:.2} mm / {r:.3} deg", t * 1e3)).collect();
    let predicted_mm: Vec<String> = predicted.iter().map(|sd| format!("{:.2} mm", sd * 1e3)).collect();
    eprintln!(
        "noisy ({outliers} outliers): {report:?}\n  pose errors {errors_mm:?}\n  predicted centre sd {predicted_mm:?}"
    );
    for ((dt, dr), sd) in errors.iter().zip(&predicted) {
        assert!(*dt < 5e-3, "pose error {dt} m (predicted sd {sd} m)");
        assert!(*dt < 4.0 * sd, "pose error {dt} m is beyond 4 predicted sd ({sd} m)");
        assert!(*dr < 0.2, "rotation error {dr} deg");
    }
}

#[test]
fn reprojection_helpers() {
    let camera = grid_camera();
    let poses = camera_path(2);
    let depth = room_inverse_depth(&camera, &poses[0]);
    // The identity gives back the grid and zero flow.
    let same = reproject(&camera, &poses[0], &poses[0], &depth);
    assert!((same[65][0] - 1.0).abs() < 1e-4 && (same[65][1] - 1.0).abs() < 1e-4);
    assert!(mean_flow(&camera, &poses[0], &poses[0], &depth).unwrap() < 1e-4);
    // Against the camera model: unproject, move, project.
    let moved = reproject(&camera, &poses[0], &poses[1], &depth);
    let p = 10 * 64 + 20;
    let x = camera.unproject(20.0, 10.0, 1.0 / f64::from(depth[p]));
    let expected = camera.project(&(poses[1] * poses[0].inverse() * Point3::from(x.coords))).unwrap();
    assert!((f64::from(moved[p][0]) - expected.x).abs() < 1e-3 && (f64::from(moved[p][1]) - expected.y).abs() < 1e-3);
    let flow = mean_flow(&camera, &poses[0], &poses[1], &depth).unwrap();
    assert!(flow > 1.0 && flow < 20.0, "mean flow {flow}");
    // Zero inverse depth is invalid.
    let mut holes = depth.clone();
    holes[3] = 0.0;
    assert!(reproject(&camera, &poses[0], &poses[1], &holes)[3][0].is_nan());
    assert!(mean_flow(&camera, &poses[0], &poses[1], &vec![0.0; depth.len()]).is_none());
}

#[test]
fn rejects_inconsistent_input() {
    let scene = Scene::new(3, 1);
    let mut poses = scene.poses.clone();
    let mut depth = scene.depth.clone();
    let mut bad = scene.edges.clone();
    bad[0].target = bad[0].source;
    let mut problem = BaProblem {
        camera: scene.camera,
        camera_from_world: &mut poses,
        inverse_depth: &mut depth,
        depth_prior: &[],
        edges: &bad,
        pose_factors: &[],
        fixed_poses: 1,
    };
    assert!(matches!(solve(&mut problem, &BaConfig::default()), Err(EngineError::InvalidInput(_))));
    let mut short = scene.edges.clone();
    short[1].weight.pop();
    problem.edges = &short;
    assert!(matches!(solve(&mut problem, &BaConfig::default()), Err(EngineError::InvalidInput(_))));
    let mut negative = scene.edges.clone();
    negative[1].weight[5] = [-1.0, 0.0];
    problem.edges = &negative;
    assert!(matches!(solve(&mut problem, &BaConfig::default()), Err(EngineError::InvalidInput(_))));
    problem.edges = &scene.edges;
    problem.inverse_depth[0][0] = f32::NAN;
    assert!(matches!(solve(&mut problem, &BaConfig::default()), Err(EngineError::InvalidInput(_))));
}

#[test]
fn everything_fixed_is_a_no_op() {
    let scene = Scene::new(3, 1);
    let mut poses = scene.poses.clone();
    let mut depth = scene.depth.clone();
    let mut problem = BaProblem {
        camera: scene.camera,
        camera_from_world: &mut poses,
        inverse_depth: &mut depth,
        depth_prior: &[],
        edges: &scene.edges,
        pose_factors: &[],
        fixed_poses: 3,
    };
    let report = solve(&mut problem, &BaConfig { optimize_depths: false, ..BaConfig::default() }).unwrap();
    assert_eq!(report.iterations, 0);
    assert!(report.final_cost < 1e-6 && report.valid_residuals > 0);
    assert_eq!(poses, scene.poses);
}

/// A local BA of DROID's size: 25 keyframes, 75 edges, 48×64 grid. Run with
/// `cargo test --release -p scout-slam dba::tests::timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing print; run in release"]
fn timing_local_ba_25_keyframes_75_edges() {
    let keyframes: usize = 25;
    let camera = grid_camera();
    let poses_true: Vec<Isometry3<f64>> = (0..keyframes)
        .map(|k| {
            let t = k as f64;
            pose([-0.5 + 0.04 * t, 0.03 * (0.4 * t).sin(), -0.2 + 0.02 * t], -4.0 + 0.4 * t, (0.3 * t).cos(), 0.2 * t)
        })
        .collect();
    let depth_true: Vec<Vec<f32>> = poses_true.iter().map(|p| room_inverse_depth(&camera, p)).collect();
    let mut edges = Vec::new();
    for i in 0..keyframes {
        for j in [i + 1, i + 2, i.wrapping_sub(1)] {
            if j < keyframes && edges.len() < 75 {
                edges.push(exact_edge(&camera, &poses_true, &depth_true, i, j));
            }
        }
    }
    while edges.len() < 75 {
        let i = edges.len() % (keyframes - 3);
        edges.push(exact_edge(&camera, &poses_true, &depth_true, i, i + 3));
    }
    let mut rng = SplitMix64::new(1);
    let priors: Vec<Option<DepthPrior>> =
        depth_true.iter().map(|d| Some(DepthPrior { inverse_depth: d.clone(), weight: vec![1.0; d.len()] })).collect();
    let run = |iterations: u32, optimize_depths: bool, rng: &mut SplitMix64| {
        let mut poses = poses_true.clone();
        perturb_poses(&mut poses, 1, 0.01, 0.5, rng);
        let mut depth = depth_true.clone();
        let mut problem = BaProblem {
            camera,
            camera_from_world: &mut poses,
            inverse_depth: &mut depth,
            depth_prior: &priors,
            edges: &edges,
            pose_factors: &[],
            fixed_poses: 1,
        };
        let config = BaConfig { iterations, optimize_depths, ..BaConfig::default() };
        let start = std::time::Instant::now();
        solve(&mut problem, &config).unwrap();
        start.elapsed().as_secs_f64() * 1e3
    };
    for optimize_depths in [true, false] {
        let _warm = run(1, optimize_depths, &mut rng);
        let best = |iterations: u32, rng: &mut SplitMix64| {
            (0..5).map(|_| run(iterations, optimize_depths, rng)).fold(f64::MAX, f64::min)
        };
        let one = best(1, &mut rng);
        let nine = best(9, &mut rng);
        eprintln!(
            "dense BA, 25 keyframes / {} edges / 48x64, depths {optimize_depths}: {:.2} ms per iteration ({one:.2} ms for 1, {nine:.2} ms for 9)",
            edges.len(),
            (nine - one) / 8.0
        );
    }
}
