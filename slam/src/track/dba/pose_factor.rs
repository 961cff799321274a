//! Relative-pose factors between keyframes: a measured `target_from_source` motion with its
//! information, added to the reduced pose system beside the flow edges.
//!
//! A factor says "keyframe `target` sees keyframe `source` moved by `Z`", with residual
//! `r = log(T_t T_s⁻¹ Z⁻¹)` (the left perturbation that takes the measurement to the estimate)
//! and cost `rᵀ Λ r`. With the solver's left perturbations `T ← exp(δ) T`,
//! `∂r/∂δ_t = J_l⁻¹(r)` and `∂r/∂δ_s = −J_l⁻¹(r) Ad(T_t T_s⁻¹)`. Factors touch poses only, so they
//! enter the Schur-reduced system directly: where the flow has no texture to measure (large flat
//! surfaces) the dense aligner's keyframe-to-keyframe motion still holds the poses.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, Vector6};

use crate::geom::se3;

/// One measured relative motion between two keyframes.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseFactor {
    /// The keyframe the motion starts from.
    pub source: usize,
    /// The keyframe whose camera the motion maps into, different from `source`.
    pub target: usize,
    /// The measured `T_target T_source⁻¹`.
    pub target_from_source: Isometry3<f64>,
    /// Information `Λ` (symmetric, positive semi-definite) of the residual's left perturbation,
    /// ordered `[ρ; ω]` like [`se3`].
    pub information: Matrix6<f64>,
}

impl PoseFactor {
    /// `log(T_t T_s⁻¹ Z⁻¹)` at the given poses.
    pub fn residual(&self, camera_from_world: &[Isometry3<f64>]) -> Vector6<f64> {
        let predicted = camera_from_world[self.target] * camera_from_world[self.source].inverse();
        se3::log(&(predicted * self.target_from_source.inverse()))
    }

    /// Whether the information is finite and symmetric (to rounding), as the solver requires.
    pub fn has_valid_information(&self) -> bool {
        let m = &self.information;
        m.iter().all(|x| x.is_finite()) && (m - m.transpose()).abs().max() <= 1e-9 * m.abs().max().max(1.0)
    }

    /// `rᵀ Λ r` at the given poses.
    pub fn cost(&self, camera_from_world: &[Isometry3<f64>]) -> f64 {
        let r = self.residual(camera_from_world);
        r.dot(&(self.information * r))
    }

    /// The residual and its Jacobians `(∂r/∂δ_source, ∂r/∂δ_target)`.
    pub fn linearize(&self, camera_from_world: &[Isometry3<f64>]) -> (Vector6<f64>, Matrix6<f64>, Matrix6<f64>) {
        let predicted = camera_from_world[self.target] * camera_from_world[self.source].inverse();
        let r = se3::log(&(predicted * self.target_from_source.inverse()));
        let d_target = se3::left_jacobian_inverse(&r);
        let d_source = -d_target * se3::adjoint(&predicted);
        (r, d_source, d_target)
    }
}

/// Adds every factor's `JᵀΛJ` to the reduced system `s` and `−JᵀΛr` to `y` (the solver solves
/// `s δ = y`); `pose_var[k]` is keyframe `k`'s variable, `None` where its pose is fixed.
pub(crate) fn accumulate(
    factors: &[PoseFactor],
    camera_from_world: &[Isometry3<f64>],
    pose_var: &[Option<usize>],
    s: &mut DMatrix<f64>,
    y: &mut DVector<f64>,
) {
    for factor in factors {
        let (r, d_source, d_target) = factor.linearize(camera_from_world);
        let ends = [(pose_var[factor.source], d_source), (pose_var[factor.target], d_target)];
        for (row_var, row_j) in ends {
            let Some(a) = row_var else { continue };
            let weighted = row_j.transpose() * factor.information;
            let mut segment = y.fixed_rows_mut::<6>(6 * a);
            segment -= weighted * r;
            for (col_var, col_j) in ends {
                let Some(b) = col_var else { continue };
                let mut block = s.fixed_view_mut::<6, 6>(6 * a, 6 * b);
                block += weighted * col_j;
            }
        }
    }
}

/// `Σ rᵀ Λ r` over the factors.
pub(crate) fn total_cost(factors: &[PoseFactor], camera_from_world: &[Isometry3<f64>]) -> f64 {
    factors.iter().map(|f| f.cost(camera_from_world)).sum()
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    use super::*;

    fn pose(t: [f64; 3], axis_angle: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::new(Vector3::from(axis_angle)))
    }

    fn factor() -> (PoseFactor, Vec<Isometry3<f64>>) {
        let poses = vec![pose([0.1, -0.2, 0.3], [0.05, 0.1, -0.02]), pose([0.3, 0.1, 0.2], [-0.1, 0.2, 0.07])];
        let measured = pose([0.02, -0.01, 0.03], [0.01, -0.02, 0.03]) * poses[1] * poses[0].inverse();
        let information = Matrix6::from_fn(|r, c| if r == c { 2.0 + r as f64 } else { 0.1 });
        (PoseFactor { source: 0, target: 1, target_from_source: measured, information }, poses)
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let (factor, poses) = factor();
        let (r0, d_source, d_target) = factor.linearize(&poses);
        let h = 1e-6;
        for (which, analytic) in [(0usize, d_source), (1, d_target)] {
            for k in 0..6 {
                let mut delta = Vector6::zeros();
                delta[k] = h;
                let mut plus = poses.clone();
                plus[which] = se3::exp(&delta) * plus[which];
                let mut minus = poses.clone();
                minus[which] = se3::exp(&-delta) * minus[which];
                let numeric = (factor.residual(&plus) - factor.residual(&minus)) / (2.0 * h);
                let error = (numeric - analytic.column(k)).norm();
                assert!(error < 1e-6, "pose {which} column {k}: {error:e}");
            }
        }
        assert!(r0.norm() > 0.01, "the test factor is not at its optimum");
    }

    #[test]
    fn a_factor_at_its_measurement_costs_nothing() {
        let (mut factor, poses) = factor();
        factor.target_from_source = poses[1] * poses[0].inverse();
        assert!(factor.residual(&poses).norm() < 1e-12);
        assert!(factor.cost(&poses) < 1e-20);
    }

    #[test]
    fn the_solver_moves_a_pose_that_no_flow_constrains_to_its_factor() {
        use crate::geom::PinholeCamera;
        use crate::track::dba::{BaConfig, BaEdge, BaProblem, solve};
        let camera = PinholeCamera::new(20.0, 20.0, 4.0, 3.0, 8, 6).expect("camera");
        let (factor, mut poses) = factor();
        let pixels = 48;
        let mut depths = vec![vec![0.5f32; pixels]; 2];
        // An edge whose every weight is zero: the flow says nothing about the motion.
        let edges =
            [BaEdge { source: 0, target: 1, target_px: vec![[1.0, 1.0]; pixels], weight: vec![[0.0, 0.0]; pixels] }];
        let mut problem = BaProblem {
            camera,
            camera_from_world: &mut poses,
            inverse_depth: &mut depths,
            depth_prior: &[],
            edges: &edges,
            pose_factors: std::slice::from_ref(&factor),
            fixed_poses: 1,
        };
        let config = BaConfig { iterations: 10, pose_damping: 0.0, optimize_depths: false, ..BaConfig::default() };
        let report = solve(&mut problem, &config).expect("solves");
        assert!(report.final_cost < 1e-6 * report.initial_cost, "{report:?}");
        let expected = factor.target_from_source * poses[0];
        assert!((poses[1].translation.vector - expected.translation.vector).norm() < 1e-6);
    }

    #[test]
    fn one_gauss_newton_step_on_a_free_target_reaches_the_measurement() {
        let (factor, mut poses) = factor();
        let pose_var = [None, Some(0)];
        for _ in 0..3 {
            let mut s = DMatrix::zeros(6, 6);
            let mut y = DVector::zeros(6);
            accumulate(std::slice::from_ref(&factor), &poses, &pose_var, &mut s, &mut y);
            let step = s.cholesky().expect("positive definite").solve(&y);
            poses[1] = se3::exp(&Vector6::from_iterator(step.iter().copied())) * poses[1];
        }
        let expected = factor.target_from_source * poses[0];
        assert!((poses[1].translation.vector - expected.translation.vector).norm() < 1e-9);
        assert!(poses[1].rotation.angle_to(&expected.rotation) < 1e-9);
        assert!(total_cost(std::slice::from_ref(&factor), &poses) < 1e-16);
    }
}
