//! SO(3): exponential and logarithm maps, hat/vee, and the left/right Jacobians.
//!
//! Rotation vectors `ω` are axis × angle in radians. The Jacobians follow Barfoot, *State
//! Estimation for Robotics*: `exp(ω + δ) ≈ exp(J_l(ω) δ) exp(ω) ≈ exp(ω) exp(J_r(ω) δ)`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Below this rotation angle (radians) the series expansions are used instead of closed forms.
pub const SMALL_ANGLE: f64 = 1e-8;

/// Below this angle the Jacobian coefficients use Taylor series: their closed forms lose digits
/// to cancellation (e.g. `θ - sin θ`) long before `SMALL_ANGLE`, and a three-term series is exact
/// to machine precision here.
const SERIES_ANGLE: f64 = 1e-3;

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Inverse of [`hat`]: the vector of a skew-symmetric matrix (only its skew part is read).
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(0.5 * (m[(2, 1)] - m[(1, 2)]), 0.5 * (m[(0, 2)] - m[(2, 0)]), 0.5 * (m[(1, 0)] - m[(0, 1)]))
}

/// Exponential map: rotation vector (axis × angle) to a unit quaternion.
pub fn exp(omega: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*omega)
}

/// Logarithm map: unit quaternion to rotation vector with angle in `[0, π]`.
///
/// The quaternion double cover (`q` and `-q`) maps to the same rotation vector. Uses `atan2`
/// rather than `acos(w)` so tiny angles keep full relative precision.
pub fn log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let quat = q.quaternion();
    // Pick the hemisphere with w >= 0 so the angle lands in [0, π].
    let (w, v) = if quat.w < 0.0 { (-quat.w, -quat.imag()) } else { (quat.w, quat.imag()) };
    let sin_half = v.norm();
    if sin_half < SMALL_ANGLE {
        // θ = 2 atan(s / w) ≈ 2 s / w (1 - s²/(3w²)); the axis is v / s.
        let w2 = w * w;
        return v * (2.0 / w) * (1.0 - sin_half * sin_half / (3.0 * w2));
    }
    let theta = 2.0 * sin_half.atan2(w);
    v * (theta / sin_half)
}

/// Rotation matrix of a rotation vector.
pub fn exp_matrix(omega: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::from_scaled_axis(*omega).into_inner()
}

/// `(1 - cos θ)/θ²` and `(θ - sin θ)/θ³` given `θ²`, accurate for all angles.
fn jacobian_coefficients(theta2: f64) -> (f64, f64) {
    if theta2 < SERIES_ANGLE * SERIES_ANGLE {
        let a = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0;
        let b = 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0;
        return (a, b);
    }
    let theta = theta2.sqrt();
    // 2 sin²(θ/2) avoids the cancellation of 1 - cos θ.
    let s = (0.5 * theta).sin();
    let a = 2.0 * s * s / theta2;
    let b = (theta - theta.sin()) / (theta2 * theta);
    (a, b)
}

/// `(1 - (θ/2) cot(θ/2)) / θ²`, the `[ω]×²` coefficient of the inverse Jacobians.
fn inverse_jacobian_coefficient(theta2: f64) -> f64 {
    if theta2 < SERIES_ANGLE * SERIES_ANGLE {
        return 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0;
    }
    let half = 0.5 * theta2.sqrt();
    (1.0 - half * half.cos() / half.sin()) / theta2
}

/// The left Jacobian `J_l(ω) = I + (1-cos θ)/θ² [ω]× + (θ-sin θ)/θ³ [ω]×²`.
///
/// It is also `V(ω)`, which maps `ρ` to the translation of the SE(3) exponential.
pub fn left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let (a, b) = jacobian_coefficients(omega.norm_squared());
    let w = hat(omega);
    Matrix3::identity() + a * w + b * (w * w)
}

/// Inverse of [`left_jacobian`].
pub fn left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let c = inverse_jacobian_coefficient(omega.norm_squared());
    let w = hat(omega);
    Matrix3::identity() - 0.5 * w + c * (w * w)
}

/// The right Jacobian `J_r(ω) = J_l(-ω) = J_l(ω)ᵀ`: `exp(ω + δ) ≈ exp(ω) exp(J_r(ω) δ)`.
pub fn right_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    left_jacobian(&-omega)
}

/// Inverse of [`right_jacobian`].
pub fn right_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    left_jacobian_inverse(&-omega)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::geom::test_rng::SplitMix64;

    fn random_omegas() -> Vec<Vector3<f64>> {
        let mut rng = SplitMix64::new(0x5eed_0003);
        let mut out = Vec::new();
        for scale in [1e-10, 1e-7, 1e-4, 1e-2, 0.5, 2.0] {
            for _ in 0..50 {
                out.push(rng.unit_vector() * scale * rng.uniform(0.5, 1.0));
            }
        }
        // Near π, where the quaternion's w crosses zero.
        for _ in 0..50 {
            out.push(rng.unit_vector() * (std::f64::consts::PI - rng.uniform(1e-9, 1e-3)));
        }
        out
    }

    #[test]
    fn hat_vee_round_trip_and_cross_product() {
        let v = Vector3::new(0.3, -1.2, 2.5);
        let w = Vector3::new(-0.7, 0.1, 0.4);
        assert_eq!(vee(&hat(&v)), v);
        assert!((hat(&v) * w - v.cross(&w)).norm() < 1e-15);
    }

    #[test]
    fn log_of_exp_is_identity_map() {
        for omega in random_omegas() {
            let back = log(&exp(&omega));
            let err = (back - omega).norm();
            assert!(err <= 1e-12 * omega.norm().max(1e-300) + 1e-15, "omega {omega:?} back {back:?} err {err}");
        }
    }

    #[test]
    fn exp_of_log_is_identity_map() {
        for omega in random_omegas() {
            let q = exp(&omega);
            let again = exp(&log(&q));
            assert!(q.angle_to(&again) < 1e-12, "{omega:?}");
        }
    }

    #[test]
    fn exp_matches_rotation_matrix() {
        for omega in random_omegas() {
            let m = exp(&omega).to_rotation_matrix().into_inner();
            assert!((m - exp_matrix(&omega)).norm() < 1e-12);
        }
    }

    #[test]
    fn log_handles_negative_w_hemisphere() {
        let omega = Vector3::new(0.1, -0.2, 0.3);
        let q = exp(&omega);
        let flipped = UnitQuaternion::new_unchecked(-q.into_inner());
        assert!((log(&flipped) - omega).norm() < 1e-14);
    }

    /// Central difference of `log(exp(ω + δ) exp(ω)⁻¹)` (left) or `log(exp(ω)⁻¹ exp(ω + δ))` (right).
    fn numeric_jacobian(omega: &Vector3<f64>, left: bool) -> Matrix3<f64> {
        let h = 1e-6;
        let base = exp(omega);
        let mut j = Matrix3::zeros();
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let f = |delta: Vector3<f64>| {
                let moved = exp(&(omega + delta));
                if left { log(&(moved * base.inverse())) } else { log(&(base.inverse() * moved)) }
            };
            j.set_column(k, &((f(d) - f(-d)) / (2.0 * h)));
        }
        j
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let mut rng = SplitMix64::new(0x5eed_0004);
        let mut omegas = vec![Vector3::zeros(), Vector3::new(1e-9, -2e-9, 5e-10), Vector3::new(0.0, 0.0, 3.0)];
        for scale in [1e-3, 0.1, 1.0, 2.5] {
            for _ in 0..10 {
                omegas.push(rng.unit_vector() * scale);
            }
        }
        for omega in omegas {
            let jl = left_jacobian(&omega);
            let jr = right_jacobian(&omega);
            assert!((jl - numeric_jacobian(&omega, true)).norm() < 1e-7, "J_l at {omega:?}");
            assert!((jr - numeric_jacobian(&omega, false)).norm() < 1e-7, "J_r at {omega:?}");
            assert!((left_jacobian_inverse(&omega) * jl - Matrix3::identity()).norm() < 1e-12);
            assert!((right_jacobian_inverse(&omega) * jr - Matrix3::identity()).norm() < 1e-12);
            assert!((jr - jl.transpose()).norm() < 1e-15);
        }
    }

    #[test]
    fn series_and_closed_forms_agree_at_the_switch() {
        let below = Vector3::new(0.0, 0.0, SERIES_ANGLE * (1.0 - 1e-13));
        let above = Vector3::new(0.0, 0.0, SERIES_ANGLE * (1.0 + 1e-13));
        assert!((left_jacobian(&below) - left_jacobian(&above)).norm() < 1e-12);
        assert!((left_jacobian_inverse(&below) - left_jacobian_inverse(&above)).norm() < 1e-12);
    }
}
