//! The Gauss–Newton / Levenberg–Marquardt loop of the dense bundle adjustment.
//!
//! Like DROID-SLAM's `BA`, every iteration linearises at the current estimate, damps the reduced
//! pose system as `S + (ep + λ S_kk)` on its diagonal (the depth diagonal is already damped by
//! `depth_damping`), solves it by Cholesky, back-substitutes the depths and applies the step
//! without a cost test: the damping is fixed, as in DROID, so the result of a call does not hinge
//! on cost comparisons across changing sets of valid pixels.
//!
//! Pose updates are left perturbations of the camera-from-world poses, `T ← exp(δ) T`, i.e. `δ`
//! is expressed in the camera frame. Inverse depths are clamped to at least
//! [`MIN_INVERSE_DEPTH`] after every update (DROID clamps disparities the same way), which also
//! keeps every optimised point in front of its source camera.

use nalgebra::{DMatrix, DVector, Vector6};

use super::pose_factor;
use super::problem::{BaConfig, BaProblem, BaReport, grid_pixels, validate};
use super::residual::{Gate, Intrinsics};
use super::schur::{Estimate, Workspace, evaluate};
use crate::EngineError;
use crate::geom::se3;

/// Smallest inverse depth (1/m) an optimised pixel may take: 1 km, beyond anything the grid
/// resolves, and positive so every point stays in front of its own camera.
pub const MIN_INVERSE_DEPTH: f32 = 1e-3;

/// Runs dense bundle adjustment on `problem` in place: the poses of keyframes
/// `fixed_poses..` and (unless [`BaConfig::optimize_depths`] is off) every inverse depth.
///
/// Errors: [`EngineError::InvalidInput`] for inconsistent sizes, out-of-range edges, negative
/// weights or non-finite inverse depths; [`EngineError::Numerical`] when the reduced system
/// cannot be solved or the step is not finite (the state is left at the last good iterate).
pub fn solve(problem: &mut BaProblem<'_>, config: &BaConfig) -> Result<BaReport, EngineError> {
    validate(problem, config)?;
    if problem.inverse_depth.iter().flatten().any(|d| !d.is_finite()) {
        return Err(EngineError::InvalidInput("an inverse depth is not finite".into()));
    }
    let keyframes = problem.camera_from_world.len();
    let pixels = grid_pixels(&problem.camera);
    let intrinsics = Intrinsics::new(&problem.camera);
    let gate = Gate::new(&problem.camera, config.min_depth_m);
    if config.optimize_depths {
        for d in problem.inverse_depth.iter_mut().flatten() {
            *d = d.max(MIN_INVERSE_DEPTH);
        }
    }
    let mut workspace = Workspace::new(
        keyframes,
        pixels,
        problem.edges,
        problem.fixed_poses,
        config.optimize_depths,
        config.depth_damping,
    );
    let has_unknowns = workspace.pose_vars() > 0 || config.optimize_depths;
    let mut initial_cost = None;
    let mut iterations = 0;
    if has_unknowns {
        for _ in 0..config.iterations {
            let (pose_step, evaluation) = step(problem, config, intrinsics, gate, &mut workspace)?;
            initial_cost.get_or_insert(evaluation.cost);
            apply(problem, config, &workspace, &pose_step);
            iterations += 1;
        }
    }
    let last = evaluate(&estimate(problem, config, intrinsics, gate));
    Ok(BaReport {
        iterations,
        initial_cost: initial_cost.unwrap_or(last.cost),
        final_cost: last.cost,
        valid_residuals: last.valid,
    })
}

/// One linearisation and damped solve at the current estimate: the pose step (6 per non-fixed
/// keyframe, in order) and, in `workspace.depth_step`, the inverse-depth step; nothing applied.
pub(crate) fn step(
    problem: &BaProblem<'_>,
    config: &BaConfig,
    intrinsics: Intrinsics,
    gate: Gate,
    workspace: &mut Workspace,
) -> Result<(DVector<f64>, super::schur::Evaluation), EngineError> {
    let evaluation = workspace.linearize(&estimate(problem, config, intrinsics, gate));
    let (mut s, mut y) = workspace.reduced_system(problem.edges);
    pose_factor::accumulate(problem.pose_factors, problem.camera_from_world, workspace.pose_var(), &mut s, &mut y);
    for k in 0..s.nrows() {
        s[(k, k)] += config.pose_damping + config.lm_lambda * s[(k, k)];
    }
    let pose_step = solve_pose_system(s, &y)?;
    workspace.back_substitute(problem.edges, &pose_step);
    if workspace.depth_step.iter().any(|x| !x.is_finite()) {
        return Err(EngineError::Numerical("dense BA inverse-depth step is not finite".into()));
    }
    Ok((pose_step, evaluation))
}

/// The step a single iteration of [`solve`] would take, without applying it (for tests that
/// compare it with a dense reference): the pose step and the inverse-depth step per keyframe pixel.
#[cfg(test)]
pub(crate) fn gauss_newton_step(
    problem: &BaProblem<'_>,
    config: &BaConfig,
) -> Result<(DVector<f64>, Vec<f64>), EngineError> {
    validate(problem, config)?;
    let mut workspace = Workspace::new(
        problem.camera_from_world.len(),
        grid_pixels(&problem.camera),
        problem.edges,
        problem.fixed_poses,
        config.optimize_depths,
        config.depth_damping,
    );
    let intrinsics = Intrinsics::new(&problem.camera);
    let gate = Gate::new(&problem.camera, config.min_depth_m);
    let (pose_step, _) = step(problem, config, intrinsics, gate, &mut workspace)?;
    Ok((pose_step, workspace.depth_step))
}

fn estimate<'a>(problem: &'a BaProblem<'_>, config: &BaConfig, intrinsics: Intrinsics, gate: Gate) -> Estimate<'a> {
    Estimate {
        intrinsics,
        gate,
        camera_from_world: problem.camera_from_world,
        inverse_depth: problem.inverse_depth,
        depth_prior: problem.depth_prior,
        edges: problem.edges,
        pose_factors: problem.pose_factors,
        prior_weight: config.prior_weight,
    }
}

/// Solves the damped reduced system by Cholesky; LU only if rounding made it lose definiteness.
fn solve_pose_system(s: DMatrix<f64>, y: &DVector<f64>) -> Result<DVector<f64>, EngineError> {
    if s.nrows() == 0 {
        return Ok(DVector::zeros(0));
    }
    let step = match s.clone().cholesky() {
        Some(cholesky) => cholesky.solve(y),
        None => s.lu().solve(y).ok_or_else(|| EngineError::Numerical("dense BA pose system is singular".into()))?,
    };
    if step.iter().all(|x| x.is_finite()) {
        Ok(step)
    } else {
        Err(EngineError::Numerical("dense BA pose step is not finite".into()))
    }
}

/// Applies a step: `T ← exp(δ) T` for the non-fixed poses, `d ← max(d + δd, MIN_INVERSE_DEPTH)`.
fn apply(problem: &mut BaProblem<'_>, config: &BaConfig, workspace: &Workspace, pose_step: &DVector<f64>) {
    let fixed = problem.fixed_poses;
    for (k, pose) in problem.camera_from_world.iter_mut().enumerate().skip(fixed) {
        let delta: Vector6<f64> = pose_step.fixed_rows::<6>(6 * (k - fixed)).into_owned();
        *pose = se3::exp(&delta) * *pose;
        // Products of unit quaternions drift off the unit sphere by rounding; over many
        // iterations and calls that would shear the rotation.
        pose.rotation.renormalize();
    }
    if config.optimize_depths {
        let pixels = grid_pixels(&problem.camera);
        for (k, depth) in problem.inverse_depth.iter_mut().enumerate() {
            for (p, d) in depth.iter_mut().enumerate() {
                let updated = f64::from(*d) + workspace.depth_step[k * pixels + p];
                *d = (updated as f32).max(MIN_INVERSE_DEPTH);
            }
        }
    }
}
