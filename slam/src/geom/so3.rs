//! SO(3): exponential and logarithm maps, hat operator.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Below this rotation angle (radians) the series expansions are used instead of closed forms.
pub const SMALL_ANGLE: f64 = 1e-8;

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Exponential map: rotation vector (axis × angle) to a unit quaternion.
pub fn exp(omega: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*omega)
}

/// Logarithm map: unit quaternion to rotation vector with angle in `[0, π]`.
///
/// The quaternion double cover (`q` and `-q`) maps to the same rotation vector.
pub fn log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// Rotation matrix of a rotation vector.
pub fn exp_matrix(omega: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::from_scaled_axis(*omega).into_inner()
}
