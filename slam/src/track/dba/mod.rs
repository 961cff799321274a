//! Dense bundle adjustment (DBA) over a keyframe graph, DROID-SLAM style (docs/DESIGN.md §4.4).
//!
//! Keyframe `i` has a pose `T_i` (camera from world) and an inverse-depth map `d_i` on the BA
//! grid; edge `(i, j)` gives, per source pixel `p`, a flow target `f̃_ij(p)` in keyframe `j`'s grid
//! and a confidence `w_ij(p)`. [`solve`] minimises
//!
//! `Σ_(i,j) Σ_p w_ij(p) ‖f̃_ij(p) − Π(T_j T_i⁻¹ Π⁻¹(p, d_i(p)))‖² + μ Σ_i Σ_p m_i(p) (d_i(p) − d̃_i(p))²`
//!
//! plus, for each measured relative motion `Z_ij` ([`PoseFactor`]), `rᵀ Λ r` with
//! `r = log(T_j T_i⁻¹ Z_ij⁻¹)`
//!
//! by damped Gauss–Newton over the non-fixed poses and all inverse depths, eliminating the depths
//! with the Schur complement (`schur.rs`). Residuals whose point lands closer than
//! [`BaConfig::min_depth_m`] to the target camera or outside its image count with zero weight in
//! that iteration. With [`BaConfig::optimize_depths`] off it is motion-only (poses only).
//!
//! Files: `problem.rs` (the types and their validation), `residual.rs` (the residual, its
//! analytic Jacobians, [`reproject`], [`mean_flow`]), `schur.rs` (normal equations and the
//! reduced pose system), `pose_factor.rs` (relative-pose factors), `solve.rs` (the iteration), `tests.rs`.

mod pose_factor;
mod problem;
mod residual;
mod schur;
mod solve;

pub use pose_factor::PoseFactor;
pub use problem::{
    BaConfig, BaEdge, BaProblem, BaReport, DEFAULT_DEPTH_DAMPING, DEFAULT_ITERATIONS, DEFAULT_LM_LAMBDA,
    DEFAULT_MIN_DEPTH_M, DEFAULT_POSE_DAMPING, DEFAULT_PRIOR_WEIGHT, DepthPrior,
};
pub use residual::{mean_flow, reproject};
pub use solve::{MIN_INVERSE_DEPTH, solve};

#[cfg(test)]
mod tests;
