//! SE(3): exponential and logarithm maps on `Isometry3<f64>`.
//!
//! Tangent vectors are `[ρ; ω]` (translation part first). `exp(ξ)` is the group element whose
//! rotation is `exp(ω)` and whose translation is `V(ω) ρ`.

use nalgebra::{Isometry3, Matrix3, Translation3, Vector3, Vector6};

use super::so3::{self, SMALL_ANGLE};

/// The left Jacobian `V(ω)` of SO(3), which maps `ρ` to the translation of `exp([ρ; ω])`.
pub fn so3_left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let w = so3::hat(omega);
    let w2 = w * w;
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        return Matrix3::identity() + 0.5 * w + w2 / 6.0;
    }
    let theta = theta2.sqrt();
    let a = (1.0 - theta.cos()) / theta2;
    let b = (theta - theta.sin()) / (theta2 * theta);
    Matrix3::identity() + a * w + b * w2
}

/// Inverse of [`so3_left_jacobian`].
pub fn so3_left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let w = so3::hat(omega);
    let w2 = w * w;
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        return Matrix3::identity() - 0.5 * w + w2 / 12.0;
    }
    let theta = theta2.sqrt();
    let half = 0.5 * theta;
    let c = (1.0 - half * half.cos() / half.sin()) / theta2;
    Matrix3::identity() - 0.5 * w + c * w2
}

/// Exponential map `ξ = [ρ; ω] ↦ exp(ξ)`.
pub fn exp(xi: &Vector6<f64>) -> Isometry3<f64> {
    let rho = xi.fixed_rows::<3>(0).into_owned();
    let omega = xi.fixed_rows::<3>(3).into_owned();
    let rotation = so3::exp(&omega);
    let translation = so3_left_jacobian(&omega) * rho;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// Logarithm map, the inverse of [`exp`] for rotation angles below π.
pub fn log(pose: &Isometry3<f64>) -> Vector6<f64> {
    let omega = so3::log(&pose.rotation);
    let rho = so3_left_jacobian_inverse(&omega) * pose.translation.vector;
    let mut xi = Vector6::zeros();
    xi.fixed_rows_mut::<3>(0).copy_from(&rho);
    xi.fixed_rows_mut::<3>(3).copy_from(&omega);
    xi
}
